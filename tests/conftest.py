"""Shared fixtures: a synthetic nuScenes-format dataset generated once per test session.

The authors' two real scenes are read from ``../shared/data/authors-example-scenes`` beside the
repository (nuScenes, CC BY-NC-SA 4.0; never copied into the package).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from vlmmpc.data.synthetic import GROUND_TRUTH_FILE, generate

AUTHORS_DIR = Path(__file__).resolve().parents[2] / "shared" / "data" / "authors-example-scenes"

#: faults injected by tests/test_fault_injection.py and wrong results found after a resume
FAULTS = {"injected": 0, "wrong": 0}


def pytest_terminal_summary(terminalreporter):
    if FAULTS["injected"]:
        terminalreporter.write_line(f"fault injection: {FAULTS['injected']} faults injected, "
                                    f"{FAULTS['wrong']} wrong results stored")


def pytest_configure(config):
    # never write the scene cache into the user's home during tests
    import tempfile

    os.environ["VLMMPC_CACHE"] = tempfile.mkdtemp(prefix="vlmmpc-test-cache-")
    if os.environ.get("CI") and not AUTHORS_DIR.is_dir():
        raise pytest.UsageError(f"CI run without the authors' example scenes at {AUTHORS_DIR}")


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory) -> Path:
    """The default synthetic set (16 scenes, images) — what `vlmmpc synth` writes."""
    root = tmp_path_factory.mktemp("synth16")
    generate(root, n_scenes=16, seed=0)
    return root


@pytest.fixture(scope="session")
def synth_truth(synth_root) -> dict:
    data = json.loads((synth_root / GROUND_TRUTH_FILE).read_text())
    return {s["token"]: s for s in data["scenes"]}


@pytest.fixture(scope="session")
def small_synth(tmp_path_factory) -> Path:
    """Three scenes without images, to copy and corrupt."""
    root = tmp_path_factory.mktemp("synth3")
    generate(root, n_scenes=3, seed=7, images=False)
    return root


@pytest.fixture()
def cache_dir(tmp_path) -> Path:
    return tmp_path / "cache"


@pytest.fixture(scope="session")
def six_scenes(tmp_path_factory) -> Path:
    """Six synthetic scenes without images: small runs that signals and faults interrupt."""
    root = tmp_path_factory.mktemp("six")
    generate(root, n_scenes=6, seed=3, images=False)
    return root


def comparable_metrics(path: Path):
    """metrics.csv without its wall-clock columns, in a fixed row order: equal for equal results."""
    import pandas as pd

    df = pd.read_csv(path).drop(columns=["wall_s", "solve_ms_median"], errors="ignore")
    return df.sort_values(["scene_name", "controller"]).reset_index(drop=True)

