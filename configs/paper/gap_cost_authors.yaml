# configs/paper/gap_cost_mpc.yaml on the two real scenes published by the paper's authors
# (nuScenes, CC BY-NC-SA 4.0, read in place from the shared folder beside this repository; the
# same scenes as configs/scenes_authors.yaml).
#   vlmmpc run --config configs/paper/gap_cost_authors.yaml
base: gap_cost_mpc.yaml
name: paper_gap_cost_authors
scenes:
  source: authors
  dataroot: ../../../shared/data/authors-example-scenes   # relative to this file's folder
  tags_table: ../authors_scenes_tags.csv                  # their tags (the CSV has none): configs/
