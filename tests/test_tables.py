"""Paper tables (TABLES 4, 5, 8) from metrics.csv, their Markdown/CSV output, the transcribed
published numbers and Figure 7."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from vlmmpc.tables import (
    CELL_COLUMNS, CELLS, PAPER_CONTROLLERS, cell_counts, cell_number, cell_table,
    paper_numbers, plot_va_distribution, to_markdown, write_table,
)

PAPER = Path(__file__).resolve().parents[2] / "shared" / "paper" / "vlm-mpc-paper.md"

# verbatim from the paper's TABLE 4
PAPER_HEADER = [
    "| | Scenario Number | 1 | 2 | 3 | 4 | 5 | 6 | 7 | 8 |",
    "|---|---|---|---|---|---|---|---|---|---|",
    "| Scenario property | Rain | 0 | 0 | 0 | 0 | 1 | 1 | 1 | 1 |",
    "| | Night | 0 | 0 | 1 | 1 | 0 | 0 | 1 | 1 |",
    "| | Intersection | 0 | 1 | 0 | 1 | 0 | 1 | 0 | 1 |",
]


def _metrics_df() -> pd.DataFrame:
    """Two controllers; scenes in cells 1, 2, 4 and 8 only (3, 5, 6, 7 are empty)."""
    rows = []
    scenes = [  # name, rain, night, intersection, pet(A), pet(B), rms(A), rms(B)
        ("s1", False, False, False, 2.0, 1.5, 0.30, 0.50),
        ("s2", False, False, False, 1.2, np.nan, 0.40, 0.70),
        ("s3", False, False, True, np.nan, np.nan, 0.20, 0.25),  # no car-following
        ("s4", False, True, True, 3.0, 0.0, 0.60, 1.00),          # B collides
        ("s5", True, True, True, 1.8, 2.2, 0.10, 0.20),
    ]
    for name, r, n, i, pa, pb, ra, rb in scenes:
        for ctrl, pet, rmsa in (("VLM-MPC", pa, ra), ("MPC", pb, rb)):
            rows.append({"scene_token": f"tok-{name}", "scene_name": name, "controller": ctrl,
                         "rain": r, "night": n, "intersection": i, "min_pet": pet,
                         "min_headway": pet, "pet_paper": 2 * (pet if pet == pet else 1.0),
                         "rms_acc": rmsa, "collision": ctrl == "MPC" and name == "s4",
                         "solver_failures": 0})
    return pd.DataFrame(rows)


def test_cells_are_in_the_papers_order():
    assert len(CELLS) == 8
    assert CELLS[0] == (False, False, False)
    assert CELLS[1] == (False, False, True)    # intersection is the fastest digit
    assert CELLS[2] == (False, True, False)
    assert CELLS[4] == (True, False, False)
    assert CELLS[7] == (True, True, True)
    assert [cell_number(*c) for c in CELLS] == list(range(1, 9))
    assert list(CELL_COLUMNS.get_level_values("Rain")) == [0, 0, 0, 0, 1, 1, 1, 1]
    assert list(CELL_COLUMNS.get_level_values("Night")) == [0, 0, 1, 1, 0, 0, 1, 1]
    assert list(CELL_COLUMNS.get_level_values("Intersection")) == [0, 1, 0, 1, 0, 1, 0, 1]


def test_cell_table_min_pet():
    t = cell_table(_metrics_df(), "min_pet", "min")
    assert list(t.index) == ["VLM-MPC", "MPC"]  # order of appearance
    sc = t.columns.get_level_values("Scenario")
    row = dict(zip(sc, t.loc["VLM-MPC"]))
    assert row[1] == pytest.approx(1.2)          # min(2.0, 1.2)
    assert math.isnan(row[2])                    # only a scene without car-following
    assert row[4] == pytest.approx(3.0) and row[8] == pytest.approx(1.8)
    for empty in (3, 5, 6, 7):                   # no scene: NaN, not 0
        assert math.isnan(row[empty])
    mpc = dict(zip(sc, t.loc["MPC"]))
    assert mpc[1] == pytest.approx(1.5)          # the NaN scene is skipped
    assert mpc[4] == 0.0                         # a collision is kept, not averaged away
    assert t.attrs == {"value": "min_pet", "agg": "min"}


def test_cell_table_mean_rms_and_controller_order():
    t = cell_table(_metrics_df(), "rms_acc", "mean", controllers=["MPC", "VLM-MPC", "LLM-MPC"])
    assert list(t.index) == ["MPC", "VLM-MPC", "LLM-MPC"]
    assert t.loc["MPC"].iloc[0] == pytest.approx(0.6)      # mean(0.5, 0.7)
    assert t.loc["VLM-MPC"].iloc[0] == pytest.approx(0.35)
    assert t.loc["VLM-MPC"].iloc[1] == pytest.approx(0.20)
    assert t.loc["LLM-MPC"].isna().all()                   # a controller without rows
    coll = cell_table(_metrics_df(), "collision", "sum")
    assert coll.loc["MPC"].iloc[3] == 1 and coll.loc["VLM-MPC"].iloc[3] == 0


def test_cell_table_reads_tags_from_csv(tmp_path):
    df = _metrics_df()
    p = tmp_path / "metrics.csv"
    df.to_csv(p, index=False)
    back = pd.read_csv(p)
    pd.testing.assert_frame_equal(cell_table(back, "min_pet", "min"),
                                  cell_table(df, "min_pet", "min"))
    as_str = df.assign(**{c: df[c].map({True: "True", False: "false"})
                          for c in ("rain", "night", "intersection")})
    pd.testing.assert_frame_equal(cell_table(as_str, "rms_acc", "mean"),
                                  cell_table(df, "rms_acc", "mean"))
    with pytest.raises(KeyError):
        cell_table(df.drop(columns="night"), "min_pet")


def test_cell_counts():
    c = cell_counts(_metrics_df())
    assert list(c.loc["VLM-MPC"]) == [2, 1, 0, 1, 0, 0, 0, 1]
    c2 = cell_counts(_metrics_df(), "min_pet")
    assert list(c2.loc["MPC"]) == [1, 0, 0, 1, 0, 0, 0, 1]
    assert c.dtypes.map(lambda d: d.kind == "i").all()


def test_markdown_layout_is_the_papers():
    t = cell_table(_metrics_df(), "min_pet", "min")
    md = to_markdown(t, title="TABLE 4 Minimum PET (s)", caption="PET: post-encroachment time.",
                     row_label="Minimum PET (s) of different controller")
    lines = md.splitlines()
    assert lines[0] == "TABLE 4 Minimum PET (s)" and lines[1] == ""
    # the paper's layout, the header naming the cells by their rni code (S1-S8 in order)
    assert lines[2] == "| | Cell | `---` | `--i` | `-n-` | `-ni` | `r--` | `r-i` | `rn-` | `rni` |"
    assert lines[3:7] == PAPER_HEADER[1:]
    assert lines[7] == ("| Minimum PET (s) of different controller | VLM-MPC | 1.20 | — | — "
                        "| 3.00 | — | — | — | 1.80 |")
    assert lines[8] == "| | MPC | 1.50 | — | — | 0.00 | — | — | — | 2.20 |"
    assert lines[-1] == "PET: post-encroachment time."
    # default label from attrs, other float format
    md2 = to_markdown(t, title="x", floatfmt=".3f")
    assert "| min min_pet | VLM-MPC | 1.200 |" in md2


def test_markdown_header_matches_the_paper_file():
    if not PAPER.is_file():
        pytest.skip(f"paper absent: {PAPER}")
    text = PAPER.read_text(encoding="utf-8").splitlines()
    i = next(k for k, ln in enumerate(text) if ln.startswith("TABLE 4"))
    paper_rows = [ln.strip() for ln in text[i + 2:i + 7]]
    assert paper_rows == PAPER_HEADER


def test_markdown_plain_table():
    t7 = paper_numbers()["table7_completion"]
    md = to_markdown(t7, title="TABLE 7", floatfmt=".1f")
    assert "| controller | completion_rate_pct |" in md
    assert "| VLM-MPC without E | 87.5 |" in md


def test_write_table_roundtrip(tmp_path):
    t = cell_table(_metrics_df(), "min_pet", "min")
    csv_path, md_path = write_table(t, tmp_path / "tables", "table4_min_pet", "TABLE 4")
    assert csv_path.name == "table4_min_pet.csv" and md_path.name == "table4_min_pet.md"
    back = pd.read_csv(csv_path, header=[0, 1, 2, 3], index_col=0)
    np.testing.assert_allclose(back.to_numpy(), t.to_numpy(), equal_nan=True)
    assert [tuple(int(x) for x in c) for c in back.columns] == list(CELL_COLUMNS)
    assert md_path.read_text().startswith("TABLE 4\n\n| | Cell | `---` |")


def test_paper_numbers_spot_values():
    p = paper_numbers()
    t4, t5 = p["table4_min_pet"], p["table5_rms_acc"]
    assert list(t4.index) == list(PAPER_CONTROLLERS) == list(t5.index)
    assert t4.columns.equals(CELL_COLUMNS)
    assert t4.loc["Real-world"].iloc[3] == 4.61
    assert t4.loc["LLM to Action"].iloc[0] == 0.45
    assert t4.loc["VLM-MPC"].iloc[2] == 1.97
    assert t4.loc["LLM-MPC"].iloc[6] == 3.13
    assert t5.loc["LLM to Action"].iloc[6] == 3.13
    assert t5.loc["VLM-MPC"].iloc[0] == 0.33
    assert t5.loc["MPC"].iloc[7] == 0.46
    assert t5.loc["Real-world"].iloc[6] == 0.68
    assert p["table8_min_pet"].loc["VLM-MPC without M"].iloc[6] == 14.95
    assert p["table8_rms_acc"].loc["VLM-MPC without E"].iloc[7] == 0.91
    assert p["table6_completion"]["completion_rate_pct"].iloc[3] == 99.7
    assert t4.attrs["source"] == "paper" and "half" in t4.attrs["caveat"]


def _parse_paper_table(lines: list[str], start: str) -> dict[str, list[float]]:
    i = next(k for k, ln in enumerate(lines) if ln.startswith(start))
    out: dict[str, list[float]] = {}
    for ln in lines[i + 2:]:
        if not ln.startswith("|"):
            if out:
                break
            continue
        cells = [c.strip().replace("*", "") for c in ln.strip().strip("|").split("|")]
        if cells[1] in ("Scenario Number", "Cell", "Rain", "Night", "Intersection", "---"):
            continue
        if len(cells) == 10 and all(re.fullmatch(r"[\d.]+", c) for c in cells[2:]):
            out[cells[1]] = [float(c) for c in cells[2:]]
    return out


def test_paper_numbers_match_the_paper_file():
    if not PAPER.is_file():
        pytest.skip(f"paper absent: {PAPER}")
    lines = PAPER.read_text(encoding="utf-8").splitlines()
    p = paper_numbers()
    for start, key in (("TABLE 4", "table4_min_pet"), ("TABLE 5", "table5_rms_acc")):
        parsed = _parse_paper_table(lines, start)
        assert list(parsed) == list(PAPER_CONTROLLERS)
        for ctrl, vals in parsed.items():
            assert list(p[key].loc[ctrl]) == vals, (key, ctrl)


def test_plot_va_distribution_writes_png(tmp_path):
    import matplotlib.image as mpimg

    rng = np.random.default_rng(0)
    tr = {
        "Real-world": pd.DataFrame({"v": rng.uniform(0, 12, 500), "a": rng.normal(0, 0.6, 500)}),
        "MPC": pd.DataFrame({"v": rng.uniform(0, 12, 2000), "a": rng.normal(0, 0.4, 2000)}),
        "LLM to Action": pd.DataFrame({"v": np.r_[rng.uniform(0, 12, 2000), np.nan],
                                       "a": np.r_[rng.normal(0, 1.5, 1999), -23.2, 0.0]}),
        "empty": pd.DataFrame({"v": [], "a": []}),
    }
    out = plot_va_distribution(tr, tmp_path / "figs" / "fig7_va.png")
    assert out == tmp_path / "figs" / "fig7_va.png" and out.is_file()
    assert out.stat().st_size > 20_000
    img = mpimg.imread(out)
    assert img.ndim == 3 and img.shape[0] > 300 and img.shape[1] > 600
    assert float(img[..., :3].std()) > 0.05  # not a blank canvas
    with pytest.raises(ValueError):
        plot_va_distribution({}, tmp_path / "x.png")


def test_a_near_miss_is_not_printed_as_the_zero_of_a_contact():
    """A 0.0008 s PET without a contact (an MPC stopping millimetres behind a cut-in) printed
    "0.00" in TABLE 4 and in the terminal table, indistinguishable from the exact 0 of an
    at-fault collision; it prints "< 0.01" now, the collision's 0 stays "0.00"."""
    from vlmmpc.tables import format_cell

    df = _metrics_df()
    df.loc[(df.scene_name == "s1") & (df.controller == "MPC"), "min_pet"] = 0.000815
    lines = to_markdown(cell_table(df, "min_pet", "min"), title="T").splitlines()
    assert lines[7].split("|")[3].strip() == "1.20"                 # VLM-MPC, cell ---
    assert lines[8].split("|")[3].strip() == "< 0.01"               # MPC's near miss
    assert lines[8].split("|")[6].strip() == "0.00"                 # MPC's collision (s4)
    assert format_cell(-0.0004, ".2f") == "> −0.01" and format_cell(0.0004, ".3f") == "< 0.001"
    assert format_cell(0.005, ".2f") == "0.01" and format_cell(float("nan"), ".2f") == "—"


def test_the_terminal_table_prints_a_near_miss_and_no_pet_as_such(capsys):
    from vlmmpc.cli import _print_summary

    df = _metrics_df()
    df["collision"] = False
    df.loc[df.controller == "MPC", "min_pet"] = [0.000815, np.nan, np.nan, 0.3, 2.2]
    df.loc[df.controller == "VLM-MPC", "min_pet"] = np.nan              # no car-following at all
    _print_summary(df, "t")
    out = {line.split("│")[1].strip(): line.split("│")[3].strip()
           for line in capsys.readouterr().out.splitlines() if line.count("│") > 3}
    assert out["MPC"] == "< 0.01" and out["VLM-MPC"] == "—"
