# The paper's full comparison (every controller and ablation, TABLES 4-8) at the paper's scale:
# 303 synthetic scenes with the embedded model (configs/vlm_mpc.yaml). The first run asks the
# model every call (hours on 2 cores; see docs/upper-layer.md for the measured rate); re-runs replay the
# response cache.
#   vlmmpc run --config configs/paper_scale.yaml
base: vlm_mpc.yaml
name: paper_scale
scenes:
  synthetic: {n_scenes: 303, seed: 0, images: true}
