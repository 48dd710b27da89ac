# The MPC baseline (paper §3.1.3): the memory θ̄ of each scene's (rain, night, intersection)
# cell, fixed for the whole scene, against the logged real-world trajectory.
#   vlmmpc run --config configs/mpc.yaml [--out DIR] [--set mpc.backend=ipopt ...]
name: mpc
# Relative paths in a config are read from the config file's folder.
scenes:
  source: synthetic            # no dataroot: generated on first use into the cache (the path is printed)
  version: v1.0-mini
controllers:
  - {name: real_world}
  - {name: mpc}
memory: package:memory/paper_table2.yaml   # the paper's TABLE 2, shipped with the package; or a path to your own
mpc:
  backend: daqp                # daqp (condensed QP, the fastest) | ipopt (the reference) | qpoases | osqp
  tau: 0.5                     # s, engine lag
  d0: 2.0                      # m, standstill gap
  v_min: 0.0
  v_max: 20.0                  # m/s, a limit, not the desired speed
  u_min: -3.5                  # m/s²
  u_max: 3.0
  rho: 10000.0                 # quadratic slack weight
  soft_min_gap: false          # optional gap_k >= d_min (off in the paper configuration)
sim:
  dt: 0.1                      # s, control step (Δt^l); at most 0.5 s and at most upper_dt
  upper_dt: 5.0                # s, upper-layer period (Δt^u)
  latency: measured            # measured | fixed | none
  crossing_yield: true         # yield to crossing traffic (beyond the paper; SPEC §2)
  look_ahead: 2.0              # s
  stop_on_collision: false
  follow_overtakers: false     # SPEC §2: a car that came from behind is never followed, even once ahead
executor:
  kind: serial                 # serial | process (scenes spread over worker processes)
  workers: 2
