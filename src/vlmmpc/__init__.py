"""VLM-MPC: a vision-language model tunes a longitudinal MPC, replayed in closed loop.

The public API (docs/api.md), imported lazily (PEP 562) so that ``import vlmmpc`` loads no
numerical library::

    import vlmmpc as vm
    scenes = vm.load_scenes(names=["scene-0061"])          # list[Scene]
    res = vm.simulate(scenes[0], theta=vm.DrivingParams(N=10, R=1.5, Q_h=2.0, v_d=6.0, h_d=2.0))
    run = vm.run("configs/mpc.yaml", "runs/first")        # writes the run directory
    run = vm.load_run("runs/first")                       # run.metrics, run.calls, run.trajectory(...)

Units are SI (s, m, m/s, m/s²); ``vm.METRIC_UNITS`` gives the unit of every metrics.csv column.
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

#: public name → module that defines it
_EXPORTS = {
    "load_scenes": "vlmmpc.api", "simulate": "vlmmpc.api", "run": "vlmmpc.api", "load_run": "vlmmpc.api",
    "Run": "vlmmpc.api", "typed_metrics": "vlmmpc.api", "typed_calls": "vlmmpc.api",
    "METRIC_UNITS": "vlmmpc.units", "TRAJECTORY_UNITS": "vlmmpc.units",
    "DrivingParams": "vlmmpc.types", "Scene": "vlmmpc.types", "SceneTags": "vlmmpc.types",
    "StopLine": "vlmmpc.types", "ObstacleTrack": "vlmmpc.types", "InvalidParamsError": "vlmmpc.types",
    "ScenesConfig": "vlmmpc.config", "load_config": "vlmmpc.config", "ConfigError": "vlmmpc.config",
    "RunConfig": "vlmmpc.experiment", "metrics_row": "vlmmpc.experiment", "rebuild_report": "vlmmpc.experiment",
    "ReferenceMemory": "vlmmpc.memory", "MPCConfig": "vlmmpc.control.mpc",
    "SimConfig": "vlmmpc.sim", "SimResult": "vlmmpc.sim", "UpperLayerAnswer": "vlmmpc.sim",
    "UpperLayerContext": "vlmmpc.sim", "replay_log": "vlmmpc.sim",
    "plot_scene": "vlmmpc.report", "write_cards": "vlmmpc.cards", "DataError": "vlmmpc.data.errors",
}

__all__ = sorted(_EXPORTS)
__version__ = "0.1.0"


def __getattr__(name: str) -> Any:
    mod = _EXPORTS.get(name)
    if mod is None:
        raise AttributeError(f"module 'vlmmpc' has no attribute {name!r}")
    value = getattr(import_module(mod), name)
    globals()[name] = value  # later lookups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))


if TYPE_CHECKING:  # for type checkers and IDEs
    from vlmmpc.api import Run, load_run, load_scenes, run, simulate, typed_calls, typed_metrics  # noqa: F401
    from vlmmpc.cards import write_cards  # noqa: F401
    from vlmmpc.config import ConfigError, ScenesConfig, load_config  # noqa: F401
    from vlmmpc.control.mpc import MPCConfig  # noqa: F401
    from vlmmpc.data.errors import DataError  # noqa: F401
    from vlmmpc.experiment import RunConfig, metrics_row, rebuild_report  # noqa: F401
    from vlmmpc.memory import ReferenceMemory  # noqa: F401
    from vlmmpc.report import plot_scene  # noqa: F401
    from vlmmpc.sim import SimConfig, SimResult, UpperLayerAnswer, UpperLayerContext, replay_log  # noqa: F401
    from vlmmpc.types import DrivingParams, InvalidParamsError, ObstacleTrack, Scene, SceneTags, StopLine  # noqa: F401
    from vlmmpc.units import METRIC_UNITS, TRAJECTORY_UNITS  # noqa: F401
