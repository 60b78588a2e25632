"""Procedural indoor glass scenes rendered with numpy (deterministic per seed).

A scene is a box-shaped room (textured walls, floor, ceiling; some walls have windows that look
out onto a far backdrop), boxes and furniture-like objects (tables, shelves), and glass: free panes,
glass doors (some half open about their hinge), floor-to-ceiling partitions and windows, framed or
frameless, clear or frosted, with a geometric mirror reflection, tint, Fresnel-like sheen, highlight
streaks and a slightly displaced (refracted) view of what lies behind. Negative scenes have no
glass (some have empty frames or doorways as distractors).

Per sample (:class:`SynthSample`), at ``H x W``:

- ``rgb``: ``[H, W, 3]`` uint8;
- ``mask``: ``[H, W]`` bool, pixels whose first surface is glass (frames are not glass);
- ``depth``: ``[H, W]`` float32 metres, glass-aware depth (first surface, glass included);
- ``background_depth``: ``[H, W]`` float32 metres, the first opaque surface (what lies behind glass);
- ``sensor_depth``: ``[H, W]`` float32 metres, NaN invalid: a simulated RGB-D reading that sees
  through glass (or drops out on it), with holes, depth-dependent noise and millimetre quantisation;
- ``intrinsics``: :class:`~silica_protocol.maths.geometry.Intrinsics` (camera optical frame, +z forward).

Depth is the camera-frame z (not the ray length), as RGB-D cameras report it.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from silica_protocol.errors import InputError
from silica_protocol.maths.geometry import Intrinsics
from silica_protocol.wire.codecs import encode_depth_png16, encode_mask_png1, encode_png_rgb

_EPS = 1e-9


@dataclass
class SynthSample:
    """One rendered scene; see the module docstring for shapes and units."""

    rgb: np.ndarray
    mask: np.ndarray
    depth: np.ndarray
    background_depth: np.ndarray
    sensor_depth: np.ndarray
    intrinsics: Intrinsics
    has_glass: bool
    meta: dict = field(default_factory=dict)


# ----------------------------------------------------------------------------------------------
# textures


class Texture:
    """A procedural surface texture evaluated at surface coordinates ``(u, v)`` in metres."""

    def __init__(self, rng: np.random.Generator, *, bright: bool = False):
        self.kind = rng.choice(["noise", "checker", "stripes", "bricks", "plain"], p=[0.3, 0.15, 0.2, 0.15, 0.2])
        base = rng.uniform(0.25, 0.95, 3) if not bright else rng.uniform(0.6, 1.0, 3)
        grey = rng.uniform(0.3, 0.9)
        mix = rng.uniform(0.2, 1.0)
        self.c0 = (mix * base + (1 - mix) * grey).astype(np.float32)
        self.c1 = np.clip(self.c0 * rng.uniform(0.55, 0.9) + rng.normal(0, 0.05, 3), 0, 1).astype(np.float32)
        self.freq = float(rng.uniform(1.0, 6.0))
        self.grid = rng.random((17, 17)).astype(np.float32)
        self.fine = rng.random((17, 17)).astype(np.float32)
        self.angle = float(rng.uniform(0, np.pi))
        self.contrast = float(rng.uniform(0.1, 0.5))

    @staticmethod
    def _noise(grid: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        n = grid.shape[0] - 1
        xi, yi = np.floor(x), np.floor(y)
        fx, fy = x - xi, y - yi
        fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
        x0, y0 = xi.astype(np.int64) % n, yi.astype(np.int64) % n
        x1, y1 = x0 + 1, y0 + 1
        a = grid[y0, x0] * (1 - fx) + grid[y0, x1] * fx
        b = grid[y1, x0] * (1 - fx) + grid[y1, x1] * fx
        return a * (1 - fy) + b * fy

    def __call__(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """``[N]`` coordinates -> ``[N, 3]`` float32 colour in [0, 1]."""
        f = self.freq
        ca, sa = math.cos(self.angle), math.sin(self.angle)
        if self.kind == "noise":
            t = 0.65 * self._noise(self.grid, u * f, v * f) + 0.35 * self._noise(self.fine, u * f * 4.1, v * f * 4.1)
        elif self.kind == "checker":
            t = ((np.floor(u * f * 0.5) + np.floor(v * f * 0.5)) % 2).astype(np.float32)
            t = 0.8 * t + 0.2 * self._noise(self.fine, u * 8, v * 8)
        elif self.kind == "stripes":
            w = u * ca + v * sa
            t = 0.5 + 0.5 * np.sin(w * f * 3.0) + 0.3 * self._noise(self.fine, u * 6, v * 6)
        elif self.kind == "bricks":
            row = np.floor(v * f)
            uu = u * f * 0.5 + 0.5 * (row % 2)
            mortar = (np.abs(v * f - np.round(v * f)) < 0.06) | (np.abs(uu - np.round(uu)) < 0.03)
            t = np.where(mortar, 1.0, 0.3 * self._noise(self.fine, u * 5, v * 5))
        else:
            t = 0.15 * self._noise(self.grid, u * 2, v * 2)
        t = np.clip(t, 0, 1)[:, None].astype(np.float32)
        return (self.c0 * (1 - t) + self.c1 * t).astype(np.float32)


# ----------------------------------------------------------------------------------------------
# geometry primitives (world frame: y up, metres)


@dataclass
class Plane:
    """Infinite plane ``x . normal = offset`` restricted to a room face; optional rectangular holes
    (windows / doorways) that let rays pass to a backdrop ``depth_beyond`` metres further."""

    normal: np.ndarray
    offset: float
    axis_u: np.ndarray
    axis_v: np.ndarray
    texture: Texture
    holes: list = field(default_factory=list)  # (u0, u1, v0, v1) in plane coordinates
    backdrop: Texture | None = None
    depth_beyond: float = 5.0


@dataclass
class Box:
    lo: np.ndarray
    hi: np.ndarray
    texture: Texture


@dataclass
class Pane:
    """A glass rectangle: centre, in-plane unit axes ``a`` (width) and ``b`` (height), half sizes."""

    center: np.ndarray
    a: np.ndarray
    b: np.ndarray
    half_a: float
    half_b: float
    frame_width: float
    frame_color: np.ndarray
    tint: np.ndarray
    transmission: float
    reflectance: float
    frosted: bool
    shift_px: tuple
    streaks: tuple
    empty: bool = False  # a frame without glass (distractor)

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.a, self.b)
        return n / (np.linalg.norm(n) + _EPS)


def _ray_plane(o, d, normal, offset):
    den = d @ normal
    num = offset - o @ normal
    with np.errstate(divide="ignore", invalid="ignore"):
        t = num / den
    t[~np.isfinite(t) | (t <= 1e-4)] = np.inf
    return t


def _ray_box(o, d, lo, hi):
    """Slab test: entry distance ``[N]`` (inf on miss) and the hit face normal ``[N, 3]``."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.where(np.abs(d) < 1e-12, 1e-12, d)
    t1 = (lo - o) * inv
    t2 = (hi - o) * inv
    tmin = np.minimum(t1, t2)
    tmax = np.maximum(t1, t2)
    tn = tmin.max(axis=1)
    tf = tmax.min(axis=1)
    hit = (tf >= tn) & (tf > 1e-4) & (tn > 1e-4)
    t = np.where(hit, tn, np.inf)
    axis = tmin.argmax(axis=1)
    nrm = np.zeros_like(d)
    idx = np.arange(len(d))
    nrm[idx, axis] = -np.sign(d[idx, axis])
    return t, nrm


def _ray_pane(o, d, pane: Pane):
    """Distance ``[N]`` (inf on miss) and in-plane coordinates ``u, v`` of a ray-rectangle hit."""
    n = pane.normal
    t = _ray_plane(o, d, n, float(pane.center @ n))
    p = o + np.where(np.isfinite(t), t, 0.0)[:, None] * d
    rel = p - pane.center
    u, v = rel @ pane.a, rel @ pane.b
    inside = (np.abs(u) <= pane.half_a) & (np.abs(v) <= pane.half_b) & np.isfinite(t)
    return np.where(inside, t, np.inf), u, v


# ----------------------------------------------------------------------------------------------
# scene


@dataclass
class Scene:
    planes: list
    boxes: list
    panes: list
    light: np.ndarray
    ambient: float
    room: np.ndarray  # [3] size (x, y, z)

    def cast_opaque(self, o: np.ndarray, d: np.ndarray):
        """Rays ``[N, 3]`` -> distance ``[N]``, colour ``[N, 3]`` (shaded), normal ``[N, 3]``."""
        n = len(o)
        best = np.full(n, np.inf)
        col = np.zeros((n, 3), np.float32)
        nrm = np.zeros((n, 3))
        for pl in self.planes:
            t = _ray_plane(o, d, pl.normal, pl.offset)
            closer = t < best
            if not closer.any():
                continue
            idx = np.nonzero(closer)[0]
            p = o[idx] + t[idx, None] * d[idx]
            u, v = p @ pl.axis_u, p @ pl.axis_v
            c = pl.texture(u, v)
            tt = t[idx]
            nn = np.broadcast_to(pl.normal, (len(idx), 3)).copy()
            if pl.holes and pl.backdrop is not None:
                inh = np.zeros(len(idx), bool)
                for (u0, u1, v0, v1) in pl.holes:
                    inh |= (u > u0) & (u < u1) & (v > v0) & (v < v1)
                if inh.any():
                    # through the hole: a far backdrop plane parallel to the wall
                    k = np.nonzero(inh)[0]
                    off = pl.offset - pl.depth_beyond  # normals point into the room
                    tb = _ray_plane(o[idx[k]], d[idx[k]], pl.normal, off)
                    tb = np.where(np.isfinite(tb), tb, tt[k] + pl.depth_beyond)
                    pb = o[idx[k]] + tb[:, None] * d[idx[k]]
                    c[k] = pl.backdrop(pb @ pl.axis_u * 0.5, pb @ pl.axis_v * 0.5) * 1.25
                    tt[k] = tb
                    nn[k] = -1.0  # marker: unlit (outdoor light)
            best[idx] = tt
            col[idx] = c
            nrm[idx] = nn
        for bx in self.boxes:
            t, bn = _ray_box(o, d, bx.lo, bx.hi)
            closer = t < best
            if not closer.any():
                continue
            idx = np.nonzero(closer)[0]
            p = o[idx] + t[idx, None] * d[idx]
            ax = np.abs(bn[idx])
            u = np.where(ax[:, 0] > 0.5, p[:, 2], p[:, 0])
            v = np.where(ax[:, 1] > 0.5, p[:, 2], p[:, 1])
            best[idx] = t[idx]
            col[idx] = bx.texture(u, v)
            nrm[idx] = bn[idx]
        # shading: ambient + diffuse from one ceiling light
        p = o + np.where(np.isfinite(best), best, 0.0)[:, None] * d
        outdoor = np.all(nrm == -1.0, axis=1)
        to_l = self.light - p
        dist = np.linalg.norm(to_l, axis=1) + _EPS
        lam = np.clip(np.sum(nrm * to_l, axis=1) / dist, 0, 1)
        shade = self.ambient + (1 - self.ambient) * lam * np.clip(3.0 / (0.5 + 0.25 * dist ** 2), 0, 1.3)
        shade[outdoor] = 1.0
        col = col * shade[:, None].astype(np.float32)
        return best, np.clip(col, 0, 1.2), nrm


def _rot_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _make_pane(rng, center, a, half_a, half_b, *, framed: bool, empty: bool = False) -> Pane:
    b = np.array([0.0, 1.0, 0.0])
    frosted = bool(rng.random() < 0.18)
    tint = np.clip(1 - rng.uniform(0, 0.25) * rng.dirichlet([1, 1, 1]) * 3, 0.55, 1.0)
    if rng.random() < 0.5:
        tint = np.array([rng.uniform(0.85, 0.97), rng.uniform(0.93, 1.0), rng.uniform(0.9, 1.0)])  # greenish float glass
    ang = rng.uniform(0, np.pi)
    return Pane(
        center=np.asarray(center, float), a=np.asarray(a, float) / np.linalg.norm(a), b=b,
        half_a=float(half_a), half_b=float(half_b),
        frame_width=float(rng.uniform(0.03, 0.09)) if framed else 0.0,
        frame_color=np.clip(rng.uniform(0.05, 0.9) + rng.normal(0, 0.05, 3), 0, 1).astype(np.float32),
        tint=tint.astype(np.float32), transmission=float(rng.uniform(0.7, 0.95)),
        reflectance=float(rng.uniform(0.06, 0.3)), frosted=frosted,
        shift_px=(float(rng.uniform(-3, 3)), float(rng.uniform(-2, 2))),
        streaks=(float(math.cos(ang)), float(math.sin(ang)), float(rng.uniform(4, 14)), float(rng.uniform(0.05, 0.35))),
        empty=empty,
    )


def make_scene(rng: np.random.Generator, *, glass: bool, cam_pos: np.ndarray, cam_fwd: np.ndarray,
               room: np.ndarray) -> Scene:
    """Random room contents around a camera looking along ``cam_fwd`` (world frame, y up)."""
    X, Y, Z = room
    wall_tex = [Texture(rng) for _ in range(4)]
    if rng.random() < 0.5:  # many rooms have matching walls
        wall_tex = [wall_tex[0]] * 4
    planes = [
        Plane(np.array([1.0, 0, 0]), 0.0, np.array([0, 0, 1.0]), np.array([0, 1.0, 0]), wall_tex[0]),
        Plane(np.array([-1.0, 0, 0]), -X, np.array([0, 0, 1.0]), np.array([0, 1.0, 0]), wall_tex[1]),
        Plane(np.array([0, 0, 1.0]), 0.0, np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), wall_tex[2]),
        Plane(np.array([0, 0, -1.0]), -Z, np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), wall_tex[3]),
        Plane(np.array([0, 1.0, 0]), 0.0, np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), Texture(rng)),
        Plane(np.array([0, -1.0, 0]), -Y, np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), Texture(rng, bright=True)),
    ]
    boxes: list[Box] = []
    panes: list[Pane] = []
    right = np.cross(np.array([0, 1.0, 0]), cam_fwd)
    right /= np.linalg.norm(right) + _EPS
    fwd_flat = np.array([cam_fwd[0], 0.0, cam_fwd[2]])
    fwd_flat /= np.linalg.norm(fwd_flat) + _EPS

    def in_view(dist, lateral):
        p = cam_pos + fwd_flat * dist + right * lateral
        return np.array([np.clip(p[0], 0.3, X - 0.3), 0.0, np.clip(p[2], 0.3, Z - 0.3)])

    # furniture: boxes, tables, shelves, mostly in front of the camera
    for _ in range(int(rng.integers(1, 6))):
        base = in_view(rng.uniform(1.0, 6.0), rng.uniform(-2.5, 2.5))
        kind = rng.choice(["box", "table", "shelf"], p=[0.5, 0.3, 0.2])
        tex = Texture(rng)
        if kind == "box":
            s = rng.uniform([0.2, 0.2, 0.2], [1.2, 1.3, 1.2])
            boxes.append(Box(base - [s[0] / 2, 0, s[2] / 2], base + [s[0] / 2, s[1], s[2] / 2], tex))
        elif kind == "table":
            w, dd, h = rng.uniform(0.6, 1.6), rng.uniform(0.5, 1.0), rng.uniform(0.65, 0.8)
            boxes.append(Box(base + [-w / 2, h - 0.05, -dd / 2], base + [w / 2, h, dd / 2], tex))
            for sx in (-1, 1):
                for sz in (-1, 1):
                    c = base + [sx * (w / 2 - 0.05), 0, sz * (dd / 2 - 0.05)]
                    boxes.append(Box(c - [0.03, 0, 0.03], c + [0.03, h - 0.05, 0.03], tex))
        else:
            w, dd, h = rng.uniform(0.6, 1.5), rng.uniform(0.3, 0.5), rng.uniform(1.2, 2.2)
            boxes.append(Box(base - [w / 2, 0, dd / 2], base + [w / 2, h, dd / 2], tex))

    def add_window(pane_glass: bool):
        """A hole in a wall the camera faces, with glass (or none) and usually a frame."""
        wi = int(np.argmax([-cam_fwd[0], cam_fwd[0], -cam_fwd[2], cam_fwd[2]]))
        pl = planes[wi]
        along = 0 if wi < 2 else 1
        extent = Z if along == 0 else X
        cu = float(np.clip((cam_pos[2] if along == 0 else cam_pos[0]) + rng.uniform(-1.5, 1.5), 0.8, extent - 0.8))
        hw = rng.uniform(0.4, min(1.6, cu - 0.2, extent - cu - 0.2))
        v0 = rng.uniform(0.0, 1.0) if rng.random() < 0.7 else 0.0
        v1 = min(Y - 0.1, v0 + rng.uniform(1.0, 2.2))
        pl.holes.append((cu - hw, cu + hw, v0, v1))
        pl.backdrop = Texture(rng, bright=True)
        pl.depth_beyond = float(rng.uniform(3.0, 15.0))
        if pane_glass:
            wall_pos = -pl.offset if pl.offset < 0 else 0.0
            inset = rng.uniform(0.0, 0.06) * (-1 if pl.offset < 0 else 1)
            center = np.zeros(3)
            center[1] = (v0 + v1) / 2
            if along == 0:
                center[0], center[2] = wall_pos + inset, cu
                a = np.array([0, 0, 1.0])
            else:
                center[2], center[0] = wall_pos + inset, cu
                a = np.array([1.0, 0, 0])
            panes.append(_make_pane(rng, center, a, hw, (v1 - v0) / 2, framed=rng.random() < 0.7))

    if glass:
        n_glass = int(rng.choice([1, 1, 2, 2, 3]))
        for _ in range(n_glass):
            kind = rng.choice(["pane", "door", "partition", "window"], p=[0.3, 0.3, 0.2, 0.2])
            if kind == "window":
                add_window(True)
                continue
            dist = rng.uniform(0.8, 4.5)
            lat = rng.uniform(-1.5, 1.5)
            base = in_view(dist, lat)
            yaw = rng.uniform(-1.0, 1.0)
            a = _rot_y(yaw) @ right
            if kind == "pane":
                hw, hh = rng.uniform(0.3, 1.0), rng.uniform(0.3, 0.9)
                cy = rng.uniform(hh, min(Y - hh, 2.2))
                panes.append(_make_pane(rng, base + [0, cy, 0], a, hw, hh, framed=rng.random() < 0.5))
            elif kind == "door":
                hw, hh = rng.uniform(0.4, 0.55), rng.uniform(0.95, 1.1)
                open_ang = rng.uniform(0.3, 1.3) * rng.choice([-1, 1]) if rng.random() < 0.5 else 0.0
                hinge = base - a * hw
                a2 = _rot_y(open_ang) @ a
                c = hinge + a2 * hw + [0, hh, 0]
                panes.append(_make_pane(rng, c, a2, hw, hh, framed=rng.random() < 0.75))
            else:
                hw = rng.uniform(0.8, 2.2)
                hh = Y / 2 - 0.01
                panes.append(_make_pane(rng, base + [0, Y / 2, 0], a, hw, hh, framed=rng.random() < 0.3))
    else:
        # distractors: empty window openings and empty frames, never glass
        if rng.random() < 0.35:
            add_window(False)
        if rng.random() < 0.3:
            base = in_view(rng.uniform(1.0, 4.0), rng.uniform(-1.2, 1.2))
            a = _rot_y(rng.uniform(-0.8, 0.8)) @ right
            hh = rng.uniform(0.3, 1.0)
            panes.append(_make_pane(rng, base + [0, rng.uniform(hh, 2.0), 0], a, rng.uniform(0.3, 1.0), hh,
                                    framed=True, empty=True))
    light = np.array([rng.uniform(0.2, 0.8) * X, Y - 0.05, rng.uniform(0.2, 0.8) * Z])
    return Scene(planes, boxes, panes, light, float(rng.uniform(0.35, 0.65)), np.asarray(room, float))


# ----------------------------------------------------------------------------------------------
# rendering


def _box_blur(img: np.ndarray, r: int) -> np.ndarray:
    """Separable box blur of ``[H, W, C]`` with radius ``r`` (edge-clamped)."""
    if r <= 0:
        return img
    out = img
    for axis in (0, 1):
        pad = [(0, 0)] * out.ndim
        pad[axis] = (r + 1, r)
        c = np.cumsum(np.pad(out, pad, mode="edge"), axis=axis, dtype=np.float64)
        n = out.shape[axis]
        hi = np.take(c, np.arange(2 * r + 1, 2 * r + 1 + n), axis=axis)
        lo = np.take(c, np.arange(0, n), axis=axis)
        out = ((hi - lo) / (2 * r + 1)).astype(np.float32)
    return out


def _shift(img: np.ndarray, dx: float, dy: float) -> np.ndarray:
    """Shift ``[H, W, C]`` by whole pixels (edge-clamped): the displaced view through glass."""
    H, W = img.shape[:2]
    ys = np.clip(np.arange(H) - int(round(dy)), 0, H - 1)
    xs = np.clip(np.arange(W) - int(round(dx)), 0, W - 1)
    return img[ys][:, xs]


def _sensor(rng, bg_depth: np.ndarray, depth: np.ndarray, mask: np.ndarray, pane_id: np.ndarray,  # noqa: ARG001
            scene: Scene) -> np.ndarray:
    """A D435-like raw reading: sees through (or drops out on) glass, holes, noise, mm steps."""
    H, W = bg_depth.shape
    s = bg_depth.copy().astype(np.float64)
    # a frosted pane is seen by the sensor as its surface
    for k, p in enumerate(scene.panes):
        if p.frosted and not p.empty:
            sel = pane_id == k
            s[sel] = depth[sel]
    # glass: per pane, part drop-out (specular / refraction) as blobs
    tex = Texture._noise
    for k in range(len(scene.panes)):
        sel = pane_id == k
        if not sel.any():
            continue
        grid = rng.random((17, 17)).astype(np.float32)
        yy, xx = np.nonzero(sel)
        nz = tex(grid, xx / 18.0, yy / 18.0)
        drop = nz < rng.uniform(0.0, 0.5)
        s[yy[drop], xx[drop]] = np.nan
    # general holes (low texture, IR absorption): blobs
    grid = rng.random((17, 17)).astype(np.float32)
    yy, xx = np.mgrid[0:H, 0:W]
    blobs = tex(grid, xx / 24.0, yy / 24.0) < rng.uniform(0.0, 0.12)
    s[blobs] = np.nan
    # depth edges: invalid shadow band
    gx = np.abs(np.diff(bg_depth, axis=1, prepend=bg_depth[:, :1]))
    gy = np.abs(np.diff(bg_depth, axis=0, prepend=bg_depth[:1]))
    s[(gx + gy) > 0.15 * bg_depth] = np.nan
    # range limits and noise (sigma grows with z^2), then mm quantisation
    noise = rng.normal(0, 1, (H, W)) * (0.001 + 0.0025 * s ** 2)
    s = s + noise
    s[(s < 0.2) | (s > 8.0) | ~np.isfinite(s)] = np.nan
    s[rng.random((H, W)) < 0.01] = np.nan
    s = np.round(s * 1000.0) / 1000.0
    return s.astype(np.float32)


def render(seed: int, *, height: int = 192, width: int = 256, glass: bool | None = None) -> SynthSample:
    """Render the scene of ``seed`` at ``height x width``; ``glass=None`` picks glass with p = 0.75."""
    if height < 16 or width < 16:
        raise InputError("synthetic images need at least 16 x 16 pixels")
    rng = np.random.default_rng([int(seed), 7741])
    if glass is None:
        glass = bool(rng.random() < 0.75)
    room = rng.uniform([3.5, 2.5, 3.5], [10.0, 3.4, 12.0])
    cam = np.array([rng.uniform(0.6, room[0] - 0.6), rng.uniform(0.7, 1.7), rng.uniform(0.6, room[2] - 0.6)])
    # look towards the far side of the room, so there is room for contents
    centre = room * np.array([0.5, 0.5, 0.5])
    yaw0 = math.atan2(centre[0] - cam[0], centre[2] - cam[2])
    if abs(centre[0] - cam[0]) + abs(centre[2] - cam[2]) < 0.5:
        yaw0 = rng.uniform(-np.pi, np.pi)
    yaw = yaw0 + rng.uniform(-0.7, 0.7)
    pitch = rng.uniform(-0.25, 0.15)
    fwd = np.array([math.cos(pitch) * math.sin(yaw), math.sin(pitch), math.cos(pitch) * math.cos(yaw)])
    up = np.array([0.0, 1.0, 0.0])
    right = np.cross(up, fwd)
    right /= np.linalg.norm(right)
    down = np.cross(right, fwd)
    roll = rng.normal(0, 0.03)
    right, down = right * math.cos(roll) + down * math.sin(roll), -right * math.sin(roll) + down * math.cos(roll)
    R = np.stack([right, down, fwd], axis=1)  # camera -> world
    scene = make_scene(rng, glass=glass, cam_pos=cam, cam_fwd=fwd, room=room)

    fov = rng.uniform(math.radians(55), math.radians(80))
    fx = fy = (width / 2) / math.tan(fov / 2)
    cx, cy = width / 2 - 0.5 + rng.normal(0, 1), height / 2 - 0.5 + rng.normal(0, 1)
    vv, uu = np.mgrid[0:height, 0:width]
    dc = np.stack([(uu - cx) / fx, (vv - cy) / fy, np.ones_like(uu, float)], -1).reshape(-1, 3)  # [N, 3]
    d = dc @ R.T
    o = np.broadcast_to(cam, d.shape).copy()
    t_op, col, _ = scene.cast_opaque(o, d)
    N = height * width
    t_op = np.where(np.isfinite(t_op), t_op, 50.0)
    img = col.reshape(height, width, 3)
    zbuf = t_op.copy()  # ray parameter = camera z (dc has z = 1)
    bg = t_op.copy()
    mask = np.zeros(N, bool)
    pane_id = np.full(N, -1)
    # panes back to front (by centre distance), z-tested against what is already there
    order = sorted(range(len(scene.panes)), key=lambda k: -np.linalg.norm(scene.panes[k].center - cam))
    for k in order:
        p = scene.panes[k]
        t, u, v = _ray_pane(o, d, p)
        hit = t < zbuf
        if not hit.any():
            continue
        fw = p.frame_width
        on_frame = hit & ((np.abs(u) > p.half_a - fw) | (np.abs(v) > p.half_b - fw)) if fw > 0 else np.zeros(N, bool)
        on_glass = hit & ~on_frame & (not p.empty)
        flat = img.reshape(-1, 3)
        if on_frame.any():
            nrm = p.normal
            lam = abs(float(nrm @ (scene.light - p.center)) / (np.linalg.norm(scene.light - p.center) + _EPS))
            flat[on_frame] = p.frame_color * (scene.ambient + (1 - scene.ambient) * lam)
            zbuf[on_frame] = t[on_frame]
            bg[on_frame] = np.minimum(bg[on_frame], t[on_frame])
            mask[on_frame] = False
            pane_id[on_frame] = -1
        if on_glass.any():
            behind = _shift(img, *p.shift_px).reshape(-1, 3)
            if p.frosted:
                behind = _box_blur(img, max(2, width // 40)).reshape(-1, 3) * 0.6 + 0.4 * 0.85
            idx = np.nonzero(on_glass)[0]
            # mirror reflection of the opaque room
            n = p.normal
            dd = d[idx] / np.linalg.norm(d[idx], axis=1, keepdims=True)
            cosi = np.abs(dd @ n)
            refl_d = dd - 2 * (dd @ n)[:, None] * n
            ph = o[idx] + t[idx, None] * d[idx]
            _, rcol, _ = scene.cast_opaque(ph + refl_d * 1e-3, refl_d)
            fres = p.reflectance + (1 - p.reflectance) * (1 - cosi) ** 5
            sx, sy, sf, sa = p.streaks
            w = (u[idx] * sx + v[idx] * sy) * sf
            streak = sa * np.clip(np.sin(w) * np.sin(w * 0.37 + 1.0), 0, 1) ** 8
            c = behind[idx] * p.tint * p.transmission * (1 - fres[:, None]) + rcol * fres[:, None] + streak[:, None]
            flat[idx] = c
            zbuf[idx] = t[idx]
            mask[idx] = True
            pane_id[idx] = k
        img = flat.reshape(height, width, 3)
    # camera: exposure, vignetting, gamma, noise
    expo = rng.uniform(0.8, 1.25)
    r2 = ((uu - cx) ** 2 + (vv - cy) ** 2) / (fx ** 2)
    img = img * expo * (1 - 0.25 * r2)[..., None]
    img = np.clip(img, 0, 1) ** (1 / 1.1)
    img = img + rng.normal(0, rng.uniform(0.005, 0.02), img.shape)
    rgb = (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)
    depth = zbuf.reshape(height, width).astype(np.float32)
    bgd = bg.reshape(height, width).astype(np.float32)
    m = mask.reshape(height, width)
    sensor = _sensor(rng, bgd, depth, m, pane_id.reshape(height, width), scene)
    meta = {"seed": int(seed), "n_panes": sum(1 for p in scene.panes if not p.empty),
            "frosted": any(p.frosted and not p.empty for p in scene.panes)}
    return SynthSample(rgb, m, depth, bgd, sensor, Intrinsics(fx, fy, cx, cy), bool(m.any()), meta)


# ----------------------------------------------------------------------------------------------
# datasets on disk (the folder format `silica eval` reads; see docs/training.md)


def write_sample(root: str | Path, name: str, s: SynthSample) -> None:
    """Write one sample in the folder format: images/, masks/, depth/, background_depth/,
    sensor_depth/ (16-bit PNG, millimetres, 0 = invalid) and intrinsics/NAME.json."""
    root = Path(root)
    for sub in ("images", "masks", "depth", "background_depth", "sensor_depth", "intrinsics"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    (root / "images" / f"{name}.png").write_bytes(encode_png_rgb(s.rgb))
    (root / "masks" / f"{name}.png").write_bytes(encode_mask_png1(s.mask))
    (root / "depth" / f"{name}.png").write_bytes(encode_depth_png16(s.depth))
    (root / "background_depth" / f"{name}.png").write_bytes(encode_depth_png16(s.background_depth))
    (root / "sensor_depth" / f"{name}.png").write_bytes(encode_depth_png16(s.sensor_depth))
    k = s.intrinsics
    (root / "intrinsics" / f"{name}.json").write_text(json.dumps({"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy}))


#: Seed offsets of the standard splits; test seeds are never used for training or validation.
SPLIT_SEEDS = {"train": 0, "depth": 1_000_000, "val": 2_000_000, "test": 3_000_000}


def split_seed(split: str, index: int) -> int:
    if split not in SPLIT_SEEDS:
        raise InputError(f"unknown split {split!r}; one of {sorted(SPLIT_SEEDS)}")
    return SPLIT_SEEDS[split] + int(index)


def write_split(root: str | Path, split: str, count: int, *, height: int = 192, width: int = 256,
                glass: bool | None = None, start: int = 0, progress: bool = False, workers: int = 1) -> Path:
    """Render ``count`` samples of ``split`` into ``root`` (folder format); returns ``root``.

    ``glass``: None = mixed (75 % glass scenes), True = all glass, False = none (depth pairs).
    ``workers`` > 1 renders in that many processes (the output does not depend on it).
    """
    from tqdm import tqdm

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    jobs = [(str(root), split, i, height, width, glass) for i in range(start, start + count)]
    if workers > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(workers) as pool:
            it = pool.imap_unordered(_render_job, jobs, chunksize=8)
            for _ in (tqdm(it, total=len(jobs), desc=f"synth {split}", unit="img") if progress else it):
                pass
    else:
        for job in (tqdm(jobs, desc=f"synth {split}", unit="img") if progress else jobs):
            _render_job(job)
    info = {"generator": "silica_core.training.synth", "split": split, "height": height, "width": width,
            "glass": glass, "depth_units": "mm (16-bit PNG, 0 = invalid)",
            "seeds": [split_seed(split, start), split_seed(split, start + count - 1)]}
    (root / "dataset.json").write_text(json.dumps(info, indent=2) + "\n")
    return root


def _render_job(job) -> None:
    root, split, i, height, width, glass = job
    write_sample(root, f"{split}_{i:06d}", render(split_seed(split, i), height=height, width=width, glass=glass))
