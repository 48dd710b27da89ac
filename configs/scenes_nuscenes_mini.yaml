# The real nuScenes v1.0-mini (download it yourself: https://www.nuscenes.org/download,
# metadata + CAN bus expansion + map expansion v1.3). Not verified here: no real data is
# reachable from the development machine.
scenes:
  source: nuscenes
  dataroot: /data/sets/nuscenes
  version: v1.0-mini
