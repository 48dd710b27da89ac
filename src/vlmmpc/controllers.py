"""Controllers (SPEC §5): each one runs a scene and returns a :class:`~vlmmpc.sim.SimResult`.

``real_world`` replays the log (metrics only); ``mpc`` drives the MPC with the memory θ̄ of
the scene's cell, fixed for the whole scene. The VLM/LLM controllers plug their upper-layer
policy into the same simulator.
"""

from __future__ import annotations

from dataclasses import dataclass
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
    """The logged human/AV trajectory, evaluated with the same metrics."""

    sim: SimConfig
    name: str = "real_world"

    def run(self, scene: Scene) -> SimResult:
        return replay_log(scene, self.sim)


@dataclass
class MemoryMPC:
    """The MPC baseline: θ̄ = M(cell of the scene's ground-truth tags), never updated."""

    memory: ReferenceMemory
    mpc: MPCConfig
    sim: SimConfig
    name: str = "mpc"

    def __post_init__(self) -> None:
        self._bank = MPCBank(self.mpc)

    def run(self, scene: Scene) -> SimResult:
        theta = self.memory.lookup(scene.tags)
        return simulate(scene, theta, FixedParamsPolicy(), mpc=self.mpc, cfg=self.sim, bank=self._bank)


@dataclass
class UpperLayerMPC:
    """An MPC driven by an upper-layer policy (``vlm_mpc``, ``llm_mpc`` and the ablations):
    the memory θ̄ of the scene's cell is in force until the policy's first answer arrives."""

    memory: ReferenceMemory
    policy: object
    mpc: MPCConfig
    sim: SimConfig
    name: str = "vlm_mpc"

    def __post_init__(self) -> None:
        self._bank = MPCBank(self.mpc)

    def run(self, scene: Scene) -> SimResult:
        theta = self.memory.lookup(scene.tags)
        return simulate(scene, theta, self.policy, mpc=self.mpc, cfg=self.sim, bank=self._bank)


CONTROLLERS = {"real_world": RealWorld, "mpc": MemoryMPC, "vlm_mpc": UpperLayerMPC,
               "llm_mpc": UpperLayerMPC, "vlm_mpc_no_memory": UpperLayerMPC,
               "vlm_mpc_no_env": UpperLayerMPC, "llm_to_action": UpperLayerMPC}
