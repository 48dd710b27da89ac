# The gap cost (SPEC §3, issue #10 item 8): eq. 15 as written (`two_sided`, the default — it also
# penalises a gap *larger* than h_d·v + d0, so a far or stationary obstacle pulls the ego above
# v_d) beside `one_sided` (only a gap shorter than h_d·v + d0 costs), for the MPC baseline and
# VLM-MPC, side by side in TABLES 4–5 (one column per label), on the synthetic set.
#   vlmmpc run --config configs/paper/gap_cost.yaml           # with the upper layer (embedded default)
#   vlmmpc run --config configs/paper/gap_cost_mpc.yaml       # the MPC only (seconds)
#   vlmmpc run --config configs/paper/gap_cost_authors.yaml   # the MPC only, the authors' real scenes
# A controller's `mpc:` keys are merged over the run's `mpc` section (like `vlm:`); e.g. add
# `{name: mpc, label: mpc_headway, mpc: {gap_cost: one_sided, min_time_headway: 1.0}}` for the
# authors' 1 s minimum time headway as a soft constraint. The memory (TABLE 2) was fitted for
# eq. 15; `vlmmpc build-memory --set mpc.gap_cost=one_sided` fits one for the one-sided cost.
base: ../vlm_mpc.yaml
name: paper_gap_cost
scenes:
  source: synthetic
  dataroot: null               # the default synthetic set, generated into the cache (as configs/mpc.yaml)
memory: ../memory/paper_table2.yaml   # TABLE 2 (relative to this file's folder)
controllers:
  - {name: real_world}
  - {name: mpc}                                                        # two_sided (eq. 15)
  - {name: mpc, label: mpc_one_sided, mpc: {gap_cost: one_sided}}
  - {name: vlm_mpc}                                                    # two_sided (eq. 15)
  - {name: vlm_mpc, label: vlm_mpc_one_sided, mpc: {gap_cost: one_sided}}
mpc:
  gap_cost: two_sided          # the run's default; the *_one_sided controllers override it
