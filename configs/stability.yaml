# Response stability (issue #14 item 2; docs/explain.md): each prompt asked K times with sampling.
#   vlmmpc stability --config configs/stability.yaml --repeats 5
# Repeat r runs the whole config at vlm.temperature (> 0) with vlm.seed + r into OUT/r<r>/ (a full
# run with its own report); the analysis (θ spread per controller and component, out-of-bounds
# answers, influence, closed-loop effect, θ distributions) is OUT/stability.md. The embedded
# SmolLM2 of vlm_mpc.yaml by default; point vlm at a real VLM for a meaningful measurement.
base: vlm_mpc.yaml
name: stability
scenes:
  names: [scene-0061, scene-0103, scene-0553, scene-0655]   # a few scenes: K repeats of each
controllers:
  - {name: mpc}                  # the closed-loop reference (added anyway when missing)
  - {name: llm_mpc}
  - {name: vlm_mpc}
  - {name: vlm_mpc_no_memory}    # the paper's claim: memory stabilises the answers
  - {name: vlm_mpc_no_env}       # ... and so does the environment encoder
vlm:
  temperature: 0.7               # sampling; --temperature overrides
  seed: 0                        # repeat r uses seed + r (recorded in seeds.csv)
executor:
  kind: serial
