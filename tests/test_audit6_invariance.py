"""Metamorphic invariances of the data layer (audit 6): a rigid motion of the global frame
carries no physical meaning, so the scene's Frenet quantities must not change under it.

The path beyond the last logged pose follows the map's lane, discretised every metre; thinning
those points to 2 m with a bare ``>=`` kept or dropped every other point by the last bit of its
coordinates, so a rotated or shifted copy of a scene got another path (2 m longer or shorter, d
off by mm) and, in a cut-in scene, a collision time 10 ms and a DRAC 0.2 % off.
"""

from __future__ import annotations

import glob
import json
import math
from pathlib import Path

import numpy as np
import pytest

from vlmmpc.data.frenet import build_path


def _rot(deg: float, ox: float = 0.0, oy: float = 0.0):
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return lambda x, y: (c * np.asarray(x) - s * np.asarray(y) + ox, s * np.asarray(x) + c * np.asarray(y) + oy)


@pytest.mark.parametrize("deg,ox,oy", [(37.0, 1e5, 0.0), (123.0, 1e5, 5e4), (0.0, 1e5, 0.0), (211.0, 0.0, 3e3)])
def test_build_path_with_lane_points_is_frame_independent(deg, ox, oy):
    # an ego driving north at x = 22.25, then lane points every metre (as discretize_lane gives)
    ey = np.arange(0.0, 200.0, 4.9)
    ex = np.full_like(ey, 22.25)
    ay = np.arange(ey[-1] + 1.8801, ey[-1] + 120.0, 1.0)
    ahead = np.column_stack([np.full_like(ay, 22.25), ay])
    base = build_path(ex, ey, np.full_like(ey, math.pi / 2), ahead=ahead)
    f = _rot(deg, ox, oy)
    rx, ry = f(ex, ey)
    ax, ay2 = f(ahead[:, 0], ahead[:, 1])
    moved = build_path(rx, ry, np.full_like(ey, math.pi / 2 + math.radians(deg)),
                       ahead=np.column_stack([ax, ay2]))
    assert len(moved.s) == len(base.s)
    assert moved.s[-1] == pytest.approx(base.s[-1], abs=1e-6)
    # the same points in both frames project to the same (s, d)
    probe = np.array([[22.25 + d, y] for y in (5.0, 150.0, 230.0, 290.0) for d in (-3.2, 0.0, 1.7)])
    px, py = f(probe[:, 0], probe[:, 1])
    s0, d0 = base.project(probe)
    s1, d1 = moved.project(np.column_stack([px, py]))
    np.testing.assert_allclose(s1, s0, atol=1e-6)
    np.testing.assert_allclose(d1, d0, atol=1e-6)


def _qmul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return [w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2]


def _rotate_dataset(root: Path, deg: float, ox: float, oy: float) -> None:
    """Rotate every global pose, annotation and map node/lane pose of a nuScenes-format set."""
    th = math.radians(deg)
    f = _rot(deg, ox, oy)
    q = [math.cos(th / 2), 0.0, 0.0, math.sin(th / 2)]
    for table in ("ego_pose", "sample_annotation"):
        p = root / "v1.0-mini" / f"{table}.json"
        rows = json.loads(p.read_text())
        for r in rows:
            x, y = f(*r["translation"][:2])
            r["translation"] = [float(x), float(y)] + r["translation"][2:]
            r["rotation"] = _qmul(q, r["rotation"])
        p.write_text(json.dumps(rows))
    for p in glob.glob(str(root / "maps" / "expansion" / "*.json")):
        m = json.loads(Path(p).read_text())
        for n in m["node"]:
            x, y = f(n["x"], n["y"])
            n["x"], n["y"] = float(x), float(y)
        for arcs in m.get("arcline_path_3", {}).values():
            for a in arcs:
                for k in ("start_pose", "end_pose"):
                    x, y = f(*a[k][:2])
                    a[k] = [float(x), float(y), a[k][2] + th]
        m["canvas_edge"] = [max(n["x"] for n in m["node"]) + 100, max(n["y"] for n in m["node"]) + 100]
        Path(p).write_text(json.dumps(m))


def test_loaded_scenes_are_frame_independent(tmp_path):
    import shutil

    from vlmmpc.data.nuscenes import load_scenes
    from vlmmpc.data.synthetic import generate

    base = tmp_path / "base"
    generate(base, n_scenes=2, seed=11, images=False)
    moved = tmp_path / "moved"
    shutil.copytree(base, moved)
    _rotate_dataset(moved, 37.0, 1e5, 0.0)
    with pytest.warns(UserWarning):  # no camera images
        a = load_scenes(base, use_cache=False)
    with pytest.warns(UserWarning):
        b = load_scenes(moved, use_cache=False)
    assert [s.name for s in a] == [s.name for s in b]
    for sa, sb in zip(a, b):
        assert sb.path.s[-1] == pytest.approx(sa.path.s[-1], abs=1e-6), sa.name
        np.testing.assert_allclose(sb.ego_s, sa.ego_s, atol=1e-6)
        np.testing.assert_allclose(sb.ego_d, sa.ego_d, atol=1e-6)
        for oa, ob in zip(sa.obstacles, sb.obstacles):
            np.testing.assert_allclose(ob.s, oa.s, atol=1e-6)
            np.testing.assert_allclose(ob.d, oa.d, atol=1e-6)
            np.testing.assert_allclose(ob.v, oa.v, atol=1e-6)
        np.testing.assert_allclose(sb.leader_gap, sa.leader_gap, atol=1e-6)
