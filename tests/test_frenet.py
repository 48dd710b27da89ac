"""Frenet path construction, projection and the non-uniform Savitzky–Golay fit."""

from __future__ import annotations

import numpy as np
import pytest

from vlmmpc.data.frenet import PathError, build_path, local_poly_derivatives, wrap_angle


def test_straight_path_projection_is_exact():
    x = np.linspace(0, 50, 21)
    p = build_path(x, np.zeros_like(x))
    s, d = p.project(np.array([[10.0, 2.0], [30.0, -1.5], [80.0, 0.5], [-10.0, 0.0]]))
    np.testing.assert_allclose(s, [10.0, 30.0, 80.0, -10.0], atol=1e-6)
    np.testing.assert_allclose(d, [2.0, -1.5, 0.5, 0.0], atol=1e-6)  # left positive
    np.testing.assert_allclose(p.point_at([0.0, 25.0]), [[0, 0], [25, 0]], atol=1e-6)


def test_arc_length_and_offset_on_a_curve():
    R = 60.0
    th = np.linspace(0, np.pi / 2, 40)
    x, y = R * np.sin(th), R * (1 - np.cos(th))  # a left turn
    p = build_path(x, y)
    s, d = p.project(np.column_stack([x, y]))
    assert s[0] == pytest.approx(0.0, abs=1e-6)
    assert s[-1] == pytest.approx(R * np.pi / 2, rel=2e-3)
    assert np.max(np.abs(d)) < 0.1  # the smoothing allowance
    # a point 1 m inside the turn (towards the centre) is on the left: d = +1
    mid = np.array([[(R - 1) * np.sin(np.pi / 4), R - (R - 1) * np.cos(np.pi / 4)]])
    _, dm = p.project(mid)
    assert dm[0] == pytest.approx(1.0, abs=0.05)


def test_stationary_ego_uses_its_yaw_and_duplicate_points():
    p = build_path(np.full(10, 5.0), np.full(10, 7.0), yaw=np.full(10, np.pi / 2))
    s, d = p.project(np.array([[5.0, 17.0], [4.0, 7.0]]))
    np.testing.assert_allclose(s, [10.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(d, [0.0, 1.0], atol=1e-6)


def test_ahead_points_continue_the_path():
    x = np.linspace(0, 20, 9)
    ahead = np.column_stack([np.linspace(22, 60, 20), np.linspace(1, 20, 20)])  # veers left
    p = build_path(x, np.zeros_like(x), ahead=ahead)
    _, d = p.project(np.array([[60.0, 20.0]]))
    assert abs(d[0]) < 0.5  # without `ahead` it would be ~20 m off


def test_nan_positions_are_an_error():
    with pytest.raises(PathError, match="NaN"):
        build_path(np.array([0.0, np.nan, 2.0]), np.zeros(3))


def test_local_poly_derivatives_exact_on_a_quadratic_with_uneven_spacing():
    rng = np.random.default_rng(0)
    t = np.cumsum(rng.uniform(0.4, 0.6, 30))
    z = 3.0 + 2.0 * t - 0.7 * t**2
    val, d1, d2 = local_poly_derivatives(t, z)
    np.testing.assert_allclose(val, z, atol=1e-8)
    np.testing.assert_allclose(d1, 2.0 - 1.4 * t, atol=1e-8)
    np.testing.assert_allclose(d2, -1.4, atol=1e-8)


def test_wrap_angle():
    np.testing.assert_allclose(wrap_angle([np.pi + 0.1, -np.pi - 0.1, 0.3]),
                               [-np.pi + 0.1, np.pi - 0.1, 0.3])
