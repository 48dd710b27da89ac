# The two real scenes published by the paper's authors (nuScenes, CC BY-NC-SA 4.0), read in
# place from the shared folder beside this repository.
scenes:
  source: authors
  dataroot: ../shared/data/authors-example-scenes
