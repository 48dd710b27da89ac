"""The closed-loop simulator (SPEC §2, §4).

- :mod:`vlmmpc.sim.loop` — the 10 Hz step loop with the asynchronous upper layer
  (:func:`simulate`) and the logged drive on the same grid (:func:`replay_log`);
- :mod:`vlmmpc.sim.obstacles` — which obstacles the MPC respects at a step (leader selection,
  stop lines, crossing-traffic yield);
- :mod:`vlmmpc.sim.contacts` — oriented-box contacts and their at-fault classification;
- :mod:`vlmmpc.sim.batch` — many fixed-θ replays of one scene in lock step
  (:func:`simulate_states_batch`, calibration), the same states as :func:`simulate`.
"""

from vlmmpc.sim.contacts import Contact, ContactMonitor, boxes_overlap, classify
from vlmmpc.sim.loop import (FixedParamsPolicy, SimConfig, SimResult, UpperLayerAnswer, UpperLayerContext,
                             UpperLayerPolicy, _follow_plan, _grid, find_overruns, obstacles_at, replay_log, simulate)
from vlmmpc.sim.batch import batch_supported, simulate_states_batch
from vlmmpc.sim.obstacles import ObstacleView, SceneTracks, prediction_limit, select_obstacles, yield_look_ahead

__all__ = [
    "Contact", "ContactMonitor", "FixedParamsPolicy", "ObstacleView", "SceneTracks", "SimConfig",
    "SimResult", "UpperLayerAnswer", "UpperLayerContext", "UpperLayerPolicy", "boxes_overlap",
    "classify", "find_overruns", "obstacles_at", "prediction_limit", "replay_log", "select_obstacles", "simulate",
    "yield_look_ahead", "simulate_states_batch", "batch_supported",
]
