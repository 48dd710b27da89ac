"""Deterministic synthetic CAM_FRONT renderer for a simple road world (nuScenes-like frames).

Units: metres, radians, global frame with x east, y north, z up (ground at z = 0); headings
follow ``atan2`` (0 = east, counter-clockwise positive). The camera is the nuScenes CAM_FRONT
pinhole ``K`` (1600x900 px), mounted ``CAM_T`` = 1.70 m forward of the ego rear axle, 0 m
lateral, 1.51 m up, looking straight ahead: ego (x fwd, y left, z up) maps to camera
(x right, y down, z forward). Polygons are clipped in camera space against a near plane
(0.5 m), a far plane (150 m) and a widened view frustum before projection, so geometry that
reaches behind the camera never flips. Drawing is PIL (polygons, lines) plus a few numpy maps
(ground lighting, noise) at reduced resolution; randomness (rain streaks, sensor noise) comes
only from ``np.random.default_rng(frame.seed)``; per-object looks (car colour, building shape)
are hashed from the object's own fields or the road arclength, so they are stable across
frames. The output is a pure function of the :class:`RenderFrame`.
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
_HZ = int(math.ceil(_CY))                     # first image row below the horizon
_FR = 1.6                                     # frustum clip slope (|x|, |y| <= 1.6 z)
_PLANES = [(np.array(a, float), b) for a, b in (
    ((0, 0, 1), -NEAR), ((0, 0, -1), FAR), ((1, 0, _FR), 0.0), ((-1, 0, _FR), 0.0),
    ((0, 1, _FR), 0.0), ((0, -1, _FR), 0.0))]
_SUN = np.array([0.45, 0.3, 0.84]) / np.linalg.norm([0.45, 0.3, 0.84])
_HEAD_COL = np.array([1.0, 0.96, 0.86])
_LAMP_COL = np.array([1.0, 0.78, 0.5])
_ASPHALT, _WHITE, _YELLOW = (92, 92, 96), (222, 222, 215), (215, 175, 45)
_SIDEWALK, _KERB, _GRASS = (138, 134, 126), (170, 168, 160), (84, 98, 70)
_CAR_COLS = [(225, 225, 222), (28, 28, 30), (160, 162, 166), (96, 99, 104), (38, 55, 98),
             (150, 26, 28), (122, 112, 92), (32, 72, 52)]
_FACADES = [(168, 150, 128), (140, 80, 62), (120, 120, 124), (190, 182, 165), (96, 92, 88)]
_CLOTHES = [(40, 40, 48), (30, 45, 80), (120, 30, 30), (200, 200, 196), (70, 90, 60), (150, 120, 80)]
_TL_COLS = {"red": (255, 45, 30), "yellow": (255, 190, 20), "green": (40, 255, 130)}


@dataclass(frozen=True)
class RenderObject:
    category: str        # nuScenes category name, e.g. "vehicle.car", "human.pedestrian.adult"
    x: float
    y: float             # box centre, global frame (m), z ground = 0
    yaw: float           # heading, rad (atan2 convention)
    length: float
    width: float
    height: float        # m
    braking: bool = False  # vehicles: brake lights lit


@dataclass(frozen=True)
class RenderFrame:
    ego_x: float
    ego_y: float
    ego_yaw: float                 # ego rear-axle pose, global (m, rad)
    road_xy: np.ndarray            # (M,2) centreline of the ego's lane, global, dense
    lane_width: float = 3.5
    lanes_left: int = 1            # extra lanes left of the ego lane (e.g. opposing lane)
    lanes_right: int = 0
    crossing_roads: tuple = ()     # (cx, cy, heading, width) perpendicular roads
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
    sky_hor: tuple
    amb: np.ndarray      # ambient light multiplier per channel
    head: float          # ego headlight strength
    lamp: float          # street-lamp strength (0 = off)
    glow: float          # bloom gain of emissive lights
    fog: float           # fog distance, m
    noise: float         # sensor noise sigma, grey levels
    wet: bool
    night: bool


def _look(f: RenderFrame) -> _Look:
    mix = lambda a, b, t: tuple(int(round(x * (1 - t) + y * t)) for x, y in zip(a, b))
    if f.lighting == "night":
        top, hor, amb, head, lamp, glow, noise = (4, 5, 10), (16, 18, 30), (0.06, 0.065, 0.085), 0.95, 0.85, 1.0, 4.5
        grey = ((9, 9, 12), (30, 28, 32))
    elif f.lighting == "dusk":
        top, hor, amb, head, lamp, glow, noise = (58, 48, 100), (238, 142, 78), (0.64, 0.5, 0.42), 0.35, 0.4, 0.7, 2.5
        grey = ((80, 72, 84), (150, 120, 105))
    elif f.lighting == "day":
        top, hor, amb, head, lamp, glow, noise = (62, 118, 192), (172, 202, 234), (1.0, 1.0, 1.0), 0.0, 0.0, 0.35, 1.5
        grey = ((128, 133, 142), (186, 189, 194))
    else:
        raise ValueError(f"lighting must be day, dusk or night, got {f.lighting!r}")
    amb, fog = np.array(amb), 700.0
    if f.rain or f.cloudy:
        t = 0.9 if f.rain else 0.75
        top, hor = mix(top, grey[0], t), mix(hor, grey[1], t)
        if f.rain:
            top, hor = mix(top, (0, 0, 0), 0.22), mix(hor, (0, 0, 0), 0.18)
        amb = amb * (0.7 if f.rain else 0.84) if f.lighting != "night" else amb
        fog = 85.0 if f.rain else 300.0
        head = max(head, 0.12 if f.rain else 0.0)
        glow *= 1.35 if f.rain else 1.0
    return _Look(top, hor, amb, head, lamp, glow, fog, noise, f.rain, f.lighting == "night")


class _Cam:
    """World -> camera transform of one frame, plus clipped drawing of 3-D polygons."""

    def __init__(self, f: RenderFrame):
        self.c, self.s = math.cos(f.ego_yaw), math.sin(f.ego_yaw)
        self.ex, self.ey = f.ego_x, f.ego_y
        self.pos = (f.ego_x + CAM_T[0] * self.c, f.ego_y + CAM_T[0] * self.s, CAM_T[2])

    def ego(self, x, y):
        dx, dy = np.asarray(x) - self.ex, np.asarray(y) - self.ey
        return self.c * dx + self.s * dy, -self.s * dx + self.c * dy

    def to_cam(self, pts) -> np.ndarray:
        p = np.asarray(pts, float).reshape(-1, 3)
        xe, ye = self.ego(p[:, 0], p[:, 1])
        return np.stack([-ye, CAM_T[2] - p[:, 2], xe - CAM_T[0]], axis=1)

    def poly(self, d: ImageDraw.ImageDraw, pts, fill) -> bool:
        p = np.asarray(pts, float)
        if p.shape[1] == 2:
            p = np.c_[p, np.zeros(len(p))]
        pc = _clip(self.to_cam(p))
        if len(pc) < 3:
            return False
        d.polygon(_proj(pc).ravel().tolist(), fill=fill)
        return True

    def point(self, x, y, z):
        pc = self.to_cam([x, y, z])[0]
        if not NEAR < pc[2] < FAR:
            return None
        u, v = _proj(pc[None])[0]
        return u, v, pc[2]


def _proj(pc: np.ndarray) -> np.ndarray:
    return np.stack([_FX * pc[:, 0] / pc[:, 2] + _CX, _FX * pc[:, 1] / pc[:, 2] + _CY], axis=1)


def _clip(pc: np.ndarray) -> np.ndarray:
    """Vectorised Sutherland-Hodgman clip of a camera-space polygon against ``_PLANES``."""
    for a, b in _PLANES:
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


def project_points(frame: RenderFrame, pts_xyz) -> tuple[np.ndarray, np.ndarray]:
    """Project global points (N,3) to pixels: ``uv`` (N,2), NaN where not ``valid`` (N,) —
    i.e. outside the near/far depth range (the image bounds are not checked)."""
    pc = _Cam(frame).to_cam(pts_xyz)
    valid = (pc[:, 2] > NEAR) & (pc[:, 2] < FAR)
    uv = _proj(np.where(valid[:, None], pc, [0.0, 0.0, 1.0]))
    uv[~valid] = np.nan
    return uv, valid


def _headlight(xe, ye, strength: float):
    r = np.asarray(xe, float) - 3.8
    beam = np.exp(-(np.arctan2(ye, np.maximum(r, 0.5)) / 0.33) ** 2)
    return strength * beam * np.clip(r / 4.0, 0.0, 1.0) / (1.0 + (np.maximum(r, 0) / 24.0) ** 2)


def _pool(lamps_e, xe, ye, strength: float):
    out = np.zeros(np.broadcast(xe, ye).shape)
    for lx, ly in lamps_e:
        out = out + np.exp(-((xe - lx) ** 2 + (ye - ly) ** 2) / (2 * 6.5 ** 2))
    return strength * out


def _scale(col, k) -> tuple:
    return tuple(int(min(255.0, max(0.0, c * kk))) for c, kk in zip(col, np.broadcast_to(k, 3)))


def _fog(col, dist: float, look: _Look) -> tuple:
    f = 1.0 - math.exp(-dist / look.fog)
    return tuple(int(c * (1 - f) + h * f) for c, h in zip(col, look.sky_hor))


# ----------------------------------------------------------------------------- road geometry
def _road(f: RenderFrame):
    xy = np.asarray(f.road_xy, float).reshape(-1, 2)
    if len(xy) < 2:
        return None
    seg = np.hypot(*np.diff(xy, axis=0).T)
    xy, seg = xy[np.r_[True, seg > 1e-6]], seg[seg > 1e-6]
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


def _in_cross(f: RenderFrame, pts: np.ndarray, margin: float = 0.0) -> np.ndarray:
    m = np.zeros(len(pts), bool)
    for cx, cy, hd, wd in f.crossing_roads:
        dx, dy = pts[:, 0] - cx, pts[:, 1] - cy
        m |= (np.abs(-dx * math.sin(hd) + dy * math.cos(hd)) < wd / 2 + margin) & \
             (np.abs(dx * math.cos(hd) + dy * math.sin(hd)) < 120.0)
    return m


def _strips(cam, d, p, n, mask, d0, d1, fill):
    """Ground strips between lateral offsets d0..d1 over each run of True in ``mask``."""
    edges = np.flatnonzero(np.diff(np.r_[0, mask.astype(np.int8), 0]))
    for a, b in zip(edges[::2], edges[1::2]):
        if b - a >= 2:
            cam.poly(d, np.r_[p[a:b] + n[a:b] * d0, (p[a:b] + n[a:b] * d1)[::-1]], fill)


def _edges(f: RenderFrame):
    lw = f.lane_width
    return lw * (f.lanes_left + 0.5), -lw * (f.lanes_right + 0.5)


def _band(cx, cy, hd, d0, d1, half_len=120.0):
    c, s = math.cos(hd), math.sin(hd)
    pts = [(-half_len, d0), (half_len, d0), (half_len, d1), (-half_len, d1)]
    return np.array([(cx + a * c - b * s, cy + a * s + b * c) for a, b in pts])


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
        for a, b in ((wd / 2, wd / 2 + 3.2), (-wd / 2 - 3.2, -wd / 2)):
            cam.poly(d, _band(cx, cy, hd, a, b), _SIDEWALK)
        cam.poly(d, _band(cx, cy, hd, -wd / 2, wd / 2), _ASPHALT)
    if road is not None:
        _strips(cam, d, p, n, on, dr, dl, _ASPHALT)
        free = ~_in_cross(f, p)
        dash = free & ((g % 9.0) <= 3.0)
        for k in range(-f.lanes_right, f.lanes_left):
            off = f.lane_width * (k + 0.5)
            if k == 0 and f.lanes_left >= 1:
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
            cam.poly(d, _footprint(o, 0.05), (40, 40, 42) if not look.night else (20, 20, 22))


def _zebra(img, cam, poly):
    """Zebra bars (0.5 m on, 0.5 m off along the polygon's long axis), masked by the polygon."""
    c = poly.mean(axis=0)
    ax = np.linalg.svd(poly - c)[2]
    pa, pb = (poly - c) @ ax[0], (poly - c) @ ax[1]
    bars = Image.new("L", (W, H))
    bd = ImageDraw.Draw(bars)
    for t in np.arange(pa.min() + 0.25, pa.max() - 0.25, 1.0):
        q = [(t, pb.min()), (t + 0.5, pb.min()), (t + 0.5, pb.max()), (t, pb.max())]
        cam.poly(bd, np.array([c + a * ax[0] + b * ax[1] for a, b in q]), 255)
    area = Image.new("L", bars.size)
    cam.poly(ImageDraw.Draw(area), poly, 255)
    img.paste(_WHITE, mask=ImageChops.multiply(bars, area))


def _footprint(o: RenderObject, grow: float = 0.0):
    c, s = math.cos(o.yaw), math.sin(o.yaw)
    hl, hw = o.length / 2 + grow, o.width / 2 + grow
    return np.array([(o.x + a * c - b * s, o.y + a * s + b * c)
                     for a, b in ((hl, hw), (hl, -hw), (-hl, -hw), (-hl, hw))])


def _light_ground(img: Image.Image, cam: _Cam, look: _Look, lamps_e):
    """Multiply the ground (rows below the horizon) by ambient + headlight + lamp pools, add
    depth fog and, when wet, a sky sheen; computed at 1/4 resolution and upsampled."""
    v = _HZ + 4.0 * np.arange((H - _HZ + 3) // 4) + 2.0
    u = 4.0 * np.arange(W // 4) + 2.0
    zc = _FX * CAM_T[2] / (v - _CY)
    xe = np.broadcast_to((zc + CAM_T[0])[:, None], (len(v), len(u)))
    ye = -(u[None, :] - _CX) * zc[:, None] / _FX
    amb = look.amb * (0.7 if look.wet else 1.0)
    lit = amb + _headlight(xe, ye, look.head)[..., None] * _HEAD_COL
    if look.lamp and lamps_e:
        lit = lit + _pool(lamps_e, xe, ye, look.lamp)[..., None] * _LAMP_COL
    size = (W, H - _HZ)
    m = Image.fromarray((np.clip(lit, 0, 1) * 255).astype(np.uint8)).resize(size, Image.BILINEAR)
    crop = ImageChops.multiply(img.crop((0, _HZ, W, H)), m)
    fog = (1.0 - np.exp(-zc / look.fog)) * 255
    fmask = Image.fromarray(fog.astype(np.uint8)[:, None]).resize(size, Image.BILINEAR)
    crop = Image.composite(Image.new("RGB", size, look.sky_hor), crop, fmask)
    if look.wet:
        sheen = np.exp(-(v - _CY) / 70.0)[:, None, None] * np.array(look.sky_hor) * 0.4
        crop = ImageChops.add(crop, Image.fromarray(sheen.astype(np.uint8)).resize(size, Image.BILINEAR))
    img.paste(crop, (0, _HZ))


# ----------------------------------------------------------------------------- solid things
def _cuboid(x, y, yaw, l, w, z0, z1):
    """Faces (name, corners (4,3) as bottom-left, bottom-right, top-right, top-left seen from
    outside, outward normal) of an oriented box."""
    c, s = math.cos(yaw), math.sin(yaw)
    P = lambda a, b, z: (x + a * c - b * s, y + a * s + b * c, z)
    hl, hw = l / 2, w / 2
    quad = lambda a0, b0, a1, b1: np.array([P(a0, b0, z0), P(a1, b1, z0), P(a1, b1, z1), P(a0, b0, z1)])
    return [("rear", quad(-hl, hw, -hl, -hw), (-c, -s, 0.0)),
            ("front", quad(hl, -hw, hl, hw), (c, s, 0.0)),
            ("left", quad(hl, hw, -hl, hw), (-s, c, 0.0)),
            ("right", quad(-hl, -hw, hl, -hw), (s, -c, 0.0)),
            ("top", np.array([P(-hl, hw, z1), P(-hl, -hw, z1), P(hl, -hw, z1), P(hl, hw, z1)]), (0.0, 0.0, 1.0))]


def _sub(q, s0, s1, t0, t1):
    """Sub-rectangle of a face quad in its (s along, t up) parameters."""
    at = lambda s, t: (1 - t) * ((1 - s) * q[0] + s * q[1]) + t * ((1 - s) * q[3] + s * q[2])
    return np.array([at(s0, t0), at(s1, t0), at(s1, t1), at(s0, t1)])


class _Painter:
    def __init__(self, d, cam: _Cam, look: _Look, lamps_e):
        self.d, self.cam, self.look, self.lamps_e, self.glows = d, cam, look, lamps_e, []

    def light(self, x, y, normal) -> np.ndarray:
        n = np.asarray(normal)
        xe, ye = self.cam.ego(x, y)
        to_cam = np.array([self.cam.pos[0] - x, self.cam.pos[1] - y, 0.0])
        facing = max(0.0, float(n @ to_cam) / (np.linalg.norm(to_cam) + 1e-9))
        lit = self.look.amb * (0.6 + 0.4 * max(0.0, float(n @ _SUN)))
        lit = lit + _HEAD_COL * float(_headlight(xe, ye, self.look.head)) * (0.3 + 0.7 * facing)
        if self.look.lamp and self.lamps_e:
            lit = lit + _LAMP_COL * float(_pool(self.lamps_e, xe, ye, self.look.lamp)) * 0.8
        return lit

    def dist(self, x, y):
        return math.hypot(x - self.cam.pos[0], y - self.cam.pos[1])

    def box(self, x, y, yaw, l, w, z0, z1, col, deco=None):
        """Shaded visible faces of a box; ``deco(name, quad, lit, dist)`` adds face details."""
        dist = self.dist(x, y)
        for name, q, n in _cuboid(x, y, yaw, l, w, z0, z1):
            centre = q.mean(axis=0)
            if np.dot(n, np.subtract(self.cam.pos, centre)) <= 0:
                continue
            lit = self.light(centre[0], centre[1], n)
            if self.cam.poly(self.d, q, _fog(_scale(col, lit), dist, self.look)) and deco:
                deco(name, q, lit, dist)

    def flat(self, q, col, lit, dist):
        self.cam.poly(self.d, q, _fog(_scale(col, lit), dist, self.look))

    def lamp(self, q, col, strength, radius):
        """Emissive quad (drawn unlit) plus a bloom entry."""
        self.cam.poly(self.d, q, _fog(col, self.dist(*q.mean(axis=0)[:2]) * 0.3, self.look))
        if strength > 0:
            self.glows.append((*q.mean(axis=0), col, radius, strength))

    def billboard(self, x, y, z0, z1, half_w):
        dx, dy = x - self.cam.pos[0], y - self.cam.pos[1]
        r = math.hypot(dx, dy) + 1e-9
        px, py = -dy / r * half_w, dx / r * half_w
        return np.array([(x + px, y + py, z0), (x - px, y - py, z0), (x - px, y - py, z1), (x + px, y + py, z1)])


def _hash(*vals) -> int:
    return zlib.crc32(repr(tuple(round(v, 2) if isinstance(v, float) else v for v in vals)).encode())


def _vehicle(pt: _Painter, o: RenderObject):
    cat, look = o.category, pt.look
    col = _CAR_COLS[_hash(cat, o.length, o.width, o.height) % len(_CAR_COLS)]
    glass = (30, 36, 46)
    tail = 1.0 if o.braking else (0.35 if look.lamp else 0.0)
    tail_col = (255, 40, 35) if o.braking else ((200, 30, 30) if look.lamp else (120, 18, 18))
    if cat.startswith(("vehicle.bicycle", "vehicle.motorcycle")):
        pt.box(o.x, o.y, o.yaw, o.length, max(o.width, 0.3) * 0.5, 0.0, o.height * 0.6, (35, 35, 38))
        pt.box(o.x, o.y, o.yaw, 0.45, 0.45, o.height * 0.45, o.height, _CLOTHES[_hash(o.x) % 6])
        return

    def deco(parts, zb, win=None):
        """Face details: wheels, bumper, tail/head lights, windows (s0, s1, t0, t1) per face."""
        def f(name, q, lit, dist):
            if name in ("left", "right") and "wheels" in parts:
                for s0 in (0.1, 0.72):
                    pt.flat(_sub(q, s0, s0 + 0.18, 0.0, min(1.0, 0.7 / zb)), (18, 18, 18), lit, dist)
            elif name == "rear" and "rear" in parts:
                pt.flat(_sub(q, 0.04, 0.96, 0.0, min(1.0, 0.25 / zb)), (30, 30, 32), lit, dist)
                for s0 in (0.03, 0.8):
                    pt.lamp(_sub(q, s0, s0 + 0.17, 0.65 / zb, 0.85 / zb), tail_col, tail, 0.35 if o.braking else 0.2)
            elif name == "front" and "front" in parts:
                for s0 in (0.04, 0.78):
                    pt.lamp(_sub(q, s0, s0 + 0.18, 0.6 / zb, 0.8 / zb), (255, 246, 215) if look.lamp else (205, 205, 200),
                            1.3 if look.lamp else 0.0, 0.5)
            if win and name in win:
                pt.flat(_sub(q, *win[name]), glass, lit, dist)
        return f

    c, s = math.cos(o.yaw), math.sin(o.yaw)
    if cat.startswith("vehicle.bus"):
        band = (0.04, 0.96, 0.5, 0.85)
        pt.box(o.x, o.y, o.yaw, o.length, o.width, 0.0, o.height, (215, 185, 60),
               deco(("wheels", "rear", "front"), o.height, {"left": band, "right": band, "front": (0.06, 0.94, 0.35, 0.9)}))
    elif cat.startswith(("vehicle.truck", "vehicle.trailer", "vehicle.constr")):
        cab = min(2.4, 0.3 * o.length)
        parts = [(-cab / 2, o.length - cab, o.height, deco(("wheels", "rear"), o.height), (200, 198, 190)),
                 (o.length / 2 - cab / 2, cab, 0.75 * o.height, deco(("wheels", "front"), 0.75 * o.height, {
                     k: (0.08, 0.92, 0.55, 0.9) for k in ("left", "right", "front")}), col)]
        for a, ln, h, dc, cc in sorted(parts, key=lambda q: -pt.dist(o.x + q[0] * c, o.y + q[0] * s)):
            pt.box(o.x + a * c, o.y + a * s, o.yaw, ln, o.width, 0.0, h, cc, dc)
    else:   # car-like: body, then a narrower glass cabin on top (camera is above the body top)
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
    p = pt.cam.point(o.x, o.y, h - 0.11)
    if p:
        u, v, z = p
        r = _FX * 0.11 / z
        col = _fog(_scale((196, 150, 120), pt.light(o.x, o.y, (0, 0, 1))), pt.dist(o.x, o.y), pt.look)
        pt.d.ellipse([u - r, v - r, u + r, v + r], fill=col)


def _traffic_light(pt: _Painter, x, y, state):
    lit = pt.light(x, y, (0, 0, 1))
    dist = pt.dist(x, y)
    pt.flat(pt.billboard(x, y, 0.0, 4.3, 0.07), (70, 72, 74), lit, dist)
    pt.flat(pt.billboard(x, y, 4.25, 5.35, 0.19), (28, 30, 26), lit, dist)
    for i, name in enumerate(("red", "yellow", "green")):
        z = 5.15 - 0.36 * i
        p = pt.cam.point(x, y, z)
        if p is None:
            continue
        u, v, zc = p
        r = max(1.5, _FX * 0.12 / zc)
        on = name == state
        col = _TL_COLS[name] if on else _scale(_TL_COLS[name], 0.18)
        pt.d.ellipse([u - r, v - r, u + r, v + r], fill=col)
        if on:
            pt.glows.append((x, y, z, col, 0.5, 1.4))


def _street_lamp(pt: _Painter, x, y, hx, hy):
    lit, dist = pt.light(x, y, (0, 0, 1)), pt.dist(x, y)
    pt.flat(pt.billboard(x, y, 0.0, 8.0, 0.09), (90, 92, 96), lit, dist)
    a, b = pt.cam.point(x, y, 7.9), pt.cam.point(hx, hy, 7.9)
    if a and b:
        pt.d.line([a[:2], b[:2]], fill=_fog(_scale((90, 92, 96), lit), dist, pt.look),
                  width=max(1, int(_FX * 0.12 / min(a[2], b[2]))))
    col = (255, 214, 150) if pt.look.lamp else (150, 150, 140)
    pt.lamp(pt.billboard(hx, hy, 7.75, 7.95, 0.35), col, pt.look.lamp * 1.3, 0.9)


def _lamps(f: RenderFrame, road):
    """(pole x, y, head x, y) of street lamps: left edge every 30 m, right edge offset 15 m."""
    if road is None or not f.street_lights:
        return []
    g, p, n = road
    dl, dr = _edges(f)
    out = []
    for side, edge, phase in ((1, dl, 0.0), (-1, dr, 15.0)):
        idx = np.flatnonzero(((g - phase) % 30.0) < 0.5)
        for i in idx:
            pole, head = p[i] + n[i] * (edge + side * 0.8), p[i] + n[i] * (edge - side * 1.2)
            if not _in_cross(f, pole[None], 1.0)[0]:
                out.append((*pole, *head))
    return out


def _buildings(pt: _Painter, f: RenderFrame, road):
    """Road-side blocks, one per 22 m arclength slot and side, shaped by a hash of the slot."""
    if road is None:
        return
    g, p, n = road
    dl, dr = _edges(f)
    todo = []
    for k in range(int(g[0] // 22), int(g[-1] // 22) + 1):
        for side in (1, -1):
            r = np.random.default_rng([k, side + 1, 17])
            length, depth, height, fac, gap = r.uniform(12, 20), r.uniform(8, 14), r.uniform(6, 24), r.integers(5), r.random()
            j = int(round((k + 0.5) * 22 - g[0]))
            if gap < 0.15 or not 0 <= j < len(g):
                continue
            off = (dl + 4.2 + depth / 2) if side > 0 else (dr - 4.2 - depth / 2)
            cx, cy = p[j] + n[j] * off
            if _in_cross(f, np.array([[cx, cy]]), 3.5 + length / 2)[0]:
                continue
            todo.append((pt.dist(cx, cy), cx, cy, math.atan2(n[j][0], -n[j][1]), length, depth, height,
                         _FACADES[fac], r.integers(0, 2 ** 31)))
    for dist, cx, cy, yaw, length, depth, height, col, wseed in sorted(todo, reverse=True):
        rw = np.random.default_rng(wseed)
        floors = max(1, int(height / 3.4))

        def deco(name, q, lit, d, floors=floors, height=height, rw=rw):
            if name == "top":
                return
            for fl in range(floors):
                t0, t1 = (fl * 3.4 + 1.0) / height, (fl * 3.4 + 2.5) / height
                pt.flat(_sub(q, 0.05, 0.95, t0, t1), (58, 66, 80), lit * 0.9, d)
                if pt.look.lamp and rw.random() < 0.6:
                    s0 = rw.uniform(0.05, 0.75)
                    pt.lamp(_sub(q, s0, s0 + 0.2, t0, t1), (235, 190, 120), 0.0, 0.0)

        pt.box(cx, cy, yaw, length, depth, 0.0, height, col, deco)


# ----------------------------------------------------------------------------- compositing
def _background(look: _Look) -> Image.Image:
    t = (np.arange(_HZ) / max(1, _HZ - 1))[:, None] ** 0.8
    sky = np.array(look.sky_top) * (1 - t) + np.array(look.sky_hor) * t
    col = np.concatenate([sky, np.tile(_GRASS, (H - _HZ, 1))]).astype(np.uint8)
    return Image.fromarray(col[:, None, :]).resize((W, H), Image.NEAREST)


def _bloom(img: Image.Image, pt: _Painter) -> Image.Image:
    if not pt.glows:
        return img
    g = Image.new("RGB", (W // 4, H // 4))
    gd = ImageDraw.Draw(g)
    for x, y, z, col, radius, strength in pt.glows:
        p = pt.cam.point(x, y, z)
        if p is None:
            continue
        u, v, zc = p[0] / 4, p[1] / 4, p[2]
        c = _scale(col, strength * pt.look.glow * (1.0 - min(0.8, zc / FAR)))
        r = 1.0 + _FX * radius / zc / 4
        gd.ellipse([u - r, v - r, u + r, v + r], fill=c)
        m, gr = pt.cam.point(x, y, -z), pt.cam.point(x, y, 0.0)
        if pt.look.wet and m and gr:     # smeared reflection on the wet road
            gd.ellipse([u - r * 0.7, gr[1] / 4, u + r * 0.7, m[1] / 4 + 3 * r], fill=_scale(c, 0.55))
    g = g.filter(ImageFilter.GaussianBlur(2.5)).resize((W, H), Image.BILINEAR)
    return ImageChops.add(img, g)


def _rain(img: Image.Image, look: _Look, rng: np.random.Generator) -> Image.Image:
    n = 1300
    x0, y0 = rng.uniform(-80, W, n), rng.uniform(-60, H, n)
    ln, ang = rng.uniform(14, 48, n), rng.normal(0.22, 0.05) + rng.normal(0, 0.03, n)
    val, wid = rng.integers(60, 150, n), rng.integers(1, 3, n)
    x1, y1 = x0 + ln * np.sin(ang), y0 + ln * np.cos(ang)
    mask = Image.new("L", (W, H))
    md = ImageDraw.Draw(mask)
    for i in range(n):
        md.line([(x0[i], y0[i]), (x1[i], y1[i])], fill=int(val[i]), width=int(wid[i]))
    col = (212, 216, 224) if not look.night else (120, 122, 132)
    img.paste(col, mask=mask)
    return img


def render_cam_front(frame: RenderFrame) -> Image.Image:
    """Render the CAM_FRONT view of ``frame`` as a 1600x900 RGB image."""
    look, cam = _look(frame), _Cam(frame)
    rng = np.random.default_rng(frame.seed)
    road = _road(frame)
    lamps = _lamps(frame, road)
    lamps_e = [tuple(cam.ego(hx, hy)) for _, _, hx, hy in lamps]
    img = _background(look)
    _draw_ground(img, cam, frame, road, look)
    _light_ground(img, cam, look, lamps_e)
    pt = _Painter(ImageDraw.Draw(img), cam, look, lamps_e)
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
                cone = "cone" in o.category
                pt.box(o.x, o.y, o.yaw, o.length, o.width, 0.0, o.height,
                       (230, 110, 30) if cone else (175, 175, 170))
        elif kind == 1:
            _traffic_light(pt, *frame.traffic_lights[i])
        else:
            _street_lamp(pt, *lamps[i])
    if frame.rain:
        img = Image.blend(img.filter(ImageFilter.GaussianBlur(1.2)), Image.new("RGB", (W, H), look.sky_hor), 0.14)
    elif frame.lighting == "dusk":
        img = Image.blend(img, Image.new("RGB", (W, H), (120, 95, 90)), 0.12)
    img = _bloom(img, pt)
    if frame.rain:
        img = _rain(img, look, rng)
    noise = np.clip(rng.normal(128.0, look.noise, (H // 4, W // 4, 3)), 0, 255).astype(np.uint8)
    return ImageChops.add(img, Image.fromarray(np.tile(noise, (4, 4, 1))), 1.0, -128)


def save_jpeg(img: Image.Image, path) -> None:
    """Write ``img`` as a quality-85 JPEG (deterministic bytes); creates parent directories."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    img.convert("RGB").save(buf, format="JPEG", quality=85, subsampling=2, optimize=False)
    path.write_bytes(buf.getvalue())
