"""Fault injection into every nuScenes table (issue #12 item 3): each table replaced by an object,
a list of numbers or an empty list, and each field of a record the loader reads deleted, set to
null, to text, to a list or to a number. Every fault either loads (the field is not read) or
raises a DataError naming the table and the fix — never another exception (a traceback)."""

from __future__ import annotations

import copy
import json
import shutil
import warnings

import pytest

from vlmmpc.data.errors import DataError
from vlmmpc.data.nuscenes import TABLES, load_scenes

KINDS = (("deleted", None), ("null", None), ("text", "abc"), ("list", []), ("number", 7))


def _records_read(tabs: dict) -> dict[str, int]:
    """Index of one record per table that loading the first scene reads."""
    scene0 = tabs["scene"][0]
    s0 = next(s for s in tabs["sample"] if s["token"] == scene0["first_sample_token"])
    lidar = next(d for d in tabs["sample_data"]
                 if d["sample_token"] == s0["token"] and "LIDAR_TOP" in d["filename"] and d["is_key_frame"])
    return {"scene": 0, "sample": tabs["sample"].index(s0), "sample_data": tabs["sample_data"].index(lidar),
            "ego_pose": next(i for i, p in enumerate(tabs["ego_pose"]) if p["token"] == lidar["ego_pose_token"]),
            "sample_annotation": next(i for i, a in enumerate(tabs["sample_annotation"])
                                      if a["sample_token"] == s0["token"]),
            "log": next(i for i, r in enumerate(tabs["log"]) if r["token"] == scene0["log_token"])}


def _faults(tabs: dict):
    read = _records_read(tabs)
    for t in TABLES:
        yield t, "an object", {}
        yield t, "a list of numbers", [1, 2]
        yield t, "an empty list", []
        i = read.get(t, 0)
        for field in tabs[t][i]:
            for kind, value in KINDS:
                rows = copy.deepcopy(tabs[t])
                if kind == "deleted":
                    del rows[i][field]
                else:
                    rows[i][field] = value
                yield t, f"{field} {kind}", rows


@pytest.mark.slow
def test_every_table_fault_is_a_message_naming_the_table(small_synth, tmp_path, capsys):
    root = tmp_path / "ds"
    shutil.copytree(small_synth, root)
    vdir = root / "v1.0-mini"
    tabs = {t: json.loads((vdir / f"{t}.json").read_text()) for t in TABLES}
    n, loaded, wrong = 0, 0, []
    for table, what, rows in _faults(tabs):
        n += 1
        (vdir / f"{table}.json").write_text(json.dumps(rows))
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                load_scenes(root, use_cache=False)
            loaded += 1
        except DataError as exc:
            msg = str(exc)
            if f"{table}.json" not in msg or " — " not in msg:
                wrong.append(f"{table}: {what}: message lacks the table or a fix: {msg[:160]}")
        except Exception as exc:  # noqa: BLE001 — the point: nothing else may escape
            wrong.append(f"{table}: {what}: {type(exc).__name__}: {exc}"[:200])
        finally:
            (vdir / f"{table}.json").write_text(json.dumps(tabs[table]))
    with capsys.disabled():
        print(f"\n{n} table faults injected: {n - loaded} refused with a message naming the table, "
              f"{loaded} loaded (field not read), {len(wrong)} tracebacks or unnamed")
    assert n > 300 and not wrong, "\n".join(wrong)
