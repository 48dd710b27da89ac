# The paper's TABLE 4 (minimum PET) and TABLE 5 (smoothness RMS^a) and Fig. 7: real world, MPC,
# LLM-to-Action, LLM-MPC and VLM-MPC over the 8 scenario cells.
#   vlmmpc run --config configs/paper/table4_5.yaml
base: ../vlm_mpc.yaml
name: paper_table4_5
controllers:
  - {name: real_world}
  - {name: mpc}
  - {name: llm_to_action, vlm: {fixed_latency_s: 1.5}}
  - {name: llm_mpc, vlm: {fixed_latency_s: 1.5}}
  - {name: vlm_mpc}
vlm:
  prefix_reuse: false           # as configs/paper.yaml: every prompt evaluated whole
  threads: 1
