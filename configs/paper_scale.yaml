# The paper's full comparison (every controller and ablation, TABLES 4-8) at the paper's scale:
# 303 synthetic scenes with the embedded model (configs/vlm_mpc.yaml). The first run asks the
# model every call (2 h 05 min on a 2-core Zen 5 VM, 5151 calls; docs/results.md has the tables and
# timings); re-runs replay the response cache.
#   vlmmpc run --config configs/paper_scale.yaml
base: vlm_mpc.yaml
name: paper_scale
scenes:
  synthetic: {n_scenes: 303, seed: 0, images: true}
