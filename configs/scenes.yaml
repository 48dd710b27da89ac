# Which scenes to load (used by `vlmmpc scenes --config configs/scenes.yaml`; `vlmmpc run` and
# `vlmmpc build-memory` configs embed the same `scenes:` section).
scenes:
  source: synthetic            # synthetic | nuscenes | authors
  dataroot: null               # synthetic + null: generated on first use into the cache (the path is
                               # printed); a folder must already hold a dataset (`vlmmpc synth --out DIR`);
                               # a relative path is read from this file's folder
  version: v1.0-mini
  names: []                    # empty = all scenes
  use_can_bus: true            # ego speed from CAN bus vehicle_monitor when present
  cache_dir: null              # default: $VLMMPC_CACHE or ~/.cache/vlmmpc
  strict: false                # true: a bad scene is an error instead of a skip with a warning
  # n_scenes: 16 = the default set (2 scenes per rain x night x intersection cell, each cell with
  # a moving leader); larger N adds distinct scenes of the default mix (up to ~900; a custom
  # mix: `vlmmpc synth --scenes N --mix mix.yaml --out DIR`, then point dataroot at DIR)
  synthetic: {n_scenes: 16, seed: 0, noise: 1.0, duration: 20.0, images: true}
  build:                       # SPEC §1 data-layer knobs
    corridor_half_width: 1.5   # m; an object is in the corridor when |d| - w/2 is below it
    stop_speed: 0.5            # m/s; the logged ego counts as stopped below it
    queue_distance: 25.0       # m; a stop this far before a stop line counts as a stop for it
    overshoot: 1.5             # m; tolerance past the stop line polygon's exit edge
    track_speed_window: 1.6    # s; local fit giving an object's own along-path speed
    ego_speed_window: 2.5      # s; Savitzky-Golay window when there is no CAN bus
  ego: {length: 4.8, rear_axle_to_front: 3.8, width: 1.9}
