"""CLI usability (issue #13 item 5): --set KEY=VALUE, flags without <bool>, -v anywhere,
`run --dataroot`, units in the --help of the metric commands."""

from __future__ import annotations

import json
import logging

from typer.testing import CliRunner

from vlmmpc.cli import app

runner = CliRunner()


def _help(*cmd: str) -> str:
    res = runner.invoke(app, [*cmd, "--help"], env={"COLUMNS": "200", "TERM": "dumb"})
    assert res.exit_code == 0, res.output
    return res.output


def test_help_shows_key_value_and_no_bool():
    for cmd in (("run",), ("scenes",), ("build-memory",)):
        text = _help(*cmd)
        assert "KEY=VALUE" in text and "list[str]" not in text, cmd
        assert "<bool>" not in text, cmd
    assert "<bool>" not in _help()


def test_units_in_the_help_of_metric_commands():
    for cmd in (("run",), ("report",), ("build-memory",)):
        text = " ".join(_help(*cmd).split())
        assert "min_pet (s)" in text and "rms_acc (m/s²)" in text, cmd
    assert "m/s" in _help("scenes") and "--scenes" in _help("report")
    # the commands that print θ, shares or closed-loop differences say their units too
    assert "ΔPET s" in " ".join(_help("influence").split()) and "v_d m/s" in " ".join(_help("influence").split())
    assert "std, IQR" in " ".join(_help("stability").split()) and "min PET s" in " ".join(_help("stability").split())
    assert "in [0, 1]" in " ".join(_help("explain").split())


def test_verbose_anywhere(small_synth, monkeypatch):
    levels = []
    monkeypatch.setattr(logging, "basicConfig", lambda **kw: levels.append(kw.get("level")))
    for args in (["-v", "scenes", "--dataroot", str(small_synth), "--json"],
                 ["scenes", "--dataroot", str(small_synth), "--json", "-v"],
                 ["scenes", "-v", "--dataroot", str(small_synth), "--json"],
                 ["scenes", "--dataroot", str(small_synth), "--json", "--verbose"],
                 ["scenes", "--dataroot", str(small_synth), "--json"]):
        res = runner.invoke(app, args)
        assert res.exit_code == 0, (args, res.output)
        assert len(json.loads(res.stdout)) == 3
    assert levels == [logging.INFO] * 4 + [logging.WARNING]


def test_run_dataroot(small_synth, tmp_path):
    name = "scene-0061"
    res = runner.invoke(app, ["run", "--config", "configs/mpc.yaml", "--dataroot", str(small_synth), "--out",
                              str(tmp_path), "--set", f"scenes.names=[{name}]", "--set", "mpc.backend=daqp"])
    assert res.exit_code == 0, res.output
    man = json.loads((tmp_path / "manifest.json").read_text())
    assert man["config"]["scenes"]["dataroot"] == str(small_synth.resolve()) and man["config"]["scenes"]["source"] == "synthetic"
    assert [s["name"] for s in man["scenes"]] == [name]


def test_run_dataroot_of_a_nuscenes_copy_reads_it_as_nuscenes(small_synth, tmp_path):
    """A folder in the nuScenes layout that `vlmmpc synth` did not write (no ground-truth file) is
    a nuScenes copy: loaded as such and recorded so — never taken for a synthetic set (whose error
    told the user to generate one into their nuScenes folder); `--version` picks its tables."""
    from vlmmpc.data.synthetic import GROUND_TRUTH_FILE

    nus = tmp_path / "nuscenes"
    nus.mkdir()
    for entry in small_synth.iterdir():
        if entry.name != GROUND_TRUTH_FILE:
            (nus / entry.name).symlink_to(entry)
    out = tmp_path / "run"
    res = runner.invoke(app, ["run", "--config", "configs/mpc.yaml", "--dataroot", str(nus), "--out", str(out),
                              "--set", "scenes.names=[scene-0061]", "--set", "mpc.backend=daqp"])
    assert res.exit_code == 0, res.output
    assert json.loads((out / "manifest.json").read_text())["config"]["scenes"]["source"] == "nuscenes"
    res = runner.invoke(app, ["run", "--config", "configs/mpc.yaml", "--dataroot", str(nus), "--version",
                              "v1.0-trainval", "--out", str(tmp_path / "run2")])
    assert res.exit_code == 2
    text = " ".join(res.output.split())
    assert "no v1.0-trainval/ folder (found: v1.0-mini)" in text and "vlmmpc synth --out" not in text.split("—")[1][:60]


def test_progress_in_a_log_file_is_printed_as_lines(monkeypatch):
    """Without a terminal (nohup, a batch job) rich would draw the bar once at the end: the
    CLI prints a line per task at its start, then at most every 30 s, and its final state."""
    import io

    from rich.console import Console

    from vlmmpc import cli

    buf = io.StringIO()
    monkeypatch.setattr(cli, "console", Console(file=buf, width=200))
    assert isinstance(cli._progress(), cli._LogProgress)  # a StringIO is not a terminal
    now = [0.0]
    with cli._LogProgress(every_s=30.0, clock=lambda: now[0]) as prog:
        task = prog.add_task("scene × controller", total=10, item="")
        prog.reset(task, total=10, completed=4, item="")  # a resumed run: 4 results already there
        for i in range(5, 9):
            now[0] += 10.0
            prog.update(task, completed=i, item=f"scene-{i}")
        other = prog.add_task("loading scenes", total=2, item="")
        prog.update(other, completed=2)  # done: a line at once, timed then (not at exit)
        now[0] += 100.0
    lines = buf.getvalue().splitlines()
    # at t=0 (the start), t=30 (throttled: 10 and 20 s are skipped), a finished task at once,
    # and the final state of the unfinished one at exit
    assert lines == ["scene × controller: 4/10 — 0 s",
                     "scene × controller: 7/10 scene-7 — 30 s, ≈ 30 s left",
                     "loading scenes: 2/2 — 0 s",
                     "scene × controller: 8/10 scene-8 — 140 s, ≈ 70 s left"]
