"""Completion rate of the upper layer (SPEC §7, issue #10 item 6): a clamped answer is a repair,
never valid on the first attempt; a controller whose every call failed is flagged."""

from __future__ import annotations

import pandas as pd
import pytest

from vlmmpc.metrics import completion_summary
from vlmmpc.report import completion_table


def test_clamped_calls_are_not_valid_first():
    s = completion_summary([True, True, True, False], {"a": [True, True], "b": [True, True]},
                           clamped=[False, True, False, False])
    assert s["call_completion"] == 0.5 and s["clamped"] == 1
    # a clamped answer is not valid (SPEC §7): its scene ("a") is not all valid
    assert s["scene_completion"] == 0.5 and s["fallbacks"] == 0 and not s["all_failed"]
    with pytest.raises(ValueError, match="clamped"):
        completion_summary([True], {"a": [True]}, clamped=[True, False])


def test_all_failed():
    s = completion_summary([False, False], {"a": [False], "b": [False]})
    assert s["all_failed"] and s["fallbacks"] == 2 and s["call_completion"] == 0.0
    assert not completion_summary([], {})["all_failed"]


def _calls(valid_first, clamped, valid):
    n = len(valid_first)
    return pd.DataFrame({"controller": ["vlm_mpc"] * n, "model": ["m"] * n, "backend": ["b"] * n,
                         "scene_name": ["s1"] * n, "valid_first": valid_first, "valid": valid,
                         "clamped": clamped, "cached": [False] * n, "latency": [1.0] * n})


def test_completion_table_uses_clamping_even_from_old_calls_csv():
    # calls.csv written before the fix marked a clamped answer valid_first=True: the table
    # must still count it as a repair, from the `clamped` column calls.csv records
    calls = _calls([True, True, True, True],
                   ['["clamped: N must be in [5, 30], got 50"]', float("nan"), "", float("nan")],
                   [True] * 4)
    t = completion_table(calls, ["vlm_mpc"])
    assert t.loc["vlm_mpc", "valid first attempt (%)"] == 75.0
    assert t.loc["vlm_mpc", "clamped"] == 1
    assert t.loc["vlm_mpc", "scenes all valid (%)"] == 0.0  # its one scene had a clamped answer
