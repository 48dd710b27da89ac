# Ablation "VLM-MPC without M" (paper TABLES 7–8): no reference memory in the prompt.
#   vlmmpc run --config configs/vlm_mpc_no_memory.yaml
# Everything else (embedded SmolLM2, E_t, memory, MPC, loop) comes from configs/vlm_mpc.yaml.
base: vlm_mpc.yaml
name: vlm_mpc_no_memory
controllers:
  - {name: real_world}
  - {name: vlm_mpc}              # beside its ablation, as in TABLE 8
  - {name: vlm_mpc_no_memory, vlm: {fixed_latency_s: 1.5}}
