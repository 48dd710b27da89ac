"""Controllers (SPEC §5): each one runs a scene and returns a :class:`~vlmmpc.sim.SimResult`.

``real_world`` replays the log (metrics only); every other controller is an
:class:`UpperLayerMPC`: ``mpc`` drives the MPC with the memory θ̄ of the scene's cell, fixed for
the whole scene; the VLM/LLM controllers plug their upper-layer policy into the same simulator.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

from vlmmpc.control.mpc import MPCBank, MPCConfig
from vlmmpc.memory import ReferenceMemory
from vlmmpc.sim import FixedParamsPolicy, SimConfig, SimResult, replay_log, simulate
from vlmmpc.types import Scene


class Controller(Protocol):
    """``name`` labels the results; ``run`` drives one scene."""

    name: str

    def run(self, scene: Scene) -> SimResult: ...


@dataclass
class RealWorld:
    """The logged human/AV trajectory, evaluated with the same metrics. ``mpc``: the run's lower
    layer, whose braking limit and engine lag set the crossing-traffic look-ahead of the obstacle
    selection (SPEC §2) as for the simulated controllers (None: the defaults)."""

    sim: SimConfig
    name: str = "real_world"
    mpc: MPCConfig | None = None

    def run(self, scene: Scene) -> SimResult:
        return replay_log(scene, self.sim, self.mpc)


@dataclass
class UpperLayerMPC:
    """An MPC whose θ comes from an upper-layer policy: the memory θ̄ of the scene's cell is in
    force until the policy's first answer arrives. With the default :class:`FixedParamsPolicy`
    (never called) this is the ``mpc`` baseline; ``vlm_mpc``, ``llm_mpc``, ``llm_to_action``
    and the ablations plug their policy in."""

    memory: ReferenceMemory
    mpc: MPCConfig
    sim: SimConfig
    policy: object = field(default_factory=FixedParamsPolicy)
    name: str = "mpc"

    def __post_init__(self) -> None:
        self._bank = MPCBank(self.mpc)

    def run(self, scene: Scene) -> SimResult:
        theta = self.memory.lookup(scene.tags)
        return simulate(scene, theta, self.policy, mpc=self.mpc, cfg=self.sim, bank=self._bank)


CONTROLLERS = {"real_world": RealWorld, "mpc": UpperLayerMPC, "vlm_mpc": UpperLayerMPC,
               "llm_mpc": UpperLayerMPC, "vlm_mpc_no_memory": UpperLayerMPC,
               "vlm_mpc_no_env": UpperLayerMPC, "llm_to_action": UpperLayerMPC}
