"""Regression tests from the audit of the authors' CSV loader (vlmmpc.data.authors_csv), 2026-12-21:
a driver still waiting inside a stop-line polygon at the end of the scene (the line never bound),
and an ego that never moves (its heading was taken as 0, losing the car ahead).
Scenes are synthetic, written in the authors' vehs_trj2.csv layout (the two real scenes of
shared/data/authors-example-scenes are nuScenes data, CC BY-NC-SA 4.0; only their format is used).
"""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from vlmmpc.data.authors_csv import authors_stop_lines, load_authors_scene

REPO = Path(__file__).resolve().parents[1]


# scenes written in the authors' vehs_trj2.csv layout, with known geometry
T0 = 1542194200.147672

def times(n, seed=0, dt=0.5, jitter=0.05):
    rng = np.random.default_rng(seed)
    d = dt + rng.uniform(-jitter, jitter, n - 1)
    return T0 + np.concatenate([[0.0], np.cumsum(d)])

def straight(s, heading=0.3, x0=786.75, y0=2366.13):
    c, sn = np.cos(heading), np.sin(heading)
    return x0 + s * c, y0 + s * sn, np.full_like(np.asarray(s, float), heading)

def make(ts, ego_s, objects, *, geom=straight, stop_tokens=None, need_stop=None, flag_rule=True):
    """objects: dict id -> (s_array (nan = absent), d_array). Returns DataFrame in the authors' layout."""
    ex, ey, eh = geom(np.asarray(ego_s, float))
    rows = []
    n = len(ts)
    for i in range(n):
        rows.append(dict(vehicle_id="ego_vehicle", timestamp=ts[i], t=np.round(ts[i]*2)/2, x=ex[i], y=ey[i],
                         delta_x=0.0, delta_y=0.0, front_vehicle=0,
                         stop_line_token=(stop_tokens[i] if stop_tokens is not None else None),
                         stop_line_need_stop=(need_stop[i] if need_stop is not None else None)))
    objrows = []
    for vid, (os_, od) in objects.items():
        os_ = np.asarray(os_, float); od = np.asarray(od, float)
        ox, oy, oh = geom(os_)
        # lateral offset: left normal
        ox = ox - od * np.sin(oh); oy = oy + od * np.cos(oh)
        for i in range(n):
            if not np.isfinite(os_[i]): continue
            dx, dy = ox[i] - ex[i], oy[i] - ey[i]
            fwd = dx * np.cos(eh[i]) + dy * np.sin(eh[i]); left = -dx * np.sin(eh[i]) + dy * np.cos(eh[i])
            objrows.append(dict(vehicle_id=vid, timestamp=ts[i], t=np.round(ts[i]*2)/2, x=ox[i], y=oy[i],
                                delta_x=fwd, delta_y=left, front_vehicle=0, stop_line_token=None, stop_line_need_stop=None, _i=i))
    ob = pd.DataFrame(objrows)
    if flag_rule and len(ob):
        # the authors' rule: |delta_y| < 2 and 0 <= delta_x < 200, nearest delta_x
        for i, g in ob.groupby("_i"):
            c = g[(g.delta_y.abs() < 2.0) & (g.delta_x >= 0) & (g.delta_x < 200)]
            if len(c):
                ob.loc[c.delta_x.idxmin(), "front_vehicle"] = 1
    df = pd.concat([pd.DataFrame(rows), ob.drop(columns="_i") if len(ob) else ob], ignore_index=True)
    return df


def _write(folder: Path, df: pd.DataFrame) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    df.to_csv(folder / "vehs_trj2.csv", index=False)
    return folder


def _load(folder: Path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return load_authors_scene(folder)


def _run(root: Path, out: Path) -> pd.DataFrame:
    from vlmmpc.config import load_config
    from vlmmpc.experiment import RunConfig, run_experiment

    cfg = load_config(REPO / "configs" / "mpc.yaml", RunConfig,
                      ["scenes.source=authors", f"scenes.dataroot={root}",
                       "controllers=[{name: real_world}, {name: mpc}]"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run_experiment(cfg, out)
    return pd.read_csv(out / "metrics.csv")


# ------------------------------------------------------------------------------------------
# 1. A driver who stops inside a stop-line polygon and is still waiting when the scene ends


def _stop_scene(wait_to_end: bool) -> pd.DataFrame:
    n = 39
    ts = times(n)
    t = ts - ts[0]
    if wait_to_end:   # 8 m/s, brakes at 2 m/s² from t = 2 s, stands still to the end (red light)
        prof = lambda tt: np.where(tt < 2, 8.0, np.where(tt < 6, 8.0 - 2.0 * (tt - 2), 0.0))
    else:             # same, but moves off at t = 12 s
        prof = lambda tt: np.where(tt < 2, 8.0, np.where(tt < 6, 8.0 - 2.0 * (tt - 2),
                                                         np.where(tt < 12, 0.0, np.minimum(2.0 * (tt - 12), 8.0))))
    tt = np.linspace(0, t[-1], 20001)
    vv = prof(tt)
    ss = np.concatenate([[0.0], np.cumsum(0.5 * (vv[1:] + vv[:-1]) * np.diff(tt))])
    es = np.interp(t, tt, ss)
    s_stop = float(np.interp(7.0, t, es))  # 32 m: rear axle while waiting
    # the stop-line polygon spans rear-axle positions [s_stop - 2, s_stop + 6] along the road:
    # the authors' step5 writes its token on every ego row whose pose is inside it, and
    # need_stop = 1 (>= 3 slow keyframes inside)
    tok = np.array(["SL1" if s_stop - 2.0 <= s <= s_stop + 6.0 else None for s in es], dtype=object)
    need = np.array([1 if x else None for x in tok], dtype=object)
    return make(ts, es, {}, stop_tokens=tok, need_stop=need)


def test_control_stop_and_go_inside_the_polygon_binds(tmp_path):
    """Control (passes today): the same stop, the driver moves off at t = 12 s -> binds."""
    sc = _load(_write(tmp_path / "stopgo", _stop_scene(wait_to_end=False)))
    (sl,) = sc.stop_lines
    assert sl.bind_start is not None and sl.bind_end == pytest.approx(12.0, abs=0.3)


def test_stop_line_binds_when_the_driver_still_waits_inside_it_at_the_end(tmp_path):
    d = _write(tmp_path / "stop_end", _stop_scene(wait_to_end=True))
    assert float(authors_stop_lines(d)["need_stop"].iloc[0]) == 1.0  # the authors: a stop line to stop at
    sc = _load(d)
    (sl,) = sc.stop_lines
    # the logged driver stood still with the rear axle inside the polygon from t ~= 6 s to the
    # end: SPEC §1 "binds while the logged driver was stopped at or before it" -> binds for the
    # whole scene (the assembler's own rule gives bind_end = t[-1] + 1 when still stopped)
    assert sl.bind_start is not None, f"stop line never binds: {sl}"
    assert sl.bind_end > sc.t[-1]


def test_mpc_does_not_run_the_stop_line_the_driver_waited_at(tmp_path):
    root = tmp_path / "scenes"
    _write(root / "stop_end", _stop_scene(wait_to_end=True))
    m = _run(root, tmp_path / "run").set_index("controller")
    sc = _load(root / "stop_end")
    tr = pd.read_parquet(tmp_path / "run" / "trajectories" / "stop_end__mpc.parquet")
    s_line = sc.stop_lines[0].s
    # either the MPC stops before the line, or running it is reported as an overrun
    assert tr["front_s"].max() <= s_line + 0.5 or bool(m.loc["mpc", "stop_line_overrun"]), (
        f"MPC front bumper reaches {tr['front_s'].max():.1f} m past the line at {s_line:.1f} m "
        f"(logged driver waited there), stop_line_overrun={m.loc['mpc', 'stop_line_overrun']}")


# ------------------------------------------------------------------------------------------
# 2. An ego that stands still for the whole scene (the CSV has no yaw)

HEADING = 2.0  # rad, the ego's true heading (recoverable from delta_x/delta_y of every object row)


def _stationary_scene() -> pd.DataFrame:
    n = 39
    ts = times(n)
    rng = np.random.default_rng(1)
    es = rng.normal(0.0, 0.01, n)  # waiting at a red light: 1 cm pose jitter
    geom = lambda s: straight(s, heading=HEADING)
    return make(ts, es, {"carahead": (np.full(n, 10.0), np.zeros(n)),   # stopped car, centre 10 m ahead
                         "carbehind": (np.full(n, -9.0), np.zeros(n)),
                         "side": (np.zeros(n), np.full(n, 12.0))}, geom=geom)


def test_stationary_ego_heading_and_leader(tmp_path):
    df = _stationary_scene()
    flagged = df[df.front_vehicle == 1].vehicle_id.unique().tolist()
    assert flagged == ["carahead"]  # the authors' own flag: delta_x = 10.0, delta_y = 0
    sc = _load(_write(tmp_path / "stationary", df))
    # the ego heading is implied by every object row: atan2(y - y_ego, x - x_ego) - atan2(delta_y, delta_x)
    assert np.allclose(np.cos(sc.ego_yaw - HEADING), 1.0, atol=1e-3), f"ego_yaw {sc.ego_yaw[:3]} vs {HEADING}"
    assert set(sc.leader_tokens) == {"carahead"}
    np.testing.assert_allclose(sc.leader_gap, 10.0 - 2.25 - 3.8, atol=0.1)


def test_mpc_does_not_drive_through_the_car_ahead_of_a_stationary_ego(tmp_path):
    root = tmp_path / "scenes"
    _write(root / "stationary", _stationary_scene())
    m = _run(root, tmp_path / "run").set_index("controller")
    tr = pd.read_parquet(tmp_path / "run" / "trajectories" / "stationary__mpc.parquet")
    # the stopped car's rear bumper is 10 - 2.25 = 7.75 m ahead of the rear axle, i.e. 3.95 m
    # ahead of the front bumper: the MPC must stay behind it (or report a collision)
    assert tr["front_s"].max() < 7.75 or bool(m.loc["mpc", "collision"]), (
        f"MPC front bumper travels to {tr['front_s'].max():.1f} m through the car whose rear is at "
        f"7.75 m; collision={m.loc['mpc', 'collision']}")
