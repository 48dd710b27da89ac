"""The run store: content-addressed results of ``vlmmpc run`` (resume, extend, never stale).

A run directory holds one result per scene × controller: ``results/<scene>__<controller>.json``
(the metrics row, the upper-layer calls, the contact/overrun events) and
``trajectories/<scene>__<controller>.parquet``, each written atomically when it finishes. Every
result carries a **result key**: the sha256 of everything it depends on —

- the package version and a fingerprint of its source files (other code, other results);
- the controller spec and the resolved sections it uses (``sim`` with its own timing, ``mpc``
  with its own overrides; for an upper-layer controller also ``vlm``, ``environment``, the
  memory key and the prompt templates' *texts*);
- the memory cell's θ̄ values the controller can use (every cell for an upper layer, which may
  look a cell up from E_t), not the memory file's path;
- the scene's data identity (:func:`scene_fingerprint`: its arrays, tracks, stop lines, tags,
  ego geometry and image files), not the dataset's path;
- the scene-building settings, the seed.

A re-run reuses exactly the results whose key is unchanged and computes the others, so editing
v_d in the memory file, a prompt template or the data recomputes what they affect, and adding a
scene to ``scenes.names`` computes only the new scene. A directory is refused only when it holds
another experiment (a manifest with another ``name``), unless ``--force``.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from vlmmpc.fileio import atomic_write, atomic_write_text

if TYPE_CHECKING:  # pragma: no cover
    from vlmmpc.experiment import ControllerSpec, RunConfig
    from vlmmpc.memory import ReferenceMemory
    from vlmmpc.types import Scene

BASELINE_KINDS = ("real_world", "mpc")


class RunStoreError(ValueError):
    """An output directory that holds another experiment."""


def _h(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str, separators=(",", ":")).encode()).hexdigest()


def _arr(h, a) -> None:
    a = np.ascontiguousarray(np.asarray(a, dtype=float))
    h.update(str(a.shape).encode())
    h.update(a.tobytes())


def scene_fingerprint(scene: "Scene") -> str:
    """sha256 of a scene's data: keyframe times, ego path and kinematics, every object track
    (token, category, size and its t, s, d, v, yaw, x, y), stop lines with their binding
    intervals, tags, ego geometry, and each image file's name and size (not its path)."""
    cached = scene.__dict__.get("_fingerprint")
    if cached is not None:
        return cached
    h = hashlib.sha256()
    h.update(json.dumps([scene.token, scene.name, scene.tags.as_dict(), scene.ego.__dict__,
                         scene.speed_source], sort_keys=True, default=str).encode())
    for a in (scene.t, scene.ego_s, scene.ego_v, scene.ego_a, scene.ego_d, scene.path.xy):
        _arr(h, a)
    for o in scene.obstacles:
        h.update(f"{o.instance_token}|{o.category}|{o.length!r}|{o.width!r}".encode())
        for a in (o.t, o.s, o.d, o.v, o.yaw_rel, o.x, o.y):
            _arr(h, a)
    for sl in scene.stop_lines:
        h.update(f"{sl.token}|{sl.s!r}|{sl.stop_line_type}|{sl.bind_start!r}|{sl.bind_end!r}".encode())
        if sl.s_overrun is not None:  # (absent before 2026-12-21: older fingerprints unchanged)
            h.update(f"|{sl.s_overrun!r}".encode())
    for im in scene.images:
        p = Path(im) if im else None
        h.update(f"{p.name}:{p.stat().st_size}".encode() if p is not None and p.is_file() else b"-")
    out = h.hexdigest()
    object.__setattr__(scene, "_fingerprint", out)  # frozen dataclass: memoised on the instance
    return out


def package_version() -> str:
    """The installed vlmmpc version and a fingerprint of its source files: results computed by
    other code — another release, or an edited checkout — are recomputed."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        v = version("vlmmpc")
    except PackageNotFoundError:  # running from a source tree without an install
        v = "0+unknown"
    return f"{v}+src.{_source_fingerprint()}"


_SOURCE: list[str] = []


def _source_fingerprint() -> str:
    """sha256 (16 hex) over the package's Python files, computed once per process."""
    if not _SOURCE:
        pkg = Path(__file__).resolve().parent
        h = hashlib.sha256()
        for f in sorted(pkg.rglob("*.py")):
            h.update(str(f.relative_to(pkg)).encode())
            h.update(f.read_bytes())
        _SOURCE.append(h.hexdigest()[:16])
    return _SOURCE[0]


def _templates(cfg: "RunConfig") -> dict[str, str]:
    from vlmmpc.prompting.generator import PromptGenerator

    d = PromptGenerator(cfg.prompts).template_dir
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(Path(d).glob("*.j2"))}


class KeyMaker:
    """Result keys for one run: ``key(spec, scene)`` (see the module docstring)."""

    def __init__(self, cfg: "RunConfig", memory: "ReferenceMemory"):
        self.cfg, self.memory = cfg, memory
        self._common = {"version": package_version(), "build": cfg.scenes.build.model_dump(mode="json"),
                        "ego": cfg.scenes.ego.model_dump(mode="json"), "seed": cfg.seed}
        self._templates: dict[str, str] | None = None
        self._all_cells = _h(sorted((str(k), v.as_dict()) for k, v in memory.cells.items()))

    def key(self, spec: "ControllerSpec", scene: "Scene") -> str:
        cfg = self.cfg
        m = {**self._common, "controller": spec.name, "spec": spec.model_dump(mode="json"),
             "scene": scene_fingerprint(scene), "sim": cfg.sim_for(spec).model_dump(mode="json")}
        if spec.name == "real_world":
            # the yield look-ahead of its obstacle selection uses the run's braking limit and lag
            mpc = cfg.mpc_for(spec)
            m["yield_look_ahead"] = {"u_min": mpc.u_min, "tau": mpc.tau}
        else:
            m["mpc"] = cfg.mpc_for(spec).model_dump(mode="json")
            m["memory_key"] = cfg.memory_key
            if spec.name == "mpc":
                m["theta_bar"] = self.memory.lookup(scene.tags).as_dict()
            else:
                if self._templates is None:
                    self._templates = _templates(cfg)
                m["memory"] = self._all_cells
                m["vlm"] = cfg.vlm_for(spec).model_dump(mode="json", exclude={"cache"})
                m["environment"] = cfg.environment.model_dump(mode="json")
                m["prompts"] = self._templates
        return _h(m)


def _whole_parquet(path: Path) -> bool:
    """A Parquet file starts and ends with the magic ``PAR1``: a truncated one does not."""
    try:
        with open(path, "rb") as f:
            head = f.read(4)
            f.seek(-4, 2)
            return head == b"PAR1" and f.read(4) == b"PAR1"
    except OSError:
        return False


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def trajectory_intact(row: dict, traj_path: Path) -> bool:
    """The trajectory file is the one written with ``row`` (its SHA-256, recorded in the row as
    ``trajectory_sha256``): a Parquet file damaged inside or cut with its footer kept still has
    its magic bytes at both ends (audit of 2026-12-21). Rows without the digest (older runs)
    are checked by the magic bytes only."""
    if not _whole_parquet(traj_path):
        return False
    want = row.get("trajectory_sha256")
    if want is None:
        return True
    try:
        return file_sha256(traj_path) == want
    except OSError:
        return False


def read_result(row_path: Path, traj_path: Path, key: str) -> dict | None:
    """A finished result with this key, or None (absent, partial, unreadable, truncated, damaged
    or stale). The trajectory is written before the row, so a row implies its trajectory."""
    if not (row_path.is_file() and traj_path.is_file()) or not _whole_parquet(traj_path):
        return None
    try:
        row = json.loads(row_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, OSError):
        return None
    if not (isinstance(row, dict) and row.get("result_key") == key):
        return None
    return row if trajectory_intact(row, traj_path) else None


def read_trajectory(path: Path, columns: list[str] | None = None, *, out: Path | None = None):
    """A stored trajectory; a damaged file raises :class:`~vlmmpc.fileio.CorruptFileError` naming
    it and the fix (``vlmmpc run`` recomputes a result whose trajectory does not match its row)."""
    import pandas as pd

    from vlmmpc.fileio import CorruptFileError

    try:
        return pd.read_parquet(path, columns=columns)
    except (OSError, ValueError) as exc:  # pyarrow's ArrowInvalid is a ValueError
        where = f" --out {out}" if out is not None else ""
        raise CorruptFileError(f"{path}: not a readable trajectory ({type(exc).__name__}: {str(exc)[:160]}) — "
                               f"re-run `vlmmpc run --config <its config>{where}`, which recomputes that "
                               f"result only") from None


def check_same_experiment(out: Path, name: str, *, force: bool) -> None:
    """Refuse a directory whose manifest names another experiment (``RunStoreError``); a corrupt
    or absent manifest, or ``force``, is no objection."""
    p = Path(out) / "manifest.json"
    if force or not p.is_file():
        return
    try:
        prev = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, OSError):
        return
    prev_name = prev.get("name") if isinstance(prev, dict) else None
    if prev_name is not None and prev_name != name:
        raise RunStoreError(f"{out} holds results of another experiment ({prev_name!r}; this config is "
                            f"{name!r}); use another --out, give this config the same `name:` to extend "
                            f"that run, or --force to replace them")


# -- the files of a run directory -----------------------------------------------------------------


def _json_default(o):
    """JSON for the NumPy scalars and paths in result rows and manifests."""
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.bool_):
        return bool(o)
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def check_distinct_files(scene_names, controllers) -> None:
    """Raise :class:`RunStoreError` when two scenes (or two controllers) of a run would write one
    result file: names that differ only in characters :func:`_safe` replaces ("a b", "a_b") or
    in case (one file on a case-insensitive file system, macOS' and Windows' default)."""
    for what, names in (("scene", scene_names), ("controller", controllers)):
        seen: dict[str, str] = {}
        for n in dict.fromkeys(str(x) for x in names):
            other = seen.setdefault(_safe(n).lower(), n)
            if other != n:
                raise RunStoreError(f"the {what}s {other!r} and {n!r} would write the same result files "
                                    f"(trajectories/{_safe(other)}__….parquet: names are written with "
                                    f"characters other than letters, digits, '-', '_' and '.' as '_', and "
                                    f"compared without case) — rename one of them")


def result_paths(out: Path, scene_name: str, controller: str) -> tuple[Path, Path]:
    """``(trajectories/<scene>__<controller>.parquet, results/<scene>__<controller>.json)``."""
    stem = f"{_safe(scene_name)}__{_safe(controller)}"
    return Path(out) / "trajectories" / f"{stem}.parquet", Path(out) / "results" / f"{stem}.json"


def result_trajectory_paths(out: Path, results) -> list[Path]:
    """The trajectory files of a run's results (rows with ``scene_name`` and ``controller``, e.g.
    its metrics), those that exist — never a glob of ``trajectories/``, which may still hold
    scenes a narrowed re-run left out or results of an older config (audit of 2026-12-21)."""
    paths = [result_paths(out, str(sn), str(c))[0] for sn, c in zip(results["scene_name"], results["controller"])]
    return [p for p in paths if p.is_file()]


def write_result(out: Path, scene_name: str, controller: str, trajectory, row: dict) -> None:
    """Write one result: the trajectory (with ``scene_name`` and ``controller`` columns first),
    then the row — each atomically, the row last, so a row on disk always has its trajectory."""
    traj_path, row_path = result_paths(out, scene_name, controller)
    tr = trajectory.copy()
    tr.insert(0, "controller", controller)
    tr.insert(0, "scene_name", scene_name)
    atomic_write(traj_path, lambda p: tr.to_parquet(p, index=False))
    row["trajectory_sha256"] = file_sha256(traj_path)  # a damaged trajectory is not a finished result
    atomic_write_text(row_path, json.dumps(row, default=_json_default))


def remove_partial_files(out: Path) -> None:
    """Temporary files of writes cut short (workers terminated mid-write on Ctrl-C / SIGTERM)."""
    for sub in ("results", "trajectories"):
        for p in (Path(out) / sub).glob(".*.tmp"):
            try:
                p.unlink()
            except OSError:
                pass


LOCK_FILE = ".vlmmpc.lock"


@contextlib.contextmanager
def run_lock(out: Path):
    """Hold the run folder for one ``vlmmpc run`` / ``vlmmpc report`` at a time: two runs on one
    ``--out`` interleaved their results file by file, each reporting success (audit of
    2026-12-21). A lock of a process that died is released with it. Where the OS has no
    ``fcntl`` (Windows) nothing is locked."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover
        yield
        return
    path = Path(out) / LOCK_FILE
    f = open(path, "a+")
    try:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read().strip() or "?"
            raise RunStoreError(f"{out} is in use by another vlmmpc process (pid {holder}): wait for it to "
                                f"finish, or use another --out") from None
        f.seek(0)
        f.truncate()
        f.write(str(os.getpid()))
        f.flush()
        yield
    finally:
        f.close()  # releases the lock


def write_manifest(out: Path, manifest: dict) -> None:
    atomic_write_text(Path(out) / "manifest.json", json.dumps(manifest, indent=1, default=_json_default))
