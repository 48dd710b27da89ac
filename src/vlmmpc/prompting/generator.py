"""Prompt generator (paper §2.2.4, eq. 7–8; SPEC §4) over editable Jinja2 templates.

The templates ship inside the package (``package:prompts``; ``configs/prompts/`` in a checkout
links there). To edit them, copy them out (``vlmmpc prompts --out DIR``) and set ``prompts: DIR``:

- ``system.j2``  — the role, the MPC cost and the meaning and bounds of θ;
- ``initial.j2`` — eq. 7, the first call: memory M(E₀), "an image is attached", E₀, S₀;
- ``update.j2``  — eq. 8, later calls: image, E_t, S_t, θ_prev;
- ``cot.j2``     — the five chain-of-thought steps and the JSON answer format (included by both);
- ``action_system.j2``/``action.j2`` — the ``llm_to_action`` baseline (waypoints, no MPC);
  ``action_steps.j2`` (included by ``action.j2``) its steps and answer format.

Order for prefix reuse (llama.cpp re-evaluates only what follows the longest common prefix of
consecutive prompts): the text that is the same for every call comes first — the system prompt,
then in the user message the chain-of-thought steps and the answer format, then what is fixed
within a scene (memory, E_t from the tags, θ in force while it does not change) — and the
per-call state last (time, S_t), closed by a one-line reminder to answer with the JSON object.

Variables available to every template: ``t``, ``state`` (S_t text), ``state_dict``,
``environment`` (E_t text or None), ``memory`` (θ̄ dict or None), ``memory_note``,
``theta_prev`` (dict or None), ``image_attached``, ``v_max``, ``upper_dt``, ``dt`` (the MPC's
step, s), ``d0``, ``u_min``, ``u_max``, ``b`` (the bounds: ``N_min``, ``N_max``, ``R_max``, ``Q_h_max``, ``h_d_min``,
``h_d_max``), ``horizons`` (action prompts) and the filter ``num`` (compact number). Undefined
variables are errors (StrictUndefined), so a typo in an edited template fails loudly.

Ablations: ``include_memory=False`` (``no_memory``) drops M, ``include_environment=False``
(``no_env``) drops E, whatever the caller passes.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import jinja2

from vlmmpc import resources
from vlmmpc.types import DrivingParams

#: the shipped templates
DEFAULT_TEMPLATE_DIR = resources.path("prompts")
REQUIRED_TEMPLATES = ("system.j2", "initial.j2", "update.j2", "cot.j2")
#: per prompt kind, the template whose text opens every prompt of that kind (the fixed prefix a
#: client with prefix reuse evaluates once): the chain-of-thought steps and the answer format
FIXED_PREFIX_TEMPLATES = {"initial": "cot.j2", "update": "cot.j2", "action": "action_steps.j2"}
ACTION_TEMPLATES = ("action_system.j2", "action.j2")
ACTION_HORIZONS = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0)


class PromptTemplateError(FileNotFoundError):
    """A template directory or file that is missing or does not render."""


@runtime_checkable
class EnvironmentLike(Protocol):
    """What the prompts need from an environment description E_t."""

    rain: bool
    night: bool

    def text(self) -> str: ...


@dataclass(frozen=True)
class Prompt:
    """A rendered prompt. ``sha256``: of the system and user text (the image is hashed
    separately by the caller). ``kind``: initial | update | action. ``fixed_prefix``: the start
    of ``user`` that does not depend on the call (the kind's :data:`FIXED_PREFIX_TEMPLATES`
    entry, ``cot.j2`` or ``action_steps.j2``, rendered, where ``user`` begins with it; None
    otherwise)."""

    system: str
    user: str
    image: str | None
    sha256: str
    kind: str
    fixed_prefix: str | None = None


def num(x: Any) -> str:
    """Compact number: integers without a point, else up to 3 decimals without trailing 0s."""
    if isinstance(x, bool) or x is None:
        return str(x)
    try:
        f = float(x)
    except (TypeError, ValueError):
        return str(x)
    if f != f or f in (float("inf"), float("-inf")):
        return str(f)
    if f.is_integer():
        return str(int(f))
    return f"{f:.3f}".rstrip("0").rstrip(".")


def _text(obj: Any) -> str | None:
    if obj is None:
        return None
    t = obj.text() if hasattr(obj, "text") and callable(obj.text) else str(obj)
    return t.strip() or None


class PromptGenerator:
    """Renders the prompts from ``template_dir`` (default: the shipped templates; ``package:NAME``
    names a folder shipped in the package).

    ``v_max``, ``upper_dt``, ``dt``, ``d0``, ``u_min``, ``u_max`` are stated to the model (they
    should match the MPC and simulator configuration: ``vlmmpc run`` passes its own). ``reasoning``: the answer format (and the JSON
    schema the policies send with it) starts with a short ``"reasoning"`` string; switch it off
    for small models, which otherwise ramble in it up to ``max_tokens``."""

    def __init__(self, template_dir: str | Path | None = None, *, include_memory: bool = True,
                 include_environment: bool = True, v_max: float = 20.0, upper_dt: float = 5.0,
                 d0: float = 2.0, u_min: float = -3.5, u_max: float = 3.0, reasoning: bool = True,
                 dt: float = 0.1):
        self.template_dir = resources.resolve(template_dir) if template_dir is not None else DEFAULT_TEMPLATE_DIR
        if not self.template_dir.is_dir():
            raise PromptTemplateError(f"prompt template directory {self.template_dir} does not exist — "
                                      f"leave `prompts:` unset for the shipped templates, or copy them "
                                      f"there with `vlmmpc prompts --out {self.template_dir}` to edit them")
        missing = [f for f in REQUIRED_TEMPLATES if not (self.template_dir / f).is_file()]
        if missing:
            raise PromptTemplateError(f"prompt template directory {self.template_dir} lacks "
                                      f"{', '.join(missing)} (copy them from {DEFAULT_TEMPLATE_DIR})")
        self.include_memory, self.include_environment = include_memory, include_environment
        self.v_max, self.upper_dt, self.d0, self.u_min, self.u_max = v_max, upper_dt, d0, u_min, u_max
        self.dt = dt
        self.reasoning = reasoning
        self.env = jinja2.Environment(loader=jinja2.FileSystemLoader(str(self.template_dir)),
                                      undefined=jinja2.StrictUndefined, keep_trailing_newline=False,
                                      trim_blocks=True, lstrip_blocks=True, autoescape=False)
        self.env.filters["num"] = num
        self._args = {"template_dir": self.template_dir, "include_memory": include_memory,
                      "include_environment": include_environment, "v_max": v_max, "upper_dt": upper_dt,
                      "d0": d0, "u_min": u_min, "u_max": u_max, "reasoning": reasoning, "dt": dt}

    def __getstate__(self):  # picklable for process workers (the Jinja environment is rebuilt)
        return dict(self._args)

    def __setstate__(self, state):
        args = dict(state)
        self.__init__(args.pop("template_dir"), **args)

    # -----------------------------------------------------------------------------------------

    def _common(self, state: Any, env: Any, image: str | None) -> dict:
        return {"t": getattr(state, "t", 0.0), "state": _text(state) or "(no state)",
                "state_dict": state.as_dict() if hasattr(state, "as_dict") else None,
                "environment": _text(env) if self.include_environment else None,
                "image_attached": image is not None, "v_max": self.v_max, "upper_dt": self.upper_dt,
                "dt": self.dt, "d0": self.d0, "u_min": self.u_min, "u_max": self.u_max,
                "b": {"N_min": 5, "N_max": 30, "R_max": 10, "Q_h_max": 10, "h_d_min": 0.5, "h_d_max": 5},
                "memory": None, "memory_note": None, "theta_prev": None, "horizons": list(ACTION_HORIZONS),
                "reasoning": self.reasoning}

    def _render(self, name: str, ctx: dict) -> str:
        try:
            return self.env.get_template(name).render(**ctx).strip() + "\n"
        except jinja2.TemplateNotFound as exc:
            raise PromptTemplateError(f"prompt template {self.template_dir / exc.name} does not exist") from None
        except jinja2.TemplateSyntaxError as exc:
            raise PromptTemplateError(f"prompt template {exc.filename or name}, line {exc.lineno}: "
                                      f"{exc.message}") from None
        except jinja2.UndefinedError as exc:
            raise PromptTemplateError(f"prompt template {self.template_dir / name}: {exc.message}") from None

    def _prompt(self, kind: str, system_t: str, user_t: str, ctx: dict, image: str | None) -> Prompt:
        system, user = self._render(system_t, ctx), self._render(user_t, ctx)
        h = hashlib.sha256((system + "\x00" + user).encode("utf-8")).hexdigest()
        fixed = None
        steps = FIXED_PREFIX_TEMPLATES.get(kind, "cot.j2")
        if (self.template_dir / steps).is_file():  # an edited template need not include it
            cot = self._render(steps, ctx).rstrip()
            fixed = cot if cot and user.startswith(cot) else None
        return Prompt(system=system, user=user, image=image, sha256=h, kind=kind, fixed_prefix=fixed)

    # -----------------------------------------------------------------------------------------

    def initial(self, memory_theta: DrivingParams | None, env: EnvironmentLike | None, state: Any, *,
                image: str | None = None, memory_note: str | None = None) -> Prompt:
        """Eq. 7: θ₀ = f(M(E₀), img₀, E₀, S₀). ``image``: the file that will be sent (None:
        the prompt does not mention an image)."""
        ctx = self._common(state, env, image)
        if self.include_memory and memory_theta is not None:
            ctx["memory"], ctx["memory_note"] = memory_theta.as_dict(), memory_note
        return self._prompt("initial", "system.j2", "initial.j2", ctx, image)

    def update(self, env: EnvironmentLike | None, state: Any, theta_prev: DrivingParams, *,
               image: str | None = None) -> Prompt:
        """Eq. 8: θ_t = f(img_t, E_t, S_t, θ_prev)."""
        ctx = self._common(state, env, image)
        ctx["theta_prev"] = theta_prev.as_dict()
        return self._prompt("update", "system.j2", "update.j2", ctx, image)

    def action(self, memory_theta: DrivingParams | None, env: EnvironmentLike | None, state: Any, *,
               memory_note: str | None = None) -> Prompt:
        """``llm_to_action``: ask for ego positions at +0.5 … +3.0 s (text only)."""
        ctx = self._common(state, env, None)
        if self.include_memory and memory_theta is not None:
            ctx["memory"], ctx["memory_note"] = memory_theta.as_dict(), memory_note
        return self._prompt("action", "action_system.j2", "action.j2", ctx, None)
