"""Lower layer: the engine-lag plant and the longitudinal MPC (SPEC §2–§3)."""

from vlmmpc.control.mpc import MPCConfig, MPCResult, LongitudinalMPC, MPCBank
from vlmmpc.control.plant import Plant, discretize

__all__ = ["MPCConfig", "MPCResult", "LongitudinalMPC", "MPCBank", "Plant", "discretize"]
