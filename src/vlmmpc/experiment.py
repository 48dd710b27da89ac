"""Config → scenes × controllers → results on disk (``vlmmpc run``).

Every scene × controller result is written as soon as it finishes (its trajectory as parquet
and its metrics row as JSON, each atomically), then ``metrics.csv``, the paper's tables,
figures, ``manifest.json`` and ``report.md`` are rebuilt from what is on disk.
"""

from __future__ import annotations

import contextlib
from contextlib import closing

import hashlib
import json
import math
import platform
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import asdict, dataclass, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Literal

import numpy as np
import pandas as pd
from pydantic import Field, ValidationError, field_validator, model_validator

from vlmmpc import metrics as M
from vlmmpc.config import ConfigError, ScenesConfig, _Model
from vlmmpc.control.mpc import MPCConfig
from vlmmpc.controllers import CONTROLLERS, RealWorld, UpperLayerMPC
from vlmmpc.data.errors import DataError
from vlmmpc.data.sources import load_configured_scenes
from vlmmpc.fileio import atomic_write_csv
from vlmmpc.memory import DEFAULT_MEMORY, ReferenceMemory
from vlmmpc.runstore import (KeyMaker, RunStoreError, check_same_experiment,  # noqa: F401 - the CLI's import
                             check_distinct_files, read_result, remove_partial_files, result_paths, run_lock,
                             trajectory_intact, write_manifest, write_result)
from vlmmpc.sim import SimConfig, SimResult
from vlmmpc.sim.loop import logged_s
from vlmmpc.sim.agents import IDMParams
from vlmmpc.types import Scene


class MPCSection(_Model):
    """Lower layer (SPEC §3): SI units; ``backend`` daqp (the default: the condensed QP, the
    fastest, agrees with ipopt to 1e-6) | ipopt (the reference) | qpoases | osqp.
    ``gap_cost``: two_sided (eq. 15 as written, the default) | one_sided (only a gap shorter
    than h_d·v + d0 costs). ``min_time_headway`` (s, null/0 = off): soft gap ≥ T·v, slack weight
    ``rho_headway`` below ``rho``. ``soft_min_gap``: soft gap ≥ ``d_min``, weight ``rho_gap``."""

    backend: Literal["ipopt", "qpoases", "osqp", "daqp"] = "daqp"
    tau: float = Field(0.5, gt=0)
    d0: float = Field(2.0, ge=0)
    v_min: float = 0.0
    v_max: float = Field(20.0, gt=0)
    u_min: float = Field(-3.5, lt=0)
    u_max: float = Field(3.0, gt=0)
    rho: float = Field(1e4, gt=0)
    soft_min_gap: bool = False
    d_min: float = Field(1.0, ge=0)
    rho_gap: float = Field(1e3, gt=0)
    gap_cost: Literal["two_sided", "one_sided"] = "two_sided"
    min_time_headway: float | None = Field(None, ge=0)
    rho_headway: float = Field(1e3, gt=0)

    @model_validator(mode="after")
    def _consistent(self) -> "MPCSection":
        MPCConfig(**self.model_dump())  # the weight rules (rho_gap, rho_headway below rho): ValueError
        return self


class SimSection(_Model):
    """Closed loop (SPEC §2, §4)."""

    dt: float = Field(0.1, gt=0, le=0.5)  # s: no coarser than the ~2 Hz keyframes it replays
    upper_dt: float = Field(5.0, gt=0)
    latency: Literal["measured", "fixed", "none"] = "measured"
    fixed_latency: float = Field(1.0, ge=0)
    crossing_yield: bool = True
    look_ahead: float = Field(2.0, ge=0)
    stop_on_collision: bool = False
    agents: Literal["replay", "idm"] = "replay"
    idm: "IDMSection" = Field(default_factory=lambda: IDMSection())
    follow_overtakers: bool = False

    @model_validator(mode="after")
    def _upper_not_faster(self) -> "SimSection":
        if self.upper_dt < self.dt:  # one call per control step at most: the call times would drift
            raise ValueError(f"sim.upper_dt ({self.upper_dt:g} s) must be at least sim.dt ({self.dt:g} s): "
                             f"the upper layer is called at most once per control step")
        return self

    def to_config(self, corridor_half_width: float) -> SimConfig:
        """The simulator's :class:`~vlmmpc.sim.SimConfig` (the corridor comes from ``scenes.build``)."""
        d = self.model_dump()
        return SimConfig(corridor_half_width=corridor_half_width, **{**d, "idm": IDMParams(**d["idm"])})


SIM_OVERRIDES = {"upper_dt", "latency", "fixed_latency"}


class IDMSection(_Model):
    """Reactive lane vehicles under ``sim.agents: idm`` (:mod:`vlmmpc.sim.agents`; IDM values of
    Treiber et al. 2000): accelerations in m/s², ``T`` in s, ``s0`` in m."""

    a: float = Field(IDMParams.a, gt=0)  # the defaults live once, in IDMParams
    b: float = Field(IDMParams.b, gt=0)
    T: float = Field(IDMParams.T, ge=0)
    s0: float = Field(IDMParams.s0, ge=0)
    b_max: float = Field(IDMParams.b_max, gt=0)
    k_s: float = Field(IDMParams.k_s, ge=0)
    k_v: float = Field(IDMParams.k_v, ge=0)


SimSection.model_rebuild()


class ExecutorSection(_Model):
    """How the runs are spread over workers. ``kind``: ``serial`` (this process), ``process``
    (``workers`` worker processes) or ``ray`` (Ray tasks: a local Ray with ``workers`` CPUs,
    or the cluster at ``address``). ``address`` (Ray only): ``auto`` (the cluster this machine
    belongs to), ``host:6379`` or ``ray://host:10001``; every node needs vlmmpc installed and
    the data and configs at the same paths. A task is one scene × controller (scene by scene).
    ``concurrency``: tasks per worker whose
    upper-layer calls may be in flight at once when ``vlm.backend`` is a server (openai,
    ollama), so the server is kept busy; the embedded llamacpp/hf backends always run one task
    per worker. Where and in which order the tasks run does not change any result
    (``config_hash`` leaves this section out)."""

    kind: Literal["serial", "process", "ray"] = "serial"
    workers: int = Field(2, ge=1)
    address: str | None = None
    concurrency: int = Field(4, ge=1)

    @model_validator(mode="after")
    def _address_is_for_ray(self) -> "ExecutorSection":
        if self.address is not None and self.kind != "ray":
            raise ValueError(f"executor.address is set ({self.address!r}) but executor.kind is {self.kind!r}: "
                             f"`address` joins a Ray cluster and applies to kind: ray only")
        return self


class VLMSection(_Model):
    """The upper layer's model. ``backend``: llamacpp (embedded, offline; ``model_path`` a GGUF,
    default the packaged SmolLM2), openai (any OpenAI-compatible server: ``base_url``, ``model``,
    API key from the env var ``api_key_env``), ollama (native API), hf (a local transformers
    LLaVA-NeXT-class model: ``model`` a hub id or ``model_path`` a directory; ``device``,
    ``dtype``; ``n_ctx`` is llamacpp-only). Sampling: temperature 0 and a
    seed by default. ``clamp``: move out-of-range values to the nearest bound instead of
    re-asking. ``reasoning``: ask for a short ``"reasoning"`` string before the numbers (off for
    small models, which ramble in it to ``max_tokens``). ``cache``: SQLite response cache (``default`` = under $VLMMPC_CACHE or
    ~/.cache/vlmmpc; ``none`` to disable). llamacpp only: ``mmproj`` (a vision GGUF's projector:
    the image is sent only then), ``threads`` (default: the cores divided among the executor's
    workers), ``prefix_reuse`` (llama.cpp's ``cache_prompt``) over ``slots`` slots,
    ``answer_decoding`` (``grammar``: the whole answer decoded under the JSON grammar;
    ``fill_in``: the JSON skeleton written by the client, only the values decoded — faster, and
    answers may differ: :mod:`vlmmpc.vlm.llamacpp`; the other backends ignore it, so a controller
    that overrides ``backend`` keeps working).
    ``fixed_latency_s``: this model's response time under ``sim.latency: fixed`` (default
    ``sim.fixed_latency``)."""

    backend: Literal["llamacpp", "openai", "ollama", "hf"] = "llamacpp"
    model: str = ""
    model_path: Path | None = None
    base_url: str = "http://127.0.0.1:8080/v1"
    api_key_env: str | None = None
    structured: Literal["json_schema", "json_object", "none"] = "json_schema"
    temperature: float = Field(0.0, ge=0)
    seed: int = 0
    max_tokens: int = Field(256, ge=16)
    timeout_s: float = Field(60.0, gt=0)
    retries: int = Field(2, ge=0)
    clamp: bool = False
    reasoning: bool = True
    send_image: bool = True
    cache: str = Field("default", json_schema_extra={"path_except": ["default", "none"]})  # a path otherwise
    n_ctx: int = Field(4096, ge=512)
    mmproj: Path | None = None
    threads: int | None = Field(None, ge=1)
    prefix_reuse: bool = True
    slots: int = Field(2, ge=1)
    answer_decoding: Literal["grammar", "fill_in"] = "grammar"
    fixed_latency_s: float | None = Field(None, ge=0)
    device: Literal["auto", "cpu", "cuda"] = "auto"
    dtype: Literal["auto", "float32", "bfloat16", "float16"] = "auto"
    # hf only (vlmmpc.explain, docs/explain.md): record the attention to the image per call
    attention: bool = False
    attention_relative: bool = False  # also the generic prompt's attention ("relative attention")
    attention_dir: str = Field("default", json_schema_extra={"path_except": ["default"]})  # default: next to the cache

    @model_validator(mode="after")
    def _attention_needs_hf(self) -> "VLMSection":
        if (self.attention or self.attention_relative) and self.backend != "hf":
            raise ValueError(f"vlm.attention is recorded only by the hf backend (transformers), not {self.backend}; "
                             "set vlm.backend: hf or turn attention off")
        return self


class EnvironmentSection(_Model):
    """E_t: ``kind`` clip (open_clip ViT-B-32; ``pretrained`` tag or ``checkpoint`` file) or
    scene_tags; ``fallback: scene_tags`` renders the ground-truth tags when CLIP weights are
    unavailable (the manifest and report then say "E_t from scene tags")."""

    kind: Literal["clip", "scene_tags"] = "clip"
    model: str = "ViT-B-32"
    pretrained: str = "openai"
    checkpoint: Path | None = None
    cache_dir: Path | None = None
    fallback: Literal["none", "scene_tags"] = "none"


class ControllerSpec(_Model):
    """One controller to run. ``name``: a registered controller; ``label``: column name in the
    tables (default: the name); ``vlm``: keys of the ``vlm`` section that differ for this
    controller (merged over it), e.g. another model for TABLE 6 —
    ``{name: vlm_mpc, label: vlm_mpc_gpt4o, vlm: {backend: openai, model: gpt-4o}}``; ``mpc``:
    the same for the ``mpc`` section (the lower layer this controller drives), e.g.
    ``{name: mpc, label: mpc_one_sided, mpc: {gap_cost: one_sided}}`` beside a plain ``mpc``;
    ``sim``: the upper layer's timing for this controller (keys ``upper_dt``, ``latency``,
    ``fixed_latency``), e.g. ``{name: vlm_mpc, label: vlm_mpc_dt1, sim: {upper_dt: 1}}`` for the
    update-rate sweep (``configs/paper/update_interval.yaml``)."""

    name: str
    label: str | None = None
    vlm: dict[str, Any] | None = None
    mpc: dict[str, Any] | None = None
    sim: dict[str, Any] | None = None

    @field_validator("name")
    @classmethod
    def _known(cls, v: str) -> str:
        if v not in CONTROLLERS:
            raise ValueError(f"unknown controller {v!r}; available: {', '.join(CONTROLLERS)}")
        return v

    @property
    def key(self) -> str:
        return self.label or self.name


def _override_error(where: str, section: str, exc: ValidationError) -> ValueError:
    """One message for the invalid keys of a controller's ``mpc:`` / ``sim:`` override."""
    return ValueError("; ".join(f"{where}: {section}{''.join('.' + str(x) for x in e['loc'])}: "
                                + ("unknown key (check its spelling and level)" if e["type"] == "extra_forbidden"
                                   else e["msg"]) for e in exc.errors()))


class RunConfig(_Model):
    """``vlmmpc run`` config: scenes, controllers, memory, lower layer and loop settings."""

    name: str = "run"
    scenes: ScenesConfig = ScenesConfig()
    controllers: list[ControllerSpec] = Field(
        default_factory=lambda: [ControllerSpec(name="real_world"), ControllerSpec(name="mpc")])
    memory: Path = DEFAULT_MEMORY
    memory_key: Literal["ground_truth", "perceived"] = "ground_truth"
    mpc: MPCSection = MPCSection()
    sim: SimSection = SimSection()
    vlm: VLMSection = VLMSection()
    environment: EnvironmentSection = EnvironmentSection()
    prompts: Path | None = None
    executor: ExecutorSection = ExecutorSection()
    out_dir: Path | None = None
    seed: int = 0

    @model_validator(mode="after")
    def _controller_overrides(self) -> "RunConfig":
        if not self.controllers:
            raise ValueError("controllers: the list is empty — name at least one controller, e.g. "
                             "[{name: real_world}, {name: mpc}]")
        labels = [c.key for c in self.controllers]
        dup = sorted({k for k in labels if labels.count(k) > 1})
        if dup:
            raise ValueError(f"controllers: the label(s) {', '.join(dup)} appear more than once; give each "
                             f"controller a distinct `label:`")
        for i, spec in enumerate(self.controllers):
            self._check_mpc_override(i, spec)
            self._check_sim_override(i, spec)
            if spec.vlm is None:
                continue
            if spec.name in BASELINES:
                raise ValueError(f"controllers[{i}] ({spec.key}): `vlm:` is set, but {spec.name} has no upper layer")
            try:
                self.vlm_for(spec)
            except ValidationError as exc:
                errs = "; ".join(f"controllers[{i}].vlm.{'.'.join(str(x) for x in e['loc'])}: {e['msg']}"
                                 for e in exc.errors())
                raise ValueError(errs) from None
        return self

    def vlm_for(self, spec: "ControllerSpec") -> VLMSection:
        """The ``vlm`` section a controller uses: the run's, with the controller's ``vlm:`` keys
        merged over it."""
        if not spec.vlm:
            return self.vlm
        from vlmmpc.config import deep_merge

        return VLMSection.model_validate(deep_merge(self.vlm.model_dump(), spec.vlm))

    def _check_mpc_override(self, i: int, spec: "ControllerSpec") -> None:
        if spec.mpc is None:
            return
        where = f"controllers[{i}] ({spec.key})"
        if spec.name == "real_world":
            raise ValueError(f"{where}: `mpc:` is set, but real_world replays the log and has no MPC")
        if "v_max" in spec.mpc and spec.name not in BASELINES:
            raise ValueError(f"{where}: `mpc: {{v_max: ...}}` per controller is not supported for an upper-layer "
                             f"controller (its answers are bounded by the run's mpc.v_max); set mpc.v_max for the run")
        try:
            self.mpc_for(spec)
        except ValidationError as exc:
            raise _override_error(where, "mpc", exc) from None

    def _check_sim_override(self, i: int, spec: "ControllerSpec") -> None:
        if spec.sim is None:
            return
        where = f"controllers[{i}] ({spec.key})"
        if spec.name in BASELINES:
            raise ValueError(f"{where}: `sim:` is set, but {spec.name} has no upper layer to time")
        extra = sorted(set(spec.sim) - SIM_OVERRIDES)
        if extra:
            raise ValueError(f"{where}: sim.{extra[0]} cannot be set per controller; allowed: "
                             f"{', '.join(sorted(SIM_OVERRIDES))} (set the others for the whole run)")
        try:
            self.sim_for(spec)
        except ValidationError as exc:
            raise _override_error(where, "sim", exc) from None

    def sim_for(self, spec: "ControllerSpec | None" = None) -> SimSection:
        """The ``sim`` section a controller uses: the run's, with its ``sim:`` keys merged over it."""
        if spec is None or not spec.sim:
            return self.sim
        return SimSection.model_validate({**self.sim.model_dump(), **spec.sim})

    def mpc_for(self, spec: "ControllerSpec | None" = None) -> MPCSection:
        """The ``mpc`` section a controller uses: the run's, with the controller's ``mpc:`` keys
        merged over it."""
        if spec is None or not spec.mpc:
            return self.mpc
        from vlmmpc.config import deep_merge

        return MPCSection.model_validate(deep_merge(self.mpc.model_dump(), spec.mpc))

    def mpc_config(self, spec: "ControllerSpec | None" = None) -> MPCConfig:
        """The lower layer of controller ``spec`` (the run's ``mpc`` section when None)."""
        return MPCConfig(dt=self.sim.dt, front_offset=self.scenes.ego.rear_axle_to_front,
                         **self.mpc_for(spec).model_dump())

    def sim_config(self, spec: "ControllerSpec | None" = None) -> SimConfig:
        """The closed loop of controller ``spec`` (the run's ``sim`` section when None)."""
        return self.sim_for(spec).to_config(self.scenes.build.corridor_half_width)

    def config_hash(self) -> str:
        blob = self.model_dump_json(exclude={"out_dir", "executor"})
        return hashlib.sha1(blob.encode()).hexdigest()[:12]


def _load_memory(cfg: RunConfig) -> ReferenceMemory:
    try:
        return ReferenceMemory.load(cfg.memory)
    except ConfigError as exc:
        raise ConfigError(f"memory: {exc}") from None


def build_controllers(cfg: RunConfig, *, memory: ReferenceMemory | None = None,
                      upper: "UpperLayerFactory | None" = None) -> dict[str, object]:
    """The configured controllers by label; ``real_world`` is always present (first) so every
    table has the logged trajectory to compare with. ``memory`` and ``upper`` (the VLM client and
    E_t encoder): reuse ones already built (loaded from the config when None)."""
    memory = memory if memory is not None else _load_memory(cfg)
    specs = list(cfg.controllers)
    if not any(s.name == "real_world" for s in specs):
        specs.insert(0, ControllerSpec(name="real_world"))
    out = {}
    for spec in specs:
        mpc = cfg.mpc_config(spec)  # this controller's lower layer (its `mpc:` keys over the run's)
        sim = cfg.sim_config(spec)  # and its loop timing (`sim:` keys)
        if spec.name == "real_world":
            out[spec.key] = RealWorld(sim=sim, name=spec.key, mpc=mpc)
        elif spec.name == "mpc":
            out[spec.key] = UpperLayerMPC(memory=memory, mpc=mpc, sim=sim, name=spec.key)
        else:
            if upper is None:
                upper = UpperLayerFactory(cfg)
            v = cfg.vlm_for(spec)
            policy = upper.policy(spec.name, spec.key, memory, v, cfg.sim_for(spec), cfg.mpc_for(spec))
            own = bool(spec.sim and "fixed_latency" in spec.sim)  # the controller's own value wins
            sim_c = sim if v.fixed_latency_s is None or own else replace(sim, fixed_latency=v.fixed_latency_s)
            out[spec.key] = UpperLayerMPC(memory=memory, policy=policy, mpc=mpc, sim=sim_c, name=spec.key)
    return out


def make_environment_encoder_of(env: "EnvironmentSection"):
    """The configured E_t encoder (CLIP, or the scene tags)."""
    from vlmmpc.perception.environment import make_environment_encoder

    kwargs = {"model_name": env.model, "pretrained": env.pretrained, "checkpoint": env.checkpoint,
              "cache_dir": env.cache_dir}
    return make_environment_encoder(env.kind, fallback=env.fallback, **(kwargs if env.kind == "clip" else {}))


class UpperLayerFactory:
    """Builds the VLM client (with its response cache), the E_t encoder (unless one is given)
    and the prompt generators once per process, and a policy per controller."""

    def __init__(self, cfg: RunConfig, *, env_encoder=None):
        self.cfg = cfg
        self._clients: dict[str, object] = {}  # one per distinct vlm section (per-controller models)
        self.env_encoder = env_encoder if env_encoder is not None else make_environment_encoder_of(cfg.environment)

    def client_for(self, v: VLMSection):
        """The client of a ``vlm`` section, built on first use and then shared."""
        key = v.model_dump_json(exclude={"fixed_latency_s"})  # one model, whatever its fixed latency
        if key not in self._clients:
            if v.backend == "llamacpp" and v.threads is None:  # the cores the executor gives a worker
                from vlmmpc.vlm.llamacpp import default_threads

                v = v.model_copy(update={"threads": default_threads(executor_slots(self.cfg))})
            self._clients[key] = make_client(v)
        return self._clients[key]

    @property
    def client(self):
        """The client of the run's ``vlm`` section."""
        return self.client_for(self.cfg.vlm)

    @client.setter
    def client(self, value) -> None:
        self._clients[self.cfg.vlm.model_dump_json(exclude={"fixed_latency_s"})] = value

    def reset_clients(self) -> None:
        """Forget what the clients carry from one run to the next (``reset_state()``, e.g.
        llama.cpp's reuse of the previous prompt's evaluated prefix): called before every scene ×
        controller, so a controller's answers on a scene do not depend on which scenes or
        controllers this worker ran before."""
        for client in self._clients.values():
            reset = getattr(client, "reset_state", None)
            if callable(reset):
                reset()

    def policy(self, kind: str, label: str, memory: ReferenceMemory, vlm: VLMSection | None = None,
               sim: SimSection | None = None, mpc: MPCSection | None = None):
        """The policy of one controller; ``vlm``, ``sim``, ``mpc``: its own sections (default the
        run's; the prompt states its control step, v_max, d0 and input limits)."""
        from vlmmpc.policies import LLMMPCPolicy, VLMMPCPolicy
        from vlmmpc.prompting.generator import PromptGenerator

        v, sim, m = (vlm or self.cfg.vlm), (sim or self.cfg.sim), (mpc or self.cfg.mpc)
        client = self.client_for(v)
        common = dict(retries=v.retries, v_max=m.v_max, clamp=v.clamp,
                      structured=v.structured != "none", temperature=v.temperature, seed=v.seed,
                      max_tokens=v.max_tokens, timeout_s=v.timeout_s, name=label)
        no_mem, no_env = kind == "vlm_mpc_no_memory", kind == "vlm_mpc_no_env"
        gen = PromptGenerator(self.cfg.prompts, include_memory=not no_mem, include_environment=not no_env,
                              v_max=m.v_max, upper_dt=sim.upper_dt, reasoning=v.reasoning,
                              dt=sim.dt, d0=m.d0, u_min=m.u_min, u_max=m.u_max)
        if kind == "llm_mpc":
            return LLMMPCPolicy(client, gen, memory, **common)
        if kind == "llm_to_action":
            from vlmmpc.policies import LLMToActionPolicy

            common.pop("clamp")
            return LLMToActionPolicy(client, gen, memory, update_interval=sim.upper_dt, **common)
        return VLMMPCPolicy(client, gen, None if no_env else self.env_encoder,
                            None if no_mem else memory, memory_key=self.cfg.memory_key,
                            update_interval=sim.upper_dt, send_image=v.send_image, **common)


def make_client(v: VLMSection):
    """The configured backend, wrapped in the SQLite response cache unless ``cache: none``."""
    if v.backend == "llamacpp":
        from vlmmpc.vlm.llamacpp import LlamaCppClient

        client = LlamaCppClient(v.model_path, n_ctx=v.n_ctx, seed=v.seed, mmproj=v.mmproj,
                                n_threads=v.threads, prefix_reuse=v.prefix_reuse,
                                slots=v.slots, timeout_s=v.timeout_s, answer_decoding=v.answer_decoding)
    elif v.backend == "openai":
        from vlmmpc.vlm.openai_compat import OpenAICompatClient

        client = OpenAICompatClient(v.base_url, v.model, api_key_env=v.api_key_env, timeout_s=v.timeout_s,
                                    structured=v.structured)
    elif v.backend == "hf":
        from vlmmpc.vlm.hf import HFVisionClient

        client = HFVisionClient(v.model_path or v.model, device=v.device, dtype=v.dtype, timeout_s=v.timeout_s,
                                attention=v.attention, attention_relative=v.attention_relative,
                                attention_dir=v.attention_dir)
    else:
        from vlmmpc.vlm.ollama import OllamaClient

        client = OllamaClient(v.base_url, v.model, timeout_s=v.timeout_s)
    if v.cache == "none":
        return client
    from vlmmpc.data.cache import default_cache_dir
    from vlmmpc.vlm.cache import CachedClient, ResponseCache

    path = default_cache_dir().parent / "vlm_responses.sqlite" if v.cache == "default" else Path(v.cache)
    return CachedClient(client, ResponseCache(path))


def pet_paper_of_run(scene: Scene, traj: pd.DataFrame, *, logged: bool = False) -> float:
    """The authors' "PET" (centre distance / forward-difference speed over 0.5 s, at the
    keyframes; :func:`vlmmpc.metrics.pet_paper`) of a run.

    ``logged`` (the replayed log, ``real_world``) on an authors' scene — one that carries
    :attr:`Scene.authors_front_xy` — is exactly the authors' number: their flagged front
    vehicle (``front_vehicle == 1``) and their formula on the global positions, so it
    reproduces 4.510 s / 5.778 s on their two scenes (SPEC §7, §8). Otherwise — a simulated ego,
    whose position the authors' flags (chosen relative to the logged ego) do not describe, or a
    nuScenes/synthetic scene, which has no such flags — it is taken along the path from the
    run's own choice: ego rear axle to the centre of the vehicle the run followed."""
    if logged and scene.authors_front_xy is not None:
        return M.pet_paper(scene.t, np.column_stack([scene.ego_x, scene.ego_y]), scene.authors_front_xy)
    t = scene.t
    k = np.clip(np.searchsorted(traj["t"].to_numpy(), t - 1e-9), 0, len(traj) - 1)
    rows = traj.iloc[k]
    ego = np.column_stack([rows["s"].to_numpy(), np.zeros(len(k))])
    lengths = {o.instance_token: o.length for o in scene.obstacles}
    centre = np.where(rows["obstacle_kind"].to_numpy() == "vehicle",
                      rows["front_s"].to_numpy() + rows["gap"].to_numpy()
                      + np.array([lengths.get(i, 0.0) / 2 for i in rows["obstacle_id"]]), np.nan)
    lead = np.column_stack([centre, np.zeros(len(k))])
    lead[np.isnan(centre)] = np.nan
    return M.pet_paper(t, ego, lead)


def contact_columns(res: SimResult) -> dict:
    """The contact and overrun columns of a metrics.csv row (SPEC §2, §7): ``collision`` (an
    at-fault contact with a vehicle or road user) with its ``collision_object`` and
    ``collision_class`` (nuPlan class); ``contacts_not_at_fault`` (count: hit from behind, from
    the side, or while stopped) with the first one's object and class; ``stop_line_overrun`` /
    ``crossing_overrun`` (bool) and their counts. Object and class columns are empty strings
    where there is nothing to name, so a row never contradicts itself."""
    coll = res.collisions
    other = [c for c in res.contacts if not c["at_fault"]]
    out = {"collision": bool(coll),
           "collision_object": coll[0]["object"] if coll else "",
           "collision_class": coll[0]["cls"] if coll else "",
           "contacts_not_at_fault": len(other),
           "contact_not_at_fault_object": other[0]["object"] if other else "",
           "contact_not_at_fault_class": other[0]["cls"] if other else ""}
    for kind in ("stop_line", "crossing"):
        n = sum(o["kind"] == kind for o in res.overruns)
        out[f"{kind}_overrun"] = bool(n)
        out[f"{kind}_overruns"] = n
    return out


def _failure_summary(errors: list[tuple[str, str, str]], controllers: list[str]) -> str:
    """``runs failed for: …`` from ``(scene name, controller, message)`` triples, the runs that
    failed with one message named together (a server refusing images fails every scene alike:
    one line, not sixteen copies of it); a scene is named alone where every one of
    ``controllers`` failed on it with that message, else with the controllers that did."""
    groups: dict[str, dict[str, list[str]]] = {}
    for name, key, msg in errors:
        groups.setdefault(msg, {}).setdefault(name, []).append(key)
    every = set(controllers)
    parts = []
    for msg, by_scene in groups.items():
        names = [s if set(keys) >= every else f"{s} ({', '.join(keys)})" for s, keys in by_scene.items()]
        more = f" and {len(names) - 3} more scene(s)" if len(names) > 3 else ""
        parts.append(f"{', '.join(names[:3])}{more}: {msg}")
    return "runs failed for: " + "; ".join(parts)


def _never_reached_the_model(row: dict) -> bool:
    """A stored result whose upper-layer calls all failed in transport (server down, timeouts):
    its metrics are the fallback's, so a later run asks again instead of replaying it."""
    try:
        n, bad = int(row.get("n_calls") or 0), int(row.get("calls_transport_error") or 0)
    except (TypeError, ValueError):
        return False
    return n > 0 and bad >= n


def _planned_span(scene: Scene, t: np.ndarray) -> np.ndarray:
    """``[t[0], end]`` (s): the start of a run's grid ``t`` and the last step of the whole grid
    of its step (the last multiple at or before the last keyframe), also where the run was cut
    short (``sim.stop_on_collision``); one sample: to the last keyframe."""
    if len(t) < 2:
        return np.array([t[0], scene.t[-1]], dtype=float)
    dt = float(t[1] - t[0])
    return np.array([t[0], t[0] + math.floor((scene.t[-1] - t[0]) / dt + 1e-9) * dt], dtype=float)


#: s, the spacing at which the logged drive's ego track is sampled for PET (between the grid's steps)
LOGGED_PET_DT = 0.01


def metrics_row(scene: Scene, controller: str, res: SimResult) -> dict:
    """One row of metrics.csv for a scene × controller result."""
    tr = res.trajectory
    t = tr["t"].to_numpy()
    data = {"t": t, "s": tr["s"].to_numpy(), "front_s": tr["front_s"].to_numpy(),
            "v": tr["v"].to_numpy(), "a": tr["a"].to_numpy(), "gap": tr["gap"].to_numpy(),
            # headway, TTC and DRAC: to the road user ahead (older trajectories: the nearest obstacle)
            **({"lead_gap": tr["lead_gap"].to_numpy(), "lead_v": tr["lead_v"].to_numpy()} if "lead_gap" in tr
               else {"lead_v": tr["obstacle_v"].to_numpy()}),
            "leaders": res.leader_segments,
            # the log over the span the run was to simulate (the 10 Hz grid may end up to a step
            # before the last keyframe), interpolated as replay_log does: the logged drive has a
            # progress of 1, and a run ended at its collision (sim.stop_on_collision) is compared
            # with the whole drive, not with the log up to the collision
            "s_log": logged_s(scene, _planned_span(scene, t)) if len(t) else scene.ego_s,
            "collision_at": (res.collisions[0]["t"], res.collisions[0]["speed"]) if res.collisions else None}
    row = {"scene_token": scene.token, "scene_name": scene.name, "controller": controller,
           **{k: bool(v) for k, v in scene.tags.as_dict().items()}, "location": scene.location}
    # the logged drive's RMS^a is that of its acceleration trace (the scene's smoothed estimate,
    # SPEC §1), like its max |a|, jerk and comfort: a re-fit of the logged speed smoothed it twice
    # where that speed is itself a fit of s(t) (no CAN bus): 1.08 against 1.28 m/s² on a sine
    logged = controller == "real_world" or res.trajectory["u"].isna().all()
    if logged and len(t) > 1:
        # PET of the logged drive on its own track (the monotone cubic through the keyframes that
        # replay_log samples) every LOGGED_PET_DT: the grid's samples joined by straight lines cut
        # its curves, so PET moved with sim.dt (76 ms from 0.1 to 0.25 s on a scene)
        tt = np.union1d(t, np.arange(t[0], t[-1], LOGGED_PET_DT))
        data["pet_ego"] = (tt, logged_s(scene, tt) + scene.ego.rear_axle_to_front)
    row.update(M.scalar_metrics(data))
    row["pet_paper"] = pet_paper_of_run(scene, tr, logged=logged)
    row.update(contact_columns(res))
    made = [c for c in res.calls if not c.get("skipped")]
    row["n_calls"] = len(made)
    row["calls_skipped_busy"] = len(res.calls) - len(made)
    if made:
        # a clamped answer is a repair, never valid on the first attempt (SPEC §7)
        clamped = [bool(c.get("clamped")) for c in made]
        row["calls_valid_first"] = int(sum(bool(c.get("valid_first")) and not k for c, k in zip(made, clamped)))
        row["calls_clamped"] = int(sum(clamped))
        row["calls_valid"] = int(sum(bool(c.get("valid")) for c in made))
        row["calls_fallback"] = int(sum(bool(c.get("fallback")) for c in made))
        row["calls_transport_error"] = int(sum(bool(c.get("transport_error")) for c in made))
        row["latency_mean_s"] = float(np.mean([c["latency"] for c in made]))
    row["solver_failures"] = int(res.solver_failures)
    row["n_steps"] = int(len(tr))
    st = tr["solve_time_ms"] if "solve_time_ms" in tr else pd.Series(dtype=float)
    row["solve_ms_median"] = float(st.median()) if st.notna().any() else float("nan")
    row["wall_s"] = float(res.wall_time)
    return row


def git_sha() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).resolve().parent, timeout=5).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def versions() -> dict[str, str]:
    out = {"python": sys.version.split()[0], "platform": platform.platform()}
    from importlib.metadata import PackageNotFoundError, version

    for pkg in ("vlmmpc", "numpy", "scipy", "pandas", "casadi", "nuscenes-devkit", "pydantic"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "not installed"
    return out


#: upper-layer backends reached over the network: several tasks per worker may wait on them
SERVER_BACKENDS = ("openai", "ollama")
#: controllers without an upper layer
BASELINES = ("real_world", "mpc")


def has_upper_layer(cfg: RunConfig) -> bool:
    return any(s.name not in BASELINES for s in cfg.controllers)


def upper_layer_backends(cfg: RunConfig) -> set[str]:
    """The VLM backends the upper-layer controllers use (per-controller ``vlm:`` included)."""
    return {cfg.vlm_for(s).backend for s in cfg.controllers if s.name not in BASELINES}


@dataclass(frozen=True)
class ExecutorPlan:
    """What ``cfg.executor`` becomes for :func:`~vlmmpc.executors.run_tasks`: ``kind`` (serial,
    thread, process or ray), ``workers`` (threads, processes or the CPUs of a local Ray),
    ``tasks_per_worker`` (Ray: tasks sharing a CPU) and ``slots`` (tasks in flight at once;
    None on a Ray cluster, whose size decides)."""

    configured: str
    kind: str
    workers: int
    tasks_per_worker: int
    slots: int | None
    address: str | None = None

    def as_dict(self) -> dict:
        return asdict(self)


def executor_plan(cfg: RunConfig) -> ExecutorPlan:
    """``executor.concurrency`` tasks per worker when an upper-layer controller talks to a
    server backend (openai, ollama), one otherwise (the embedded backend: one model per worker).
    serial → that many threads; process → workers × concurrency processes; ray → tasks of
    1/concurrency CPU on a Ray of ``workers`` CPUs (or the cluster at ``address``)."""
    ex = cfg.executor
    backends = upper_layer_backends(cfg)
    per = ex.concurrency if backends and backends <= set(SERVER_BACKENDS) else 1
    if ex.kind == "serial":
        return ExecutorPlan("serial", "thread" if per > 1 else "serial", per, 1, per)
    if ex.kind == "process":
        return ExecutorPlan("process", "process", ex.workers * per, 1, ex.workers * per)
    return ExecutorPlan("ray", "ray", ex.workers, per, None if ex.address else ex.workers * per, ex.address)


def executor_slots(cfg: RunConfig) -> int | None:
    """Tasks (scene × controller) in flight at once under ``cfg`` (None: a Ray cluster's size decides)."""
    return executor_plan(cfg).slots


class _SharedEncoder:
    """One E_t encoder for all the threads of a process (CLIP is loaded once); calls are
    serialised, since the encoder keeps an unsynchronised frame cache."""

    def __init__(self, inner):
        self._inner, self._lock = inner, threading.Lock()

    def describe(self, *args, **kwargs):
        with self._lock:
            return self._inner.describe(*args, **kwargs)

    def describe_many(self, *args, **kwargs):
        with self._lock:
            return self._inner.describe_many(*args, **kwargs)

    def __getattr__(self, name: str):
        if name.startswith("_"):
            raise AttributeError(name)
        return getattr(self._inner, name)


# Per-worker reuse of what is slow to build (the memory, the VLM client — an embedded model
# loads once —, the E_t encoder — CLIP loads once per process), keyed by the run's token: a new
# run_experiment call builds afresh, and a process keeps one run's objects. The
# controllers themselves (their MPC solvers, whose qpOASES/OSQP hot starts carry over between
# solves, and the policies) are built anew for every task (scene × controller), so a result does
# not depend on which tasks a worker ran before it.
_SHARED_LOCK = threading.Lock()
_SHARED: dict[str, dict] = {}
_LOCAL = threading.local()


def _worker_parts(cfg: RunConfig, token: str) -> tuple[ReferenceMemory, UpperLayerFactory | None]:
    key = token  # one run: one config (the workers' copy differs only in an equivalent E_t kind)
    mine = getattr(_LOCAL, "parts", None)
    if mine is not None and mine[0] == key:
        return mine[1], mine[2]
    with _SHARED_LOCK:
        shared = _SHARED.get(key)
        if shared is None:
            _SHARED.clear()
            shared = _SHARED[key] = {"memory": _load_memory(cfg), "env": None}
        if has_upper_layer(cfg) and shared["env"] is None:
            shared["env"] = _SharedEncoder(make_environment_encoder_of(cfg.environment))
    upper = UpperLayerFactory(cfg, env_encoder=shared["env"]) if has_upper_layer(cfg) else None
    _LOCAL.parts = (key, shared["memory"], upper)  # the client: one per thread
    return shared["memory"], upper


def _release_worker_parts(token: str) -> None:
    with _SHARED_LOCK:
        _SHARED.pop(token, None)
    mine = getattr(_LOCAL, "parts", None)
    if mine is not None and mine[0] == token:
        del _LOCAL.parts


def _scene_task(args: tuple) -> list[tuple[str, SimResult]] | list[tuple[str, dict]]:
    """The given controllers on one scene (in a worker thread, process or Ray task).

    ``(scene, cfg, keys, token)``: returns ``(key, SimResult)`` per controller.
    ``(scene, cfg, keys, token, store)`` with ``store = (out, config_hash, {key: result_key})``:
    the worker stores each result itself (:func:`_store_result`, atomic, the trajectory first)
    and returns ``(key, row)`` — the small metrics row the driver merges."""
    scene, cfg, keys, token = args[:4]
    store = args[4] if len(args) > 4 else None
    memory, upper = _worker_parts(cfg, token)
    ctls = build_controllers(cfg, memory=memory, upper=upper)

    def run(key: str) -> SimResult:
        if upper is not None:
            # every controller starts from the same client state (llama.cpp's slots back to the
            # evaluated fixed prefix), so its answers depend neither on the scenes nor on the other
            # controllers this worker ran before: the same alone (configs/llm_mpc.yaml), resumed,
            # or beside the others, in whatever order the tasks are handed out
            upper.reset_clients()
        return ctls[key].run(scene)

    if store is None:
        return [(key, run(key)) for key in keys]
    out, h, rkeys = store
    return [(key, _store_result(Path(out), scene, key, run(key), h, rkeys[key])) for key in keys]


def _store_result(out: Path, scene: Scene, key: str, res: SimResult, h: str, result_key: str) -> dict:
    """One scene × controller result: its metrics row (with ``config_hash``, ``result_key``, the
    upper-layer calls and the contact/overrun events for the scene cards), written by
    :func:`vlmmpc.runstore.write_result`; returns the row."""
    row = metrics_row(scene, key, res)
    row["config_hash"] = h
    row["result_key"] = result_key
    row["calls"] = res.calls
    row["events"] = {"contacts": res.contacts, "overruns": res.overruns}  # for the scene cards
    write_result(out, scene.name, key, res.trajectory, row)
    return row


def run_experiment(cfg: RunConfig, out: Path, *, progress: Callable[[int, int, str], None] | None = None,
                   scenes: list[Scene] | None = None, force: bool = False,
                   report_progress: Callable[[int, int, str], None] | None = None) -> pd.DataFrame:
    """Run every configured controller on every scene; write all outputs under ``out``.

    Resumable and content-addressed (:mod:`vlmmpc.runstore`): each scene × controller result
    (``results/*.json`` + ``trajectories/*.parquet``) is written atomically as it finishes with
    the key of everything it depends on; a re-run reuses the results whose key is unchanged and
    computes the rest (``force`` redoes everything). A directory holding another experiment (a
    manifest with another ``name``) is refused.
    The scene × controller runs are spread as :func:`executor_plan` says (recorded as
    ``executor`` in the manifest), scene by scene.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with run_lock(out):  # one run (or report) on a folder at a time
        return _run_locked(cfg, out, progress=progress, scenes=scenes, force=force, report_progress=report_progress)


def _run_locked(cfg: RunConfig, out: Path, *, progress, scenes, force: bool, report_progress=None) -> pd.DataFrame:
    h = cfg.config_hash()
    check_same_experiment(out, cfg.name, force=force)
    remove_partial_files(out)  # left by a run that was killed (SIGKILL) mid-write; never read
    _drop_stale_summaries(out, h)
    started = datetime.now(timezone.utc).isoformat(timespec="seconds")
    t0 = time.perf_counter()
    scenes = scenes if scenes is not None else load_configured_scenes(cfg.scenes)
    if not scenes:
        skipped = "; ".join(f"{r}" for r in getattr(scenes, "skipped", {}).values())
        raise DataError("no scenes to run: " + (f"every scene was skipped for bad data ({skipped})" if skipped
                                                else "check scenes.names and the dataset (`vlmmpc scenes`)"))
    plan = executor_plan(cfg)
    token = uuid.uuid4().hex
    try:
        return _run(cfg, out, h, plan, token, scenes, started, t0, progress, force, report_progress)
    except BaseException as exc:  # a manifest never stays "running" after the run ended
        _mark_ended(out, exc)
        raise
    finally:
        _release_worker_parts(token)


#: the summaries of a run folder, rebuilt from its results at the end of every run
SUMMARY_FILES = ("metrics.csv", "calls.csv", "report.md", "report.html")


def _drop_stale_summaries(out: Path, h: str) -> None:
    """A re-run with another config: the summaries of the previous config go before any result is
    replaced, so an interrupted re-run does not leave them beside a manifest of the new config
    (audit of 2026-12-21). The results stay; ``vlmmpc report`` rebuilds from those that match."""
    try:
        prev = json.loads((out / "manifest.json").read_text())
    except (OSError, ValueError):
        return
    if not isinstance(prev, dict) or prev.get("config_hash") in (None, h):
        return
    for name in SUMMARY_FILES:
        with contextlib.suppress(OSError):
            (out / name).unlink()


def _mark_ended(out: Path, exc: BaseException) -> None:
    """Set a manifest still "running" (or writing its report) to "interrupted" (Ctrl-C, SIGTERM)
    or "failed", with the error; a write that fails too (a full disk) leaves it as it is."""
    try:
        man = json.loads((out / "manifest.json").read_text())
        if not isinstance(man, dict) or man.get("status") not in ("running", "reporting"):
            return
        interrupted = isinstance(exc, (KeyboardInterrupt, SystemExit))
        man.update(status="interrupted" if interrupted else "failed", error=f"{type(exc).__name__}: {exc}"[:500],
                   finished=datetime.now(timezone.utc).isoformat(timespec="seconds"))
        write_manifest(out, man)
    except (OSError, ValueError):
        pass


def _worker_config(cfg: RunConfig, upper: "UpperLayerFactory | None") -> RunConfig:
    """The config the workers build from: when this process found CLIP unavailable and fell back
    to the scene tags (``fallback: scene_tags``), the workers take the scene tags directly instead
    of each importing torch and probing for the weights again — the same E_t, seconds less per
    worker. Results keep the run's config hash."""
    if cfg.environment.kind == "clip" and getattr(getattr(upper, "env_encoder", None), "fell_back", False):
        return cfg.model_copy(update={"environment": cfg.environment.model_copy(update={"kind": "scene_tags"})})
    return cfg


def _run(cfg: RunConfig, out: Path, h: str, plan: ExecutorPlan, token: str, scenes: list[Scene], started: str,
         t0: float, progress, force: bool, report_progress=None) -> pd.DataFrame:
    from vlmmpc.executors import TaskError, run_tasks
    from vlmmpc.report import scene_notes

    memory, upper = _worker_parts(cfg, token)  # a serial run reuses them
    if any(s.name != "real_world" for s in cfg.controllers):  # before any scene runs
        needed: dict[tuple, list[str]] = {}
        for s in scenes:
            needed.setdefault(s.tags.cell, []).append(s.name)
        memory.check(v_max=cfg.mpc.v_max, needed=needed)
    controllers = build_controllers(cfg, memory=memory, upper=upper)  # validates the memory and controllers up front
    check_distinct_files([s.name for s in scenes], list(controllers))
    env_notes = sorted({str(getattr(getattr(c.policy, "env_encoder", None), "manifest_note", "") or "")
                        for c in controllers.values() if isinstance(c, UpperLayerMPC)} - {""})
    manifest = {"environment_note": "; ".join(env_notes), "name": cfg.name, "config_hash": h, "status": "running", "config": json.loads(cfg.model_dump_json()),
                "versions": versions(), "git_sha": git_sha(), "seed": cfg.seed, "started": started,
                "n_scenes": len(scenes), "controllers": list(controllers), "memory": str(cfg.memory),
                "executor": plan.as_dict(),
                "scenes": [{"name": s.name, "token": s.token, "source": s.source, "notes": scene_notes(s)}
                           for s in scenes]}
    # scenes the loader left out for bad data (NaN poses...): in the manifest and the report too
    manifest["skipped_scenes"] = [{"name": n, "reason": r} for n, r in getattr(scenes, "skipped", {}).items()]
    results: dict[tuple[int, str], dict] = {}
    todo: list[tuple[int, list[str]]] = []
    specs = {s.key: s for s in cfg.controllers}
    keymaker = KeyMaker(cfg, memory)
    rkeys = {(k, key): keymaker.key(specs.get(key) or ControllerSpec(name=key), scene)
             for k, scene in enumerate(scenes) for key in controllers}
    # the key each result of this config must have: `vlmmpc report` takes no other
    manifest["result_keys"] = {result_paths(out, scenes[k].name, key)[1].stem: rk for (k, key), rk in rkeys.items()}
    write_manifest(out, manifest)
    unreached = 0
    for k, scene in enumerate(scenes):
        missing = []
        for key in controllers:
            traj_path, row_path = result_paths(out, scene.name, key)
            row = None if force else read_result(row_path, traj_path, rkeys[(k, key)])
            if row is not None and any(bool(row.get(t)) != v for t, v in scene.tags.as_dict().items()):
                row = None  # the scene's tags changed since (an edited tags table): its memory cell may too
            if row is not None and _never_reached_the_model(row):
                row = None  # asked again: the server may be back (the stored result is the fallback's)
                unreached += 1
            if row is None:
                missing.append(key)
            else:
                results[(k, key)] = row
        if missing:
            todo.append((k, missing))
    total = len(scenes) * len(controllers)
    done = len(results)
    if progress is not None:
        note = ", ".join(x for x in (f"{done} already done" if done else "",
                                     f"{unreached} run again (every upper-layer call of the stored result "
                                     f"failed to reach the model)" if unreached else "") if x)
        progress(done, total, note)
    errors = []
    worker_cfg = _worker_config(cfg, upper)
    # the workers write their own results (they share this file system) and return the rows; on
    # a Ray cluster (address:) the driver writes them
    workers_store = plan.address is None
    # one task per scene × controller, scene by scene in the config's order: the workers finish
    # within about one controller's run of each other (with a task per scene, one worker of
    # command 1 sat idle for up to a scene's model time at the end), and the progress bar moves at
    # every result at a steady rate (its time left holds; handing out the controllers with the
    # most calls first would make it 2-3x too long)
    order = [(k, key) for k, keys in todo for key in keys]
    # one scene runs here, as it did as one task: worker processes (seconds to start, each loading
    # its own model) would cost a small run more than they save
    kind = "serial" if plan.kind == "process" and len(todo) <= 1 else plan.kind
    tasks = [(scenes[k], worker_cfg, [key], token,
              *([(str(out.resolve()), h, {key: rkeys[(k, key)]})] if workers_store else []))
             for k, key in order]
    try:
        # closing(): an exception in this loop (Ctrl-C while writing) stops the workers at once
        with closing(run_tasks(_scene_task, tasks, kind=kind, workers=plan.workers,
                               tasks_per_worker=plan.tasks_per_worker, address=plan.address)) as stream:
            for j, res_list in stream:
                k = order[j][0]
                scene = scenes[k]
                if isinstance(res_list, TaskError):
                    errors.append((k, order[j][1], res_list.message))
                    continue
                for key, res in res_list:
                    row = res if workers_store else _store_result(out, scene, key, res, h, rkeys[(k, key)])
                    results[(k, key)] = row
                    done += 1
                    if progress is not None:
                        progress(done, total, f"{scene.name} · {key}")
    except BaseException:
        remove_partial_files(out)  # the workers are stopped by now
        raise
    if errors:
        keys = list(controllers)
        errors = [(scenes[k].name, key, m) for k, key, m in sorted(errors, key=lambda e: (e[0], keys.index(e[1])))]
        manifest.update(status="failed", failures=[f"{n} · {key}: {m}" for n, key, m in errors],
                        wall_s=round(time.perf_counter() - t0, 3),
                        finished=datetime.now(timezone.utc).isoformat(timespec="seconds"))
        write_manifest(out, manifest)
        raise RuntimeError(_failure_summary(errors, keys))
    rows = [results[(k, key)] for k in range(len(scenes)) for key in controllers]
    df = _write_tables_of_rows(out, rows)
    # "reporting" until the report is written: a run stopped while drawing it is "interrupted",
    # never "complete" without a report (audit of 2026-12-21)
    manifest.update(status="reporting", wall_s=round(time.perf_counter() - t0, 3),
                    finished=datetime.now(timezone.utc).isoformat(timespec="seconds"))
    write_manifest(out, manifest)
    from vlmmpc.report import write_report

    write_report(out, df, list(controllers), scenes, progress=report_progress)
    manifest.update(status="complete")
    write_manifest(out, manifest)
    return df


#: calls.csv columns written as integers (a skipped slot's blank made pandas write "0.0")
INTEGER_CALL_COLUMNS = ("call_index", "attempts", "prompt_tokens", "completion_tokens")


def _write_tables_of_rows(out: Path, rows: list[dict]) -> pd.DataFrame:
    """metrics.csv and calls.csv (one row per upper-layer call) from stored result rows."""
    calls = [{"scene_name": r["scene_name"], "controller": r["controller"], **c}
             for r in rows for c in r.get("calls", [])]
    df = pd.DataFrame([{k: v for k, v in r.items() if k not in ("calls", "events")} for r in rows])
    df = df.drop(columns=["config_hash", "result_key", "trajectory_sha256"], errors="ignore")
    atomic_write_csv(out / "metrics.csv", df, index=False)
    calls_path = out / "calls.csv"
    if calls:
        cf = pd.DataFrame(calls)
        for col in INTEGER_CALL_COLUMNS:  # whole numbers, blank where a row has none (a skipped slot)
            if col in cf:
                num = pd.to_numeric(cf[col], errors="coerce")
                if num.notna().any() and (num.dropna() % 1 == 0).all():
                    cf[col] = num.astype("Int64")
        atomic_write_csv(calls_path, cf, index=False)
    elif calls_path.exists():
        calls_path.unlink()
    return df


def _card_scenes(k) -> "int | None | str":
    """``card_scenes`` as the report takes it: ``"default"``, ``None`` or ``"all"`` (every scene),
    or a count K ≥ 0 (an int or its digits); ValueError otherwise."""
    if k is None or k == "default":
        return k
    if isinstance(k, str) and k.strip().lower() == "all":
        return None
    if isinstance(k, str) and k.strip().isdigit():
        return int(k.strip())
    if isinstance(k, int) and not isinstance(k, bool) and k >= 0:
        return k
    raise ValueError(f"card_scenes={k!r}: give a number of scenes K (0 or more), 'all' (or None) for every scene")


def rebuild_report(out: Path, *, card_scenes: int | None | str = "default",
                   progress: Callable[[int, int, str], None] | None = None) -> pd.DataFrame:
    """``vlmmpc report``: metrics.csv, tables, figures and report.md/.html from stored results,
    without re-simulating. ``card_scenes``: scene cards for the worst K scenes plus every
    flagged one (None or ``"all"``: every scene; see :func:`vlmmpc.report.write_report`)."""
    from vlmmpc.fileio import ensure_writable_dir, read_json

    card_scenes = _card_scenes(card_scenes)
    out = Path(out)
    man_path = out / "manifest.json"
    if not out.exists():
        raise DataError(f"{out} does not exist — pass the --out folder of a `vlmmpc run`")
    if not man_path.is_file():
        raise DataError(f"{out} is not a run directory (no manifest.json) — pass the --out of a `vlmmpc run`")
    rerun = f"re-run `vlmmpc run --config <its config> --out {out}` (finished results are kept)"
    man = read_json(man_path, fix=f"it was edited or cut short; {rerun}")
    if not (isinstance(man.get("scenes"), list) and all(isinstance(s, dict) and isinstance(s.get("name"), str)
                                                        for s in man["scenes"])
            and isinstance(man.get("controllers"), list) and all(isinstance(c, str) for c in man["controllers"])):
        raise DataError(f"{man_path} lacks a list of `scenes` (each with a name) or of `controllers` — {rerun}")
    ensure_writable_dir(out, what="run folder", fix=f"copy it somewhere writable (cp -r {out} NEW) and run "
                                                    f"`vlmmpc report NEW`")
    with run_lock(out):  # not while a run writes into it
        return _rebuild_locked(out, man, rerun, card_scenes, progress)


def _rebuild_locked(out: Path, man: dict, rerun: str, card_scenes, progress=None) -> pd.DataFrame:
    import warnings

    from vlmmpc.fileio import read_json
    from vlmmpc.report import write_report

    expected = man.get("result_keys") if isinstance(man.get("result_keys"), dict) else None
    rows, stale, damaged = [], [], []
    for sc in man["scenes"]:
        for key in man["controllers"]:
            traj_path, p = result_paths(out, sc["name"], key)
            if p.is_file():
                fix = f"re-run `vlmmpc run --config <its config> --out {out}`, which recomputes that result only"
                row = read_json(p, fix=fix)
                if not {"scene_name", "controller"} <= set(row):
                    raise DataError(f"{p} lacks scene_name/controller: it is not a result — {fix}")
                if expected is not None and row.get("result_key") != expected.get(p.stem):
                    stale.append(p.stem)  # computed with another config, data or code than the manifest's
                    continue
                if not traj_path.is_file() or not trajectory_intact(row, traj_path):
                    damaged.append(p.stem)
                    continue
                rows.append(row)
    if not rows:
        raise DataError(f"{out}/results holds no finished result of this run's config yet"
                        + (f" ({len(stale)} of another config)" if stale else "") + f" — {rerun}")
    missing = len(man["scenes"]) * len(man["controllers"]) - len(rows)
    status = str(man.get("status") or "")
    notes = []
    if stale:
        notes.append(f"{len(stale)} of them computed with another config than the manifest's (e.g. {stale[0]}): "
                     f"a re-run with a changed setting was stopped before it replaced them")
    if damaged:
        notes.append(f"{len(damaged)} with a damaged or missing trajectory file (e.g. {damaged[0]})")
    if status in ("running", "reporting"):  # no run holds the folder (the lock is ours): it was killed
        notes.append(f"the last `vlmmpc run` on this folder ended without finishing (killed while {status})")
    elif status and status != "complete":
        notes.append(f"the last `vlmmpc run` on this folder was {status}"
                     + (f" ({str(man['error'])[:200]})" if man.get("error") else ""))
    for n in notes:
        warnings.warn(f"{out}: {n} — {rerun}", stacklevel=2)
    df = _write_tables_of_rows(out, rows)
    write_report(out, df, man["controllers"], None, incomplete=missing, card_scenes=card_scenes, progress=progress,
                 incomplete_notes=notes)
    return df
