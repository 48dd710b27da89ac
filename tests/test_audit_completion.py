"""Completion rate and busy slots (audit): a scene with a clamped answer is not "all valid"
(SPEC §7: clamping is a repair), and upper-layer slots skipped because the model was still busy
(`calls_skipped_busy`) are shown in the report's TABLES 6–7."""

from __future__ import annotations

import json

import pandas as pd
import pytest
from typer.testing import CliRunner

import vlmmpc.experiment as E
from vlmmpc.cli import app
from vlmmpc.metrics import completion_summary
from vlmmpc.report import completion_table, skipped_busy
from vlmmpc.vlm.fake import ScriptedClient

runner = CliRunner()
GOOD = json.dumps({"N": 10, "Q": 1, "R": 1.5, "Q_h": 2.0, "v_d": 5.0, "h_d": 2.5})
OOB = json.dumps({"N": 50, "Q": 1, "R": 1.5, "Q_h": 2.0, "v_d": 5.0, "h_d": 2.5})
CLAMP = '["clamped: N must be in [5, 30], got 50"]'


def test_a_scene_with_a_clamped_call_is_not_all_valid():
    # flat flags in the order of the per-scene ones: the clamped call is scene a's second
    s = completion_summary([True, True, True, True], {"a": [True, True], "b": [True, True]},
                           clamped=[False, True, False, False])
    assert s["scene_completion"] == 0.5 and s["call_completion"] == 0.75 and s["clamped"] == 1
    assert s["fallbacks"] == 0 and not s["all_failed"]
    # the same per scene
    m = completion_summary([True, True, True, True], {"a": [True, True], "b": [True, True]},
                           clamped={"b": [False, False], "a": [False, True]})
    assert m == s
    # nothing clamped: unchanged
    assert completion_summary([True, False], {"a": [True], "b": [True]})["scene_completion"] == 1.0


def test_clamped_flags_must_describe_the_same_calls():
    with pytest.raises(ValueError, match="clamped"):
        completion_summary([True], {"a": [True]}, clamped=[True, False])
    with pytest.raises(ValueError, match="clamped"):
        completion_summary([True, True], {"a": [True], "b": [True]}, clamped={"a": [True]})
    with pytest.raises(ValueError, match="clamped"):
        completion_summary([True], {"a": [True]}, clamped={"a": [True, False]})


def _calls(rows):
    cols = ["controller", "model", "backend", "scene_name", "valid_first", "valid", "clamped",
            "cached", "latency", "skipped"]
    return pd.DataFrame([dict(zip(cols, r)) for r in rows])


def test_completion_table_counts_clamped_scenes_and_busy_slots_with_interleaved_rows():
    nan = float("nan")
    # calls.csv rows of two scenes interleaved (as a parallel run may write them): the clamped
    # call is in s2, the invalid-first (re-asked, then valid) one in s1
    calls = _calls([
        ("vlm_mpc", "m", "b", "s2", True, True, CLAMP, False, 1.0, nan),
        ("vlm_mpc", "m", "b", "s1", False, True, "", False, 2.0, nan),
        ("vlm_mpc", nan, nan, "s1", nan, nan, nan, nan, nan, "upper layer busy"),
        ("vlm_mpc", "m", "b", "s2", True, True, "[]", False, 1.0, nan),
        ("vlm_mpc", "m", "b", "s3", True, True, nan, False, 1.0, nan),
        ("vlm_mpc", nan, nan, "s3", nan, nan, nan, nan, nan, "upper layer busy"),
        ("mpc_like", "m", "b", "s1", True, True, "", False, 1.0, nan),
    ])
    t = completion_table(calls, ["vlm_mpc", "mpc_like"])
    row = t.loc["vlm_mpc"]
    assert int(row["calls"]) == 4 and int(row["skipped (busy)"]) == 2
    assert row["valid first attempt (%)"] == 50.0  # s1's first answer was invalid, s2's clamped
    assert row["scenes all valid (%)"] == pytest.approx(200 / 3)  # s2 had a clamped call
    assert int(row["clamped"]) == 1 and int(row["fallbacks"]) == 0
    assert int(t.loc["mpc_like", "skipped (busy)"]) == 0
    assert skipped_busy(calls) == {"vlm_mpc": 2}


CONFIG = """name: audit
scenes:
  source: nuscenes
  dataroot: {root}
  version: v1.0-mini
  names: [scene-0061, scene-0553]
controllers:
  - {{name: real_world}}
  - {{name: vlm_mpc}}
memory: package:memory/paper_table2.yaml
vlm: {{backend: openai, model: fake, retries: 1, clamp: true, cache: none}}
environment: {{kind: scene_tags}}
sim: {{upper_dt: 5.0, latency: measured}}
executor: {{kind: serial, workers: 1}}
"""


def _run(synth_root, tmp_path, monkeypatch, answers, latency):
    """`vlmmpc run` of vlm_mpc on two scenes, in this process (serial), with a scripted model
    answering ``answers`` in turn, each after ``latency`` s (measured latency drives the loop)."""
    monkeypatch.setattr(E, "make_client", lambda v: ScriptedClient(answers, latency_s=latency, cycle=True,
                                                                   name="openai", model="fake"))
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text(CONFIG.format(root=synth_root))
    out = tmp_path / "out"
    res = runner.invoke(app, ["run", "--config", str(cfg), "--out", str(out)])
    assert res.exit_code == 0, res.output
    _run.output = " ".join(res.output.split())  # the terminal, line wraps undone
    return (pd.read_csv(out / "metrics.csv"), (out / "report.md").read_text(),
            pd.read_csv(out / "tables" / "table6_completion.csv", index_col=0))


def test_run_with_clamped_answers_has_no_all_valid_scene(synth_root, tmp_path, monkeypatch):
    df, report, t6 = _run(synth_root, tmp_path, monkeypatch, [GOOD, OOB], 0.5)
    vlm = df[df.controller == "vlm_mpc"]
    assert (vlm.calls_clamped > 0).all() and (vlm.calls_valid == vlm.n_calls).all()
    # metrics.csv and TABLE 6 agree: a scene is all valid when every call ended valid and none
    # was clamped
    all_valid = ((vlm.calls_valid == vlm.n_calls) & (vlm.calls_clamped == 0)).mean()
    assert all_valid == 0.0
    assert t6.loc["vlm_mpc", "scenes all valid (%)"] == 0.0
    assert int(t6.loc["vlm_mpc", "clamped"]) == int(vlm.calls_clamped.sum())
    assert t6.loc["vlm_mpc", "valid first attempt (%)"] == pytest.approx(
        100 * vlm.calls_valid_first.sum() / vlm.n_calls.sum())
    assert "none was clamped" in report


def test_run_with_a_busy_model_shows_skipped_slots_in_the_report(synth_root, tmp_path, monkeypatch):
    # 7 s answers at Δt^u = 5 s: every other slot finds the model still busy
    df, report, t6 = _run(synth_root, tmp_path, monkeypatch, [GOOD], 7.0)
    vlm = df[df.controller == "vlm_mpc"]
    skipped = int(vlm.calls_skipped_busy.sum())
    assert skipped > 0
    assert int(t6.loc["vlm_mpc", "skipped (busy)"]) == skipped
    assert int(t6.loc["vlm_mpc", "calls"]) == int(vlm.n_calls.sum())
    assert "| skipped (busy) |" in report
    slots = skipped + int(vlm.n_calls.sum())
    assert f"`vlm_mpc`: {skipped} of {slots} upper-layer slots skipped" in report
    # and the terminal says so at the end of the run, with the same numbers
    assert f"warning: vlm_mpc: {skipped} of {slots} upper-layer slots skipped because the model" in _run.output


def test_run_without_busy_slots_has_no_skipped_line(synth_root, tmp_path, monkeypatch):
    df, report, t6 = _run(synth_root, tmp_path, monkeypatch, [GOOD], 0.5)
    assert int(df.calls_skipped_busy.fillna(0).sum()) == 0
    assert int(t6.loc["vlm_mpc", "skipped (busy)"]) == 0
    assert not [ln for ln in report.splitlines() if ln.startswith("> ") and "slots skipped" in ln]
    assert "slots skipped" not in _run.output
    assert t6.loc["vlm_mpc", "scenes all valid (%)"] == 100.0


def test_a_rerun_asks_again_where_every_call_of_the_stored_result_failed_in_transport(
        synth_root, tmp_path, monkeypatch):
    """The server was down for the first run (every call a timeout: the stored results are the
    fallback's); the re-run after it is back asks the model instead of replaying them."""
    from vlmmpc.vlm.base import VLMTimeout

    _run_down = [VLMTimeout("no answer within 60 s")]
    df1, _, _ = _run(synth_root, tmp_path, monkeypatch, _run_down, 0.5)
    vlm1 = df1[df1.controller == "vlm_mpc"]
    assert (vlm1.calls_transport_error == vlm1.n_calls).all() and (vlm1.n_calls > 0).all()
    monkeypatch.setattr(E, "make_client", lambda v: ScriptedClient([GOOD], latency_s=0.5, cycle=True,
                                                                   name="openai", model="fake"))
    res = runner.invoke(app, ["run", "--config", str(tmp_path / "cfg.yaml"), "--out", str(tmp_path / "out")])
    assert res.exit_code == 0, res.output
    assert "2 run again (every upper-layer call of the stored result failed to reach the model)" in res.output
    assert "2 already done" in res.output  # the logged drives are kept
    df2 = pd.read_csv(tmp_path / "out" / "metrics.csv")
    vlm2 = df2[df2.controller == "vlm_mpc"]
    assert (vlm2.calls_transport_error == 0).all() and (vlm2.calls_valid == vlm2.n_calls).all()
