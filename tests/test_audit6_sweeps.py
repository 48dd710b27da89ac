"""Sixth audit (2026-12-25): the closed loop and the safety metrics away from the default settings
(``sim.dt``, ``sim.upper_dt``, latency, τ, N, ego geometry, corridor, ``v_max``, gap cost, backends,
``agents: idm``, ``stop_on_collision``, ``follow_overtakers``), each recomputed independently.

Each test failed on the code before its fix:
- a contact that began and ended between two control steps was never seen (the boxes were tested
  at the steps only): a crossing car clipping the ego's front corner for 15–40 ms was missed at
  every ``sim.dt``, a side contact of 0.17 s at ``sim.dt`` 0.25;
- a contact was classified at the first control step in overlap, not at its onset: the ego's front
  edge meeting a crossing car's side was ``active_front`` (a collision) at ``sim.dt`` 0.05 and
  ``active_lateral`` (none) at 0.1 and 0.25, where the car had moved on to the ego's side;
- ``sim.stop_on_collision``: ``progress`` compared the distance driven up to the collision with the
  log up to the collision (1.13 for a run that ended at 8.8 s of 19.3 s), not with the whole drive;
- OSQP's "solved inaccurate" was a solver failure (shifted-plan fallback) although its u₀ was within
  1e-10 of the other backends' (12 fallbacks in a scene, Δv 0.18 m/s at ``sim.dt`` 0.2);
- settings that cannot work ran silently: ``sim.dt`` 30 s (one step, every metric NaN), 2 s (the
  last 1.4 s of the scene dropped), ``sim.upper_dt`` below ``sim.dt`` (the call times drifted),
  ``mpc.v_min`` < 0 (speeds the plant cannot drive) or ≥ ``v_max``, a rear axle behind the rear
  bumper (``scenes.ego.rear_axle_to_front`` > ``length``);
- an overrun's speed was the ego's at the control step before the crossing, not at the crossing
  (0.37 m/s off braking at 1.5 m/s² at ``sim.dt`` 0.25, 0.74 m/s at 0.5);
- the upper layer's system prompt said "10 Hz (time step 0.1 s)" and "N: … 0.1 s steps" at any
  ``sim.dt``, and stated the default d0 and input limits whatever ``mpc.d0``/``u_min``/``u_max``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import vlmmpc as vm
from vlmmpc.config import ConfigError, load_config_data
from vlmmpc.control.mpc import LongitudinalMPC, MPCConfig
from vlmmpc.data.scene_build import RawTrack, assemble_scene
from vlmmpc.experiment import RunConfig, metrics_row
from vlmmpc.sim import SimConfig, replay_log, simulate
from vlmmpc.types import DrivingParams, SceneTags


def straight_scene(v_ego: float, tracks: list[RawTrack], duration: float = 20.0):
    """A straight road along +x; the logged ego drives at ``v_ego`` m/s from x = 0 (rear axle)."""
    t = np.arange(0.0, duration + 1e-9, 0.5)
    ts = (1_500_000_000_000_000 + t * 1e6).astype(np.int64)
    return assemble_scene(token="a6", name="a6", location="singapore-onenorth", description="a6",
                          tags=SceneTags(), timestamps_us=ts, ego_x=v_ego * t, ego_y=np.zeros_like(t),
                          ego_yaw=np.zeros_like(t), tracks=tracks, images=[None] * len(t),
                          can_speed=(t, np.full_like(t, v_ego)), path_ahead=None)


def crossing_car(t_cross: float, x: float = 60.0, speed: float = 10.0) -> RawTrack:
    """A car (4.5 × 1.8 m) driving north across the road at ``x``, its centre on the path at ``t_cross``."""
    t = np.arange(0.0, 20.0 + 1e-9, 0.5)
    return RawTrack("crosser", "vehicle.car", 4.5, 1.8, t, np.full_like(t, x), speed * (t - t_cross),
                    np.full_like(t, math.pi / 2))


@pytest.mark.parametrize("dt", [0.05, 0.1, 0.2, 0.25])
def test_a_contact_between_two_control_steps_is_found_at_any_step(dt):
    # the logged ego at 14 m/s; its boxes against the car's every 0.1 ms (shapely, independently):
    # the car's rear corner sweeps the ego's side 4.2801–4.4215 s (no grid point of 0.25 s inside),
    # and its side clips the ego's front corner 3.9501–3.9700 s (no grid point of 0.1 s or 0.25 s)
    side = replay_log(straight_scene(14.0, [crossing_car(4.6)]), SimConfig(dt=dt, crossing_yield=False))
    assert len(side.contacts) == 1, side.contacts
    c = side.contacts[0]
    assert c["t"] == pytest.approx(4.2801, abs=0.001) and c["t_end"] <= 4.4215 + 1e-9
    assert c["cls"] == "active_lateral" and not c["at_fault"]  # it drove into the ego's side
    corner = replay_log(straight_scene(14.0, [crossing_car(3.65)]), SimConfig(dt=dt, crossing_yield=False))
    assert [(e["cls"], e["at_fault"]) for e in corner.contacts] == [("active_front", True)]
    assert corner.contacts[0]["t"] == pytest.approx(3.9501, abs=0.001)
    row = metrics_row(straight_scene(14.0, [crossing_car(3.65)]), "real_world", corner)
    assert row["collision"] and row["collision_class"] == "active_front"
    assert row["collision_time"] == pytest.approx(3.9501, abs=0.001) and row["min_pet"] == 0.0


def test_a_contact_between_steps_ends_a_run_that_stops_on_collision():
    # the MPC (v_d 14 m/s, no gap cost) drives into the corner of the crossing car between two
    # steps of 0.25 s: the run stops at the next step
    scene = straight_scene(14.0, [crossing_car(3.65)])
    theta = DrivingParams(N=10, Q=1.0, R=1.0, Q_h=0.0, v_d=14.0, h_d=1.0)
    cfg = SimConfig(dt=0.25, crossing_yield=False, stop_on_collision=True)
    res = simulate(scene, theta, mpc=MPCConfig(backend="daqp", dt=0.25), cfg=cfg)
    assert res.collisions and res.collisions[0]["cls"] == "active_front"
    t_end = float(res.trajectory["t"].iloc[-1])
    assert res.collisions[0]["t"] < t_end <= res.collisions[0]["t"] + 0.25
    assert bool(res.trajectory["collision"].iloc[-1])


def test_progress_of_a_run_stopped_at_its_collision_is_against_the_whole_drive():
    # the logged ego drives 10 m/s for 20 s; the MPC without a gap cost drives into a car stopped
    # at x = 60 m (about 5.5 s in) and the run stops there: it covered ≈ 54 of the log's 200 m
    stopped = RawTrack("parked", "vehicle.car", 4.5, 1.8, np.arange(0.0, 20.0 + 1e-9, 0.5),
                       np.full(41, 60.0), np.zeros(41), np.zeros(41))
    scene = straight_scene(10.0, [stopped])
    theta = DrivingParams(N=10, Q=1.0, R=1.0, Q_h=0.0, v_d=10.0, h_d=1.0)
    full = simulate(scene, theta, mpc=MPCConfig(backend="daqp"), cfg=SimConfig())
    cut = simulate(scene, theta, mpc=MPCConfig(backend="daqp"), cfg=SimConfig(stop_on_collision=True))
    assert cut.collisions and len(cut.trajectory) < len(full.trajectory)
    s = cut.trajectory["s"].to_numpy()
    logged = 10.0 * float(full.trajectory["t"].iloc[-1])  # the log over the whole grid
    assert metrics_row(scene, "mpc", cut)["progress"] == pytest.approx((s[-1] - s[0]) / logged, rel=1e-3)
    assert metrics_row(scene, "mpc", cut)["progress"] < 0.35
    # an uncut run, and the logged drive, are unchanged: compared over their own grid
    s = full.trajectory["s"].to_numpy()
    assert metrics_row(scene, "mpc", full)["progress"] == pytest.approx((s[-1] - s[0]) / logged, rel=1e-9)
    assert metrics_row(scene, "real_world", replay_log(scene))["progress"] == pytest.approx(1.0, abs=1e-12)


def test_osqp_solved_inaccurate_is_solved_again_not_a_failure():
    # two steps of a closed loop (scene-1077 of the default set, sim.dt 0.2, τ 1 s, one-sided gap cost
    # with the soft headway, Q_h = 0): warm-started from the first, OSQP ends "solved inaccurate"
    theta = DrivingParams(N=15, Q=1.0, R=1.0, Q_h=0.0, v_d=10.0, h_d=2.0)
    kw = dict(dt=0.2, tau=1.0, gap_cost="one_sided", min_time_headway=1.0)
    x_a = np.array([34.15396740611828, 6.040315402207425, -2.454788426431184])
    lim_a = np.array([44.263007620613415, 44.51591792749244, 44.76882823437146, 45.02173854125048,
                      45.2746488481295, 45.527559155008525, 45.78046946188755, 46.03337976876657,
                      46.286290075645596, 46.53920038252462, 46.792110689403636, 47.04502099628266,
                      47.29793130316168, 47.550841610040706, 47.80375191691973])
    x_b = np.array([35.31159122084728, 5.529531224868964, -2.6466618267397286])
    lim_b = np.array([44.34782620211972, 44.51290431982549, 44.67798243753126, 44.84306055523704,
                      45.00813867294281, 45.17321679064858, 45.33829490835436, 45.50337302606013,
                      45.6684511437659, 45.833529261471675, 45.99860737917745, 46.163685496883225,
                      46.32876361458899, 46.49384173229477, 46.658919850000544])
    m = LongitudinalMPC(15, MPCConfig(backend="osqp", **kw))
    m.solve(x_a, theta, lim_a)
    r = m.solve(x_b, theta, lim_b)
    ref = LongitudinalMPC(15, MPCConfig(backend="daqp", **kw)).solve(x_b, theta, lim_b)
    assert r.success, r.status
    if "inaccurate" in r.status:  # the status says what happened
        assert "qpoases" in r.status
    assert r.u0 == pytest.approx(ref.u0, abs=1e-6)


@pytest.mark.parametrize("override, key", [
    ("sim.dt=30", "sim.dt"), ("sim.dt=2", "sim.dt"), ("sim.upper_dt=0.05", "sim.upper_dt"),
    ("mpc.v_min=-1", "mpc.v_min"), ("mpc.v_min=25", "mpc.v_min"),
    ("scenes.ego.rear_axle_to_front=6", "rear_axle_to_front"),
    ("scenes.build.corridor_half_width=0.5", "scenes.build.corridor_half_width"),
])
def test_settings_that_cannot_work_are_refused_naming_the_key(override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_config_data({}, RunConfig, [override])


def test_the_api_refuses_them_too():
    scene = straight_scene(10.0, [])
    with pytest.raises(ConfigError, match="sim.dt"):
        vm.simulate(scene, [9, 1, 1.68, 2.75, 6.44, 2.6], mpc={"backend": "daqp"}, sim={"dt": 2.0})
    with pytest.raises(ConfigError, match="v_min"):
        vm.simulate(scene, [9, 1, 1.68, 2.75, 6.44, 2.6], mpc={"backend": "daqp", "v_min": -1.0})
    with pytest.raises(ValueError, match="v_min"):
        MPCConfig(v_min=-0.5)
    # the bounds themselves are valid settings
    assert load_config_data({}, RunConfig, ["sim.dt=0.5", "sim.upper_dt=0.5", "mpc.v_min=0",
                                            "scenes.ego.rear_axle_to_front=4.8"]).sim.dt == 0.5


def test_the_prompt_states_the_runs_control_step_and_mpc_limits(monkeypatch):
    # the system prompt said "10 Hz (time step 0.1 s)" and "N: … 0.1 s steps" at any sim.dt, and the
    # d0 / input limits of the generator's defaults whatever mpc.d0, u_min, u_max were
    from vlmmpc import experiment as E
    from vlmmpc.memory import ReferenceMemory
    from vlmmpc.prompting import generator as G

    default = G.PromptGenerator().initial(None, None, None).system
    assert "at 10 Hz (time step 0.1 s)" in default and "number of 0.1 s steps" in default
    coarse = G.PromptGenerator(dt=0.25).initial(None, None, None).system
    assert "at 4 Hz (time step 0.25 s)" in coarse and "number of 0.25 s steps" in coarse
    made = {}

    class Spy(G.PromptGenerator):
        def __init__(self, *a, **kw):
            made.update(kw)
            super().__init__(*a, **kw)

    monkeypatch.setattr(G, "PromptGenerator", Spy)
    cfg = load_config_data({"controllers": [{"name": "vlm_mpc"}]}, RunConfig,
                           ["sim.dt=0.25", "mpc.d0=3", "mpc.u_min=-4", "mpc.u_max=2", "vlm.cache=none"])
    factory = E.UpperLayerFactory(cfg, env_encoder=object())
    factory.client = object()  # never asked here
    factory.policy("vlm_mpc", "vlm_mpc", ReferenceMemory.load())
    assert (made["dt"], made["d0"], made["u_min"], made["u_max"]) == (0.25, 3.0, -4.0, 2.0)
    system = Spy(**{k: v for k, v in made.items()}).initial(None, None, None).system
    assert "time step 0.25 s" in system and "3 m))²" in system and "[-4, 2]" in system
    # a controller's own `mpc:` keys are what its prompt states (not the run's)
    made.clear()
    cfg = load_config_data({"controllers": [{"name": "vlm_mpc", "label": "own", "mpc": {"u_min": -5, "d0": 2.5}}]},
                           RunConfig, ["vlm.cache=none"])
    factory = E.UpperLayerFactory(cfg, env_encoder=object())
    factory.client_for = lambda v: object()  # never asked here
    E.build_controllers(cfg, memory=ReferenceMemory.load(), upper=factory)
    assert (made["u_min"], made["d0"], made["dt"]) == (-5.0, 2.5, 0.1)


@pytest.mark.parametrize("dt", [0.05, 0.1, 0.25])
def test_a_contact_is_classified_at_its_onset_whatever_the_step(dt):
    # the ego's front edge meets the crossing car's side at 4.0301 s (shapely every 0.1 ms): the
    # ego's fault. It was classified at the first step in overlap, where the car had moved on to
    # the ego's side: active_lateral, no collision, at sim.dt 0.1 and 0.25 (active_front at 0.05)
    scene = straight_scene(14.0, [crossing_car(4.35)])
    res = replay_log(scene, SimConfig(dt=dt, crossing_yield=False))
    assert [(c["cls"], c["at_fault"]) for c in res.contacts] == [("active_front", True)]
    assert res.contacts[0]["t"] == pytest.approx(4.0301, abs=0.001)
    assert metrics_row(scene, "real_world", res)["collision"]


@pytest.mark.parametrize("dt", [0.1, 0.25, 0.5])
def test_an_overruns_speed_is_the_speed_at_the_crossing(dt):
    # a logged ego braking at 1.5 m/s² from 15 m/s runs a binding stop line at s = 60 m: its front
    # bumper (3.8 m ahead of the rear axle) crosses it at 4.9933 s, at 7.510 m/s. The overrun's speed
    # was the speed at the step before (7.875 m/s at sim.dt 0.25, 8.25 m/s at 0.5)
    from dataclasses import replace

    from vlmmpc.types import StopLine

    t = np.arange(0.0, 8.0 + 1e-9, 0.5)
    ts = (1_500_000_000_000_000 + t * 1e6).astype(np.int64)
    scene = assemble_scene(token="a6", name="a6", location="singapore-onenorth", description="a6",
                           tags=SceneTags(), timestamps_us=ts, ego_x=15.0 * t - 0.75 * t**2,
                           ego_y=np.zeros_like(t), ego_yaw=np.zeros_like(t), tracks=[], images=[None] * len(t),
                           can_speed=(t, 15.0 - 1.5 * t), path_ahead=None)
    scene = replace(scene, stop_lines=(StopLine("red", 60.0, "TRAFFIC_LIGHT", 0.0, 8.0),))
    tc = (15.0 - math.sqrt(225.0 - 3.0 * 56.2)) / 1.5
    res = replay_log(scene, SimConfig(dt=dt))
    assert [o["kind"] for o in res.overruns] == ["stop_line"]
    assert res.overruns[0]["t"] == pytest.approx(tc, abs=0.01)
    assert res.overruns[0]["speed"] == pytest.approx(15.0 - 1.5 * tc, abs=0.02)
