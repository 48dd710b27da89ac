# VLM-MPC with LLaVA 1.6 (Mistral 7B) run in-process by transformers (`backend: hf`). Not run or
# verified here: it needs `pip install 'vlmmpc[hf]'`, a GPU-sized machine (the 7B model in
# bfloat16 takes about 16 GB of GPU memory; on a CPU it is impractically slow) and the weights:
# downloaded from the hub on first use when online, otherwise fetched beforehand on a machine with
# internet (`hf download llava-hf/llava-v1.6-mistral-7b-hf`) and found in the HF cache, or saved
# to a directory named by `model_path` below.
name: vlm_mpc_llava_hf
scenes: {source: synthetic}
controllers:
  - {name: real_world}
  - {name: mpc}
  - {name: vlm_mpc}
  - {name: vlm_mpc_no_memory}
  - {name: vlm_mpc_no_env}
vlm:
  backend: hf
  model: llava-hf/llava-v1.6-mistral-7b-hf
  # model_path: models/llava-v1.6-mistral-7b-hf   # a local directory instead of the hub id
  # device: auto    # auto | cpu | cuda
  # dtype: auto     # auto (bfloat16 on a GPU) | float32 | bfloat16 | float16
  timeout_s: 120
environment: {kind: clip, pretrained: openai, fallback: none}
mpc: {backend: daqp}
