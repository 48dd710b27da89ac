# LLM-MPC (SPEC §5): text only, memory, θ set once at t = 0.
#   vlmmpc run --config configs/llm_mpc.yaml
# Everything else (embedded SmolLM2, E_t, memory, MPC, loop) comes from configs/vlm_mpc.yaml.
base: vlm_mpc.yaml
name: llm_mpc
controllers:
  - {name: real_world}
  - {name: llm_mpc, vlm: {fixed_latency_s: 1.5}}    # Llama 3.1's response time (paper Fig. 9)
