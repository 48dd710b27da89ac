"""How `vlmmpc run` hands out its work: one task per scene × controller, scene by scene, and every
controller starting from the same client state (the embedded llama.cpp's slots back to the
evaluated fixed prefix), so a controller's answers do not depend on the other controllers, their
order, or the scenes a worker ran before."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
from typer.testing import CliRunner

import vlmmpc.experiment as E
from vlmmpc.cli import app
from vlmmpc.config import load_config
from vlmmpc.vlm.base import VLMRequest, VLMResponse

runner = CliRunner()


class StatefulClient:
    """A client whose answer depends on the calls since its last ``reset_state()``, as llama.cpp's
    reuse of the previous prompt's evaluated tokens can make a real one's: v_d = 4 + 0.5 × that count."""

    name, model, supports_images = "stateful", "stateful-model", False

    def __init__(self):
        self.since_reset = 0
        self.resets = 0

    def reset_state(self) -> None:
        self.since_reset = 0
        self.resets += 1

    def complete(self, request: VLMRequest) -> VLMResponse:
        v_d = 4.0 + 0.5 * self.since_reset
        self.since_reset += 1
        text = json.dumps({"N": 10, "Q": 1, "R": 1.5, "Q_h": 2.0, "v_d": v_d, "h_d": 2.5})
        return VLMResponse(text=text, latency_s=0.3, prompt_tokens=10, completion_tokens=5, model=self.model)


def _run(tmp_path, name, controllers, synth_root, monkeypatch, *, scenes="scene-0061,scene-0103",
         executor="serial"):
    monkeypatch.setattr(E, "make_client", lambda v: StatefulClient())
    out = tmp_path / name
    res = runner.invoke(app, ["run", "--config", "configs/vlm_mpc.yaml", "--out", str(out),
                              "--set", f"scenes.dataroot={synth_root}", "--set", f"scenes.names=[{scenes}]",
                              "--set", "environment.kind=scene_tags", "--set", f"executor.kind={executor}",
                              "--set", f"controllers={json.dumps([{'name': c} for c in controllers])}"])
    assert res.exit_code == 0, res.output
    return out


def _thetas(out, controller):
    calls = pd.read_csv(out / "calls.csv")
    c = calls[calls.controller == controller].sort_values(["scene_name", "call_index"])
    return list(zip(c.scene_name, c.call_index, c.theta))


def test_a_controller_answers_alike_alone_and_after_the_others(synth_root, tmp_path, monkeypatch):
    """Before, a scene's controllers ran in one task from one reset: vlm_mpc's first answer in the
    full comparison came from the state llm_mpc's call left (v_d 4.5), alone from a fresh one (4)."""
    alone = _run(tmp_path, "alone", ["vlm_mpc"], synth_root, monkeypatch)
    both = _run(tmp_path, "both", ["llm_mpc", "vlm_mpc_no_env", "vlm_mpc"], synth_root, monkeypatch)
    a, b = _thetas(alone, "vlm_mpc"), _thetas(both, "vlm_mpc")
    assert len(a) == 8 and a == b
    # and every controller starts afresh: its first call is the client's first since a reset
    calls = pd.read_csv(both / "calls.csv")
    first = calls[calls.call_index == 0]
    assert len(first) == 6 and all(json.loads(t)[4] == 4.0 for t in first.theta)  # [N, Q, R, Q_h, v_d, h_d]


def test_a_task_of_several_controllers_resets_the_client_before_each(synth_root, monkeypatch):
    """`_scene_task` with several keys (an API caller's, or a resumed run's) resets per controller."""
    client = StatefulClient()
    monkeypatch.setattr(E, "make_client", lambda v: client)
    cfg = load_config(Path("configs/vlm_mpc.yaml"), E.RunConfig,
                      [f"scenes.dataroot={synth_root}", "environment.kind=scene_tags", "executor.kind=serial"])
    scene = next(s for s in E.load_configured_scenes(cfg.scenes) if s.name == "scene-0061")
    res = dict(E._scene_task((scene, cfg, ["llm_mpc", "vlm_mpc"], "tok-reset")))
    alone = dict(E._scene_task((scene, cfg, ["vlm_mpc"], "tok-reset")))
    got = [c["theta"] for c in res["vlm_mpc"].calls]
    assert got == [c["theta"] for c in alone["vlm_mpc"].calls] and len(got) == 4
    assert client.resets >= 3


def test_one_task_per_scene_and_controller_scene_by_scene(synth_root, tmp_path, monkeypatch):
    """Before, one task ran all of a scene's controllers: a worker could sit idle for a whole
    scene's model time at the end, and a run of one scene used one worker."""
    order = []
    real = E._scene_task

    def spy(args):
        order.append((args[0].name, *args[2]))
        return real(args)

    monkeypatch.setattr(E, "_scene_task", spy)
    _run(tmp_path, "order", ["mpc", "llm_mpc", "vlm_mpc"], synth_root, monkeypatch)
    assert order == [(s, c) for s in ("scene-0061", "scene-0103") for c in ("real_world", "mpc", "llm_mpc", "vlm_mpc")]


def test_a_run_of_one_scene_runs_in_this_process(synth_root, tmp_path, monkeypatch):
    """Its tasks (one per controller) run here under the process executor too, as the one task of
    a scene did: starting workers, each loading its own model, costs a small run seconds."""
    seen = []
    real = E._scene_task

    def spy(args):
        seen.append(args[2][0])
        return real(args)

    monkeypatch.setattr(E, "_scene_task", spy)
    _run(tmp_path, "one", ["mpc", "llm_mpc"], synth_root, monkeypatch, scenes="scene-0061", executor="process")
    assert seen == ["real_world", "mpc", "llm_mpc"]


def test_failures_name_the_scene_and_the_controllers_that_failed():
    s = E._failure_summary([("scene-0061", "mpc", "boom"), ("scene-0061", "vlm_mpc", "boom"),
                            ("scene-0103", "vlm_mpc", "boom"), ("scene-0103", "mpc", "other")],
                           ["mpc", "vlm_mpc"])
    assert s == "runs failed for: scene-0061, scene-0103 (vlm_mpc): boom; scene-0103 (mpc): other"
