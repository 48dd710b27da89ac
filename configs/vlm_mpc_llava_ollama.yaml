# VLM-MPC with LLaVA 1.6 served by Ollama's native API (images in the `images` field, `format`
# schema). Not run here: start `ollama serve` and `ollama pull llava:7b` first.
name: vlm_mpc_llava
scenes: {source: synthetic}
controllers:
  - {name: real_world}
  - {name: mpc}
  - {name: vlm_mpc}
  - {name: vlm_mpc_no_memory}
  - {name: vlm_mpc_no_env}
vlm:
  backend: ollama
  base_url: http://127.0.0.1:11434
  model: llava:7b
  timeout_s: 120
environment: {kind: clip, pretrained: openai, fallback: none}
mpc: {backend: daqp}
