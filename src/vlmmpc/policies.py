"""Upper-layer policies (SPEC §4–5) for :func:`vlmmpc.sim.simulate`.

- :class:`VLMMPCPolicy` — ``vlm_mpc``: image + E_t + S_t (+ M(E₀) on the first call, θ_prev on
  updates) every Δt^u; its ablations are the same class with a generator built with
  ``include_memory=False`` (``no_memory``) or ``env_encoder=None`` plus
  ``include_environment=False`` (``no_env``).
- :class:`LLMMPCPolicy` — ``llm_mpc``: text only, memory yes, one call at t = 0.
- :class:`LLMToActionPolicy` — ``llm_to_action``: the LLM plans ego positions at +0.5…+3.0 s.
  The plan goes back as ``UpperLayerAnswer.plan`` (and into ``log["plan"]``); the simulator
  follows it kinematically, without the MPC, once it takes effect.

Every call returns an :class:`~vlmmpc.sim.UpperLayerAnswer` whose ``latency`` is the total
latency of all its turns (measured, or recorded for cached answers) and whose ``log`` is one
row of calls.csv: ``policy``, ``backend``, ``model``, ``call_index``, ``t``, ``prompt_kind``,
``prompt_sha256``, ``image_sha256`` ("" when no image was attached), ``image_sent``,
``env_text``, ``memory_cell``, ``raw_text`` (last answer, truncated to 20 000 characters),
``theta`` (JSON list ``[N, Q, R, Q_h, v_d, h_d]`` or ""), ``valid_first`` (the first answer was
valid *as answered*: never for a clamped one), ``valid``,
``attempts``, ``prompt_tokens``, ``completion_tokens`` (summed over turns; None when the
backend does not report them), ``turn_latencies``, ``turn_errors``, ``turn_texts`` (each turn's
answer, truncated like ``raw_text``) and ``turn_tokens`` (``[prompt, completion]`` per turn) — JSON lists,
``error`` ("" on success), ``transport_error``, ``fallback`` ("" | "previous" | "memory": what
stays in force when no valid θ came back), ``cached``, ``clamped`` (JSON list of what clamp mode
moved into the bounds, "" when nothing; such a call is valid but not ``valid_first``).
Values are scalars or strings so the rows write to CSV and parquet alike.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any, Literal, Protocol, Sequence

import numpy as np

from vlmmpc.memory import ReferenceMemory
from vlmmpc.perception.scene_encoder import SceneState, encode_scene
from vlmmpc.prompting.generator import ACTION_HORIZONS, EnvironmentLike, Prompt, PromptGenerator
from vlmmpc.sim import UpperLayerAnswer, UpperLayerContext
from vlmmpc.types import DrivingParams
from vlmmpc.vlm.base import (_NUM, MAX_PARSE_CHARS, Answer, AnswerError, VLMClient, VLMRequest, ask, ask_theta,
                             file_sha256, iter_json_objects, theta_schema)

MemoryKey = Literal["ground_truth", "perceived"]


class EnvironmentEncoderLike(Protocol):
    """Anything that describes the camera frame: ``describe(image_path, scene) -> E_t``."""

    def describe(self, image_path: str | None, scene: Any) -> EnvironmentLike: ...


def _yn(b: bool) -> str:
    return "yes" if b else "no"


def _jnum(x: float) -> float | int:
    return int(x) if isinstance(x, int) else round(float(x), 6)


class _PolicyBase:
    """Shared plumbing: S_t, E_t, the memory lookup, the request and the log row."""

    name: str
    update_interval: float | None

    def __init__(self, client: VLMClient, generator: PromptGenerator, env_encoder: EnvironmentEncoderLike | None,
                 memory: ReferenceMemory | None, *, memory_key: MemoryKey = "ground_truth",
                 update_interval: float | None = 5.0, send_image: bool = True, retries: int = 2,
                 v_max: float = 20.0, clamp: bool = False, structured: bool = True, temperature: float = 0.0,
                 seed: int = 0, max_tokens: int = 1024, timeout_s: float = 60.0, gamma: int = 5,
                 name: str = "vlm_mpc"):
        if memory_key not in ("ground_truth", "perceived"):
            raise ValueError(f"memory_key must be ground_truth or perceived, got {memory_key!r}")
        if retries < 0:
            raise ValueError(f"retries must be >= 0, got {retries}")
        if timeout_s <= 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s} (every request needs a timeout)")
        self.client, self.generator, self.env_encoder, self.memory = client, generator, env_encoder, memory
        self.memory_key, self.update_interval, self.send_image = memory_key, update_interval, send_image
        self.retries, self.v_max, self.clamp, self.structured = retries, v_max, clamp, structured
        self.temperature, self.seed, self.max_tokens, self.timeout_s = temperature, seed, max_tokens, timeout_s
        self.gamma, self.name = gamma, name
        self._had_valid = False

    @property
    def _reasoning(self) -> bool:
        """Whether the answer format (rendered by the generator) and the schema carry ``reasoning``."""
        return bool(getattr(self.generator, "reasoning", True))

    # --- inputs -------------------------------------------------------------------------------

    def _environment(self, ctx: UpperLayerContext) -> EnvironmentLike | None:
        """E_t of this call; None without an encoder, or when the encoder needs the camera frame
        (``needs_image``, true unless it says otherwise) and this step has none — the prompt then
        carries no description, as in the ``no_env`` ablation, and the log row's ``env_text`` is
        empty."""
        if self.env_encoder is None:
            return None
        if getattr(self.env_encoder, "needs_image", True) and (ctx.image is None or not Path(ctx.image).is_file()):
            return None
        return self.env_encoder.describe(ctx.image, ctx.scene)

    def _image(self, ctx: UpperLayerContext) -> tuple[str | None, str]:
        """(image to attach or None, note)."""
        if not self.send_image:  # a text-only controller by design (llm_mpc) records no reason
            return None, "" if getattr(self, "text_only", False) else "vlm.send_image: false"
        if not getattr(self.client, "supports_images", False):
            return None, f"{self.client.model or self.client.name} takes no image (a text-only model)"
        if ctx.image is None:
            return None, "no camera frame"
        if not Path(ctx.image).is_file():
            return None, f"camera frame missing: {ctx.image}"
        return ctx.image, ""

    def _memory(self, ctx: UpperLayerContext, env: EnvironmentLike | None) -> tuple[DrivingParams, str, str]:
        """(M(E) θ̄, cell label for the log, note for the prompt or None)."""
        tags = ctx.scene.tags
        if self.memory_key == "perceived" and env is not None:
            cell, src = (bool(env.rain), bool(env.night), bool(tags.intersection)), "perceived"
        else:
            cell, src = tags.cell, "ground_truth"
        label = f"rain={int(cell[0])},night={int(cell[1])},intersection={int(cell[2])},{src}"
        theta = ctx.memory_theta
        if self.memory is not None:
            try:
                theta = self.memory.lookup(cell)
            except KeyError:
                label += ",missing->default"
        # naming the cell would hand the no_env ablation what the environment encoder provides
        note = (f"rain: {_yn(cell[0])}, night: {_yn(cell[1])}, intersection: {_yn(cell[2])}"
                if env is not None else None)
        return theta, label, note

    def _request(self, prompt: Prompt, schema: dict | None) -> VLMRequest:
        return VLMRequest(system=prompt.system, user=prompt.user, image=prompt.image,
                          json_schema=schema if self.structured else None, temperature=self.temperature,
                          seed=self.seed, max_tokens=self.max_tokens, timeout_s=self.timeout_s,
                          fixed_prefix=prompt.fixed_prefix)

    def _row(self, ctx: UpperLayerContext, prompt: Prompt, ans: Answer, env: EnvironmentLike | None,
             cell: str, note: str) -> dict:
        img_hash = file_sha256(prompt.image) if prompt.image else ""
        return {
            "policy": self.name, "backend": self.client.name, "model": self.client.model,
            "call_index": int(ctx.call_index), "t": float(ctx.t), "prompt_kind": prompt.kind,
            "prompt_sha256": prompt.sha256, "prompt_system": prompt.system, "prompt_user": prompt.user,
            "image_sha256": img_hash,
            "image_sent": bool(ans.image_sent and prompt.image is not None),
            "image_note": note, "env_text": env.text() if env is not None else "", "memory_cell": cell,
            "raw_text": ans.raw_text, "valid_first": bool(ans.valid_first), "valid": bool(ans.valid),
            "attempts": int(ans.attempts), "prompt_tokens": ans.prompt_tokens,
            "completion_tokens": ans.completion_tokens,
            "turn_latencies": json.dumps([round(t["latency_s"], 6) for t in ans.turns]),
            "turn_errors": json.dumps([t["error"] for t in ans.turns]),
            # every turn's answer and tokens (raw_text is the last): the first answer decides
            # "valid on the first attempt" (SPEC §4: logged for each turn)
            "turn_texts": json.dumps([t["text"] for t in ans.turns]),
            "turn_tokens": json.dumps([[t["prompt_tokens"], t["completion_tokens"]] for t in ans.turns]),
            "error": ans.error, "transport_error": bool(ans.transport_error), "cached": bool(ans.cached),
            "clamped": json.dumps(ans.clamped) if ans.clamped else "",
        }

    def _fallback(self, valid: bool) -> str:
        if valid:
            self._had_valid = True
            return ""
        return "previous" if self._had_valid else "memory"


class VLMMPCPolicy(_PolicyBase):
    """``vlm_mpc``: the VLM chooses θ every ``update_interval`` s (SPEC §4, eq. 7–8).

    First call of a scene (``ctx.call_index == 0``): the initial prompt with M(E₀) — the
    memory cell from the perceived rain/night of E₀ and the scene's intersection tag when
    ``memory_key="perceived"`` (ground-truth tags when there is no environment encoder), else
    the scene's tags. Later calls: the update prompt with θ_prev (the θ in force). The image is
    attached when ``send_image`` and the client supports images. ``env_encoder=None`` is the
    ``no_env`` ablation (build the generator with ``include_environment=False`` too). ``v_max``
    must equal the MPC's (the simulator re-validates θ against its own v_max).
    An answer that stays invalid after ``retries`` re-asks, or a transport error, returns
    ``theta=None``: the θ in force is kept (``fallback`` = "memory" before any valid answer
    in the scene, "previous" after one).
    """

    def __init__(self, client: VLMClient, generator: PromptGenerator, env_encoder: EnvironmentEncoderLike | None,
                 memory: ReferenceMemory | None, *, memory_key: MemoryKey = "ground_truth",
                 update_interval: float | None = 5.0, send_image: bool = True, retries: int = 2,
                 v_max: float = 20.0, clamp: bool = False, name: str = "vlm_mpc", **kw):
        super().__init__(client, generator, env_encoder, memory, memory_key=memory_key,
                         update_interval=update_interval, send_image=send_image, retries=retries, v_max=v_max,
                         clamp=clamp, name=name, **kw)

    def prompt(self, ctx: UpperLayerContext) -> tuple[Prompt, EnvironmentLike | None, str, str]:
        """The prompt of this call (exposed for inspection): (prompt, E_t, memory cell, image note)."""
        return self._prompt_and_memory(ctx)[:4]

    def _prompt_and_memory(self, ctx: UpperLayerContext):
        """:meth:`prompt` and the memory θ̄ the initial prompt states (None for an update)."""
        state = encode_scene(ctx, gamma=self.gamma)
        env = self._environment(ctx)
        image, note = self._image(ctx)
        mem = None
        if ctx.call_index == 0:
            mem, cell, mnote = self._memory(ctx, env)
            p = self.generator.initial(mem, env, state, image=image, memory_note=mnote)
        else:
            cell = ""
            p = self.generator.update(env, state, ctx.theta_prev, image=image)
        return p, env, cell, note, mem

    def __call__(self, ctx: UpperLayerContext) -> UpperLayerAnswer:
        if ctx.call_index == 0:
            self._had_valid = False
        prompt, env, cell, note, mem = self._prompt_and_memory(ctx)
        ans = ask_theta(self.client, self._request(prompt, theta_schema(self.v_max, reasoning=self._reasoning)), retries=self.retries,
                        v_max=self.v_max, clamp=self.clamp)
        row = self._row(ctx, prompt, ans, env, cell, note)
        row["theta"] = json.dumps([_jnum(x) for x in ans.theta.as_list()]) if ans.theta is not None else ""
        row["fallback"] = self._fallback(ans.theta is not None)
        # mem: the θ̄ of the cell the prompt named (perceived or ground truth), in force until an answer
        return UpperLayerAnswer(theta=ans.theta, latency=ans.total_latency_s, log=row, memory_theta=mem)


class LLMMPCPolicy(VLMMPCPolicy):
    """``llm_mpc`` (SPEC §5): text only (no image), memory yes, θ set once at t = 0
    (``update_interval=None``). ``env_encoder`` is None by default: a text-only model has no
    camera; pass one to give it the CLIP description."""

    text_only = True

    def __init__(self, client: VLMClient, generator: PromptGenerator, memory: ReferenceMemory | None = None, *,
                 env_encoder: EnvironmentEncoderLike | None = None, memory_key: MemoryKey = "ground_truth",
                 retries: int = 2, v_max: float = 20.0, clamp: bool = False, name: str = "llm_mpc", **kw):
        super().__init__(client, generator, env_encoder, memory, memory_key=memory_key, update_interval=None,
                         send_image=False, retries=retries, v_max=v_max, clamp=clamp, name=name, **kw)


# ---------------------------------------------------------------------------------------------
# llm_to_action
# ---------------------------------------------------------------------------------------------


def plan_schema(n: int = len(ACTION_HORIZONS), v_max: float = 20.0, *, reasoning: bool = True) -> dict:
    """JSON schema of a waypoint plan: ``{"reasoning"?: str, "s": [n numbers ≥ 0]}`` (without
    ``reasoning`` when ``reasoning=False``)."""
    props: dict = {"reasoning": {"type": "string"}} if reasoning else {}
    return {"type": "object",
            "properties": {**props,
                           "s": {"type": "array", "items": {"type": "number", "minimum": 0,
                                                            "maximum": float(v_max) * 3.0 + 1.0},
                                 "minItems": n, "maxItems": n}},
            "required": ["s"], "additionalProperties": False}




def parse_plan(text: str, *, v_max: float = 20.0, horizons: Sequence[float] = ACTION_HORIZONS,
               slack: float = 1.0) -> list[float]:
    """Planned ego positions (m, relative to now) at ``horizons`` from an answer: a JSON object
    ``{"s": [...]}`` (fences/prose allowed, as for θ) or a bare list of ``len(horizons)``
    numbers. Validated: finite, s ≥ 0 (no reversing), non-decreasing, and every step no
    longer than ``v_max`` allows (Δs ≤ v_max·Δt + ``slack`` m, Δs from 0 at now).
    :class:`AnswerError` otherwise, with a message for a re-ask."""
    n = len(horizons)
    if text is None or not str(text).strip():
        raise AnswerError('the answer was empty; reply with the JSON object {"s": [...]}')
    text = str(text)
    if len(text) > MAX_PARSE_CHARS:
        raise AnswerError(f"the answer is {len(text)} characters long; reply with only the short JSON object")
    vals = None
    for obj in iter_json_objects(text):
        key = next((k for k in obj if str(k).strip().lower() in ("s", "positions", "waypoints")), None)
        if key is not None:
            vals = obj[key]
            break
    if vals is None:
        m = re.search(r"\[\s*(" + _NUM + r"(?:\s*,\s*" + _NUM + r")*)\s*\]", text)
        if m:
            vals = [float(x) for x in re.split(r"\s*,\s*", m.group(1).strip())]
    if vals is None:
        raise AnswerError(f'no JSON object {{"s": [{n} numbers]}} was found in the answer')
    if not isinstance(vals, list) or len(vals) != n:
        raise AnswerError(f'"s" must be a list of {n} numbers (positions at '
                          f'{", ".join(f"+{h:g}" for h in horizons)} s), got {json.dumps(vals)[:80]}')
    out = []
    for i, v in enumerate(vals):
        if isinstance(v, str) and re.fullmatch(r"\s*" + _NUM + r"\s*", v):
            v = float(v)  # a number written as a string, accepted as in θ's answers
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise AnswerError(f"s[{i}] must be a number, got {json.dumps(v)[:40]}")
        if isinstance(v, int) and not -1e300 < v < 1e300:  # float() would raise OverflowError
            raise AnswerError(f"s[{i}] must be finite, got an integer of {v.bit_length()} bits")
        if not math.isfinite(v):
            raise AnswerError(f"s[{i}] must be finite, got {v}")
        out.append(float(v))
    prev_s, prev_t = 0.0, 0.0
    for i, (s, h) in enumerate(zip(out, horizons)):
        if s < prev_s - 1e-6:
            raise AnswerError(f"positions must be non-decreasing from 0 (the vehicle never reverses): "
                              f"s[{i}] = {s:g} after {prev_s:g}")
        if s - prev_s > v_max * (h - prev_t) + slack:
            raise AnswerError(f"s[{i}] = {s:g} m needs more than the maximum speed {v_max:g} m/s "
                              f"between +{prev_t:g} s and +{h:g} s")
        prev_s, prev_t = s, h
    return out


class LLMToActionPolicy(_PolicyBase):
    """``llm_to_action`` (SPEC §5): every ``update_interval`` s the LLM plans ego positions
    at +0.5 … +3.0 s (text only, memory's v_d/h_d as reference). Returns ``theta=None`` and
    the plan in ``log["plan"]`` (JSON list, m relative to the ego position at the call),
    ``log["plan_t"]`` (absolute scene times) and ``log["plan_s"]`` (absolute along-path s).

    The plan also goes back as ``UpperLayerAnswer.plan``; once it takes effect the simulator
    follows it kinematically without the MPC (``sim._follow_plan``); until the first valid plan
    the MPC with the memory θ̄ drives."""

    def __init__(self, client: VLMClient, generator: PromptGenerator, memory: ReferenceMemory | None = None, *,
                 env_encoder: EnvironmentEncoderLike | None = None, update_interval: float | None = 5.0,
                 retries: int = 2, v_max: float = 20.0, name: str = "llm_to_action", **kw):
        super().__init__(client, generator, env_encoder, memory, memory_key="ground_truth",
                         update_interval=update_interval, send_image=False, retries=retries, v_max=v_max,
                         name=name, **kw)

    def __call__(self, ctx: UpperLayerContext) -> UpperLayerAnswer:
        if ctx.call_index == 0:
            self._had_valid = False
        state: SceneState = encode_scene(ctx, gamma=self.gamma)
        env = self._environment(ctx)
        mem, cell, mnote = self._memory(ctx, env)
        prompt = self.generator.action(mem, env, state, memory_note=mnote)
        ans = ask(self.client, self._request(prompt, plan_schema(v_max=self.v_max, reasoning=self._reasoning)),
                  lambda text: (parse_plan(text, v_max=self.v_max), []), retries=self.retries)
        row = self._row(ctx, prompt, ans, env, cell, "")
        row["theta"] = ""
        plan = ans.value
        s_now = state.now.s if state.ego else float("nan")
        row["plan"] = json.dumps([round(x, 4) for x in plan]) if plan is not None else ""
        row["plan_t"] = json.dumps([round(ctx.t + h, 4) for h in ACTION_HORIZONS]) if plan is not None else ""
        row["plan_s"] = json.dumps([round(s_now + x, 4) for x in plan]) if plan is not None else ""
        row["fallback"] = self._fallback(plan is not None)
        waypoints = None
        if plan is not None:
            waypoints = (np.array([ctx.t + h for h in ACTION_HORIZONS]), np.array([s_now + x for x in plan]))
        return UpperLayerAnswer(theta=None, latency=ans.total_latency_s, log=row, plan=waypoints)
