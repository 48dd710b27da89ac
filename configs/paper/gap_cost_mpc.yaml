# The MPC-only part of configs/paper/gap_cost.yaml: the MPC baseline with eq. 15 as written
# (`mpc`) and with the one-sided gap cost (`mpc_one_sided`) beside the logged drive, synthetic set,
# DAQP (the default backend, as configs/mpc.yaml; IPOPT, the reference: --set mpc.backend=ipopt). No upper layer: runs in seconds.
#   vlmmpc run --config configs/paper/gap_cost_mpc.yaml
base: ../mpc.yaml
name: paper_gap_cost_mpc
controllers:
  - {name: real_world}
  - {name: mpc}                                                        # two_sided (eq. 15)
  - {name: mpc, label: mpc_one_sided, mpc: {gap_cost: one_sided}}
