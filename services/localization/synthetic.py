"""Benchmark data made by the project: indoor scenes of planes and boxes, rendered twice.

Paper 002 matched HoloLens photos against Unity renders of a LoD-300 BIM whose pixels carry
world coordinates (§3.1, §4.3). This module makes both sides of that problem with known truth:

* a **scene** of axis-aligned rectangles (walls with openings, doors with frames, recessed
  windows, pilasters in repetitive bays, skirting, ceiling lights, cabinets): `indoor_scene`;
* a **model render** — flat shading per face from one fixed light, one colour per material, the
  way an untextured BIM looks in Unity — with its XYZ map (float32 H×W×3, NaN where empty):
  `render_model`;
* a **real photo** of the same scene at the true pose: procedural textures fixed in the world
  (plaster, wood grain, floor tiles, ceiling panels), point lights with inverse-square fall-off,
  vignetting, an exposure change, blur and sensor noise: `render_photo`;
* a **trajectory** through corridor and rooms whose tracked pose drifts like the HoloLens' did,
  1–90 px RMSE (paper 002 Fig. 10): `drifting_trajectory`.

Pure numpy ray casting: each rectangle is intersected only with the rays inside its projected
bounding box. World frame: right-handed, z up, metres (DESIGN §4); cameras in OpenCV axes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

# 760×428, the paper's HoloLens frames (§4.5); ~64.5° horizontal field of view.
WIDTH, HEIGHT = 760, 428
FOCAL_PX = 600.0


def intrinsics(width: int = WIDTH, height: int = HEIGHT, focal_px: float = FOCAL_PX) -> np.ndarray:
    """K (3, 3): square pixels, principal point at the image centre."""
    f = focal_px * width / WIDTH
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


# ----------------------------------------------------------------------------- materials


@dataclass(frozen=True)
class Material:
    name: str
    model_rgb: tuple[float, float, float]  # the BIM's flat colour, 0..1
    photo_rgb: tuple[float, float, float]  # the real surface's mean albedo, 0..1
    texture: str  # plaster | wood | tiles | panels | glass | metal | plain
    emissive: float = 0.0  # light panels glow in the photo


MATERIALS: tuple[Material, ...] = (
    Material("wall", (0.82, 0.80, 0.74), (0.78, 0.76, 0.70), "plaster"),
    Material("floor", (0.45, 0.42, 0.40), (0.52, 0.47, 0.42), "tiles"),
    Material("ceiling", (0.93, 0.93, 0.93), (0.88, 0.88, 0.86), "panels"),
    Material("door", (0.55, 0.38, 0.22), (0.60, 0.42, 0.26), "wood"),
    Material("frame", (0.35, 0.35, 0.38), (0.42, 0.42, 0.44), "metal"),
    Material("glass", (0.55, 0.70, 0.80), (0.70, 0.80, 0.88), "glass"),
    Material("pilaster", (0.70, 0.70, 0.68), (0.74, 0.73, 0.70), "plaster"),
    Material("skirting", (0.25, 0.25, 0.25), (0.30, 0.28, 0.26), "plain"),
    Material("light", (1.0, 1.0, 0.95), (1.0, 1.0, 0.95), "plain", emissive=1.0),
    Material("cabinet", (0.30, 0.45, 0.55), (0.34, 0.48, 0.58), "wood"),
    Material("radiator", (0.90, 0.90, 0.88), (0.92, 0.92, 0.90), "metal"),
    Material("board", (0.20, 0.30, 0.25), (0.18, 0.28, 0.22), "plaster"),
)
MATERIAL_IDS = {m.name: i for i, m in enumerate(MATERIALS)}


# ----------------------------------------------------------------------------- geometry


@dataclass(frozen=True)
class Rect:
    """An axis-aligned rectangle: `axis` ∈ {0, 1, 2} is its normal axis, at coordinate `at`;
    it spans `lo`..`hi` on the two other axes (in increasing axis order)."""

    axis: int
    at: float
    lo: tuple[float, float]
    hi: tuple[float, float]
    material: int

    def corners(self) -> np.ndarray:
        a, b = [i for i in range(3) if i != self.axis]
        out = np.empty((4, 3))
        for k, (u, v) in enumerate(
            ((self.lo[0], self.lo[1]), (self.hi[0], self.lo[1]), (self.hi[0], self.hi[1]),
             (self.lo[0], self.hi[1]))
        ):  # fmt: skip
            out[k, self.axis], out[k, a], out[k, b] = self.at, u, v
        return out


@dataclass
class Scene:
    """Rectangles plus the photo's point lights (world metres)."""

    rects: list[Rect] = field(default_factory=list)
    lights: list[tuple[float, float, float]] = field(default_factory=list)

    def add(self, axis: int, at: float, lo: tuple[float, float], hi: tuple[float, float],
            material: str) -> None:  # fmt: skip
        if hi[0] - lo[0] > 1e-9 and hi[1] - lo[1] > 1e-9:
            self.rects.append(Rect(axis, at, lo, hi, MATERIAL_IDS[material]))

    def box(self, lo: tuple[float, float, float], hi: tuple[float, float, float],
            material: str, skip: tuple[int, ...] = ()) -> None:  # fmt: skip
        """The six faces of an axis-aligned box (faces listed in `skip` as 2·axis + side are
        left out, e.g. the face against a wall)."""
        for axis in range(3):
            a, b = [i for i in range(3) if i != axis]
            for side, at in enumerate((lo[axis], hi[axis])):
                if 2 * axis + side not in skip:
                    self.add(axis, at, (lo[a], lo[b]), (hi[a], hi[b]), material)

    def wall(self, axis: int, at: float, span: tuple[float, float], height: float,
             openings: list[tuple[float, float, float, float]] = ()) -> None:  # fmt: skip
        """A vertical wall (normal `axis` 0 or 1) from z = 0 to `height` along `span`, with
        rectangular holes `(s0, s1, z0, z1)`; tiled into rectangles around the holes."""
        cuts = sorted({span[0], span[1], *[s for o in openings for s in o[:2]]})
        for s0, s1 in zip(cuts[:-1], cuts[1:], strict=False):
            zs = sorted((o[2], o[3]) for o in openings if o[0] <= s0 and o[1] >= s1)
            z = 0.0
            for z0, z1 in [*zs, (height, height)]:
                self._vertical(axis, at, (s0, s1), (z, z0), "wall")
                z = max(z, z1)

    def _vertical(self, axis: int, at: float, s: tuple[float, float], z: tuple[float, float],
                  material: str) -> None:  # fmt: skip
        self.add(axis, at, (s[0], z[0]), (s[1], z[1]), material)


def _door(scene: Scene, axis: int, at: float, s0: float, inward: float, open_: bool) -> None:
    """A door 0.9 × 2.1 m in a wall at `at` (normal `axis`), its frame proud of the wall by
    3 cm towards `inward` (±1); a closed door's leaf is recessed 2 cm behind the frame."""
    w, h, f = 0.9, 2.1, 0.06
    o = at + inward * 0.03
    other = 1 - axis

    def slab(a0: float, a1: float, z0: float, z1: float, d0: float, d1: float, mat: str) -> None:
        lo, hi = [0.0, 0.0, z0], [0.0, 0.0, z1]
        lo[other], hi[other] = a0, a1
        lo[axis], hi[axis] = min(d0, d1), max(d0, d1)
        scene.box(tuple(lo), tuple(hi), mat)  # type: ignore[arg-type]

    slab(s0 - f, s0, 0.0, h + f, at, o, "frame")
    slab(s0 + w, s0 + w + f, 0.0, h + f, at, o, "frame")
    slab(s0, s0 + w, h, h + f, at, o, "frame")
    if not open_:
        leaf = at + inward * 0.01
        lo, hi = (s0, 0.0), (s0 + w, h)
        scene.add(axis, leaf, lo, hi, "door")
        # handle: a small box, a strong corner feature on an otherwise plain leaf
        hx = s0 + w - 0.12
        slab(hx - 0.12, hx, 1.0, 1.04, leaf, leaf + inward * 0.05, "frame")


def _window(scene: Scene, axis: int, at: float, s0: float, s1: float, z0: float, z1: float,
            outward: float) -> None:  # fmt: skip
    """A window recessed 0.15 m behind the wall plane (reveals, sill, glass, a mullion)."""
    d = at + outward * 0.15
    other = 1 - axis
    for s in (s0, s1):  # reveals
        scene.add(other, s, (min(at, d), z0), (max(at, d), z1), "wall")
    lo2, hi2 = _order(axis, (s0, s1), (at, d))
    scene.add(2, z0, lo2, hi2, "wall")  # sill
    scene.add(2, z1, lo2, hi2, "wall")  # lintel
    scene.add(axis, d, (s0, z0), (s1, z1), "glass")
    mid = 0.5 * (s0 + s1)
    lo3, hi3 = [0.0, 0.0, z0], [0.0, 0.0, z1]
    lo3[other], hi3[other] = mid - 0.03, mid + 0.03
    lo3[axis], hi3[axis] = min(d, d - outward * 0.05), max(d, d - outward * 0.05)
    scene.box(tuple(lo3), tuple(hi3), "frame")  # type: ignore[arg-type]
    zt = z0 + 0.62 * (z1 - z0)
    lo3[other], hi3[other] = s0, s1
    lo3[2], hi3[2] = zt - 0.03, zt + 0.03
    scene.box(tuple(lo3), tuple(hi3), "frame")  # type: ignore[arg-type]


def _order(axis: int, s: tuple[float, float], d: tuple[float, float]):
    """(lo, hi) of a horizontal rectangle spanning `s` on the wall's axis and `d` across."""
    dlo, dhi = min(d), max(d)
    if axis == 0:  # wall normal x: the rectangle spans x = d, y = s
        return (dlo, s[0]), (dhi, s[1])
    return (s[0], dlo), (s[1], dhi)


def indoor_scene() -> Scene:
    """A corridor 24 m × 2.2 m × 2.8 m along x with pilasters every 3 m (repetitive bays),
    closed doors, two rooms through open doorways (windows, radiators, cabinets, a board),
    windows at both ends, skirting boards and ceiling lights."""
    sc = Scene()
    H, y0, y1, L = 2.8, -1.1, 1.1, 24.0
    # corridor: floor, ceiling, end walls with windows
    sc.add(2, 0.0, (0.0, y0), (L, y1), "floor")
    sc.add(2, H, (0.0, y0), (L, y1), "ceiling")
    for x, out in ((0.0, -1.0), (L, 1.0)):
        sc.wall(0, x, (y0, y1), H, [(-0.6, 0.6, 0.9, 2.2)])
        _window(sc, 0, x, -0.6, 0.6, 0.9, 2.2, out)
    # side walls: room A door at x 6..6.9 (+y), room B at x 16..16.9 (−y)
    sc.wall(1, y1, (0.0, L), H, [(6.0, 6.9, 0.0, 2.1)])
    sc.wall(1, y0, (0.0, L), H, [(16.0, 16.9, 0.0, 2.1)])
    _door(sc, 1, y1, 6.0, -1.0, open_=True)
    _door(sc, 1, y0, 16.0, 1.0, open_=True)
    for x in (2.5, 12.0, 19.5):
        _door(sc, 1, y1, x, -1.0, open_=False)
    for x in (3.5, 9.0, 21.0):
        _door(sc, 1, y0, x, 1.0, open_=False)
    for x in np.arange(1.5, L, 3.0):  # pilasters 0.3 × 0.12, the repetitive bays
        for y, s in ((y1, -1.0), (y0, 1.0)):
            if any(d - 0.1 < x + 0.15 and x - 0.15 < d + 1.0 for d in (2.5, 6.0, 12.0, 19.5)) \
                    and y == y1:  # fmt: skip
                continue
            if any(d - 0.1 < x + 0.15 and x - 0.15 < d + 1.0 for d in (3.5, 9.0, 16.0, 21.0)) \
                    and y == y0:  # fmt: skip
                continue
            sc.box((x - 0.15, min(y, y + s * 0.12), 0.0), (x + 0.15, max(y, y + s * 0.12), H),
                   "pilaster", skip=(2 + (1 if s < 0 else 0), 4, 5))  # fmt: skip
    for y, s in ((y1, -1.0), (y0, 1.0)):  # skirting
        sc.add(1, y + s * 0.015, (0.0, 0.0), (L, 0.1), "skirting")
    for x in np.arange(1.5, L, 3.0):  # light panels
        sc.add(2, H - 0.01, (x - 0.3, -0.3), (x + 0.3, 0.3), "light")
        sc.lights.append((float(x), 0.0, H - 0.1))
    # room A: x 4..10, y 1.1..6
    _room(sc, (4.0, 10.0), (y1, 6.0), H, door_side=-1)
    # room B: x 14..20, y −6..−1.1
    _room(sc, (14.0, 20.0), (-6.0, y0), H, door_side=1)
    return sc


def _room(sc: Scene, xs: tuple[float, float], ys: tuple[float, float], H: float,
          door_side: int) -> None:  # fmt: skip
    (xa, xb), (ya, yb) = xs, ys
    far = yb if door_side < 0 else ya  # the wall opposite the door
    out = 1.0 if door_side < 0 else -1.0
    sc.add(2, 0.0, (xa, ya), (xb, yb), "floor")
    sc.add(2, H, (xa, ya), (xb, yb), "ceiling")
    wins = [(xa + 1.0, xa + 2.4, 0.9, 2.2), (xb - 2.4, xb - 1.0, 0.9, 2.2)]
    sc.wall(1, far, (xa, xb), H, wins)
    for s0, s1, z0, z1 in wins:
        _window(sc, 1, far, s0, s1, z0, z1, out)
        ry = far - out * 0.1
        sc.box((s0 + 0.1, min(far, ry), 0.15), (s1 - 0.1, max(far, ry), 0.7), "radiator")
    sc.wall(0, xa, ys, H)
    sc.wall(0, xb, ys, H)
    # cabinet against the left wall, a board on the right wall
    mid = 0.5 * (ya + yb)
    sc.box((xa, mid - 0.6, 0.0), (xa + 0.5, mid + 0.6, 1.9), "cabinet", skip=(0,))
    sc.box((xb - 0.02, mid - 1.0, 1.0), (xb, mid + 1.0, 2.0), "board", skip=(1,))
    sc.add(1, far - out * 0.015, (xa, 0.0), (xb, 0.1), "skirting")
    cx, cy = 0.5 * (xa + xb), mid
    sc.add(2, H - 0.01, (cx - 0.3, cy - 0.3), (cx + 0.3, cy + 0.3), "light")
    sc.lights.append((cx, cy, H - 0.1))


# ----------------------------------------------------------------------------- ray casting


@dataclass(frozen=True)
class Hits:
    """Per-pixel ray-cast result at one pose (H×W): world points (NaN where nothing was hit),
    material index (−1 there) and the hit face's normal axis."""

    xyz: np.ndarray  # (H, W, 3) float64
    material: np.ndarray  # (H, W) int16
    axis: np.ndarray  # (H, W) int8
    depth: np.ndarray  # (H, W) ray parameter (metres along the unit ray), inf where empty


def cast(scene: Scene, K: np.ndarray, R_cam_from_world: np.ndarray,
         t_cam_from_world: np.ndarray, width: int, height: int) -> Hits:  # fmt: skip
    """Cast one ray through every pixel centre and keep the nearest rectangle hit."""
    R = np.asarray(R_cam_from_world, float)
    t = np.asarray(t_cam_from_world, float).reshape(3)
    C = -R.T @ t
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    rays_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    rays = rays_cam @ R  # world directions (Rᵀ·d for each row)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    best = np.full((height, width), np.inf)
    mat = np.full((height, width), -1, np.int16)
    ax = np.zeros((height, width), np.int8)
    for rect in scene.rects:
        box = _pixel_box(rect, K, R, t, width, height)
        if box is None:
            continue
        r0, r1, c0, c1 = box
        d = rays[r0:r1, c0:c1]
        a, b = [i for i in range(3) if i != rect.axis]
        da = d[..., rect.axis]
        with np.errstate(divide="ignore", invalid="ignore"):
            tt = (rect.at - C[rect.axis]) / da
        pa = C[a] + tt * d[..., a]
        pb = C[b] + tt * d[..., b]
        sub = best[r0:r1, c0:c1]
        hit = (tt > 1e-6) & (tt < sub) & (pa >= rect.lo[0]) & (pa <= rect.hi[0])
        hit &= (pb >= rect.lo[1]) & (pb <= rect.hi[1])
        sub[hit] = tt[hit]
        mat[r0:r1, c0:c1][hit] = rect.material
        ax[r0:r1, c0:c1][hit] = rect.axis
    empty = ~np.isfinite(best)
    xyz = C + rays * np.where(empty, np.nan, best)[..., None]
    return Hits(xyz=xyz, material=mat, axis=ax, depth=best)


def _pixel_box(rect: Rect, K: np.ndarray, R: np.ndarray, t: np.ndarray, width: int,
               height: int) -> tuple[int, int, int, int] | None:  # fmt: skip
    """Pixel rows/cols (r0, r1, c0, c1) that can see `rect`; the whole image when a corner is
    behind the camera; None when it is wholly behind or outside."""
    pc = rect.corners() @ R.T + t
    z = pc[:, 2]
    if np.all(z <= 1e-3):
        return None
    if np.any(z <= 1e-3):
        return 0, height, 0, width
    uv = pc[:, :2] / z[:, None] * K[[0, 1], [0, 1]] + K[:2, 2]
    c0, r0 = np.floor(uv.min(0)).astype(int) - 1
    c1, r1 = np.ceil(uv.max(0)).astype(int) + 1
    c0, r0, c1, r1 = max(c0, 0), max(r0, 0), min(c1, width), min(r1, height)
    if c0 >= c1 or r0 >= r1:
        return None
    return r0, r1, c0, c1


# ----------------------------------------------------------------------------- shading

# Unity-like default: one directional light from above and the side.
_MODEL_LIGHT = np.array([0.35, 0.55, 0.76])


def render_model(scene: Scene, K: np.ndarray, R_cam_from_world: np.ndarray,
                 t_cam_from_world: np.ndarray, width: int = WIDTH,
                 height: int = HEIGHT) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The model's view: (RGB uint8 H×W×3, XYZ float32 H×W×3 with NaN where empty).

    Flat shading: colour = material colour × (0.55 + 0.45·|n·l|), no texture, no fall-off.
    """
    hits = cast(scene, K, R_cam_from_world, t_cam_from_world, width, height)
    colours = np.array([m.model_rgb for m in MATERIALS] + [(0.0, 0.0, 0.0)])
    shade = 0.55 + 0.45 * np.abs(_MODEL_LIGHT)[hits.axis]
    rgb = colours[hits.material] * np.where(hits.material >= 0, shade, 0.0)[..., None]
    img = np.clip(rgb * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return img, hits.xyz.astype(np.float32)


def _hash(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    h = (ix * 374761393 + iy * 668265263 + seed * 2147483647) & 0xFFFFFFFF
    h = ((h ^ (h >> 13)) * 1274126177) & 0xFFFFFFFF
    return ((h ^ (h >> 16)) & 0xFFFF) / 65535.0


def _value_noise(u: np.ndarray, v: np.ndarray, scale: float, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1] on a lattice of `scale` metres (world-fixed)."""
    x, y = u / scale, v / scale
    ix, iy = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = x - ix, y - iy
    fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    n00, n10 = _hash(ix, iy, seed), _hash(ix + 1, iy, seed)
    n01, n11 = _hash(ix, iy + 1, seed), _hash(ix + 1, iy + 1, seed)
    return (n00 * (1 - fx) + n10 * fx) * (1 - fy) + (n01 * (1 - fx) + n11 * fx) * fy


def _texture(hits: Hits) -> np.ndarray:
    """Albedo multiplier (H×W) from world-fixed procedural textures per material."""
    xyz = np.nan_to_num(hits.xyz)
    # in-plane coordinates of each hit: the two axes other than its normal
    uu = np.where(hits.axis == 0, xyz[..., 1], xyz[..., 0])
    vv = np.where(hits.axis == 2, xyz[..., 1], xyz[..., 2])
    tex = np.ones(hits.material.shape)
    kinds = np.array([m.texture for m in MATERIALS] + ["plain"])[hits.material]
    plaster = 0.9 + 0.12 * _value_noise(uu, vv, 0.35, 1) + 0.08 * _value_noise(uu, vv, 0.02, 2)
    grain = 0.85 + 0.1 * np.sin(vv * 3.0 + 6.0 * _value_noise(uu, vv * 0.2, 0.08, 3)) \
        + 0.1 * _value_noise(uu, vv, 0.015, 4)  # fmt: skip
    tu, tv = np.mod(uu, 0.5), np.mod(vv, 0.5)
    grout = (np.minimum(tu, 0.5 - tu) < 0.006) | (np.minimum(tv, 0.5 - tv) < 0.006)
    tile_tint = 0.9 + 0.2 * _hash(np.floor(uu / 0.5).astype(np.int64),
                                  np.floor(vv / 0.5).astype(np.int64), 5)  # fmt: skip
    tiles = np.where(grout, 0.55, tile_tint) * (0.95 + 0.05 * _value_noise(uu, vv, 0.03, 6))
    pu, pv = np.mod(uu, 0.6), np.mod(vv, 0.6)
    seam = (np.minimum(pu, 0.6 - pu) < 0.008) | (np.minimum(pv, 0.6 - pv) < 0.008)
    panels = np.where(seam, 0.8, 0.97 + 0.03 * _value_noise(uu, vv, 0.01, 7))
    glass = 0.8 + 0.35 * _value_noise(uu, vv, 0.6, 8)
    metal = 0.9 + 0.1 * _value_noise(uu, vv, 0.05, 9)
    for name, t in (("plaster", plaster), ("wood", grain), ("tiles", tiles),
                    ("panels", panels), ("glass", glass), ("metal", metal)):  # fmt: skip
        tex = np.where(kinds == name, t, tex)
    return tex


@dataclass(frozen=True)
class PhotoStyle:
    """How the real photo differs from the model (drawn per frame by `photo_style`)."""

    exposure: float = 1.0  # gain before the tone curve (auto exposure changes, 0.6–1.6)
    blur_sigma_px: float = 0.8
    motion_px: float = 0.0  # length of a horizontal motion-blur kernel
    noise_sigma: float = 0.015  # read noise, in 0..1 units
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)


def photo_style(rng: np.random.Generator) -> PhotoStyle:
    return PhotoStyle(
        exposure=float(math.exp(rng.uniform(math.log(0.6), math.log(1.6)))),
        blur_sigma_px=float(rng.uniform(0.5, 1.3)),
        motion_px=float(rng.choice([0.0, 0.0, 0.0, rng.uniform(2.0, 6.0)])),
        noise_sigma=float(rng.uniform(0.008, 0.025)),
        white_balance=tuple(float(v) for v in rng.uniform(0.9, 1.1, 3)),  # type: ignore[arg-type]
    )


def render_photo(scene: Scene, K: np.ndarray, R_cam_from_world: np.ndarray,
                 t_cam_from_world: np.ndarray, rng: np.random.Generator,
                 style: PhotoStyle | None = None, width: int = WIDTH,
                 height: int = HEIGHT) -> np.ndarray:  # fmt: skip
    """The "real" photo (RGB uint8 H×W×3) of the scene at the true pose: textured, lit by the
    point lights (inverse-square fall-off, Lambert), vignetted, exposed, blurred, noisy."""
    style = style or photo_style(rng)
    hits = cast(scene, K, R_cam_from_world, t_cam_from_world, width, height)
    albedo = np.array([m.photo_rgb for m in MATERIALS] + [(0.0, 0.0, 0.0)])[hits.material]
    albedo = albedo * _texture(hits)[..., None]
    xyz = np.nan_to_num(hits.xyz)
    irradiance = np.full(hits.material.shape, 0.18)  # ambient (bounce light)
    for light in scene.lights:
        d = np.asarray(light) - xyz
        r2 = np.maximum(np.einsum("...i,...i->...", d, d), 0.05)
        cos = np.abs(np.take_along_axis(d, hits.axis[..., None].astype(np.int64), -1)[..., 0])
        irradiance += 1.4 * cos / (r2 * np.sqrt(r2))
    emissive = np.array([m.emissive for m in MATERIALS] + [0.0])[hits.material]
    radiance = albedo * (irradiance[..., None] * 0.55) + emissive[..., None] * 1.5
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    r = np.hypot((u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1])
    vignette = np.cos(np.arctan(r)) ** 4
    img = radiance * vignette[..., None] * style.exposure * np.asarray(style.white_balance)
    img = np.clip(img, 0.0, None)
    img = 1.0 - np.exp(-1.6 * img)  # filmic shoulder: bright lights saturate smoothly
    img = img.astype(np.float32)
    if style.motion_px >= 1.0:
        n = int(round(style.motion_px))
        kernel = np.full((1, n), 1.0 / n, np.float32)
        img = cv2.filter2D(img, -1, kernel, borderType=cv2.BORDER_REFLECT)
    img = cv2.GaussianBlur(img, (0, 0), style.blur_sigma_px)
    img = img + rng.normal(0.0, style.noise_sigma, img.shape).astype(np.float32)
    img = img + rng.normal(0.0, 1.0, img.shape).astype(np.float32) * np.sqrt(
        np.clip(img, 0, 1) * 0.0004
    )  # shot noise
    return np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------- trajectories


def look_rotation(yaw_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
    """R_cam_from_world (3, 3) of an OpenCV camera looking along heading `yaw` (from +x towards
    +y), tilted up by `pitch`, rolled clockwise by `roll`, with world z up."""
    yaw, pitch, roll = (math.radians(a) for a in (yaw_deg, pitch_deg, roll_deg))
    f = np.array([math.cos(yaw) * math.cos(pitch), math.sin(yaw) * math.cos(pitch),
                  math.sin(pitch)])  # fmt: skip
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    c, s = math.cos(roll), math.sin(roll)
    r, d = c * r + s * d, -s * r + c * d
    return np.stack([r, d, f])  # rows: camera axes in world coordinates


def pose_from_center(
    R_cam_from_world: np.ndarray, center: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of cam_from_world for a rotation and a camera centre (world metres)."""
    R = np.asarray(R_cam_from_world, float)
    return R, -R @ np.asarray(center, float)


@dataclass(frozen=True)
class TrajectoryFrame:
    index: int
    R_true: np.ndarray  # cam_from_world
    t_true: np.ndarray
    R_drifted: np.ndarray
    t_drifted: np.ndarray
    drift_px: float  # the drift's target size in pixels (the RMSE is measured separately)


# Walk: corridor → room A → corridor → room B → corridor end (centre x, y; heading in degrees).
_WAYPOINTS = [
    (1.0, 0.0), (5.5, 0.0), (6.45, 0.3), (6.45, 2.5), (7.5, 3.8), (6.45, 2.5), (6.45, 0.0),
    (11.0, -0.2), (16.45, -0.3), (16.45, -2.5), (17.5, -3.8), (16.45, -2.5), (16.45, 0.0),
    (22.5, 0.0),
]  # fmt: skip


def drifting_trajectory(n_frames: int = 300, seed: int = 0, K: np.ndarray | None = None,
                        max_drift_px: float = 90.0) -> list[TrajectoryFrame]:  # fmt: skip
    """True poses along a walk through the scene (eye height ~1.6 m, looking around) and the
    tracked poses that drift from them.

    Drift (paper 002 §5, Fig. 10): a smooth random rotation and translation error whose size in
    pixels wanders log-uniformly between 1 and `max_drift_px` along the walk, growing between
    the device's own relocalisations.
    """
    rng = np.random.default_rng(seed)
    K = intrinsics() if K is None else K
    f = float(K[0, 0])
    pts = np.array(_WAYPOINTS)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    at = np.linspace(0, s[-1], n_frames)
    xy = np.stack([np.interp(at, s, pts[:, 0]), np.interp(at, s, pts[:, 1])], 1)
    heading = np.degrees(np.unwrap(np.arctan2(*np.gradient(xy, axis=0)[:, ::-1].T)))
    heading = _smooth(heading, 9)
    phase = rng.uniform(0, 2 * np.pi, 3)
    i = np.arange(n_frames)
    look = 30.0 * np.sin(i / 11.0 + phase[0]) + 10.0 * np.sin(i / 4.3 + phase[1])
    pitch = -4.0 + 7.0 * np.sin(i / 17.0 + phase[2])
    roll = 2.0 * np.sin(i / 23.0)
    z = 1.6 + 0.03 * np.sin(i / 2.0)
    # drift size: log-uniform between 1 px and max_drift_px, a smooth random walk
    walk = _smooth(np.cumsum(rng.normal(0, 0.35, n_frames)), 15)
    walk = (walk - walk.min()) / max(np.ptp(walk), 1e-9)
    drift_px = np.exp(np.log(1.0) + walk * (np.log(max_drift_px) - np.log(1.0)))
    axes = _smooth(rng.normal(size=(n_frames, 3)), 25)
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    dirs = _smooth(rng.normal(size=(n_frames, 3)), 25)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    out = []
    for k in range(n_frames):
        R = look_rotation(heading[k] + look[k], pitch[k], roll[k])
        C = np.array([xy[k, 0], xy[k, 1], z[k]])
        R_true, t_true = pose_from_center(R, C)
        # split the drift between rotation (px ≈ f·angle) and translation (px ≈ f·|dt|/2.5 m)
        share = 0.7
        angle = share * drift_px[k] / f
        dt_m = (1 - share) * drift_px[k] / f * 2.5
        dR = cv2.Rodrigues(axes[k] * angle)[0]
        R_d = dR @ R_true
        C_d = C + dirs[k] * dt_m
        R_d, t_d = pose_from_center(R_d, C_d)
        out.append(TrajectoryFrame(k, R_true, t_true, R_d, t_d, float(drift_px[k])))
    return out


def _smooth(x: np.ndarray, width: int) -> np.ndarray:
    """Moving average along axis 0 with edge padding (keeps the length)."""
    x = np.asarray(x, float)
    kernel = np.ones(width) / width
    pad = width // 2
    if x.ndim == 1:
        return np.convolve(np.pad(x, (pad, width - 1 - pad), mode="edge"), kernel, "valid")
    return np.stack([_smooth(x[:, j], width) for j in range(x.shape[1])], 1)


@dataclass(frozen=True)
class FramePair:
    """One benchmark frame: the photo at the true pose, the model render + XYZ at the drifted
    pose, and the truth."""

    photo: np.ndarray
    render: np.ndarray
    xyz: np.ndarray
    K: np.ndarray
    frame: TrajectoryFrame


def make_frame(scene: Scene, frame: TrajectoryFrame, K: np.ndarray, seed: int,
               width: int = WIDTH, height: int = HEIGHT) -> FramePair:  # fmt: skip
    rng = np.random.default_rng([seed, frame.index])
    photo = render_photo(scene, K, frame.R_true, frame.t_true, rng, width=width, height=height)
    render, xyz = render_model(scene, K, frame.R_drifted, frame.t_drifted, width, height)
    return FramePair(photo, render, xyz, K, frame)
