"""Regression test (second audit of 2026-12-21; the behaviour described was the bug, now fixed). crossing_overrun (SPEC §7: "likewise ... so it does not depend on the speed or on where the 10 Hz
grid falls"; only for a road user *still crossing*). A car crossing at 5 m/s (yaw 90°) is in the
corridor for t in (t_enter, t_enter + 1.5). The ego front reaches its near edge at tc, after the car
has left the corridor but before the next 10 Hz step: find_overruns reads 'still crossing' at the
grid step *before* tc (active[i, k]) and flags an overrun. With t_exit on the grid the same
geometry gives none."""
import math
import numpy as np
import pytest
from test_contacts import straight_scene, car
from vlmmpc.sim import SceneTracks, SimConfig, _grid, find_overruns


def _overruns(t_enter, tc, v):
    t = np.arange(0.0, 20.01, 0.5)
    y = -(1.5 + 2.25) + 5.0 * (t - t_enter)
    sc = straight_scene(10.0, [car("crosser", t, 60.0, y, yaw=math.pi / 2)])
    grid = _grid(sc, 0.1)
    front = (60.0 - 0.9) + v * (grid - tc)
    return find_overruns(sc, SceneTracks(sc, grid), grid, front, np.full_like(grid, v), SimConfig())


@pytest.mark.parametrize("v", [3.0, 10.0])
@pytest.mark.parametrize("off", [0.0, 0.01, 0.03, 0.05, 0.07])
def test_no_crossing_overrun_once_the_car_has_left_the_corridor(v, off):
    t_enter = 8.0 + off
    t_exit = t_enter + 1.5
    tc = t_exit + 0.5 * (9.6 - t_exit)  # after the exit (0.2–0.25 m clear), before the next step
    assert _overruns(t_enter, tc, v) == []


@pytest.mark.parametrize("off", [0.0, 0.03, 0.07])
def test_a_crossing_overrun_while_the_car_is_in_the_corridor_is_found(off):
    t_enter = 8.0 + off
    assert [o["kind"] for o in _overruns(t_enter, t_enter + 0.75, 10.0)] == ["crossing"]
