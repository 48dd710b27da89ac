# LLM-to-Action (SPEC §5): the LLM plans s at +0.5…+3 s every upper_dt, followed
# kinematically without the MPC.
#   vlmmpc run --config configs/llm_to_action.yaml
# Everything else (embedded SmolLM2, E_t, memory, MPC, loop) comes from configs/vlm_mpc.yaml.
base: vlm_mpc.yaml
name: llm_to_action
controllers:
  - {name: real_world}
  - {name: llm_to_action, vlm: {fixed_latency_s: 1.5}}    # the text model's response time (paper Fig. 9)
