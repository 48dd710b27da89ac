"""Tests of the synthetic CAM_FRONT renderer (vlmmpc.data.render)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vlmmpc.data.render import (RenderFrame, RenderObject, project_points, render_cam_front,
                                save_jpeg)

YAW = 0.4                     # a non-trivial ego heading, so the world->ego transform is exercised
EGO = (120.0, -35.0)


def ahead(a: float, b: float = 0.0) -> tuple[float, float]:
    """Global point ``a`` m ahead of and ``b`` m left of the ego rear axle."""
    c, s = math.cos(YAW), math.sin(YAW)
    return EGO[0] + a * c - b * s, EGO[1] + a * s + b * c


def frame(**kw) -> RenderFrame:
    road = np.array([ahead(a) for a in np.arange(-40.0, 260.0, 1.0)])
    base = dict(ego_x=EGO[0], ego_y=EGO[1], ego_yaw=YAW, road_xy=road)
    base.update(kw)
    return RenderFrame(**base)


def car(dist: float, **kw) -> RenderObject:
    """A car whose rear bumper is ``dist`` m ahead of the ego camera, straight ahead."""
    return RenderObject("vehicle.car", *ahead(1.70 + dist + 2.3), YAW, 4.6, 1.9, 1.5, **kw)


def arr(img) -> np.ndarray:
    return np.asarray(img).astype(np.float64)


def test_size_and_mode():
    img = render_cam_front(frame())
    assert img.size == (1600, 900) and img.mode == "RGB"


def test_project_points_principal_point_and_validity():
    pts = np.array([[*ahead(1.70 + 20.0), 1.51],     # on the optical axis
                    [*ahead(1.70 + 20.0, 2.0), 1.51],  # 2 m to the left
                    [*ahead(1.70 + 20.0), 3.0],       # higher
                    [*ahead(-5.0), 1.0]])             # behind the camera
    uv, valid = project_points(frame(), pts)
    assert valid.tolist() == [True, True, True, False]
    np.testing.assert_allclose(uv[0], [816.3, 491.5], atol=1.0)
    np.testing.assert_allclose(uv[1], [816.3 - 1266.4 * 2.0 / 20.0, 491.5], atol=1.0)
    assert uv[2, 1] < 491.5 - 50
    assert np.isnan(uv[3]).all()


def test_jpeg_bytes_are_deterministic(tmp_path):
    stop = np.array([ahead(35, -1.75), ahead(35, 1.75), ahead(35.5, 1.75), ahead(35.5, -1.75)])
    f = frame(lighting="night", rain=True, seed=7, objects=(car(12.0, braking=True),),
              traffic_lights=((*ahead(40.0, -5.0), "red"),), stop_lines=(stop,))
    save_jpeg(render_cam_front(f), tmp_path / "a" / "x.jpg")
    save_jpeg(render_cam_front(f), tmp_path / "b" / "x.jpg")
    a, b = (tmp_path / "a" / "x.jpg").read_bytes(), (tmp_path / "b" / "x.jpg").read_bytes()
    assert a[:2] == b"\xff\xd8" and a == b


def test_night_is_much_darker_than_day():
    day, night = arr(render_cam_front(frame())).mean(), arr(render_cam_front(frame(lighting="night"))).mean()
    assert night < 0.4 * day
    dusk = arr(render_cam_front(frame(lighting="dusk")))
    assert night < dusk.mean() < day
    assert dusk[:480, :, 0].mean() > dusk[:480, :, 2].mean()    # warm sky near the horizon


def test_night_headlight_cone_lights_the_road_ahead():
    im = arr(render_cam_front(frame(lighting="night", street_lights=False))).mean(axis=2)
    cone, side = im[640:700, 760:880].mean(), im[640:700, 40:160].mean()
    assert cone > side + 15


def _edges(a: np.ndarray) -> float:
    """Fraction of sky-region pixels with a strong horizontal step (rain streaks are near-vertical
    lines; sensor noise and the smooth sky gradient stay below the threshold)."""
    return float((np.abs(np.diff(a[:380].mean(axis=2), axis=1)) > 10).mean())


@pytest.mark.parametrize("lighting", ["day", "night"])
def test_rain_adds_streaks(lighting):
    dry = arr(render_cam_front(frame(lighting=lighting, cloudy=True)))
    wet = arr(render_cam_front(frame(lighting=lighting, cloudy=True, rain=True)))
    assert _edges(wet) > 3.0 * _edges(dry) and _edges(wet) > 0.02


def test_rain_is_measurably_different_and_seeded():
    dry = arr(render_cam_front(frame(cloudy=True)))
    wet = arr(render_cam_front(frame(cloudy=True, rain=True, seed=1)))
    wet2 = arr(render_cam_front(frame(cloudy=True, rain=True, seed=2)))
    assert np.abs(wet - dry).mean() > 5.0
    assert np.abs(wet - wet2)[:380].mean() > 1.0               # different streaks
    assert np.array_equal(wet, arr(render_cam_front(frame(cloudy=True, rain=True, seed=1))))


def _diff_box(obj):
    """Pixel bounding box (u0, u1, v0, v1) where a frame with ``obj`` differs from one without."""
    base = arr(render_cam_front(frame()))
    d = np.abs(arr(render_cam_front(frame(objects=(obj,)))) - base).max(axis=2) > 25
    vs, us = np.nonzero(d)
    return us.min(), us.max(), vs.min(), vs.max()


def _corner_box(o: RenderObject):
    c, s = math.cos(o.yaw), math.sin(o.yaw)
    pts = [(o.x + a * c - b * s, o.y + a * s + b * c, z) for a in (-o.length / 2, o.length / 2)
           for b in (-o.width / 2, o.width / 2) for z in (0.0, o.height)]
    uv, valid = project_points(frame(), np.array(pts))
    assert valid.all()
    return uv[:, 0].min(), uv[:, 0].max(), uv[:, 1].min(), uv[:, 1].max()


@pytest.mark.parametrize("dist", [10.0, 20.0, 40.0])
def test_car_is_drawn_at_its_projected_size(dist):
    o = car(dist)
    u0, u1, v0, v1 = _diff_box(o)
    e0, e1, f0, f1 = _corner_box(o)
    tol = 6 + 60 / dist                        # contact shadow and the narrower cabin
    assert abs(u0 - e0) < tol and abs(u1 - e1) < tol
    assert abs(v1 - f1) < tol and abs(v0 - f0) < tol
    assert abs((u0 + u1) / 2 - 816.3) < 3     # straight ahead: centred on the principal point


def test_near_car_is_larger_than_far_car():
    u0, u1, v0, v1 = _diff_box(car(10.0))
    a0, a1, b0, b1 = _diff_box(car(40.0))
    assert (u1 - u0) > 3 * (a1 - a0) and (v1 - v0) > 3 * (b1 - b0)


def test_road_under_the_camera_is_asphalt_and_sky_is_blue():
    im = arr(render_cam_front(frame()))
    bottom = im[860:900, 780:850].reshape(-1, 3).mean(axis=0)
    assert 70 < bottom.mean() < 120 and np.ptp(bottom) < 12      # grey asphalt, not flipped geometry
    top = im[:40].reshape(-1, 3).mean(axis=0)
    assert top[2] > top[0] + 60


def test_traffic_light_shows_its_state():
    x, y = ahead(30.0, -4.0)
    for state, ch, other in (("red", 0, 1), ("green", 1, 0)):
        im = arr(render_cam_front(frame(traffic_lights=((x, y, state),))))
        z = {"red": 5.15, "green": 4.43}[state]
        (u, v), = project_points(frame(), np.array([[x, y, z]]))[0]
        px = im[int(v) - 1:int(v) + 2, int(u) - 1:int(u) + 2].reshape(-1, 3).mean(axis=0)
        assert px[ch] > 200 and px[ch] > px[other] + 100


def test_nearer_car_occludes_farther_truck():
    near = car(10.0)
    truck = RenderObject("vehicle.truck", *ahead(1.70 + 25.0 + 4.0), YAW, 8.0, 2.5, 3.4)
    both, alone = arr(render_cam_front(frame(objects=(truck, near)))), arr(render_cam_front(frame(objects=(near,))))
    u0, u1, v0, v1 = (int(x) for x in _corner_box(near))
    region = (slice(v0 + 12, v1 - 12), slice(u0 + 12, u1 - 12))   # inside the near car's silhouette
    assert np.array_equal(both[region], alone[region])
    assert np.abs(both - alone).max() > 50                        # the truck itself is drawn
