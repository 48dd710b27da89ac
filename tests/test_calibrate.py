"""`vlmmpc build-memory`: recovery of the known law, identifiability, the authors' scenes, CLI."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from conftest import AUTHORS_DIR
from vlmmpc.calibrate import BuildMemoryConfig, NoUsableSceneError, build_memory, calibrate, fit_scene
from vlmmpc.cli import app
from vlmmpc.data.nuscenes import load_scenes
from vlmmpc.data.scene_build import assemble_scene
from vlmmpc.data.sources import load_authors_dir
from vlmmpc.data.synthetic import GROUND_TRUTH_FILE, generate
from vlmmpc.memory import ReferenceMemory
from vlmmpc.types import SceneTags

CFG = BuildMemoryConfig(executor={"kind": "process", "workers": 2})


@pytest.fixture(scope="session")
def noise_free(tmp_path_factory):
    root = tmp_path_factory.mktemp("syn_noise_free")
    # 4 scenes per cell: the default 16, then 16 of a mix that gives v_d (free road) and h_d
    # (car following) scenes to fit — the default mix has few free roads
    from vlmmpc.data.scenarios import SynthMix

    mix = SynthMix.from_dict({"scenarios": {"free_road": 3, "leader_brake_accel": 2, "leader_green_light": 2,
                                            "red_light_queue": 1, "cut_out": 1}})
    generate(root, n_scenes=32, seed=0, noise=0.0, images=False, mix=mix)
    truth = {s["token"]: s for s in json.loads((root / GROUND_TRUTH_FILE).read_text())["scenes"]}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scenes = load_scenes(root, cache_dir=tmp_path_factory.mktemp("c"))
    return root, scenes, truth


@pytest.fixture(scope="session")
def calibrated(noise_free, tmp_path_factory):
    """The whole noise-free set at the default budget (~5 min on 2 workers)."""
    root, scenes, truth = noise_free
    out = tmp_path_factory.mktemp("memory")
    res = build_memory(CFG, out, scenes=scenes)
    return out, res, truth


def test_recovers_the_known_law_where_the_scene_excites_it(calibrated):
    _, res, truth = calibrated
    df = res["calibration"]
    n_vd = n_hd = 0
    kinds = {t: s["scenario"] for t, s in truth.items()}
    for r in df[df.kept].itertuples():  # scenes the quality filter keeps
        law = truth[r.scene_token]["law"]
        if r.identified_v_d:
            n_vd += 1
            assert abs(r.v_d - law["v_d"]) < 0.5, (r.scene_name, r.v_d, law["v_d"])
        if r.identified_h_d:
            n_hd += 1
            if kinds[r.scene_token] == "red_light_queue":
                # Most of a red-light queue is a standstill behind the stopped leader, where the MPC
                # rests at d0 − Q·v_d/(Q_h·h_d) (SPEC §2) and the logged CTH driver at d0: h_d absorbs
                # that model mismatch and comes out high (measured +0.31 s on scene-1077, +0.46 s
                # on scene-0011), never low.
                assert r.h_d > law["h_d"] - 0.3, (r.scene_name, r.h_d, law["h_d"])
                continue
            assert abs(r.h_d - law["h_d"]) < 0.3, (r.scene_name, r.h_d, law["h_d"])
    assert n_vd >= 4 and n_hd >= 4, (n_vd, n_hd)
    # free-road scenes always excite v_d, car-following scenes h_d
    assert df[df.scene_token.map(kinds) == "free_road"].identified_v_d.all()
    assert df[df.scene_token.map(kinds) == "leader_brake_accel"].identified_h_d.all()
    assert (df[df.kept].rmse_s < 1.5).all() and not df.collisions.any()
    # scenes the MPC cannot reproduce (yielding to crossing traffic) are dropped and listed
    assert all("max_rmse" in d or "identifiable" in d for d in res["dropped"])


def test_memory_ranks_the_cells_like_the_ground_truth(calibrated):
    out, res, truth = calibrated
    mem = ReferenceMemory.load(res["memory_path"])
    law = {(s["rain"], s["night"], s["intersection"]): s["law"] for s in truth.values()}
    cells = sorted(mem.cells)
    calib = pd.read_csv(out / "calibration.csv")
    kinds = {t: s["scenario"] for t, s in truth.items()}
    for p in ("v_d", "h_d"):
        got = np.array([getattr(mem.cells[c], p) for c in cells])
        if p == "h_d":
            # red-light queues bias h_d upward in their (intersection) cells — a standstill behind
            # the stopped leader, where the MPC's rest gap is not the driver's d0 (SPEC §2; see
            # test_recovers_the_known_law...): rank h_d on the fits of the other scenes
            ok = calib[calib.kept & calib.identified_h_d & (calib.scene_token.map(kinds) != "red_light_queue")]
            got = np.array([ok[(ok.rain == c[0]) & (ok.night == c[1]) & (ok.intersection == c[2])].h_d.mean()
                            for c in cells])
        want = np.array([law[c][p] for c in cells])
        # every pair of cells the memory tells apart is ordered as in the ground truth
        for i in range(len(cells)):
            for j in range(len(cells)):
                if got[i] < got[j] - 1e-9:
                    assert want[i] <= want[j] + 1e-9, (p, cells[i], cells[j], got[i], got[j])
    assert (out / "figures" / "fig4_pvalues.png").stat().st_size > 10_000
    assert (out / "figures" / "cell_histograms.png").stat().st_size > 10_000
    calib = pd.read_csv(out / "calibration.csv")
    assert len(calib) == 32 and {"scene_name", "rain", "N", "R", "Q_h", "v_d", "h_d", "rmse",
                                 "evaluations", "kept"} <= set(calib.columns)


def test_resume_reuses_finished_scenes(calibrated, noise_free, monkeypatch):
    out, _, _ = calibrated
    _, scenes, _ = noise_free
    import vlmmpc.calibrate as C

    monkeypatch.setattr(C, "fit_scene", lambda *a, **k: pytest.fail("refit a finished scene"))
    df = calibrate(BuildMemoryConfig(executor={"kind": "serial"}), scenes, out)
    assert len(df) == 32


def test_resume_refits_a_scene_whose_data_or_code_changed(calibrated, noise_free, monkeypatch, tmp_path):
    """A stored fit is reused only for the same scene data and code: a replaced log (another
    fingerprint) or a fit written by other code is fitted again."""
    import shutil

    import vlmmpc.calibrate as C

    src, _, _ = calibrated
    _, scenes, _ = noise_free
    out = tmp_path / "m"
    shutil.copytree(src / "calibration", out / "calibration")
    a, b = scenes[0], scenes[1]
    pa, pb = out / "calibration" / f"{a.name}.json", out / "calibration" / f"{b.name}.json"
    ra, rb = json.loads(pa.read_text()), json.loads(pb.read_text())
    assert ra["scene_fingerprint"] and ra["code"]
    pa.write_text(json.dumps({**ra, "scene_fingerprint": "0" * 64}))  # the log was replaced since
    pb.write_text(json.dumps({**rb, "code": "0.0.1+src.0000"}))      # fitted by other code
    refit = []
    monkeypatch.setattr(C, "fit_scene", lambda sc, cfg: refit.append(sc.name) or {**ra, "scene_name": sc.name,
                                                                                     "scene_token": sc.token})
    calibrate(BuildMemoryConfig(executor={"kind": "serial"}), scenes[:4], out)
    assert sorted(refit) == sorted([a.name, b.name])


def test_constant_speed_without_leader_is_reported_unidentifiable():
    t = np.arange(40) * 0.5
    ts = (t * 1e6).astype(np.int64) + 1_500_000_000_000_000
    x = 8.0 * t
    scene = assemble_scene(token="const", name="scene-const", location="boston-seaport", description="",
                           tags=SceneTags(), timestamps_us=ts, ego_x=x, ego_y=np.zeros_like(x),
                           ego_yaw=np.zeros_like(x), tracks=[], images=[None] * len(t),
                           can_speed=(t, np.full_like(t, 8.0)))
    row = fit_scene(scene, BuildMemoryConfig())
    assert abs(row["v_d"] - 8.0) < 0.3 and row["identified_v_d"]  # the speed itself is seen
    assert not any(row[f"identified_{p}"] for p in ("N", "R", "Q_h", "h_d"))


@pytest.mark.skipif(not AUTHORS_DIR.is_dir(), reason="authors' scenes absent")
def test_fits_the_authors_scenes_better_than_they_did(tmp_path):
    cfg = CFG.model_copy(update={"scenes": CFG.scenes.model_copy(update={
        "source": "authors", "dataroot": AUTHORS_DIR, "tags_table": "configs/authors_scenes_tags.csv"})})
    scenes = load_authors_dir(AUTHORS_DIR, cfg.scenes)
    try:
        comp = build_memory(cfg, tmp_path, scenes=scenes)["authors"]
    except NoUsableSceneError as exc:  # both scenes may be dropped: then no memory, but the comparison
        comp = exc.authors
        assert not (tmp_path / "memory.yaml").exists()
    assert comp is not None and len(comp) == 2
    # their best θ (last row of best_MPC_parameter.csv) replayed in our closed loop and scored by
    # the same loss as our fit — no hard-coded numbers of theirs
    for r in comp.itertuples():
        assert r.theirs_note == "" and np.isfinite(r.theirs_loss) and np.isfinite(r.theirs_mse_m2), r
        assert r.ours_loss <= r.theirs_loss + 1e-9, (r.scene, r.ours_loss, r.theirs_loss)
    assert (tmp_path / "authors_comparison.csv").is_file()


def test_cli_build_memory_then_run_with_it(noise_free, tmp_path):
    root, scenes, truth = noise_free
    runner = CliRunner()
    pick = [s.name for s in scenes if truth[s.token]["scenario"] in ("free_road", "leader_brake_accel")][:2]
    names = "[" + ",".join(pick) + "]"
    res = runner.invoke(app, ["build-memory", "--out-dir", str(tmp_path / "bm"), "--dataroot", str(root),
                              "--out", str(tmp_path / "mem.yaml"), "--set", f"scenes.names={names}",
                              "--set", "calibration.popsize=4", "--set", "calibration.maxiter=3",
                              "--set", "executor.kind=serial"])
    assert res.exit_code == 0, res.output
    mem = ReferenceMemory.load(tmp_path / "mem.yaml")
    assert mem.cells and mem.meta["config_hash"]
    # two scenes cannot test any factor: nothing is significant, every cell pools both scenes
    assert all(not f for f in mem.meta["significant"].values())
    assert "N" in mem.meta.get("identified_by_no_scene", {})  # flagged, not silently filled
    text = " ".join(res.output.split())  # and said on the terminal: borrowed cells, untested factors
    assert "without a scene of their own" in text and "factors without a test" in text
    res = runner.invoke(app, ["run", "--config", "configs/mpc.yaml", "--out", str(tmp_path / "run"),
                              "--set", f"scenes.dataroot={root}", "--set", f"scenes.names={names}",
                              "--set", f"memory={tmp_path / 'mem.yaml'}", "--set", "mpc.backend=qpoases"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["build-memory", "--set", "calibration.bounds.N=[20, 10]"])
    assert res.exit_code == 2 and "calibration" in res.output


def test_every_scene_dropped_is_an_error_not_an_empty_memory(noise_free, tmp_path):
    """When the quality filter drops every scene there is nothing to build a memory from: an
    error naming each scene's reason, and no memory file (issue #10 item 10) — never a memory
    filled with zeros or defaults, nor an empty one that exits 0."""
    root, scenes, truth = noise_free
    pick = [s for s in scenes if truth[s.token]["scenario"] == "free_road"][:1]
    cfg = BuildMemoryConfig(calibration={"popsize": 4, "maxiter": 3, "max_rmse": 1e-6})  # drops it
    with pytest.raises(NoUsableSceneError, match="every scene was dropped") as err:
        build_memory(cfg, tmp_path, scenes=pick)
    assert err.value.dropped and "max_rmse" in err.value.dropped[0]
    assert not (tmp_path / "memory.yaml").exists() and (tmp_path / "calibration.csv").is_file()


def test_ray_executor_fits_the_same_as_serial(noise_free, tmp_path):
    pytest.importorskip("ray")
    root, scenes, truth = noise_free
    pick = [s for s in scenes if truth[s.token]["scenario"] in ("free_road", "leader_brake_accel")][:2]
    fits = {}
    for kind in ("serial", "ray"):
        cfg = BuildMemoryConfig(calibration={"popsize": 4, "maxiter": 2}, executor={"kind": kind, "workers": 2})
        build_memory(cfg, tmp_path / kind, scenes=pick)
        fits[kind] = pd.read_csv(tmp_path / kind / "calibration.csv").sort_values("scene_name")
    cols = ["N", "R", "Q_h", "v_d", "h_d", "rmse_s", "rmse_v"]
    pd.testing.assert_frame_equal(fits["serial"][cols].reset_index(drop=True), fits["ray"][cols].reset_index(drop=True))
    with pytest.raises(ValueError, match="kind: ray only"):
        BuildMemoryConfig(executor={"kind": "process", "address": "auto"})
