"""Issue 16: the synthetic set at the paper's scale — distinct scenes, a configurable mix, the
exact format the real devkit loads. The 303/850-scene sets themselves are measured once (README,
Data); here the planning at those sizes and a 36-scene set on disk."""

from __future__ import annotations

import filecmp
import json
import time
import warnings
from collections import Counter

import numpy as np
import pytest

from vlmmpc.data.nuscenes import load_scenes
from vlmmpc.data.scenarios import (CELLS, DEFAULT_SET, INTERSECTION_KINDS, KINDS, MOVING_LEADER,
                                   SynthMix, plan_scenes)
from vlmmpc.data.synthetic import (_CAN_BLACKLIST, GROUND_TRUTH_FILE, SynthError, _scene_numbers,
                                   _footprint, generate, plan_layout)

N_DISK = 36


def test_default_mix_at_303_has_20_scenes_per_cell_mostly_with_a_moving_leader():
    specs = plan_scenes(303, seed=0)
    assert specs[:16] == DEFAULT_SET  # any N contains the default set first
    per_cell = Counter(s.cell for s in specs)
    moving = Counter(s.cell for s in specs if s.kind in MOVING_LEADER)
    assert set(per_cell) == set(CELLS) and sum(per_cell.values()) == 303
    for cell in CELLS:
        assert per_cell[cell] >= 20, (cell, per_cell[cell])
        assert moving[cell] > per_cell[cell] / 2, (cell, moving[cell], per_cell[cell])
    assert {s.kind for s in specs} == set(KINDS)
    for s in specs:  # intersection kinds exactly in the intersection cells
        assert (s.kind in INTERSECTION_KINDS) == s.cell[2]
    assert sum(s.parking_lot for s in specs) >= 5 and sum(s.curved for s in specs) >= 30
    assert plan_scenes(303, seed=0) == specs and plan_scenes(303, seed=1) != specs


def test_850_scenes_fit_the_four_maps_with_valid_distinct_numbers():
    specs = plan_scenes(850, seed=0)
    places = plan_layout(specs)
    assert len(places) == 850 and len({p[0] for p in places}) == 4
    nums = _scene_numbers(850)
    assert len(set(nums)) == 850 and not set(nums) & _CAN_BLACKLIST and max(nums) <= 9999
    # footprints of the scenes on one map never overlap (no scene's road reaches another's path)
    for loc in {p[0] for p in places}:
        boxes = []
        for spec, (l2, x0, y0) in zip(specs, places):
            if l2 == loc:
                x_lo, y_lo, x_hi, y_hi = _footprint(spec)
                boxes.append((x0 + x_lo, y0 + y_lo, x0 + x_hi, y0 + y_hi))
        b = np.array(boxes)
        for i in range(len(b)):
            ov = (b[i, 0] < b[:, 2]) & (b[:, 0] < b[i, 2]) & (b[i, 1] < b[:, 3]) & (b[:, 1] < b[i, 3])
            assert ov.sum() == 1, (loc, i)  # only itself


def test_mix_is_configurable_and_checked():
    mix = SynthMix.from_dict({"cells": {"rni": 1, "---": 3}, "scenarios": {"late_crossing": 1, "follower": 1},
                              "default_prefix": False})
    specs = plan_scenes(40, seed=0, mix=mix)
    assert Counter(s.cell for s in specs) == {(True, True, True): 10, (False, False, False): 30}
    assert Counter(s.kind for s in specs) == {"late_crossing": 10, "follower": 30}
    for bad in ({"cells": {"x": 1}}, {"scenarios": {"warp": 1}}, {"cells": {"--i": 1}, "scenarios": {"follower": 1}},
                {"colour": 1}, {"cells": {"---": -1}}):
        with pytest.raises(ValueError):
            SynthMix.from_dict(bad)
    assert SynthMix.parse_weights("rni=2, ---") == {"rni": 2.0, "---": 1.0}
    with pytest.raises(SynthError, match="full"):  # a mix that cannot fit says so before writing
        generate("/nonexistent/never-written", n_scenes=900, images=False,
                 mix=SynthMix.from_dict({"scenarios": {k: 1 for k in INTERSECTION_KINDS},
                                         "cells": {"--i": 1}}))


@pytest.fixture(scope="module")
def big(tmp_path_factory):
    a, b = tmp_path_factory.mktemp("scale_a"), tmp_path_factory.mktemp("scale_b")
    t0 = time.perf_counter()
    generate(a, n_scenes=N_DISK, seed=5, images=False)
    gen_s = time.perf_counter() - t0
    generate(b, n_scenes=N_DISK, seed=5, images=False)
    return a, b, gen_s


def test_large_set_is_byte_identical_per_seed(big):
    a, b, _ = big
    files = sorted(str(p.relative_to(a)) for p in a.rglob("*") if p.is_file())
    assert files == sorted(str(p.relative_to(b)) for p in b.rglob("*") if p.is_file())
    _, mismatch, errors = filecmp.cmpfiles(a, b, files, shallow=False)
    assert not mismatch and not errors


def test_large_set_loads_with_the_devkit_and_matches_ground_truth(big, tmp_path):
    from nuscenes.map_expansion.map_api import NuScenesMap
    from nuscenes.nuscenes import NuScenes

    root, _, gen_s = big
    assert gen_s < 10 * N_DISK  # generous: ~0.2 s a scene without images
    t0 = time.perf_counter()
    nusc = NuScenes("v1.0-mini", str(root), verbose=False)
    assert time.perf_counter() - t0 < 30 and len(nusc.scene) == N_DISK
    for rec in nusc.map:
        loc = nusc.get("log", rec["log_tokens"][0])["location"]
        NuScenesMap(dataroot=str(root), map_name=loc)
    truth = {s["token"]: s for s in json.loads((root / GROUND_TRUTH_FILE).read_text())["scenes"]}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # no camera files
        scenes = load_scenes(root, cache_dir=tmp_path / "c")
    assert len(scenes) == N_DISK
    for sc in scenes:  # the mix scenes keep the ground truth as well as the default set
        g = truth[sc.token]
        assert (sc.tags.rain, sc.tags.night, sc.tags.intersection, sc.tags.parking_lot) == (
            g["rain"], g["night"], g["intersection"], g["parking_lot"]), sc.name
        kf = g["keyframes"]
        assert list(sc.leader_tokens) == kf["leader"], sc.name
        assert np.max(np.abs(sc.ego_s - np.array(kf["ego_s"]))) < 0.1, sc.name
        assert len(sc.stop_lines) == len(g["stop_lines"]), sc.name
        for got, want in zip(sc.stop_lines, g["stop_lines"]):
            assert got.binds == want["binds"], sc.name
    # distinct scenes, not copies: no two share an ego drive, and the same kind differs in detail
    drives = {tuple(np.round(sc.ego_s[:10], 2)) for sc in scenes}
    assert len(drives) == N_DISK
    names = [sc.name for sc in scenes]
    assert len(set(names)) == N_DISK and not {int(n[-4:]) for n in names} & _CAN_BLACKLIST


def test_synth_command_takes_a_mix(tmp_path):
    from typer.testing import CliRunner

    from vlmmpc.cli import app

    mix = tmp_path / "mix.yaml"
    mix.write_text("mix:\n  cells: {'r-i': 1}\n  scenarios: {late_crossing: 1, red_light_queue: 1}\n"
                   "  default_prefix: false\n")
    res = CliRunner().invoke(app, ["synth", "--out", str(tmp_path / "d"), "--scenes", "4", "--no-images",
                                   "--mix", str(mix)])
    assert res.exit_code == 0, res.output
    truth = json.loads((tmp_path / "d" / GROUND_TRUTH_FILE).read_text())["scenes"]
    assert Counter(s["scenario"] for s in truth) == {"late_crossing": 2, "red_light_queue": 2}
    assert all((s["rain"], s["night"], s["intersection"]) == (True, False, True) for s in truth)
    bad = CliRunner().invoke(app, ["synth", "--out", str(tmp_path / "e"), "--scenes", "4", "--cells", "x=1"])
    assert bad.exit_code == 2 and "unknown cell key" in bad.output


def test_a_run_config_can_set_the_synthetic_mix(tmp_path, monkeypatch):
    """scenes.synthetic.mix reaches the generator and names its own cached set; a bad mix is an
    error when the config loads."""
    import pytest

    from vlmmpc.config import ConfigError, ScenesConfig
    from vlmmpc.data.nuscenes import load_scenes
    from vlmmpc.data.sources import ensure_synthetic

    monkeypatch.setenv("VLMMPC_CACHE", str(tmp_path / "cache" / "scenes"))
    mix = {"cells": {"rni": 1}, "scenarios": {"late_crossing": 1}}
    cfg = ScenesConfig.model_validate({"synthetic": {"n_scenes": 18, "images": False, "mix": mix}})
    plain = ScenesConfig.model_validate({"synthetic": {"n_scenes": 18, "images": False}})
    assert cfg.default_synthetic_root() != plain.default_synthetic_root()
    root = ensure_synthetic(cfg)
    extra = [s for s in load_scenes(root, cache_dir=tmp_path / "c") if s.name not in
             {"scene-0061", "scene-0103", "scene-0553", "scene-0655", "scene-0757", "scene-0796", "scene-0916",
              "scene-1077", "scene-1094", "scene-1100", "scene-0001", "scene-0002", "scene-0003", "scene-0004",
              "scene-0005", "scene-0006"}]
    assert len(extra) == 2
    assert all(s.tags.rain and s.tags.night and s.tags.intersection for s in extra)
    assert all("crossing" in s.description.lower() for s in extra)
    with pytest.raises((ValueError, ConfigError)):
        ScenesConfig.model_validate({"synthetic": {"mix": {"colour": 1}}})
