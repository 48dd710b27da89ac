"""The synthetic dataset: real devkit loads it; loader output matches the generator's truth."""

from __future__ import annotations

import filecmp
import json
import math

import numpy as np
import pytest
from PIL import Image

from vlmmpc.data.nuscenes import load_scenes
from vlmmpc.data.scenarios import (CELLS, FOLLOWER_GAP, INTERSECTION_KINDS, KINDS,
                                   cell_law, drive, make_scenario, simulate_ego)
from vlmmpc.data.synthetic import (MAP_TOKENS, SynthError, _CAN_BLACKLIST,
                                   generate)
from vlmmpc.metrics import min_pet
from vlmmpc.types import EgoGeometry

REQUIRED_MAP_KEYS = {"version", "canvas_edge", "node", "polygon", "line", "drivable_area",
                     "road_segment", "road_block", "lane", "lane_connector", "ped_crossing",
                     "walkway", "stop_line", "carpark_area", "road_divider", "lane_divider",
                     "traffic_light", "arcline_path_3", "connectivity"}


@pytest.fixture(scope="module")
def scenes(synth_root, tmp_path_factory):
    return {s.token: s for s in load_scenes(synth_root, "v1.0-mini",
                                            cache_dir=tmp_path_factory.mktemp("c"))}


def test_devkit_loads_all_tables_maps_and_can_bus(synth_root):
    from nuscenes.can_bus.can_bus_api import NuScenesCanBus
    from nuscenes.map_expansion.map_api import NuScenesMap
    from nuscenes.nuscenes import NuScenes

    nusc = NuScenes("v1.0-mini", str(synth_root), verbose=False)
    assert len(nusc.scene) == 16
    assert len(nusc.category) == 23 and len(nusc.attribute) == 8 and len(nusc.sensor) == 12
    can = NuScenesCanBus(dataroot=str(synth_root))
    for sc in nusc.scene:
        num = int(sc["name"][-4:])
        assert sc["name"].startswith("scene-") and num not in _CAN_BLACKLIST
        assert sc["nbr_samples"] >= 35
        vm = can.get_messages(sc["name"], "vehicle_monitor")
        assert len(vm) >= 35 and "vehicle_speed" in vm[0]
        assert len(can.get_messages(sc["name"], "pose")) > 900
        # the sample chain, ego pose token = sample_data token, camera frame size
        s = nusc.get("sample", sc["first_sample_token"])
        assert s["prev"] == ""
        lidar = nusc.get("sample_data", s["data"]["LIDAR_TOP"])
        assert lidar["ego_pose_token"] == lidar["token"] and lidar["timestamp"] == s["timestamp"]
        cam = nusc.get("sample_data", s["data"]["CAM_FRONT"])
        assert (cam["width"], cam["height"]) == (1600, 900)
        with Image.open(synth_root / cam["filename"]) as im:
            assert im.size == (1600, 900)
    for rec in nusc.map:
        assert rec["token"] in MAP_TOKENS.values()
        loc = next(k for k, v in MAP_TOKENS.items() if v == rec["token"])
        raw = json.loads((synth_root / "maps" / "expansion" / f"{loc}.json").read_text())
        assert set(raw) == REQUIRED_MAP_KEYS and raw["version"] == "1.3"
        NuScenesMap(dataroot=str(synth_root), map_name=loc)


def test_keyframe_spacing_is_real_not_assumed(scenes):
    for sc in scenes.values():
        dt = np.diff(sc.t)
        assert dt.min() >= 0.40 and dt.max() <= 0.60
        assert np.std(dt) > 0.01  # jittered like real keyframes, not a fixed 0.5 s


def test_all_cells_and_scenarios_present(synth_truth):
    cells = {(s["rain"], s["night"], s["intersection"]) for s in synth_truth.values()}
    assert cells == set(CELLS)
    kinds = {s["scenario"] for s in synth_truth.values()}
    assert kinds == set(KINDS)  # every kind, incl. late crossing, follower and the red-light queue
    assert any(s["curved"] for s in synth_truth.values())
    assert any(s["parking_lot"] for s in synth_truth.values())


def test_tags_match_ground_truth(scenes, synth_truth):
    for tok, sc in scenes.items():
        g = synth_truth[tok]
        assert (sc.tags.rain, sc.tags.night, sc.tags.intersection, sc.tags.parking_lot) == (
            g["rain"], g["night"], g["intersection"], g["parking_lot"]), sc.name
    # "after rain" is not rain
    assert any("after rain" in sc.description.lower() and not sc.tags.rain for sc in scenes.values())


def test_leaders_and_gaps_match_ground_truth(scenes, synth_truth):
    for tok, sc in scenes.items():
        kf = synth_truth[tok]["keyframes"]
        assert list(sc.leader_tokens) == kf["leader"], sc.name
        truth_gap = np.array([np.nan if g is None else g for g in kf["leader_gap"]])
        assert np.array_equal(np.isnan(sc.leader_gap), np.isnan(truth_gap))
        if np.isfinite(truth_gap).any():
            assert np.nanmax(np.abs(sc.leader_gap - truth_gap)) < 0.3, sc.name


def test_ego_kinematics_match_ground_truth(scenes, synth_truth):
    for tok, sc in scenes.items():
        kf = synth_truth[tok]["keyframes"]
        assert sc.speed_source == "can_bus"
        assert np.max(np.abs(sc.ego_s - np.array(kf["ego_s"]))) < 0.1, sc.name
        assert np.max(np.abs(sc.ego_v - np.array(kf["ego_v"]))) < 0.25, sc.name
        assert np.max(np.abs(sc.ego_d)) < 0.2  # smoothing across curvature jumps of the road


def test_stop_lines_match_ground_truth(scenes, synth_truth):
    n_binding = n_free = 0
    for tok, sc in scenes.items():
        truth = synth_truth[tok]["stop_lines"]
        assert len(sc.stop_lines) == len(truth), sc.name
        for got, want in zip(sc.stop_lines, truth):
            assert got.token == want["token"] and got.stop_line_type == want["type"]
            assert abs(got.s - want["s"]) < 0.1
            assert got.binds == want["binds"], sc.name
            if got.binds:
                n_binding += 1
                # released when the logged driver moved off, resolved to the keyframe spacing
                assert abs(got.bind_end - want["moved_off"]) < 0.6
                assert got.bind_end > want["red_until"]
            else:
                n_free += 1
    assert n_binding >= 3 and n_free >= 1


def test_scenarios_exercise_the_controller(scenes, synth_truth):
    for tok, sc in scenes.items():
        g = synth_truth[tok]
        kind = g["scenario"]
        if kind in ("cut_in", "cut_out"):
            assert len(sc.leader_ids) == 2, sc.name  # the leader's identity changes
        if kind == "red_light_queue":  # the ego queues behind a leader stopped at the red light
            lead = sc.obstacle(g["instances"]["leader"])
            assert sc.leader_ids == [lead.instance_token] and lead.v.min() < 0.3 < 3 < lead.v.max()
            assert sc.stop_lines and sc.stop_lines[0].binds
        if kind == "stopped_vehicle":
            truck = sc.obstacle(g["instances"]["truck"])
            assert np.max(np.abs(truck.v)) < 0.3
            assert sc.leader_ids == [truck.instance_token]
        if kind in ("stopped_vehicle", "free_road", "red_light"):
            parked = [v for k, v in g["instances"].items() if k.startswith("parked")]
            assert parked and not set(parked) & set(sc.leader_ids)  # beside, not in, the corridor
            for p in parked:
                ob = sc.obstacle(p)
                assert np.all(np.abs(ob.d) - ob.width / 2 >= 1.5)
        if kind in ("crossing_vehicle", "late_crossing"):
            car = sc.obstacle(g["instances"]["crossing_car"])
            assert np.all(np.abs(np.abs(car.yaw_rel) - math.pi / 2) < 0.2)
            assert car.d.min() < -1.5 and car.d.max() > 1.5  # it crosses the ego path (2 Hz samples)
            assert np.min(sc.ego_v) < 0.8 * np.max(sc.ego_v)  # and the logged ego yields
        if kind == "pedestrian_crossing":
            ped = sc.obstacle(g["instances"]["pedestrian"])
            assert ped.is_pedestrian and np.any(np.abs(ped.d) < 1.5)
        if kind == "leader_brake_accel":
            lead = sc.obstacle(g["instances"]["leader"])
            assert lead.v.min() < 0.5 * lead.v.max()  # brakes, then accelerates again
            assert lead.v[-1] > lead.v.min() + 2
        if g["curved"]:
            assert np.ptp(np.unwrap(sc.ego_yaw)) > math.radians(20), sc.name


def test_logged_ego_never_collides_and_stays_in_bounds():
    """Every kind in every cell it fits, 4 seeds: the logged drive keeps a positive gap to all
    it follows, stops before red lights and crossing traffic, and never touches the follower."""
    ego = EgoGeometry()
    for cell in CELLS:
        for kind in KINDS:
            if (kind in INTERSECTION_KINDS) != cell[2]:
                continue
            for seed in range(4):
                rng = np.random.default_rng(seed)
                law = cell_law(cell, 1.0)
                sc, sim = drive(kind, seed % 2 == 1 and not cell[2], law, rng)
                gap = sim["gap"][sc.t >= 0]
                if np.isfinite(gap).any():
                    assert np.nanmin(gap) > 0.5, (kind, cell, seed)
                assert sim["u"].min() >= law.u_min - 1e-9 and sim["u"].max() <= law.u_max + 1e-9
                assert sim["v"].min() >= 0
                front, rear = sim["s"] + ego.rear_axle_to_front, sim["s"] - (ego.length - ego.rear_axle_to_front)
                for ob in sc.objects:  # no box overlap in the Frenet frame with anything
                    half_l = 0.5 * (ob.length * np.abs(np.cos(ob.yaw_rel)) + ob.width * np.abs(np.sin(ob.yaw_rel)))
                    half_w = 0.5 * (ob.length * np.abs(np.sin(ob.yaw_rel)) + ob.width * np.abs(np.cos(ob.yaw_rel)))
                    lon = (ob.s - half_l < front) & (ob.s + half_l > rear)
                    lat = np.abs(ob.d) - half_w < ego.width / 2
                    assert not np.any(lon & lat), (kind, cell, seed, ob.key)
                if sc.stop_line_s is not None and sc.red_until is not None:
                    red = sc.t < sc.red_until
                    assert np.all(front[red] < sc.stop_line_s + 0.5), (kind, cell, seed)


def test_noise_free_law_reaches_its_known_steady_state():
    """Free road without noise: the logged speed settles at the cell's v_d."""
    cell = (True, True, False)
    law = cell_law(cell, 0.0)
    rng = np.random.default_rng(0)
    sc = make_scenario("free_road", False, law, rng)
    sim = simulate_ego(sc, law, rng)
    assert abs(sim["v"][-1] - law.v_d) < 0.05


def test_night_frames_are_darker_and_rain_frames_differ(scenes, synth_truth):
    def mean_brightness(sc):
        with Image.open(sc.images[len(sc.images) // 2]) as im:
            return float(np.asarray(im.convert("L")).mean())

    day = [mean_brightness(sc) for t, sc in scenes.items() if not synth_truth[t]["night"]]
    night = [mean_brightness(sc) for t, sc in scenes.items() if synth_truth[t]["night"]]
    assert max(night) < 0.6 * min(day)


def test_deterministic_bytes(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    generate(a, n_scenes=2, seed=3)
    generate(b, n_scenes=2, seed=3)
    files_a = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    assert files_a == files_b and len(files_a) > 80
    _, mismatch, errors = filecmp.cmpfiles(a, b, [str(f) for f in files_a], shallow=False)
    assert not mismatch and not errors
    w = tmp_path / "w"  # camera frames rendered in one process instead of a pool: the same bytes
    seen = []
    generate(w, n_scenes=2, seed=3, workers=1, progress=lambda i, n, name: seen.append((i, n, name)))
    assert [i for i, n, _ in seen] == [1, 2] and seen[-1][1] == 2
    _, mismatch, errors = filecmp.cmpfiles(a, w, [str(f) for f in files_a], shallow=False)
    assert not mismatch and not errors
    c = tmp_path / "c"
    generate(c, n_scenes=2, seed=4, images=False)
    assert (a / "v1.0-mini" / "ego_pose.json").read_bytes() != (c / "v1.0-mini" / "ego_pose.json").read_bytes()


def test_ground_truth_sidecar_records_the_law(synth_truth):
    for g in synth_truth.values():
        law = g["law"]
        expect = cell_law((g["rain"], g["night"], g["intersection"]), 1.0)
        assert law["v_d"] == expect.v_d and law["h_d"] == expect.h_d


def test_too_many_scenes_is_a_clear_error(tmp_path):
    with pytest.raises(SynthError, match="at most"):
        generate(tmp_path, n_scenes=10_000, images=False)


# ---------------------------------------------------------------------------------------------
# Issue 10: every cell of the default set has car following; late crossing; follower
# ---------------------------------------------------------------------------------------------


def _logged_pet(sc) -> float:
    """TABLE 4's PET of the logged drive: every followed leader segment of the log."""
    ego = EgoGeometry()
    front = sc.ego_s + ego.rear_axle_to_front
    segs = []
    toks = list(sc.leader_tokens)
    for tok in dict.fromkeys(t for t in toks if t):
        ob = sc.obstacle(tok)
        on = np.array([t == tok for t in toks])
        t_on = sc.t[on]
        keep = (ob.t >= t_on.min() - 1e-6) & (ob.t <= t_on.max() + 1e-6)
        if keep.sum() >= 2:
            segs.append((ob.t[keep], ob.s[keep] - ob.length / 2))
    return min_pet(sc.t, front, segs)


def test_every_cell_of_the_default_set_has_a_moving_leader(scenes, synth_truth):
    pet_by_cell: dict = {}
    for tok, sc in scenes.items():
        g = synth_truth[tok]
        cell = (g["rain"], g["night"], g["intersection"])
        pet = _logged_pet(sc)
        if g["moving_leader"]:
            lead = sc.obstacle(sc.leader_ids[0])
            assert lead.v.max() > 3.0, sc.name  # a moving vehicle ahead, not a parked one
            assert np.isfinite(pet) and pet > 0.5, (sc.name, pet)
        pet_by_cell.setdefault(cell, []).append(pet)
    assert set(pet_by_cell) == set(CELLS)
    for cell, pets in pet_by_cell.items():
        assert len(pets) == 2 and np.isfinite(pets).any(), cell  # TABLE 4 has a PET in every cell


def test_late_crossing_enters_a_2s_look_ahead_about_12m_ahead(scenes, synth_truth):
    """The crossing car is 2 s from the ego corridor (what a fixed 2 s look-ahead sees) when its
    near side is 10–14 m ahead of the ego's front bumper at 6.5–8.5 m/s: closer than the ego's
    stopping distance. A look-ahead of the stopping time v/|u_min| + τ + 0.5 s sees it early
    enough to stop with the 2 m standstill gap. Measured from the loaded data: the ego at the
    speed it holds before the logged driver reacts (4 s before), carried on at that speed."""
    ego, corridor, u_min, tau = EgoGeometry(), 1.5, 3.5, 0.5
    found = 0
    for tok, sc in scenes.items():
        g = synth_truth[tok]
        if g["scenario"] != "late_crossing":
            continue
        found += 1
        car = sc.obstacle(g["instances"]["crossing_car"])
        assert np.all(np.abs(np.abs(car.yaw_rel) - math.pi / 2) < 0.2)
        t = np.arange(car.t[0], car.t[-1], 0.01)
        d = np.interp(t, car.t, car.d)
        v_lat = np.gradient(d, t)
        half_perp = car.length / 2
        t_enter = t[np.argmax(np.abs(d) - half_perp < corridor)]

        def first_within(look_ahead):  # first time the car is predicted inside within look_ahead
            return t[np.argmax((-(corridor + half_perp) - d) / np.maximum(v_lat, 1e-6) <= look_ahead)]

        t_ref = t_enter - 4.3  # before the logged driver (4 s look-ahead) reacts
        v0 = float(np.interp(t_ref, sc.t, sc.ego_v))
        front_ref = float(np.interp(t_ref, sc.t, sc.ego_s)) + ego.rear_axle_to_front
        near = float(np.mean(car.s)) - car.width / 2

        def gap_at(tt):
            return near - (front_ref + v0 * (tt - t_ref))

        assert 6.5 <= v0 <= 8.5, (sc.name, v0)
        gap2 = gap_at(first_within(2.0))
        assert 10.0 <= gap2 <= 14.0, (sc.name, gap2)
        stop_dist = v0 * tau + v0**2 / (2 * u_min)  # full braking through the engine lag
        t_stop = v0 / u_min + tau + 0.5
        assert 3.0 <= t_stop <= 3.3
        assert gap2 < stop_dist + 2.0 < gap_at(first_within(t_stop)), sc.name
        # the logged driver yields: it stops or nearly so before the crossing point
        assert np.min(sc.ego_v) < 0.4 * v0
        front_log = sc.ego_s + ego.rear_axle_to_front
        in_path = (np.interp(sc.t, car.t, np.abs(car.d)) - half_perp) < ego.width / 2
        assert np.all(front_log[in_path] < near), sc.name
    assert found == 1


def test_follower_is_behind_the_ego_in_its_lane_5_to_8m(scenes, synth_truth):
    ego = EgoGeometry()
    found = 0
    for tok, sc in scenes.items():
        g = synth_truth[tok]
        if not g["follower"]:
            continue
        found += 1
        f = sc.obstacle(g["instances"]["follower"])
        assert f.instance_token not in sc.leader_ids
        rear = np.interp(f.t, sc.t, sc.ego_s) - (ego.length - ego.rear_axle_to_front)
        gap = rear - (f.s + f.length / 2)
        lo, hi = FOLLOWER_GAP
        assert lo - 0.2 <= gap.min() and gap.max() <= hi + 0.2, (sc.name, gap.min(), gap.max())
        assert np.all(np.abs(f.d) < 0.5) and len(f.t) >= 0.9 * len(sc.t)  # same lane, all scene
        assert f.v.max() > 3.0  # it drives with the ego
    assert found >= 2
