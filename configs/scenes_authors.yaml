# The two real scenes published by the paper's authors (nuScenes, CC BY-NC-SA 4.0), read in
# place from the shared folder beside this repository. Their CSV carries no description, so the
# tags (rain, night, intersection, parking lot), place and description come from a tags table:
# configs/authors_scenes_tags.csv ships it for these two scenes (the shared folder is
# read-only). For your own folders of that format, put a scenes.csv beside them (found by
# default) or point tags_table at one; a scene without a row is loaded untagged and reported.
# Paths are relative to this file's folder (configs/).
scenes:
  source: authors
  dataroot: ../../shared/data/authors-example-scenes
  tags_table: authors_scenes_tags.csv
