# The MPC-only part of the paper's comparison at the paper's scale: 303 synthetic scenes (the
# paper evaluates 303 nuScenes scenes), the default cell and scenario mix (every cell of
# TABLES 4-5 with at least 20 scenes, most with a moving leader). No images: no controller here
# looks at the camera.
#   vlmmpc run --config configs/paper_scale_mpc.yaml
# 850 scenes (the trainval size): --set scenes.synthetic.n_scenes=850
base: mpc.yaml
name: paper_scale_mpc
scenes:
  synthetic: {n_scenes: 303, seed: 0, images: false}
