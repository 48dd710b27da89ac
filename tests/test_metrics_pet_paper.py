"""``pet_paper``: the authors' centre time-headway "PET", kept for comparison (SPEC §7, §8).

Real-data cases read ``shared/data/authors-example-scenes/`` (nuScenes, Caesar et al. 2020,
CC BY-NC-SA 4.0, as prepared by the VLM-MPC authors); the data is not copied into the package.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vlmmpc.metrics import pet_paper

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "authors-example-scenes"


def _straight(n: int = 10, dt: float = 0.5, v: float = 10.0, ahead: float = 25.0):
    t = np.arange(n) * dt
    ego = np.column_stack([v * t, np.zeros(n)])
    lead = ego + np.array([ahead, 0.0])
    return t, ego, lead


def test_known_answer_constant_speed():
    t, ego, lead = _straight()
    assert pet_paper(t, ego, lead) == pytest.approx(2.5, abs=1e-12)


def test_euclidean_centre_distance_in_any_direction():
    t, ego, _ = _straight()
    # leader 15 m ahead and 20 m to the side: centre distance 25 m
    lead = ego + np.array([15.0, 20.0])
    assert pet_paper(t, ego, lead) == pytest.approx(2.5)
    # rotate the whole scene: same value
    c, s = np.cos(0.7), np.sin(0.7)
    rot = np.array([[c, -s], [s, c]])
    assert pet_paper(t, ego @ rot.T, lead @ rot.T) == pytest.approx(2.5)


def test_nan_rows_ignored():
    t, ego, lead = _straight()
    lead[3] = [ego[3, 0] + 5.0, 0.0]  # a close leader at keyframe 3 → 0.5 s
    assert pet_paper(t, ego, lead) == pytest.approx(0.5)
    lead[3] = np.nan  # ... but no front vehicle there
    assert pet_paper(t, ego, lead) == pytest.approx(2.5)
    lead[:] = np.nan
    assert np.isnan(pet_paper(t, ego, lead))


def test_last_keyframe_and_zero_speed_ignored():
    t, ego, lead = _straight()
    lead[-1] = ego[-1] + [1.0, 0.0]  # no forward difference at the last keyframe
    assert pet_paper(t, ego, lead) == pytest.approx(2.5)
    ego[4:7] = ego[4]  # stopped between keyframes 4..6 (speeds at 4 and 5 are zero)
    lead = ego + [25.0, 0.0]
    lead[4:6] = ego[4:6] + [0.1, 0.0]
    val = pet_paper(t, ego, lead)
    assert np.isfinite(val) and val > 0.5


def test_forward_difference_over_nominal_dt_not_real_dt():
    # real spacing 0.4 s at 10 m/s: 4 m per keyframe. The authors divide by 0.5 s → 8 m/s.
    t, ego, lead = _straight(dt=0.4)
    assert pet_paper(t, ego, lead) == pytest.approx(25.0 / 8.0)
    assert pet_paper(t, ego, lead, nominal_dt=None) == pytest.approx(2.5)


def test_forward_not_central_difference():
    # accelerating ego: speed at keyframe i is (x[i+1] - x[i]) / 0.5
    t = np.arange(5) * 0.5
    x = np.array([0.0, 1.0, 3.0, 6.0, 10.0])
    ego = np.column_stack([x, np.zeros(5)])
    lead = np.full((5, 2), np.nan)
    lead[1] = [x[1] + 10.0, 0.0]  # forward speed 4 m/s → 2.5 s (central would be 5 m/s → 2 s)
    assert pet_paper(t, ego, lead) == pytest.approx(2.5)


def test_shape_and_input_errors():
    t, ego, lead = _straight()
    with pytest.raises(ValueError, match="shape"):
        pet_paper(t, ego[:-1], lead)
    with pytest.raises(ValueError, match="shape"):
        pet_paper(t, ego, lead[:, :1])
    with pytest.raises(ValueError, match="increasing"):
        pet_paper(t[::-1], ego, lead)
    with pytest.raises(ValueError, match="nominal_dt"):
        pet_paper(t, ego, lead, nominal_dt=0.0)
    assert np.isnan(pet_paper(t[:1], ego[:1], lead[:1]))


@pytest.mark.skipif(not DATA.is_dir(), reason=f"authors' example scenes absent: {DATA}")
@pytest.mark.parametrize("tok, expected, precise", [
    ("19640fe4b6894f97b16e0faad51432b4", 4.510, 4.5097),  # at keyframe 0
    ("28e4134bcd664522907277f1ceec2893", 5.778, 5.7785),  # at keyframe 9
])
def test_authors_scenes_reproduce_paper_values(tok, expected, precise):
    from vlmmpc.data.authors_csv import authors_pet_paper_arrays, pet_paper_from_authors_csv

    assert pet_paper_from_authors_csv(DATA / tok) == pytest.approx(expected, abs=0.005)
    # the same through the pure function, and sensitive to the authors' fixed 0.5 s
    t, ego, lead = authors_pet_paper_arrays(DATA / tok)
    assert t.shape == (39,) and ego.shape == lead.shape == (39, 2)
    assert np.isfinite(lead).all(axis=1).sum() >= 20
    assert pet_paper(t, ego, lead) == pytest.approx(expected, abs=0.005)
    nominal = pet_paper(t, ego, lead)
    assert nominal == pytest.approx(precise, abs=1e-4)
    # the real keyframe spacing (0.40-0.60 s) gives a different number
    assert abs(pet_paper(t, ego, lead, nominal_dt=None) - nominal) > 1e-3
