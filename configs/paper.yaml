# Every table and figure of the paper in one run, on the synthetic set, fully offline:
#   vlmmpc run --config configs/paper.yaml        # → runs/paper/report.md (+ report.html)
#   vlmmpc report runs/paper                      # rebuild tables/figures without re-simulating
# TABLE 4 (min PET) and TABLE 5 (RMS^a): real world, MPC, LLM-to-Action, LLM-MPC, VLM-MPC;
# TABLE 6 (completion and response time per controller and model); TABLES 7–8 (the ablations
# without M / without E beside VLM-MPC); Fig. 7 (v–a distributions), Figs. 8–9 (response times).
# The published numbers are shown beside ours, labelled "paper" (their PET was a centre
# time-headway and their RMS half the true value: SPEC §7). One result per config:
# configs/paper/table4_5.yaml, table6_models.yaml, table7_8_ablations.yaml.
#
# Upper layer: the embedded SmolLM2-135M (configs/vlm_mpc.yaml) — it exercises the real pipeline,
# it is not a good driver. TABLE 6 compares foundation models: add one controller per model with
# its own `vlm:` (merged over the section below), e.g.
#   - {name: vlm_mpc, label: vlm_mpc_gpt4o, vlm: {backend: openai, base_url: "https://api.openai.com/v1",
#      model: gpt-4o, api_key_env: OPENAI_API_KEY, clamp: false, retries: 2, reasoning: true}}
#   - {name: vlm_mpc, label: vlm_mpc_llava, vlm: {backend: ollama, base_url: "http://127.0.0.1:11434",
#      model: "llava:7b", clamp: false, reasoning: true}}
base: vlm_mpc.yaml
name: paper
controllers:
  - {name: real_world}
  - {name: mpc}
  - {name: llm_to_action, vlm: {fixed_latency_s: 1.5}}
  - {name: llm_mpc, vlm: {fixed_latency_s: 1.5}}
  - {name: vlm_mpc}
  - {name: vlm_mpc_no_memory, vlm: {fixed_latency_s: 1.5}}
  - {name: vlm_mpc_no_env}
# Reproducibility first: llama.cpp's prefix reuse gave answers that differ from a fresh evaluation
# of the same prompt, and so did another thread count (docs/upper-layer.md), so the paper run
# evaluates every prompt whole on one thread per worker.
# Answers take effect after the paper's response times (sim.latency: fixed, from vlm_mpc.yaml).
vlm:
  prefix_reuse: false
  threads: 1                     # the whole evaluation also depends on the thread split (docs/upper-layer.md)
