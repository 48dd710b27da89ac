# The paper's TABLE 7 (completion rate of the ablations) and TABLE 8 (their minimum PET and
# RMS^a per cell): VLM-MPC without the reference memory M, without the environment encoder E,
# and VLM-MPC itself.
#   vlmmpc run --config configs/paper/table7_8_ablations.yaml
base: ../vlm_mpc.yaml
name: paper_table7_8_ablations
controllers:
  - {name: real_world}
  - {name: vlm_mpc}
  - {name: vlm_mpc_no_memory, vlm: {fixed_latency_s: 1.5}}
  - {name: vlm_mpc_no_env}
vlm:
  prefix_reuse: false           # as configs/paper.yaml: every prompt evaluated whole
  threads: 1
