# VLM-MPC with GPT-4o (or gpt-4o-mini) through the OpenAI API. Not run here (no internet):
#   export OPENAI_API_KEY=...; vlmmpc run --config configs/vlm_mpc_gpt4o.yaml
# Any OpenAI-compatible server works the same way (vLLM, SGLang, llama.cpp server, Ollama /v1):
# set base_url and model.
name: vlm_mpc_gpt4o
scenes: {source: synthetic}
controllers:
  - {name: real_world}
  - {name: mpc}
  - {name: llm_mpc}
  - {name: vlm_mpc}
vlm:
  backend: openai
  base_url: https://api.openai.com/v1
  model: gpt-4o
  api_key_env: OPENAI_API_KEY
  structured: json_schema
  timeout_s: 60
environment: {kind: clip, pretrained: openai, fallback: none}
mpc: {backend: daqp}
