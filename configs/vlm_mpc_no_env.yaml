# Ablation "VLM-MPC without E" (paper TABLES 7–8): no environment description E_t.
#   vlmmpc run --config configs/vlm_mpc_no_env.yaml
# Everything else (embedded SmolLM2, E_t, memory, MPC, loop) comes from configs/vlm_mpc.yaml.
base: vlm_mpc.yaml
name: vlm_mpc_no_env
controllers:
  - {name: real_world}
  - {name: vlm_mpc}              # beside its ablation, as in TABLE 8
  - {name: vlm_mpc_no_env}
