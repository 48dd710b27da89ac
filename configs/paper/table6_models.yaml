# The paper's TABLE 6 (completion rate per foundation model) and Figs. 8–9 (response times):
# every upper-layer controller, one row per controller × model. Offline only the embedded
# SmolLM2 is available; add a controller per model with its own `vlm:` to compare models, e.g.
#   - {name: vlm_mpc, label: vlm_mpc_gpt4o_mini, vlm: {backend: openai, base_url: "https://api.openai.com/v1",
#      model: gpt-4o-mini, api_key_env: OPENAI_API_KEY, clamp: false, retries: 2, reasoning: true}}
#   vlmmpc run --config configs/paper/table6_models.yaml
base: ../vlm_mpc.yaml
name: paper_table6_models
controllers:
  - {name: real_world}
  - {name: llm_to_action, vlm: {fixed_latency_s: 1.5}}
  - {name: llm_mpc, vlm: {fixed_latency_s: 1.5}}
  - {name: vlm_mpc}
vlm:
  prefix_reuse: false           # as configs/paper.yaml: every prompt evaluated whole
  threads: 1
