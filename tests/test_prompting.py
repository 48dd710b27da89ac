"""Prompt generator (eq. 7/8, the five CoT steps, ablations, editable templates) and S_t."""

from __future__ import annotations

import shutil
from types import SimpleNamespace

import numpy as np
import pytest

from vlmmpc.perception.scene_encoder import SceneState, encode_scene
from vlmmpc.prompting import DEFAULT_TEMPLATE_DIR, PromptGenerator, PromptTemplateError
from vlmmpc.sim import ObstacleView
from vlmmpc.types import DrivingParams, SceneTags

MEM = DrivingParams(N=11, Q=1.0, R=3.21, Q_h=0.77, v_d=7.89, h_d=2.34)
PREV = DrivingParams(N=13, Q=1.0, R=4.56, Q_h=1.23, v_d=5.67, h_d=3.45)
COT = ["Understand the environment", "Evaluate the horizon N", "Q fixed at 1",
       "Define the desired speed", "Determine the desired headway"]


class Env:
    """Stand-in for perception.environment.EnvironmentDescription."""

    rain, night = True, True

    def text(self) -> str:
        return ("Weather: rainy; Lighting: night; Road type: urban road; Road condition: wet and slippery; "
                "Obstacles: parked vehicles")


class State:
    t = 5.0

    def text(self) -> str:
        return "Ego vehicle now: speed 4.20 m/s"


def test_initial_prompt_has_memory_image_environment_state_cot_and_format():
    p = PromptGenerator().initial(MEM, Env(), State(), image="frame.jpg", memory_note="rain: yes")
    u = p.user
    for x in ("3.21", "0.77", "7.89", "2.34", "N = 11"):
        assert x in u
    assert "image from the front camera is attached" in u
    assert Env().text() in u and "speed 4.20 m/s" in u
    steps = [u.index(s) for s in COT]
    assert steps == sorted(steps)  # the five steps, in order
    for key in ('"N"', '"Q"', '"R"', '"Q_h"', '"v_d"', '"h_d"', '"reasoning"'):
        assert key in u
    assert "5-30" in u and "[0.5, 5]" in u and "(0, 10]" in u and "[0, 20]" in u
    assert p.image == "frame.jpg" and p.kind == "initial" and len(p.sha256) == 64
    assert "θ = [N, Q, R, Q_h, v_d, h_d]" in p.system


def test_ablations_drop_memory_or_environment():
    no_mem = PromptGenerator(include_memory=False).initial(MEM, Env(), State())
    assert not any(x in no_mem.user for x in ("3.21", "0.77", "7.89", "2.34", "Reference memory"))
    assert Env().text() in no_mem.user
    no_env = PromptGenerator(include_environment=False).initial(MEM, Env(), State())
    assert "Weather" not in no_env.user and "Environment description" not in no_env.user
    assert "3.21" in no_env.user
    # no image → no claim that one is attached; a different prompt has a different hash
    assert "attached" not in no_env.user
    assert no_mem.sha256 != no_env.sha256


def test_update_prompt_has_previous_theta_and_no_memory():
    p = PromptGenerator().update(Env(), State(), PREV, image="f.jpg")
    for x in ("4.56", "1.23", "5.67", "3.45", "N = 13"):
        assert x in p.user
    assert "3.21" not in p.user and "Reference memory" not in p.user
    assert Env().text() in p.user and "attached" in p.user and p.kind == "update"
    assert all(s in p.user for s in COT)


def test_prompt_hash_is_deterministic():
    g = PromptGenerator()
    assert g.initial(MEM, Env(), State()).sha256 == g.initial(MEM, Env(), State()).sha256
    assert g.initial(MEM, Env(), State()).sha256 != g.initial(PREV, Env(), State()).sha256


def test_edited_template_dir_is_used(tmp_path):
    d = tmp_path / "prompts"
    shutil.copytree(DEFAULT_TEMPLATE_DIR, d)
    (d / "cot.j2").write_text("MY EDITED STEPS. Reply {\"N\": ...} with v_max={{ v_max | num }}")
    p = PromptGenerator(d, v_max=15.0).initial(MEM, Env(), State())
    assert "MY EDITED STEPS" in p.user and "v_max=15" in p.user
    assert "Evaluate the horizon N" not in p.user


def test_missing_template_dir_or_file_is_a_clear_error(tmp_path):
    with pytest.raises(PromptTemplateError, match="nowhere"):
        PromptGenerator(tmp_path / "nowhere")
    d = tmp_path / "prompts"
    shutil.copytree(DEFAULT_TEMPLATE_DIR, d)
    (d / "update.j2").unlink()
    with pytest.raises(PromptTemplateError, match="update.j2"):
        PromptGenerator(d)
    (d / "update.j2").write_text("{{ not_a_variable }}")
    with pytest.raises(PromptTemplateError, match="not_a_variable"):
        PromptGenerator(d).update(Env(), State(), PREV)
    (d / "action.j2").unlink()
    with pytest.raises(PromptTemplateError, match="action.j2"):
        PromptGenerator(d).action(MEM, None, State())


def test_action_prompt_asks_for_six_positions():
    p = PromptGenerator().action(MEM, None, State())
    assert '"s"' in p.user and "+0.5" in p.user and "+3 s" in p.user and p.image is None
    assert "7.89" in p.user  # memory v_d as a reference


# ---------------------------------------------------------------------------------------------
# scene encoder
# ---------------------------------------------------------------------------------------------


def _ctx(t_now: float, lead=None, stop=np.nan):
    t = np.arange(0.0, t_now + 1e-9, 0.1)
    s = 2.0 * t + 0.5 * 0.3 * t**2
    v = 2.0 + 0.3 * t
    a = np.full_like(t, 0.3)
    track = SimpleNamespace(instance_token="car1", t=np.array([0.0, 10.0]), v=np.array([5.0, 3.0]))
    scene = SimpleNamespace(obstacles=(track,), tags=SceneTags())
    return SimpleNamespace(t=float(t[-1]), history={"t": t, "s": s, "v": v, "a": a}, lead=lead,
                           stop_line_gap=stop, scene=scene)


def test_scene_encoder_takes_the_last_samples_and_renders_units():
    lead = ObstacleView("car1", "vehicle", rear=50.0, v=4.0, gap=12.345)
    st = encode_scene(_ctx(6.0, lead, stop=23.456))
    assert isinstance(st, SceneState)
    assert [round(e.t, 6) for e in st.ego] == [4.0, 4.5, 5.0, 5.5, 6.0]  # the last 2 s, not the first
    assert st.ego[-1].v == pytest.approx(2.0 + 0.3 * 6.0)
    assert st.ego[2].s == pytest.approx(2.0 * 5 + 0.15 * 25)
    assert st.leader.gap == pytest.approx(12.345) and st.leader.a == pytest.approx(-0.2)
    assert st.leader.a_estimated and st.stop_line_gap == pytest.approx(23.456)
    txt = st.text()
    assert "gap 12.3 m" in txt and "speed 4.0 m/s" in txt and "-0.2 m/s²" in txt and "23.5 m" in txt
    assert "at t-2.0, t-1.5, t-1.0, t-0.5 s and now:" in txt
    assert "acceleration (m/s²): +0.3, +0.3, +0.3, +0.3, +0.3" in txt
    pos = [float(x) for x in txt.split("position (m, along the lane from now): ")[1].split("\n")[0].split(", ")]
    assert pos[-1] == 0.0 and pos == sorted(pos) and pos[2] == pytest.approx(st.ego[2].s - st.ego[-1].s, abs=0.05)
    assert "-0.0" not in txt
    d = st.as_dict()
    assert len(d["ego"]) == 5 and d["leader"]["v"] == 4.0 and d["stop_line_gap"] == pytest.approx(23.456)


def test_scene_encoder_young_run_no_leader_no_stop_line():
    st = encode_scene(_ctx(1.0))
    assert [round(e.t, 6) for e in st.ego] == [0.0, 0.5, 1.0]
    assert st.leader is None and st.stop_line_gap is None and st.notes
    txt = st.text()
    assert "Preceding vehicle: none" in txt and "Stop line: none" in txt


def test_scene_encoder_unknown_leader_acceleration_is_zero_with_a_note():
    st = encode_scene(_ctx(3.0, ObstacleView("ped9", "crossing", rear=10.0, v=0.0, gap=5.0)))
    assert st.leader.a == 0.0 and not st.leader.a_estimated
    assert any("assumed 0" in n for n in st.notes) and "assumed 0" in st.text()


def test_generator_pickles_for_process_workers(tmp_path):
    import pickle

    g = PromptGenerator(include_memory=False, v_max=15.0)
    g2 = pickle.loads(pickle.dumps(g))
    assert g2.initial(MEM, Env(), State()).sha256 == g.initial(MEM, Env(), State()).sha256
    assert not g2.include_memory and g2.v_max == 15.0


def test_reasoning_switch_drops_the_field_from_format_and_schemas():
    import json

    from vlmmpc.policies import plan_schema
    from vlmmpc.vlm.base import parse_theta, theta_schema

    with_r = PromptGenerator().initial(MEM, Env(), State())
    without = PromptGenerator(reasoning=False).initial(MEM, Env(), State())
    assert '"reasoning"' in with_r.user and '"reasoning"' not in without.user
    fmt = next(line for line in without.user.splitlines() if line.startswith("{"))
    assert fmt.startswith('{"N": <integer 5-30>') and fmt.endswith("}")
    act = next(line for line in PromptGenerator(reasoning=False).action(MEM, Env(), State()).user.splitlines()
               if line.startswith("{"))
    assert act.startswith('{"s": [') and '"reasoning"' not in act
    assert "reasoning" in theta_schema()["properties"] and "reasoning" not in theta_schema(reasoning=False)["properties"]
    assert "reasoning" not in plan_schema(reasoning=False)["properties"]
    assert list(theta_schema(reasoning=False)["properties"]) == ["N", "Q", "R", "Q_h", "v_d", "h_d"]
    # the answer the format describes parses
    assert parse_theta(json.dumps(MEM.as_dict())) == MEM
    import pickle
    assert pickle.loads(pickle.dumps(PromptGenerator(reasoning=False))).reasoning is False


def test_fixed_text_comes_first_for_prefix_reuse():
    """The instructions and answer format (the same for every call) open the user message and
    the per-call part (time, E_t, S_t, θ_prev) closes it, so llama.cpp re-evaluates only the end."""
    gen = PromptGenerator()
    a = gen.initial(MEM, Env(), State())
    b = gen.update(Env(), State(), MEM)
    cot = gen._render("cot.j2", gen._common(State(), Env(), None)).strip()
    assert a.user.startswith(cot) and b.user.startswith(cot) and a.system == b.system
    for p in (a, b):
        assert p.user.index("Scene state") > p.user.index("Answer format")
        assert p.user.rstrip().endswith("Reply with the JSON object for this situation.")
    assert a.user.index("first decision") < a.user.index("Reference memory") < a.user.index("Scene state")
    assert b.user.index("Environment description") < b.user.index("Parameters in force") < b.user.index("Scene state")
    act = gen.action(MEM, Env(), State()).user
    assert act.index("Answer format") < act.index("Reference memory") < act.index("Scene state")


@pytest.mark.parametrize("gap", [0.0, -0.4])
def test_scene_encoder_a_stop_line_the_bumper_is_past_but_still_held_by(gap):
    """Past the entry edge of a deep polygon, short of its exit edge, the line still holds the ego
    (sim.obstacles.stop_line_hold): the prompt says so instead of "-0.4 m ahead"."""
    txt = encode_scene(_ctx(3.0, stop=gap)).text()
    assert f"the front bumper is {abs(gap):.1f} m past it; stay stopped" in txt and "ahead (must stop)" not in txt


def test_every_prompt_kind_has_a_fixed_prefix_and_old_template_copies_still_render(tmp_path):
    """The LLM-to-Action prompts open with their steps and answer format (``action_steps.j2``),
    which a client with prefix reuse evaluates once like the θ prompts' ``cot.j2`` — not left to
    whatever the previous scene's prompt shared with them. A template folder copied before that
    file existed renders the same text, without a fixed prefix."""
    gen = PromptGenerator(reasoning=False)
    mem = DrivingParams(N=12, R=1.5, Q_h=2.0, v_d=8.0, h_d=2.0)
    st = [SimpleNamespace(t=t, text=lambda v=v: f"Ego speed {v:.1f} m/s.") for t, v in ((0.0, 5.0), (5.0, 9.5))]
    acts = [gen.action(mem, None, s) for s in st]
    steps = gen._render("action_steps.j2", gen._common(st[0], None, None)).rstrip()
    for p in acts:
        assert p.fixed_prefix == steps and p.user.startswith(steps)
        assert '"s": [' in p.fixed_prefix and "Ego speed" not in p.fixed_prefix
    assert gen.initial(mem, None, st[0]).fixed_prefix == gen.update(None, st[1], mem).fixed_prefix
    old = tmp_path / "old"
    shutil.copytree(DEFAULT_TEMPLATE_DIR, old)
    # the action.j2 of before: the steps inline (the include line and the newline it ate replaced)
    (old / "action.j2").write_text((old / "action_steps.j2").read_text().rstrip("\n")
                                   + (old / "action.j2").read_text().split("\n", 1)[1])
    (old / "action_steps.j2").unlink()
    old_gen = PromptGenerator(old, reasoning=False)
    for s, p in zip(st, acts):
        q = old_gen.action(mem, None, s)
        assert q.user == p.user and q.fixed_prefix is None
