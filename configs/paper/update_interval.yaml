# The paper's future work (§4): how the frequency of the asynchronous upper layer affects the
# closed loop. VLM-MPC with Δt^u ∈ {1, 2, 5, 10 s, once per scene}, each with the latency the
# answers really take (`measured`, replayed from the response cache on a re-run) and with none
# (answers take effect at once). The report plots min PET, RMS^a and the share of calls skipped
# because the upper layer was still busy against Δt^u (figures/update_interval.png).
#   vlmmpc run --config configs/paper/update_interval.yaml
# Only new prompts cost model time: the Δt^u = 5 s rows reuse the answers of configs/vlm_mpc.yaml.
base: ../vlm_mpc.yaml
name: paper_update_interval
controllers:
  - {name: real_world}
  - {name: mpc}
  - {name: vlm_mpc, label: vlm_mpc_dt1,        sim: {upper_dt: 1.0,    latency: measured}}
  - {name: vlm_mpc, label: vlm_mpc_dt2,        sim: {upper_dt: 2.0,    latency: measured}}
  - {name: vlm_mpc, label: vlm_mpc_dt5,        sim: {upper_dt: 5.0,    latency: measured}}
  - {name: vlm_mpc, label: vlm_mpc_dt10,       sim: {upper_dt: 10.0,   latency: measured}}
  - {name: vlm_mpc, label: vlm_mpc_once,       sim: {upper_dt: 1000.0, latency: measured}}  # one call at t = 0
  - {name: vlm_mpc, label: vlm_mpc_dt1_nolat,  sim: {upper_dt: 1.0,    latency: none}}
  - {name: vlm_mpc, label: vlm_mpc_dt2_nolat,  sim: {upper_dt: 2.0,    latency: none}}
  - {name: vlm_mpc, label: vlm_mpc_dt5_nolat,  sim: {upper_dt: 5.0,    latency: none}}
  - {name: vlm_mpc, label: vlm_mpc_dt10_nolat, sim: {upper_dt: 10.0,   latency: none}}
  - {name: vlm_mpc, label: vlm_mpc_once_nolat, sim: {upper_dt: 1000.0, latency: none}}
