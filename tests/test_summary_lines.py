"""The report's summary lines that explain a small PET: near misses and contacts not at fault."""

import numpy as np
import pandas as pd

from vlmmpc.report import NEAR_MISS_PET_S, _contact_line, _near_miss_line


def _df(rows):
    cols = ["scene_name", "controller", "min_pet", "collision", "contacts_not_at_fault", "contact_not_at_fault_class"]
    return pd.DataFrame(rows, columns=cols)


def test_near_misses_are_low_pets_without_an_at_fault_collision():
    df = _df([("a", "mpc", 0.000815, False, 0, ""),      # a cut-in braked for: listed, 3 digits
              ("b", "mpc", 0.0, True, 0, ""),            # a collision: PET 0 by definition, not a near miss
              ("c", "mpc", NEAR_MISS_PET_S, False, 0, ""),  # at the threshold: not below it
              ("d", "mpc", np.nan, False, 0, ""),        # no car following
              ("e", "vlm_mpc", 0.42, False, 1, "active_rear")])
    line = _near_miss_line(df)
    assert "**2**" in line
    assert "a (mpc, 0.000815 s)" in line and "e (vlm_mpc, 0.42 s)" in line
    assert line.index("a (mpc") < line.index("e (vlm_mpc")  # smallest first
    assert "b (" not in line and "c (" not in line and "d (" not in line
    assert "**0**" in _near_miss_line(df[df.scene_name.isin(["b", "c", "d"])])


def test_contact_line_counts_contacts_and_runs():
    df = _df([("a", "mpc", 2.5, False, 2, "active_rear"), ("b", "mpc", 2.0, False, 1, "stopped_ego"),
              ("c", "mpc", 2.0, False, 0, "")])
    line = _contact_line(df, {})
    assert "**3** in 2 runs" in line
    assert "a (mpc, active_rear, 2 contacts)" in line and "b (mpc, stopped_ego)" in line and "c (" not in line


def test_calls_csv_keeps_whole_numbers_whole(tmp_path):
    """A skipped slot has no call_index/attempts: the others are still written as 0, 1 ... not 0.0."""
    from vlmmpc.experiment import _write_tables_of_rows

    rows = [{"scene_name": "a", "controller": "vlm_mpc", "min_pet": 2.0,
             "calls": [{"t_call": 0.0, "call_index": 0, "attempts": 1, "latency": 1.25},
                       {"t_call": 5.0, "skipped": "upper layer busy"},
                       {"t_call": 10.0, "call_index": 1, "attempts": 2, "latency": 2.5}]}]
    _write_tables_of_rows(tmp_path, rows)
    lines = (tmp_path / "calls.csv").read_text().splitlines()
    head = lines[0].split(",")
    ci, at, lat = head.index("call_index"), head.index("attempts"), head.index("latency")
    assert [ln.split(",")[ci] for ln in lines[1:]] == ["0", "", "1"]
    assert [ln.split(",")[at] for ln in lines[1:]] == ["1", "", "2"]
    assert [ln.split(",")[lat] for ln in lines[1:]] == ["1.25", "", "2.5"]
