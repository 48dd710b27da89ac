# Calibrate the reference memory from data (SPEC §6):
#   vlmmpc build-memory --config configs/build_memory.yaml [--out runs/memory/memory.yaml]
# Per scene, θ is fitted so that the closed-loop MPC replay reproduces the logged ego; then
# Welch t / Mann-Whitney U tests per parameter and factor decide which cells are merged.
name: memory
scenes:
  source: synthetic            # synthetic (no dataroot: generated on first use) | nuscenes | authors (set dataroot)
  version: v1.0-mini
mpc:
  backend: daqp                # the condensed QP, agrees with ipopt to 1e-6 (and the batched replays need it)
sim:
  crossing_yield: true
calibration:
  bounds: {N: [5, 15], R: [0.1, 5.0], Q_h: [0.1, 5.0], v_d: [0.5, 15.0], h_d: [0.5, 4.0]}
  Q: 1.0                       # fixed, as in the paper
  weight_s: 1.0                # loss = weight_s * RMSE(s) [m] + weight_v * RMSE(v) [m/s]
  weight_v: 1.0
  popsize: 4                   # differential evolution; budget = popsize * 5 * (maxiter + 1) = 360 replays
  maxiter: 17
  updating: deferred           # deferred: a generation's replays run batched (fast) | immediate: one at a
                               # time (memories built before 2026-12-18 used immediate, popsize 8, maxiter 8)
  early_stop: true             # deferred: stop a trial's replay once it is surely rejected (the same fit)
  seed: 0
  max_rmse: 1.5                # quality filter (weighted m + m/s): worse fits are dropped and listed
  ident_delta: 0.15            # identifiability probe: ± this share of each parameter's range
  ident_tol: 0.02              # ... must raise the loss by more than this
  min_excitation_s: 4.0        # v_d needs this long free, h_d / Q_h this long following
statistics:
  alpha: 0.05
  test: welch                  # welch | mannwhitney | either | both: which p decides a merge
executor:
  kind: process                # serial | process | ray (a local Ray, or address: to join a cluster)
  workers: 2
