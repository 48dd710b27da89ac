"""Bad input gives one message naming the file, the record and the fix, exit 2 — never a
traceback (issue #12 items 3, 4 and 8): corrupted tables, unusable output folders, corrupt run
folders, a memory outside the MPC's bounds or missing a cell, scenes skipped for bad data."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from vlmmpc.cli import app

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[1]
MPC_CONFIG = ROOT / "configs" / "mpc.yaml"
MEMORY = ROOT / "configs" / "memory" / "paper_table2.yaml"
# the small set has no images: the loader's warning about it is expected
pytestmark = pytest.mark.filterwarnings("ignore:.*CAM_FRONT files are missing")


def _table(root: Path, name: str):
    return json.loads((root / "v1.0-mini" / f"{name}.json").read_text())


def _write_table(root: Path, name: str, rows) -> None:
    (root / "v1.0-mini" / f"{name}.json").write_text(json.dumps(rows))


@pytest.fixture()
def ds(small_synth, tmp_path) -> Path:
    dst = tmp_path / "ds"
    shutil.copytree(small_synth, dst)
    return dst


def _scenes(root: Path, cache: Path):
    return runner.invoke(app, ["scenes", "--dataroot", str(root), "--json", "--set", f"scenes.cache_dir={cache}"])


def _first_lidar_pose_token(root: Path) -> str:
    scene0 = _table(root, "scene")[0]
    sd = next(d for d in _table(root, "sample_data")
              if d["sample_token"] == scene0["first_sample_token"] and "LIDAR_TOP" in d["filename"])
    return sd["ego_pose_token"]


def _set_pose_translation(value):
    def corrupt(root: Path) -> str:
        tok = _first_lidar_pose_token(root)
        rows = _table(root, "ego_pose")
        for r in rows:
            if r["token"] == tok:
                r["translation"] = value
        _write_table(root, "ego_pose", rows)
        return tok
    return corrupt


def _ego_pose_object(root: Path) -> str:
    (root / "v1.0-mini" / "ego_pose.json").write_text("{}")
    return "must be a JSON list of records"


def _annotation_without_size(root: Path) -> str:
    rows = _table(root, "sample_annotation")
    del rows[0]["size"]
    _write_table(root, "sample_annotation", rows)
    return rows[0]["token"]


def _annotation_size_text(root: Path) -> str:
    rows = _table(root, "sample_annotation")
    rows[0]["size"] = "big"
    _write_table(root, "sample_annotation", rows)
    return rows[0]["token"]


def _dangling_pose_reference(root: Path) -> str:
    tok = _first_lidar_pose_token(root)
    _write_table(root, "ego_pose", [r for r in _table(root, "ego_pose") if r["token"] != tok])
    return tok


def _sample_table_of_numbers(root: Path) -> str:
    _write_table(root, "sample", [1, 2, 3])
    return "record #0 is a int"


@pytest.mark.parametrize("corrupt, table, field", [
    (_set_pose_translation(None), "ego_pose.json", "'translation' is None"),
    (_set_pose_translation(["abc", 1.0, 0.0]), "ego_pose.json", "'translation' is ['abc'"),
    (_ego_pose_object, "ego_pose.json", ""),
    (_annotation_without_size, "sample_annotation.json", "no field 'size'"),
    (_annotation_size_text, "sample_annotation.json", "'size' is 'big'"),
    (_dangling_pose_reference, "ego_pose.json", "has no record"),
    (_sample_table_of_numbers, "sample.json", ""),
], ids=["pose-null", "pose-abc", "ego_pose-object", "annotation-no-size", "size-text", "dangling-token",
        "table-of-numbers"])
def test_corrupt_tables_name_file_record_and_fix(ds, tmp_path, corrupt, table, field):
    record = corrupt(ds)
    res = _scenes(ds, tmp_path / "cache")
    assert res.exit_code == 2, res.output
    assert "Traceback" not in res.output
    msg = " ".join(res.stderr.split())
    assert str(ds / "v1.0-mini" / table) in msg and record in msg and field in msg
    assert f"vlmmpc synth --out {ds}" in msg  # the fix
    assert msg.count("error:") == 1


def _run(args: list[str], root: Path, *extra: str):
    return runner.invoke(app, ["run", "--config", str(MPC_CONFIG), *args,
                               "--set", f"scenes.dataroot={root}", "--set", "scenes.names=[scene-0061]",
                               "--set", "mpc.backend=qpoases", "--set", f"memory={MEMORY}", *extra])


def test_out_that_is_a_file_or_under_a_file(small_synth, tmp_path):
    f = tmp_path / "afile"
    f.write_text("x")
    res = _run(["--out", str(f)], small_synth)
    assert res.exit_code == 2 and "Traceback" not in res.output
    assert f"--out {f} is a file, not a folder" in " ".join(res.stderr.split())
    res = _run(["--out", str(f / "sub" / "run")], small_synth)
    assert res.exit_code == 2 and "Traceback" not in res.output
    assert f"lies under {f}, which is a file" in " ".join(res.stderr.split())


def _deny_writes(monkeypatch, folder: Path) -> None:
    """Simulate a read-only folder (the tests may run as root, which ignores permissions)."""
    import vlmmpc.fileio as fileio

    real_open = os.open

    def fake_open(path, flags, *args, **kwargs):
        if Path(path).parent == folder and flags & os.O_CREAT:
            raise PermissionError(13, "Permission denied", str(path))
        return real_open(path, flags, *args, **kwargs)

    monkeypatch.setattr(fileio.os, "open", fake_open)


def test_out_read_only(small_synth, tmp_path, monkeypatch):
    ro = tmp_path / "ro"
    ro.mkdir()
    _deny_writes(monkeypatch, ro)
    res = _run(["--out", str(ro)], small_synth)
    assert res.exit_code == 2 and "Traceback" not in res.output
    msg = " ".join(res.stderr.split())
    assert f"--out {ro} cannot be written" in msg and "permission denied" in msg and "choose another --out" in msg


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0, reason="root ignores permissions")
def test_out_read_only_for_real(small_synth, tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        res = _run(["--out", str(ro / "run")], small_synth)
    finally:
        ro.chmod(0o755)
    assert res.exit_code == 2 and "Traceback" not in res.output and "cannot be written" in res.output


@pytest.fixture(scope="module")
def finished_run(small_synth, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("run1")
    res = _run(["--out", str(out)], small_synth)
    assert res.exit_code == 0, res.output
    return out


@pytest.fixture()
def run_copy(finished_run, tmp_path) -> Path:
    dst = tmp_path / "run"
    shutil.copytree(finished_run, dst)
    return dst


@pytest.mark.parametrize("content, says", [
    ('{"name": "mpc", "scen', "manifest.json is not valid JSON"),
    ("[1, 2]", "manifest.json holds a JSON list"),
    ('{"name": "mpc"}', "manifest.json lacks a list of `scenes`"),
    (b"\xff\xfe\x00", "manifest.json is not a text file"),
])
def test_report_on_a_corrupt_manifest(run_copy, content, says):
    p = run_copy / "manifest.json"
    p.write_bytes(content) if isinstance(content, bytes) else p.write_text(content)
    res = runner.invoke(app, ["report", str(run_copy)])
    assert res.exit_code == 2 and "Traceback" not in res.output
    msg = " ".join(res.stderr.split())
    assert str(run_copy) in msg and says in msg and f"--out {run_copy}" in msg


@pytest.mark.parametrize("content, says", [
    ('{"scene_name": "scene-00', "is not valid JSON"),
    ('["a"]', "holds a JSON list"),
    ('{"min_pet": 1.0}', "lacks scene_name/controller"),
])
def test_report_on_a_corrupt_result(run_copy, content, says):
    p = run_copy / "results" / "scene-0061__mpc.json"
    p.write_text(content)
    res = runner.invoke(app, ["report", str(run_copy)])
    assert res.exit_code == 2 and "Traceback" not in res.output
    msg = " ".join(res.stderr.split())
    assert str(p) in msg and says in msg and "recomputes that result" in msg


def test_a_rerun_repairs_a_corrupt_manifest_and_result(run_copy, small_synth):
    (run_copy / "manifest.json").write_text("[1]")
    (run_copy / "results" / "scene-0061__mpc.json").write_text("[1]")
    res = _run(["--out", str(run_copy)], small_synth)
    assert res.exit_code == 0, res.output
    assert runner.invoke(app, ["report", str(run_copy)]).exit_code == 0


def test_report_on_a_read_only_run(run_copy, monkeypatch):
    _deny_writes(monkeypatch, run_copy)
    res = runner.invoke(app, ["report", str(run_copy)])
    assert res.exit_code == 2 and "Traceback" not in res.output
    msg = " ".join(res.stderr.split())
    assert f"run folder {run_copy} cannot be written" in msg and f"cp -r {run_copy}" in msg


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0, reason="root ignores permissions")
def test_report_on_a_read_only_run_for_real(run_copy):
    for p in (run_copy, *run_copy.rglob("*")):
        p.chmod(0o555 if p.is_dir() else 0o444)
    try:
        res = runner.invoke(app, ["report", str(run_copy)])
    finally:
        for p in (run_copy, *run_copy.rglob("*")):
            p.chmod(0o755 if p.is_dir() else 0o644)
    assert res.exit_code == 2 and "Traceback" not in res.output and "cannot be written" in res.output


# --- item 4: a memory the MPC cannot use fails before any scene runs ---------------------------

def _memory_with(tmp_path: Path, edit) -> Path:
    import yaml

    doc = yaml.safe_load(MEMORY.read_text())
    edit(doc)
    p = tmp_path / "memory.yaml"
    p.write_text(yaml.safe_dump(doc, sort_keys=False))
    return p


def _nothing_ran(out: Path) -> bool:
    results = list((out / "results").glob("*.json")) if (out / "results").is_dir() else []
    man = json.loads((out / "manifest.json").read_text()) if (out / "manifest.json").is_file() else {}
    return not results and man.get("status") != "running"


def test_memory_above_the_speed_limit_fails_before_any_scene(small_synth, tmp_path):
    def fast(doc):
        doc["cells"][0]["v_d"] = 25.0

    mem = _memory_with(tmp_path, fast)
    out = tmp_path / "run"
    res = _run(["--out", str(out)], small_synth, "--set", f"memory={mem}")
    assert res.exit_code == 2 and "Traceback" not in res.output
    msg = " ".join(res.stderr.split())
    assert f"memory file {mem}" in msg and "v_d must be in [0, 20], got 25.0" in msg and "mpc.v_max" in msg
    assert "runs failed for" not in msg and _nothing_ran(out)


def test_speed_limit_below_the_memory_fails_before_any_scene(small_synth, tmp_path):
    out = tmp_path / "run"
    res = _run(["--out", str(out)], small_synth, "--set", "mpc.v_max=5")
    assert res.exit_code == 2 and "Traceback" not in res.output
    msg = " ".join(res.stderr.split())
    assert "mpc.v_max = 5 m/s" in msg and "v_d must be in [0, 5]" in msg and _nothing_ran(out)


def test_memory_missing_a_cell_fails_before_any_scene(small_synth, tmp_path):
    from vlmmpc.data.nuscenes import load_scenes

    scene = load_scenes(small_synth, scene_names=["scene-0061"], cache_dir=tmp_path / "c")[0]
    cell = scene.tags.cell

    def drop(doc):
        doc["cells"] = [c for c in doc["cells"] if (c["rain"], c["night"], c["intersection"]) != cell]

    mem = _memory_with(tmp_path, drop)
    out = tmp_path / "run"
    res = _run(["--out", str(out)], small_synth, "--set", f"memory={mem}")
    assert res.exit_code == 2 and "Traceback" not in res.output
    msg = " ".join(res.stderr.split())
    assert f"memory file {mem} has no cell" in msg and "scene-0061" in msg and "vlmmpc build-memory" in msg
    assert _nothing_ran(out)


def test_a_run_that_ends_with_failures_marks_its_manifest(small_synth, tmp_path, monkeypatch):
    from vlmmpc.controllers import UpperLayerMPC

    def boom(self, scene):
        raise RuntimeError("solver exploded")

    monkeypatch.setattr(UpperLayerMPC, "run", boom)
    out = tmp_path / "run"
    res = _run(["--out", str(out)], small_synth)
    assert res.exit_code == 2 and "runs failed for: scene-0061" in res.output
    man = json.loads((out / "manifest.json").read_text())
    assert man["status"] == "failed" and "solver exploded" in man["failures"][0] and man["finished"]


# --- item 8: a scene skipped for bad data is in the manifest and the report ---------------------

def test_a_skipped_scene_is_in_the_manifest_and_the_report(ds, tmp_path):
    names = [r["name"] for r in _table(ds, "scene")][:2]
    tok = _first_lidar_pose_token(ds)  # of the first scene
    rows = _table(ds, "ego_pose")
    for r in rows:
        if r["token"] == tok:
            r["translation"][0] = float("nan")
    _write_table(ds, "ego_pose", rows)
    out = tmp_path / "run"
    res = runner.invoke(app, ["run", "--config", str(MPC_CONFIG), "--out", str(out), "--set", f"scenes.dataroot={ds}",
                              "--set", f"scenes.names={json.dumps(names)}", "--set", "mpc.backend=qpoases",
                              "--set", f"memory={MEMORY}", "--set", f"scenes.cache_dir={tmp_path / 'c'}"])
    assert res.exit_code == 0, res.output
    man = json.loads((out / "manifest.json").read_text())
    assert [s["name"] for s in man["skipped_scenes"]] == [names[0]]
    assert "NaN" in man["skipped_scenes"][0]["reason"] and [s["name"] for s in man["scenes"]] == names[1:]
    for _ in range(2):  # the run's report, then `vlmmpc report`'s rebuild
        rep = (out / "report.md").read_text()
        assert "Skipped for bad data" in rep and names[0] in rep and "NaN" in rep
        assert runner.invoke(app, ["report", str(out)]).exit_code == 0


# --- file system errors during a run ------------------------------------------------------------

def test_a_full_disk_during_a_run_is_a_message_and_marks_the_manifest(small_synth, tmp_path, monkeypatch):
    import errno

    import vlmmpc.runstore as E  # where the run directory's files are written

    real = E.atomic_write

    def full(path, write):
        if str(path).endswith(".parquet"):
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real(path, write)

    monkeypatch.setattr(E, "atomic_write", full)
    out = tmp_path / "run"
    res = _run(["--out", str(out)], small_synth)
    assert res.exit_code == 2 and "Traceback" not in res.output
    msg = " ".join(res.stderr.split()).lower()
    assert "no space left on device" in msg and ".parquet" in msg  # the file, and why
    man = json.loads((out / "manifest.json").read_text())
    assert man["status"] == "failed" and "No space left" in (man.get("error", "") + " ".join(man.get("failures", [])))
    assert not list((out / "results").glob("*.json")) if (out / "results").is_dir() else True


def test_scenes_plot_into_a_file(small_synth, tmp_path):
    f = tmp_path / "afile"
    f.write_text("x")
    res = runner.invoke(app, ["scenes", "--dataroot", str(small_synth), "--plot", str(f)])
    assert res.exit_code == 2 and "Traceback" not in res.output
    assert f"--plot {f} is a file, not a folder" in " ".join(res.stderr.split())


def test_synth_into_a_file(tmp_path):
    f = tmp_path / "afile"
    f.write_text("x")
    res = runner.invoke(app, ["synth", "--out", str(f / "set"), "--scenes", "1", "--no-images"])
    assert res.exit_code == 2 and "Traceback" not in res.output
    assert f"--out {f / 'set'} lies under {f}, which is a file" in " ".join(res.stderr.split())


def test_build_memory_out_dir_that_is_a_file(small_synth, tmp_path):
    f = tmp_path / "afile"
    f.write_text("x")
    res = runner.invoke(app, ["build-memory", "--config", str(ROOT / "configs" / "build_memory.yaml"),
                              "--dataroot", str(small_synth), "--out-dir", str(f)])
    assert res.exit_code == 2 and "Traceback" not in res.output
    assert f"--out-dir {f} is a file, not a folder" in " ".join(res.stderr.split())
