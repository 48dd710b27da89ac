"""The public API (issue #13 item 4): `import vlmmpc as vm` is light, vm.load_scenes,
vm.simulate(scene, theta=...), vm.DrivingParams with Q = 1, vm.run and vm.load_run."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

import vlmmpc as vm
from vlmmpc.sim import simulate as sim_simulate


def test_import_is_lazy_and_light():
    code = ("import sys, vlmmpc; heavy = [m for m in ('torch', 'casadi', 'pandas', 'numpy', 'matplotlib') "
            "if m in sys.modules]; print(heavy); vlmmpc.DrivingParams; print('pandas' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split("\n")
    assert out[0] == "[]"
    assert out[1] == "False"  # DrivingParams does not pull pandas in
    assert "simulate" in dir(vm) and set(vm.__all__) >= {"load_scenes", "simulate", "run", "load_run", "DrivingParams"}
    with pytest.raises(AttributeError):
        vm.no_such_name


def test_driving_params_q_defaults_to_one():
    p = vm.DrivingParams(N=10, R=1.5, Q_h=2.0, v_d=6.0, h_d=2.0)
    assert p.Q == 1.0 and p == vm.DrivingParams(10, 1.0, 1.5, 2.0, 6.0, 2.0)  # positional order kept
    assert vm.DrivingParams(9, 2.0, 1.0, 1.0, 5.0, 2.0).Q == 2.0
    with pytest.raises(TypeError, match="Q_h, v_d, h_d"):
        vm.DrivingParams(N=10, R=1.5)
    with pytest.raises(TypeError):
        vm.DrivingParams(10, 1.5, 2.0, 6.0, 2.0)  # five positional values: h_d missing, never misread
    import dataclasses
    import pickle

    assert pickle.loads(pickle.dumps(p)) == p and dataclasses.replace(p, N=12).N == 12


def test_load_scenes_and_simulate_with_theta(small_synth):
    scenes = vm.load_scenes(dataroot=small_synth, source="synthetic")
    assert len(scenes) == 3 and all(isinstance(s, vm.Scene) for s in scenes)
    one = vm.load_scenes(dataroot=small_synth, source="synthetic", names=[scenes[1].name])
    assert [s.name for s in one] == [scenes[1].name]
    sc = scenes[0]
    theta = vm.DrivingParams(N=10, R=1.5, Q_h=2.0, v_d=4.0, h_d=2.0)
    res = vm.simulate(sc, theta=theta, mpc={"backend": "daqp"})
    tr = res.trajectory
    assert (tr["v_d"] == 4.0).all() and (tr["Q"] == 1.0).all() and np.isclose(tr["t"].diff().iloc[1], 0.1)
    same = sim_simulate(sc, theta, mpc=vm.MPCConfig(backend="daqp", front_offset=sc.ego.rear_axle_to_front))
    assert np.allclose(tr["v"], same.trajectory["v"])  # a thin wrapper of sim.simulate(memory_theta=...)
    as_dict = vm.simulate(sc, theta={"N": 10, "R": 1.5, "Q_h": 2.0, "v_d": 4.0, "h_d": 2.0}, mpc={"backend": "daqp"})
    assert np.allclose(as_dict.trajectory["v"], tr["v"])
    memory = vm.simulate(sc, mpc={"backend": "daqp"})  # no θ: the memory θ̄ of the scene's cell
    assert memory.trajectory["v_d"].iloc[0] == vm.ReferenceMemory.load().lookup(sc.tags).v_d


def test_run_and_load_run_typed(small_synth, tmp_path):
    name = vm.load_scenes(dataroot=small_synth, source="synthetic")[0].name
    run = vm.run("configs/mpc.yaml", tmp_path / "r", overrides=[f"scenes.dataroot={small_synth}",
                                                              f"scenes.names={json.dumps([name])}",
                                                              "mpc.backend=daqp"])
    assert isinstance(run, vm.Run) and run.controllers == ["real_world", "mpc"] and run.scenes == [name]
    m = run.metrics
    assert m["collision"].dtype == bool and m["rain"].dtype == bool
    assert str(m["n_steps"].dtype) == "Int64" and m["min_pet"].dtype == np.float64
    assert str(m["controller"].dtype) == "string"
    assert run.calls.empty and "table4_min_pet" in run.tables
    tr = run.trajectory(name, "mpc")
    assert {"t", "s", "v", "a", "u", "gap", "v_d"} <= set(tr.columns)
    both = run.trajectories()
    assert set(both["controller"]) == {"real_world", "mpc"}
    again = vm.load_run(tmp_path / "r")
    pd.testing.assert_frame_equal(again.metrics, m)
    with pytest.raises(KeyError):
        run.trajectory(name, "vlm_mpc")
    with pytest.raises(vm.DataError):
        vm.load_run(tmp_path / "nothing")
    for col in ("min_pet", "rms_acc", "min_headway", "collision_time"):
        assert col in vm.METRIC_UNITS and col in m.columns
    # one-line reprs in a notebook (a Run's dumped the manifest and frames: 5-16k characters)
    assert again.status == "complete"
    scene = vm.load_scenes(dataroot=small_synth, source="synthetic", names=[name])[0]
    res = vm.simulate(scene, mpc={"backend": "daqp"})
    for obj, want in ((again, "status='complete'"), (scene, name), (res, "steps")):
        text = repr(obj)
        assert want in text and "\n" not in text and len(text) < 400, text


def test_typed_calls_parse_theta():
    calls = pd.DataFrame({"t_call": ["0.0", "5.0"], "valid": ["True", "False"], "theta": ["[10, 1.0, 1.5, 2, 5, 2.5]", None],
                          "controller": ["vlm_mpc", "vlm_mpc"]})
    out = vm.typed_calls(calls)
    assert out["theta"].iloc[0] == [10, 1.0, 1.5, 2, 5, 2.5] and out["theta"].iloc[1] is None
    assert list(out["valid"]) == [True, False] and out["t_call"].dtype == np.float64
