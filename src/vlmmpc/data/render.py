"""Deterministic synthetic CAM_FRONT renderer for a simple road world (nuScenes-like frames).

Units: metres, radians; global frame x east, y north, z up, ground at z = 0; headings follow
``atan2`` (0 = east, counter-clockwise positive). The camera is the nuScenes CAM_FRONT pinhole
``K`` (1600x900 px) mounted at ``CAM_T`` = (1.70 m forward of the ego rear axle, 0, 1.51 m up),
looking straight ahead: ego (x fwd, y left, z up) maps to camera (x right, y down, z forward),
so the horizon is image row 491.5. Polygons are clipped in camera space against a near plane
(0.5 m), a far plane (150 m) and a widened frustum before projection, so geometry reaching
behind the camera never flips. Drawing is PIL (painter's algorithm, far to near) plus small
numpy maps (ground lighting and bloom at 1/8 resolution, a 1/4-size noise tile). Randomness
(rain streaks, sensor noise) comes only from ``np.random.default_rng(frame.seed)``; per-thing
looks (car colour, building shape) are hashed from the object's own fields or the road
arclength, so they are stable across the frames of a scene.
The output is a pure function of the :class:`RenderFrame`.
"""

from __future__ import annotations

import io
import math
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, ImageChops, ImageDraw, ImageFilter

W, H = 1600, 900
K = np.array([[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]])
CAM_T = (1.70, 0.0, 1.51)
NEAR, FAR = 0.5, 150.0
_FX, _CX, _CY = K[0, 0], K[0, 2], K[1, 2]
_HZ = int(math.ceil(_CY))                       # first image row below the horizon
_PA = np.array([(0, 0, 1), (0, 0, -1), (1, 0, 1.6), (-1, 0, 1.6), (0, 1, 1.6), (0, -1, 1.6)], float)
_PB = np.array([-NEAR, FAR, 0, 0, 0, 0], float)  # clip planes: _PA @ p + _PB >= 0
_SUN = np.array([0.45, 0.3, 0.84]) / np.linalg.norm([0.45, 0.3, 0.84])
_HEAD_COL, _LAMP_COL = np.array([1.0, 0.96, 0.86]), np.array([1.0, 0.78, 0.5])
_ASPHALT, _WHITE, _YELLOW = (92, 92, 96), (222, 222, 215), (215, 175, 45)
_SIDEWALK, _KERB, _GRASS, _GLASS = (138, 134, 126), (170, 168, 160), (84, 98, 70), (30, 36, 46)
_CAR_COLS = [(225, 225, 222), (28, 28, 30), (160, 162, 166), (96, 99, 104), (38, 55, 98),
             (150, 26, 28), (122, 112, 92), (32, 72, 52)]
_FACADES = [(168, 150, 128), (140, 80, 62), (120, 120, 124), (190, 182, 165), (96, 92, 88)]
_CLOTHES = [(40, 40, 48), (30, 45, 80), (120, 30, 30), (200, 200, 196), (70, 90, 60), (150, 120, 80)]
_TL_COLS = {"red": (255, 45, 30), "yellow": (255, 190, 20), "green": (40, 255, 130)}


@dataclass(frozen=True)
class RenderObject:
    category: str          # nuScenes category name, e.g. "vehicle.car", "human.pedestrian.adult"
    x: float               # box centre, global frame (m), z ground = 0
    y: float
    yaw: float             # heading, rad (atan2 convention)
    length: float          # m
    width: float
    height: float
    braking: bool = False  # vehicles: brake lights lit


@dataclass(frozen=True)
class RenderFrame:
    ego_x: float                   # ego rear-axle pose, global (m, rad)
    ego_y: float
    ego_yaw: float
    road_xy: np.ndarray            # (M,2) centreline of the ego's lane, global, dense
    lane_width: float = 3.5
    lanes_left: int = 1            # extra lanes left of the ego lane (e.g. opposing lane)
    lanes_right: int = 0
    crossing_roads: tuple = ()     # (cx, cy, heading, width): perpendicular road at a junction
    crosswalks: tuple = ()         # (N,2) ground polygons, drawn as zebra stripes
    stop_lines: tuple = ()         # (N,2) ground polygons, white
    traffic_lights: tuple = ()     # (x, y, state), state in {"red","yellow","green"}
    objects: tuple = ()            # tuple[RenderObject, ...]
    lighting: str = "day"          # "day" | "dusk" | "night"
    rain: bool = False
    cloudy: bool = False
    street_lights: bool = True
    seed: int = 0


@dataclass(frozen=True)
class _Look:
    sky_top: tuple
    sky_hor: tuple       # also the fog / haze colour
    amb: np.ndarray      # ambient light per channel
    head: float          # ego headlight strength
    lamp: float          # street-lamp strength (0 = off)
    glow: float          # bloom gain
    fog: float           # fog distance, m
    haze: float          # fog fraction at zero distance (low contrast in rain / at dusk)
    noise: float         # sensor noise sigma, grey levels
    wet: bool
    night: bool


def _look(f: RenderFrame) -> _Look:
    mix = lambda a, b, t: tuple(int(round(x * (1 - t) + y * t)) for x, y in zip(a, b))
    # sky top, sky at horizon, ambient, headlight, lamps, bloom, noise, (overcast top, horizon)
    table = {"night": ((4, 5, 10), (16, 18, 30), (0.05, 0.055, 0.07), 0.95, 0.5, 1.0, 4.5,
                       ((9, 9, 12), (30, 28, 32))),
             "dusk": ((58, 48, 100), (238, 142, 78), (0.64, 0.5, 0.42), 0.35, 0.4, 0.7, 2.5,
                      ((80, 72, 84), (150, 120, 105))),
             "day": ((62, 118, 192), (172, 202, 234), (1.0, 1.0, 1.0), 0.0, 0.0, 0.35, 1.5,
                     ((128, 133, 142), (186, 189, 194)))}
    if f.lighting not in table:
        raise ValueError(f"lighting must be day, dusk or night, got {f.lighting!r}")
    top, hor, amb, head, lamp, glow, noise, grey = table[f.lighting]
    amb, fog, haze = np.array(amb), 700.0, 0.12 if f.lighting == "dusk" else 0.0
    if f.rain or f.cloudy:
        t = 0.9 if f.rain else 0.75
        top, hor = mix(top, grey[0], t), mix(hor, grey[1], t)
        if f.rain:
            top, hor = mix(top, (0, 0, 0), 0.22), mix(hor, (0, 0, 0), 0.18)
        amb = amb * (0.7 if f.rain else 0.84) if f.lighting != "night" else amb
        fog, haze = (85.0, 0.14) if f.rain else (300.0, haze)
        head = max(head, 0.12 if f.rain else 0.0)
        glow *= 1.35 if f.rain else 1.0
    return _Look(top, hor, amb, head, lamp, glow, fog, haze, noise, f.rain, f.lighting == "night")


def _clip(pc: np.ndarray) -> np.ndarray:
    """Vectorised Sutherland-Hodgman clip of a camera-space polygon (k,3) against the planes."""
    for a, b in zip(_PA, _PB):
        s = pc @ a + b
        inside = s >= 0
        if inside.all():
            continue
        if not inside.any():
            return pc[:0]
        nxt, sn = np.roll(pc, -1, axis=0), np.roll(s, -1)
        cross = inside != (sn >= 0)
        t = np.where(cross, s / np.where(cross, s - sn, 1.0), 0.0)
        both = np.stack([pc, pc + t[:, None] * (nxt - pc)], axis=1).reshape(-1, 3)
        pc = both[np.stack([inside, cross], axis=1).reshape(-1)]
    return pc


def _proj(pc: np.ndarray) -> np.ndarray:
    return np.stack([_FX * pc[..., 0] / pc[..., 2] + _CX, _FX * pc[..., 1] / pc[..., 2] + _CY], axis=-1)


class _Cam:
    """World -> camera transform of one frame, plus clipped drawing of 3-D polygons."""

    def __init__(self, f: RenderFrame):
        self.c, self.s, self.ex, self.ey = math.cos(f.ego_yaw), math.sin(f.ego_yaw), f.ego_x, f.ego_y
        self.pos = np.array([f.ego_x + CAM_T[0] * self.c, f.ego_y + CAM_T[0] * self.s, CAM_T[2]])

    def ego(self, x, y):
        dx, dy = np.asarray(x) - self.ex, np.asarray(y) - self.ey
        return self.c * dx + self.s * dy, -self.s * dx + self.c * dy

    def to_cam(self, pts) -> np.ndarray:
        p = np.asarray(pts, float)
        xe, ye = self.ego(p[..., 0], p[..., 1])
        z = p[..., 2] if p.shape[-1] == 3 else np.zeros_like(xe)
        return np.stack([-ye, CAM_T[2] - z, xe - CAM_T[0]], axis=-1)

    def polys(self, d: ImageDraw.ImageDraw, polys, fills) -> None:
        """Draw polygons (n,k,3) world (or (n,k,2) on the ground) in order; clip only if needed."""
        pc = self.to_cam(polys)
        if pc.shape[1] < 3:
            return
        ok = pc @ _PA.T + _PB >= 0                          # (n, k, planes)
        full, gone = ok.all(axis=(1, 2)), (~ok).all(axis=1).any(axis=1)
        uv = _proj(np.where(full[:, None, None], pc, 1.0))
        for i, fill in enumerate(fills):
            if full[i]:
                d.polygon(uv[i].ravel().tolist(), fill=fill)
            elif not gone[i]:
                c = _clip(pc[i])
                if len(c) >= 3:
                    d.polygon(_proj(c).ravel().tolist(), fill=fill)

    def poly(self, d, pts, fill) -> None:
        self.polys(d, np.asarray(pts, float)[None], [fill])

    def project(self, pts):
        """(uv (n,2), depth (n,), valid (n,)) of world points (n,3)."""
        pc = self.to_cam(pts)
        valid = (pc[:, 2] > NEAR) & (pc[:, 2] < FAR)
        return _proj(np.where(valid[:, None], pc, 1.0)), pc[:, 2], valid


def project_points(frame: RenderFrame, pts_xyz) -> tuple[np.ndarray, np.ndarray]:
    """Project global points (N,3) to pixels: ``uv`` (N,2), NaN where not ``valid`` (N,), i.e.
    outside the near/far depth range (image bounds are not checked)."""
    uv, _, valid = _Cam(frame).project(np.asarray(pts_xyz, float).reshape(-1, 3))
    uv[~valid] = np.nan
    return uv, valid


def _headlight(xe, ye, strength: float):
    r = np.asarray(xe, float) - 3.8
    beam = np.exp(-(np.arctan2(ye, np.maximum(r, 0.5)) / 0.33) ** 2)
    return strength * beam * np.clip(r / 4.0, 0.0, 1.0) / (1.0 + (np.maximum(r, 0) / 24.0) ** 2)


def _pool(lamps_e: np.ndarray, xe, ye, strength: float):
    d2 = (np.asarray(xe)[..., None] - lamps_e[:, 0]) ** 2 + (np.asarray(ye)[..., None] - lamps_e[:, 1]) ** 2
    return strength * np.exp(-d2 / (2 * 5.5 ** 2)).sum(axis=-1)


def _scale(col, k) -> tuple:
    return tuple(int(min(255.0, max(0.0, c * kk))) for c, kk in zip(col, np.broadcast_to(k, 3)))


def _fog(col, dist: float, look: _Look) -> tuple:
    f = 1.0 - (1.0 - look.haze) * math.exp(-dist / look.fog)
    return tuple(int(c * (1 - f) + h * f) for c, h in zip(col, look.sky_hor))


# ----------------------------------------------------------------------------- ground
def _road(f: RenderFrame):
    """Centreline resampled every 1 m of arclength from 15 m behind to 170 m ahead of the ego:
    (arclength from road_xy[0], points, left normals), or None."""
    xy = np.asarray(f.road_xy, float).reshape(-1, 2)
    seg = np.hypot(*np.diff(xy, axis=0).T) if len(xy) > 1 else np.zeros(0)
    xy, seg = xy[np.r_[True, seg > 1e-6]] if len(xy) else xy, seg[seg > 1e-6]
    if len(xy) < 2:
        return None
    s = np.r_[0.0, np.cumsum(seg)]
    s0 = s[np.argmin(np.hypot(xy[:, 0] - f.ego_x, xy[:, 1] - f.ego_y))]
    g = np.arange(max(0.0, math.floor(s0) - 15.0), min(s[-1], s0 + 170.0) + 1e-9, 1.0)
    if len(g) < 2:
        return None
    p = np.stack([np.interp(g, s, xy[:, 0]), np.interp(g, s, xy[:, 1])], axis=1)
    t = np.gradient(p, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    return g, p, np.stack([-t[:, 1], t[:, 0]], axis=1)


def _edges(f: RenderFrame):
    return f.lane_width * (f.lanes_left + 0.5), -f.lane_width * (f.lanes_right + 0.5)


def _in_cross(f: RenderFrame, pts: np.ndarray, margin: float = 0.0) -> np.ndarray:
    m = np.zeros(len(pts), bool)
    for cx, cy, hd, wd in f.crossing_roads:
        dx, dy = pts[:, 0] - cx, pts[:, 1] - cy
        m |= (np.abs(-dx * math.sin(hd) + dy * math.cos(hd)) < wd / 2 + margin) & \
             (np.abs(dx * math.cos(hd) + dy * math.sin(hd)) < 120.0)
    return m


def _band(cx, cy, hd, d0, d1, half_len=120.0):
    c, s = math.cos(hd), math.sin(hd)
    return np.array([(cx + a * c - b * s, cy + a * s + b * c)
                     for a, b in ((-half_len, d0), (half_len, d0), (half_len, d1), (-half_len, d1))])


def _strips(cam, d, p, n, mask, d0, d1, fill):
    """Ground strips between lateral offsets d0..d1 over each run of True in ``mask``."""
    edges = np.flatnonzero(np.diff(np.r_[0, mask.astype(np.int8), 0]))
    for a, b in zip(edges[::2], edges[1::2]):
        if b - a >= 2:
            cam.poly(d, np.r_[p[a:b] + n[a:b] * d0, (p[a:b] + n[a:b] * d1)[::-1]], fill)


def _footprint(o: RenderObject, grow: float = 0.0):
    c, s = math.cos(o.yaw), math.sin(o.yaw)
    hl, hw = o.length / 2 + grow, o.width / 2 + grow
    return np.array([(o.x + a * c - b * s, o.y + a * s + b * c)
                     for a, b in ((hl, hw), (hl, -hw), (-hl, -hw), (-hl, hw))])


def _draw_ground(img, cam, f: RenderFrame, road, look: _Look):
    d = ImageDraw.Draw(img)
    dl, dr = _edges(f)
    if road is not None:
        g, p, n = road
        on = np.ones(len(g), bool)
        for a, b, col in ((dl, dl + 3.2, _SIDEWALK), (dr - 3.2, dr, _SIDEWALK),
                          (dl, dl + 0.25, _KERB), (dr - 0.25, dr, _KERB)):
            _strips(cam, d, p, n, on, a, b, col)
    for cx, cy, hd, wd in f.crossing_roads:
        bands = [(wd / 2, wd / 2 + 3.2), (-wd / 2 - 3.2, -wd / 2), (-wd / 2, wd / 2)]
        cam.polys(d, np.stack([_band(cx, cy, hd, a, b) for a, b in bands]), [_SIDEWALK, _SIDEWALK, _ASPHALT])
    if road is not None:
        _strips(cam, d, p, n, on, dr, dl, _ASPHALT)
        free = ~_in_cross(f, p)
        dash = free & ((g % 9.0) <= 3.0)
        for k in range(-f.lanes_right, f.lanes_left):
            off = f.lane_width * (k + 0.5)
            if k == 0:      # centre of a two-way road: double solid yellow
                for o in (off - 0.11, off + 0.11):
                    _strips(cam, d, p, n, free, o - 0.06, o + 0.06, _YELLOW)
            else:
                _strips(cam, d, p, n, dash, off - 0.075, off + 0.075, _WHITE)
        for off in (dl - 0.3, dr + 0.3):
            _strips(cam, d, p, n, free, off - 0.075, off + 0.075, _WHITE)
    for poly in f.stop_lines:
        cam.poly(d, np.asarray(poly, float)[:, :2], _WHITE)
    for poly in f.crosswalks:
        _zebra(img, cam, np.asarray(poly, float)[:, :2])
    for o in f.objects:       # contact shadows
        if o.category.startswith(("vehicle.", "human.")):
            cam.poly(d, _footprint(o, 0.05), (20, 20, 22) if look.night else (40, 40, 42))


def _zebra(img, cam, poly):
    """Zebra bars (0.5 m on, 0.5 m off along the polygon's long axis), masked by the polygon."""
    area = Image.new("L", (W, H))
    cam.poly(ImageDraw.Draw(area), poly, 255)
    box = area.getbbox()
    if box is None:
        return
    c = poly.mean(axis=0)
    ax = np.linalg.svd(poly - c)[2]
    pa, pb = (poly - c) @ ax[0], (poly - c) @ ax[1]
    ts = np.arange(pa.min() + 0.25, pa.max() - 0.25, 1.0)
    if not len(ts):
        return
    b0, b1 = pb.min(), pb.max()
    bars = np.array([[c + a * ax[0] + b * ax[1] for a, b in ((t, b0), (t + 0.5, b0), (t + 0.5, b1), (t, b1))]
                     for t in ts])
    mask = Image.new("L", (W, H))
    cam.polys(ImageDraw.Draw(mask), bars, [255] * len(bars))
    img.paste(_WHITE, box, mask=ImageChops.multiply(mask.crop(box), area.crop(box)))


def _light_ground(img: Image.Image, look: _Look, lamps_e: np.ndarray) -> None:
    """Ground rows (below the horizon): times ambient + headlight + lamp pools and (1 - fog), plus
    fog colour and, when wet, a grazing-angle sky sheen; maps at 1/8 resolution, in place."""
    size = (W, H - _HZ)
    col = lambda a: Image.fromarray(np.clip(np.round(a), 0, 255).astype(np.uint8)[:, None]).resize(
        size, Image.NEAREST)                                        # one colour per image row
    fog_at = lambda dv: 1.0 - (1.0 - look.haze) * np.exp(-_FX * CAM_T[2] / dv / look.fog)
    amb = look.amb * (0.7 if look.wet else 1.0)
    rows = np.arange(_HZ, H) + 0.5 - _CY
    if look.head or (look.lamp and len(lamps_e)):
        v = 8.0 * np.arange((H - _HZ + 7) // 8) + 4.0 + _HZ - _CY
        u = 8.0 * np.arange(W // 8) + 4.0
        zc = _FX * CAM_T[2] / v
        xe = np.broadcast_to((zc + CAM_T[0])[:, None], (len(v), len(u)))
        ye = -(u[None, :] - _CX) * zc[:, None] / _FX
        lit = amb + _headlight(xe, ye, look.head)[..., None] * _HEAD_COL
        if look.lamp and len(lamps_e):
            lit = lit + _pool(lamps_e, xe, ye, look.lamp)[..., None] * _LAMP_COL
        lit = np.clip(lit, 0, 1) * (1 - fog_at(v))[:, None, None] * 255
        m = Image.fromarray(np.round(lit).astype(np.uint8)).resize(size, Image.BILINEAR)
    else:
        m = col((1 - fog_at(rows))[:, None] * np.clip(amb, 0, 1) * 255)
    fog = fog_at(rows)[:, None]
    sheen = (1 - fog) * np.exp(-rows / 70.0)[:, None] * 0.4 if look.wet else 0.0
    add = (fog + sheen) * np.array(look.sky_hor)
    img.paste(ImageChops.add(ImageChops.multiply(img.crop((0, _HZ, W, H)), m), col(add)), (0, _HZ))


# ----------------------------------------------------------------------------- solid things
def _cuboid(x, y, yaw, l, w, z0, z1):
    """Faces (name, corners (4,3): bottom-left, bottom-right, top-right, top-left seen from
    outside, outward normal) of an oriented box."""
    c, s = math.cos(yaw), math.sin(yaw)
    P = lambda a, b, z: (x + a * c - b * s, y + a * s + b * c, z)
    hl, hw = l / 2, w / 2
    quad = lambda a0, b0, a1, b1: np.array([P(a0, b0, z0), P(a1, b1, z0), P(a1, b1, z1), P(a0, b0, z1)])
    return [("rear", quad(-hl, hw, -hl, -hw), (-c, -s, 0.0)), ("front", quad(hl, -hw, hl, hw), (c, s, 0.0)),
            ("left", quad(hl, hw, -hl, hw), (-s, c, 0.0)), ("right", quad(-hl, -hw, hl, -hw), (s, -c, 0.0)),
            ("top", np.array([P(-hl, hw, z1), P(-hl, -hw, z1), P(hl, -hw, z1), P(hl, hw, z1)]),
             (0.0, 0.0, 1.0))]


def _sub(q, s0, s1, t0, t1):
    """Sub-rectangle of a face quad in its (s along, t up) parameters."""
    at = lambda s, t: (1 - t) * ((1 - s) * q[0] + s * q[1]) + t * ((1 - s) * q[3] + s * q[2])
    return np.array([at(s0, t0), at(s1, t0), at(s1, t1), at(s0, t1)])


class _Painter:
    """Draws solid things onto the frame; collects emissive lights for the bloom pass."""

    def __init__(self, img, cam: _Cam, look: _Look, lamps_e):
        self.d, self.cam, self.look, self.lamps_e, self.glows = ImageDraw.Draw(img), cam, look, lamps_e, []

    def light(self, x, y, normal) -> np.ndarray:
        n, look = np.asarray(normal), self.look
        xe, ye = self.cam.ego(x, y)
        to_cam = np.array([self.cam.pos[0] - x, self.cam.pos[1] - y, 0.0])
        facing = max(0.0, float(n @ to_cam) / (np.linalg.norm(to_cam) + 1e-9))
        lit = look.amb * (0.6 + 0.4 * max(0.0, float(n @ _SUN)))
        lit = lit + _HEAD_COL * float(_headlight(xe, ye, look.head)) * (0.15 + 0.4 * facing)
        if look.lamp and len(self.lamps_e):
            lit = lit + _LAMP_COL * float(_pool(self.lamps_e, xe, ye, look.lamp)) * 0.5
        return lit

    def dist(self, x, y):
        return math.hypot(x - self.cam.pos[0], y - self.cam.pos[1])

    def box(self, x, y, yaw, l, w, z0, z1, col, deco=None):
        """Shaded visible faces of a box. ``deco(face_name, quad)`` yields face details
        (quad, colour, glow): glow None = shaded like the face, else emissive (strength, radius)."""
        dist, quads, fills = self.dist(x, y), [], []
        for name, q, n in _cuboid(x, y, yaw, l, w, z0, z1):
            centre = q.mean(axis=0)
            if np.dot(n, self.cam.pos - centre) <= 0:
                continue
            lit = self.light(centre[0], centre[1], n)
            quads.append(q)
            fills.append(_fog(_scale(col, lit), dist, self.look))
            for dq, dc, glow in (deco(name, q) if deco else ()):
                quads.append(dq)
                if glow is None:
                    fills.append(_fog(_scale(dc, lit), dist, self.look))
                else:
                    fills.append(_fog(dc, dist * 0.3, self.look))
                    if glow[0] > 0:
                        self.glows.append((dq.mean(axis=0), dc, glow[1], glow[0], fills[-1]))
        if quads:
            self.cam.polys(self.d, np.stack(quads), fills)

    def billboard(self, x, y, z0, z1, half_w):
        dx, dy = x - self.cam.pos[0], y - self.cam.pos[1]
        r = math.hypot(dx, dy) + 1e-9
        px, py = -dy / r * half_w, dx / r * half_w
        return np.array([(x + px, y + py, z0), (x - px, y - py, z0),
                         (x - px, y - py, z1), (x + px, y + py, z1)])

    def disc(self, x, y, z, radius, col, glow=None):
        (uv,), (zc,), (ok,) = self.cam.project(np.array([[x, y, z]]))
        if ok:
            r = max(1.5, _FX * radius / zc)
            self.d.ellipse([uv[0] - r, uv[1] - r, uv[0] + r, uv[1] + r], fill=col)
            if glow:
                self.glows.append((np.array([x, y, z]), col, glow[1], glow[0], col))


def _hash(*vals) -> int:
    return zlib.crc32(repr(tuple(round(v, 2) if isinstance(v, float) else v for v in vals)).encode())


def _vehicle(pt: _Painter, o: RenderObject):
    cat, lights_on = o.category, pt.look.lamp > 0
    col = _CAR_COLS[_hash(cat, o.length, o.width, o.height) % len(_CAR_COLS)]
    tail = (1.0, 0.25) if o.braking else ((0.35, 0.2) if lights_on else None)
    tail_col = (255, 40, 35) if o.braking else ((200, 30, 30) if lights_on else (120, 18, 18))
    head_col = (255, 246, 215) if lights_on else (205, 205, 200)
    c, s = math.cos(o.yaw), math.sin(o.yaw)
    if cat.startswith(("vehicle.bicycle", "vehicle.motorcycle")):
        pt.box(o.x, o.y, o.yaw, o.length, max(o.width, 0.3) * 0.5, 0.0, o.height * 0.6, (35, 35, 38))
        pt.box(o.x, o.y, o.yaw, 0.45, 0.45, o.height * 0.45, o.height, _CLOTHES[_hash(o.x) % 6])
        return

    def deco(parts, zb, win=None):
        """Face details of a box of height zb: wheels, bumper, tail/head lights, glass."""
        zb = max(zb, 0.05)

        def f(name, q):
            if name in ("left", "right") and "wheels" in parts:
                for s0 in (0.1, 0.72):
                    yield _sub(q, s0, s0 + 0.18, 0.0, min(1.0, 0.7 / zb)), (18, 18, 18), None
            if name == "rear" and "rear" in parts:
                yield _sub(q, 0.04, 0.96, 0.0, min(1.0, 0.25 / zb)), (30, 30, 32), None
                for s0 in (0.03, 0.8):
                    yield _sub(q, s0, s0 + 0.17, 0.65 / zb, 0.85 / zb), tail_col, tail or (0, 0)
            if name == "front" and "front" in parts:
                for s0 in (0.04, 0.78):
                    yield _sub(q, s0, s0 + 0.18, 0.6 / zb, 0.8 / zb), head_col, (0.9 * lights_on, 0.3)
            if win and name in win:
                yield _sub(q, *win[name]), _GLASS, None
        return f

    if cat.startswith("vehicle.bus"):
        band = (0.04, 0.96, 0.5, 0.85)
        win = {"left": band, "right": band, "front": (0.06, 0.94, 0.35, 0.9)}
        pt.box(o.x, o.y, o.yaw, o.length, o.width, 0.0, o.height, (215, 185, 60),
               deco(("wheels", "rear", "front"), o.height, win))
    elif cat.startswith(("vehicle.truck", "vehicle.trailer", "vehicle.constr")):
        cab = min(2.4, 0.3 * o.length)
        cab_win = {k: (0.08, 0.92, 0.55, 0.9) for k in ("left", "right", "front")}
        hc = 0.75 * o.height
        parts = [(-cab / 2, o.length - cab, o.height, deco(("wheels", "rear"), o.height), (200, 198, 190)),
                 (o.length / 2 - cab / 2, cab, hc, deco(("wheels", "front"), hc, cab_win), col)]
        for a, ln, h, dc, cc in sorted(parts, key=lambda q: -pt.dist(o.x + q[0] * c, o.y + q[0] * s)):
            pt.box(o.x + a * c, o.y + a * s, o.yaw, ln, o.width, 0.0, h, cc, dc)
    else:   # car-like: body, then a narrower glass cabin on top (the camera is above the body top)
        zb, off = 0.58 * o.height, -0.06 * o.length
        pt.box(o.x, o.y, o.yaw, o.length, o.width, 0.0, zb, col, deco(("wheels", "rear", "front"), zb))
        win = {k: (0.07, 0.93, 0.08, 0.9) for k in ("left", "right", "front", "rear")}
        pt.box(o.x + off * c, o.y + off * s, o.yaw, 0.52 * o.length, 0.9 * o.width, zb, o.height, col,
               deco((), zb, win))


def _pedestrian(pt: _Painter, o: RenderObject):
    h, k = o.height, _hash(o.category, o.length, o.width, o.height)
    w, l = max(0.3, o.width) * 0.75, max(0.25, o.length) * 0.6
    pt.box(o.x, o.y, o.yaw, l, w * 0.8, 0.0, 0.47 * h, _CLOTHES[k % 6])
    pt.box(o.x, o.y, o.yaw, l, w, 0.47 * h, h - 0.23, _CLOTHES[(k // 7 + 3) % 6])
    skin = _fog(_scale((196, 150, 120), pt.light(o.x, o.y, (0, 0, 1))), pt.dist(o.x, o.y), pt.look)
    pt.disc(o.x, o.y, h - 0.11, 0.11, skin)


def _traffic_light(pt: _Painter, x, y, state):
    lit, dist = pt.light(x, y, (0, 0, 1)), pt.dist(x, y)
    pt.cam.polys(pt.d, np.stack([pt.billboard(x, y, 0.0, 4.3, 0.07), pt.billboard(x, y, 4.25, 5.35, 0.19)]),
                 [_fog(_scale(c, lit), dist, pt.look) for c in ((70, 72, 74), (28, 30, 26))])
    for i, name in enumerate(("red", "yellow", "green")):
        on = name == state
        col = _TL_COLS[name] if on else _fog(_scale(_TL_COLS[name], 0.18 * lit), dist, pt.look)
        pt.disc(x, y, 5.15 - 0.36 * i, 0.12, col, (1.4, 0.5) if on else None)


def _street_lamp(pt: _Painter, x, y, hx, hy):
    lit, dist = pt.light(x, y, (0, 0, 1)), pt.dist(x, y)
    grey = _fog(_scale((90, 92, 96), lit), dist, pt.look)
    pt.cam.poly(pt.d, pt.billboard(x, y, 0.0, 8.0, 0.09), grey)
    uv, zc, ok = pt.cam.project(np.array([[x, y, 7.9], [hx, hy, 7.9]]))
    if ok.all():
        pt.d.line([tuple(uv[0]), tuple(uv[1])], fill=grey, width=max(1, int(_FX * 0.12 / zc.min())))
    head = pt.billboard(hx, hy, 7.75, 7.95, 0.35)
    col = (255, 214, 150) if pt.look.lamp else (150, 150, 140)
    fill = _fog(col, dist * 0.3, pt.look)
    pt.cam.poly(pt.d, head, fill)
    if pt.look.lamp:
        pt.glows.append((head.mean(axis=0), col, 0.9, pt.look.lamp * 1.3, fill))


def _lamps(f: RenderFrame, road):
    """(pole x, y, head x, y) of street lamps: left edge every 30 m, right edge offset 15 m."""
    if road is None or not f.street_lights:
        return []
    g, p, n = road
    out = []
    for side, edge, phase in ((1, _edges(f)[0], 0.0), (-1, _edges(f)[1], 15.0)):
        for i in np.flatnonzero(((g - phase) % 30.0) < 0.5):
            pole, head = p[i] + n[i] * (edge + side * 0.8), p[i] + n[i] * (edge - side * 1.2)
            if not _in_cross(f, pole[None], 1.0)[0]:
                out.append((*pole, *head))
    return out


def _buildings(pt: _Painter, f: RenderFrame, road):
    """Road-side blocks, one per 22 m arclength slot and side, shaped by a hash of the slot and of
    the (rounded) first centreline point, so each road gets its own street."""
    if road is None:
        return
    g, p, n = road
    dl, dr = _edges(f)
    base = _hash(*(int(round(v)) for v in np.asarray(f.road_xy, float).reshape(-1, 2)[0]))
    todo = []
    for k in range(int(g[0] // 22), int(g[-1] // 22) + 1):
        for side in (1, -1):
            r = np.random.default_rng([base, k, side + 1, 17])
            length, depth, height = r.uniform(12, 20), r.uniform(8, 14), r.uniform(6, 24)
            fac, gap = r.integers(len(_FACADES)), r.random()
            j = int(round((k + 0.5) * 22 - g[0]))
            if gap < 0.15 or not 0 <= j < len(g):
                continue
            cx, cy = p[j] + n[j] * ((dl + 4.2 + depth / 2) if side > 0 else (dr - 4.2 - depth / 2))
            if not _in_cross(f, np.array([[cx, cy]]), 3.5 + length / 2)[0]:
                yaw = math.atan2(n[j][0], -n[j][1])
                todo.append((pt.dist(cx, cy), cx, cy, yaw, length, depth, height, fac, k, side))
    for _, cx, cy, yaw, length, depth, height, fac, k, side in sorted(todo, reverse=True):
        rw = np.random.default_rng([base, k, side + 1, 29])
        lit_p = (0.4 if pt.look.night else 0.2) if pt.look.lamp else 0.0

        def deco(name, q, height=height, rw=rw, lit_p=lit_p):
            if name == "top":
                return
            for fl in range(max(1, int(height / 3.4))):
                t0, t1 = (fl * 3.4 + 1.0) / height, (fl * 3.4 + 2.5) / height
                yield _sub(q, 0.05, 0.95, t0, t1), (58, 66, 80), None
                if rw.random() < lit_p:
                    s0 = rw.uniform(0.05, 0.75)
                    yield _sub(q, s0, s0 + 0.15, t0, t1), (175, 140, 90), (0.0, 0.0)

        pt.box(cx, cy, yaw, length, depth, 0.0, height, _FACADES[fac], deco)


# ----------------------------------------------------------------------------- compositing
def _background(look: _Look) -> Image.Image:
    t = (np.arange(_HZ) / max(1, _HZ - 1))[:, None] ** 0.8
    sky = np.array(look.sky_top) * (1 - t) + np.array(look.sky_hor) * t
    col = np.concatenate([sky, np.tile(_GRASS, (H - _HZ, 1))]).astype(np.uint8)
    return Image.fromarray(col[:, None, :]).resize((W, H), Image.NEAREST)


def _bloom(img: Image.Image, pt: _Painter, glows, s: int = 8) -> Image.Image:
    """Add blurred halos (and, when wet, vertical road reflections) of the visible lights, drawn
    at 1/s resolution and upsampled box by box (overlapping boxes merged)."""
    if not glows:
        return img
    pos = np.array([g[0] for g in glows])
    uv, zc, _ = pt.cam.project(pos)
    gr = pt.cam.project(pos * [1, 1, 0])[0]
    mir = pt.cam.project(pos * [1, 1, -1])
    g = Image.new("RGB", (W // s, H // s))
    gd, boxes = ImageDraw.Draw(g), []
    for i, (_, col, radius, strength, _) in enumerate(glows):
        u, v = uv[i] / s
        c = _scale(col, strength * pt.look.glow * (1.0 - min(0.8, zc[i] / FAR)))
        r = 0.5 + _FX * radius / zc[i] / s
        box = [u - r, v - r, u + r, v + r]
        gd.ellipse(box, fill=c)
        if pt.look.wet and mir[2][i]:
            box[3] = mir[0][i, 1] / s + r
            gd.ellipse([u - r * 0.5, gr[i, 1] / s, u + r * 0.5, box[3]], fill=_scale(c, 0.4))
        boxes.append([max(0, int(box[0]) - 5), max(0, int(box[1]) - 5),
                      min(W // s, int(box[2]) + 6), min(H // s, int(box[3]) + 6)])
    g = g.filter(ImageFilter.GaussianBlur(10.0 / s))
    merged = []             # pairwise disjoint boxes, so no pixel gets its halo twice
    for b in (b for b in boxes if b[0] < b[2] and b[1] < b[3]):
        hit = True
        while hit:
            hit = next((m for m in merged if m[0] < b[2] and b[0] < m[2] and m[1] < b[3] and b[1] < m[3]),
                       None)
            if hit:
                merged.remove(hit)
                b = [min(b[0], hit[0]), min(b[1], hit[1]), max(b[2], hit[2]), max(b[3], hit[3])]
        merged.append(b)
    for b in merged:
        full = tuple(s * x for x in b)
        up = g.crop(tuple(b)).resize((full[2] - full[0], full[3] - full[1]), Image.BILINEAR)
        img.paste(ImageChops.add(img.crop(full), up), full[:2])
    return img


def _visible_glows(img: Image.Image, pt: _Painter):
    """Lights whose centre pixel still shows their own colour (not hidden by nearer things)."""
    if not pt.glows:
        return []
    uv, _, valid = pt.cam.project(np.array([g[0] for g in pt.glows]))
    out = []
    for (u, v), ok, gl in zip(uv, valid, pt.glows):
        if ok and 0 <= u < W and 0 <= v < H:
            if max(abs(a - b) for a, b in zip(img.getpixel((int(u), int(v))), gl[4])) <= 40:
                out.append(gl)
    return out


def _grain(f: RenderFrame, look: _Look, rng: np.random.Generator) -> Image.Image:
    """Image to add with offset -128: sensor noise (a 400x225 tile repeated 4x4) plus, in rain,
    ~1200 short slanted light streaks (1-2 px wide)."""
    tile = rng.standard_normal((H // 4, W // 4, 3), dtype=np.float32) * look.noise + 128.5
    g = np.tile(np.clip(tile, 0, 255).astype(np.uint8), (4, 4, 1))
    if f.rain:
        n, k = 1200, 32
        x0, y0 = rng.uniform(-80, W, n), rng.uniform(-60, H, n)
        ln, ang = rng.uniform(14, 42, n), rng.normal(0.22, 0.05) + rng.normal(0, 0.03, n)
        alpha, wide = rng.uniform(0.22, 0.55, n), rng.random(n) < 0.4
        t = np.linspace(0, 1, k)[None, :] * ln[:, None]
        xs = (x0[:, None] + t * np.sin(ang)[:, None]).astype(np.int64)
        ys = (y0[:, None] + t * np.cos(ang)[:, None]).astype(np.int64)
        xs, ys = np.r_[xs.ravel(), xs[wide].ravel() + 1], np.r_[ys.ravel(), ys[wide].ravel()]  # 2 px wide
        a = np.r_[np.repeat(alpha, k), np.repeat(alpha[wide], k)]
        ok = (xs >= 0) & (xs < W) & (ys >= 0) & (ys < H)
        idx = ys[ok] * W + xs[ok]
        streak = np.array((212, 216, 224) if not look.night else (120, 122, 132)) - np.array(look.sky_hor)
        flat = g.reshape(-1, 3)
        flat[idx] = np.minimum(flat[idx] + a[ok, None] * np.clip(streak, 40, 110), 255).astype(np.uint8)
    return Image.fromarray(g)


def render_cam_front(frame: RenderFrame) -> Image.Image:
    """Render the CAM_FRONT view of ``frame`` as a 1600x900 RGB image."""
    look, cam = _look(frame), _Cam(frame)
    rng = np.random.default_rng(frame.seed)
    road = _road(frame)
    lamps = _lamps(frame, road)
    lamps_e = np.array([cam.ego(hx, hy) for _, _, hx, hy in lamps]).reshape(-1, 2)
    img = _background(look)
    _draw_ground(img, cam, frame, road, look)
    _light_ground(img, look, lamps_e)
    pt = _Painter(img, cam, look, lamps_e)
    _buildings(pt, frame, road)
    items = [(pt.dist(o.x, o.y), 0, i) for i, o in enumerate(frame.objects)]
    items += [(pt.dist(x, y), 1, i) for i, (x, y, _) in enumerate(frame.traffic_lights)]
    items += [(pt.dist(x, y), 2, i) for i, (x, y, _, _) in enumerate(lamps)]
    for _, kind, i in sorted(items, reverse=True):        # painter's algorithm: far to near
        if kind == 0:
            o = frame.objects[i]
            if o.category.startswith("vehicle."):
                _vehicle(pt, o)
            elif o.category.startswith("human."):
                _pedestrian(pt, o)
            else:
                pt.box(o.x, o.y, o.yaw, o.length, o.width, 0.0, o.height,
                       (230, 110, 30) if "cone" in o.category else (175, 175, 170))
        elif kind == 1:
            _traffic_light(pt, *frame.traffic_lights[i])
        else:
            _street_lamp(pt, *lamps[i])
    glows = _visible_glows(img, pt)
    if frame.rain:      # wet lens / spray: slight blur
        img = Image.blend(img, ImageChops.offset(img, 1, 1), 0.5)
    img = _bloom(img, pt, glows)
    return ImageChops.add(img, _grain(frame, look, rng), 1.0, -128)


def save_jpeg(img: Image.Image, path) -> None:
    """Write ``img`` as a quality-85 JPEG (deterministic bytes); creates parent directories."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    img.convert("RGB").save(buf, format="JPEG", quality=85, subsampling=2, optimize=False)
    path.write_bytes(buf.getvalue())
