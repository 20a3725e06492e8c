"""Synthetic rig captures with exact depth (issue 16): a TunnelCAM-like ring of cameras
(paper 000 §2: seven cameras covering the full viewing circle, neighbours overlapping) at a
station of the synthetic tunnel of `services.inspection.synthetic`, rendered by casting every
pixel's ray onto the lining analytically.

The lining is the tunnel's cylinder at the station: axis through the centreline point at the
station along its tangent (exact for a straight tunnel; on `make_tunnel`'s gentle curves the
tangent cylinder departs from the true one by s²/(2·R_curve), 8 mm 5 m away on a 1,500 m
curve), radius r plus the defect model's deviation (`synthetic._defect_depth`, + outward: a
spall). A ray x(λ) = o + λ·d meets the cylinder where |(o − c)⊥ + λ·d⊥|² = ρ² (⊥: the part
normal to the axis), the larger root from inside; with defects ρ = r + dev(s, θ) at the hit,
iterated to a fixed point (the deviation varies slowly, so a few rounds converge to 1e-6 m).

The lining's texture is a function of the world point (chainage, arc length around), so every
camera and every capture sees the same concrete: multi-octave value noise (concrete), dark
formwork joints (a ring every 10 m as in `make_tunnel`, a panel joint every 1.5 m of arc and
across every 1.2 m), tie holes, a wet invert, and exposed aggregate where the spall is deeper
than 5 mm. Octaves finer than the pixel footprint fade out (analytic anti-aliasing), so a
small render is not aliased noise. Images then take a per-camera exposure (± `exposure_spread`
stops), the rig's LED fall-off with distance, vignetting (cos⁴-like) and sensor noise.

Frames as in services/inspection/rigs.py: x_cam = R_cam_from_rig·x_rig + t, x_rig =
R_rig_from_world·X + t (OpenCV camera axes). Pixels: origin at the top-left pixel's corner,
so pixel (col, row) shows the ray through (col + ½, row + ½) of K.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.inspection.synthetic import BLUE_MOUNTAIN_DEFECTS, Defect, _defect_depth, centreline

FIXED_POINT_ROUNDS = 8  # defect refinement rounds (converges well below 1e-6 m)
RING_JOINT_SPACING_M = 10.0  # construction joints, as make_tunnel's colours
PANEL_ARC_M = 1.5  # formwork panels around the lining
PANEL_LENGTH_M = 1.2  # and along it
JOINT_WIDTH_M = 0.018
NOISE_CELLS_M = (0.64, 0.16, 0.04, 0.012)  # concrete noise octaves (lattice cell sizes)
NOISE_AMPLITUDES = (0.10, 0.10, 0.10, 0.08)


@dataclass(frozen=True)
class TunnelModel:
    """The synthetic tunnel's geometry (the defaults of `synthetic.make_tunnel`)."""

    radius_m: float = 3.5
    origin: tuple[float, float, float] = (500_000.0, 7_000_000.0, 120.0)
    azimuth_deg: float = 20.0
    slope: float = 0.004
    curve_radius_m: float | None = None
    defects: tuple[Defect, ...] = BLUE_MOUNTAIN_DEFECTS

    def frame_at(self, station: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(centre, tangent, crown, right) at a chainage: unit axes, angles clockwise from the
        crown looking along the tunnel (θ = atan2(·right, ·crown), as make_tunnel)."""
        c, t = centreline(
            np.array([float(station)]),
            origin=np.asarray(self.origin, dtype=np.float64),
            azimuth_deg=self.azimuth_deg,
            slope=self.slope,
            curve_radius_m=self.curve_radius_m,
        )
        centre, tangent = c[0], t[0]
        z = np.array([0.0, 0.0, 1.0])
        crown = z - (tangent @ z) * tangent
        crown /= np.linalg.norm(crown)
        right = np.cross(tangent, crown)
        return centre, tangent, crown, right

    def surface_coords(
        self, station: float, points: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(chainage m, angle deg, distance from the axis m) of world points (…, 3), in the
        tangent cylinder at `station` (chainage = station + distance along the tangent,
        divided by √(1 + slope²) as make_tunnel's arc length of the horizontal path)."""
        centre, tangent, crown, right = self.frame_at(station)
        d = np.asarray(points, dtype=np.float64) - centre
        along = d @ tangent
        s = station + along / math.sqrt(1.0 + self.slope**2)
        radial = d - along[..., None] * tangent
        theta = np.degrees(np.arctan2(radial @ right, radial @ crown)) % 360.0
        return s, theta, np.linalg.norm(radial, axis=-1)

    def deviation_mm(self, s: np.ndarray, theta_deg: np.ndarray) -> np.ndarray:
        return _defect_depth(s, theta_deg, self.radius_m, self.defects)


@dataclass
class RenderedCapture:
    """A rendered capture: per camera a BGR image, its exact depth (metres along the camera z,
    inf where the ray meets no lining), intrinsics (pixel-corner origin), and the poses."""

    images: list[np.ndarray]  # (h, w, 3) uint8 BGR
    depth: list[np.ndarray]  # (h, w) float32
    K: list[np.ndarray]  # (3, 3)
    R_cam_from_rig: list[np.ndarray]
    t_cam_from_rig: list[np.ndarray]
    R_rig_from_world: np.ndarray
    t_rig_from_world: np.ndarray
    exposures: list[float]  # relative exposure of each camera (1 = nominal)
    station: float
    tunnel: TunnelModel
    names: list[str] = field(default_factory=list)
    truth: dict = field(default_factory=dict)

    @property
    def sizes(self) -> list[tuple[int, int]]:
        return [(img.shape[1], img.shape[0]) for img in self.images]

    def cam_from_world(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        R = self.R_cam_from_rig[i] @ self.R_rig_from_world
        t = self.R_cam_from_rig[i] @ self.t_rig_from_world + self.t_cam_from_rig[i]
        return R, t

    def world_points(self, i: int) -> np.ndarray:
        """(h, w, 3) world points of camera i's pixel centres (NaN where no surface)."""
        h, w = self.depth[i].shape
        rays_cam = _pixel_rays(self.K[i], w, h)
        R, t = self.cam_from_world(i)
        centre = -R.T @ t
        depth = self.depth[i].astype(np.float64)
        depth = np.where(np.isfinite(depth), depth, np.nan)
        return centre + (rays_cam @ R) * depth[..., None]


def _pixel_rays(K: np.ndarray, w: int, h: int) -> np.ndarray:
    """(h, w, 3) camera-frame rays with z = 1 through the pixel centres (corner origin)."""
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    x = (u - K[0, 2]) / K[0, 0] - K[0, 1] * (v - K[1, 2]) / (K[0, 0] * K[1, 1])
    y = (v - K[1, 2]) / K[1, 1]
    return np.stack([x, y, np.ones_like(x)], axis=-1)


def ring_rig(
    n_cameras: int, *, ring_radius_m: float
) -> tuple[list[np.ndarray], list[np.ndarray], list[str]]:
    """Cameras on a ring around the rig's z axis looking outward (as synthetic.make_rig_capture):
    camera i looks along (cos a, sin a, 0), a = 2πi/n, its image y axis is rig −z, so image x
    runs around the ring and neighbours overlap side by side."""
    Rs, ts, names = [], [], []
    for i in range(n_cameras):
        a = 2 * math.pi * i / n_cameras
        z_cam = np.array([math.cos(a), math.sin(a), 0.0])
        y_cam = np.array([0.0, 0.0, -1.0])
        x_cam = np.cross(y_cam, z_cam)
        R = np.stack([x_cam, y_cam, z_cam])
        Rs.append(R)
        ts.append(-R @ (ring_radius_m * z_cam))
        names.append(f"cam{i}")
    return Rs, ts, names


def _hash01(ix: np.ndarray, iy: np.ndarray, salt: int) -> np.ndarray:
    """A deterministic uniform [0, 1) per integer lattice point (a 64-bit integer mix)."""
    with np.errstate(over="ignore"):
        h = ix.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)
        h ^= iy.astype(np.uint64) * np.uint64(0xC2B2AE3D27D4EB4F) + np.uint64(salt * 0x165667B1)
        h ^= h >> np.uint64(31)
        h *= np.uint64(0xBF58476D1CE4E5B9)
        h ^= h >> np.uint64(29)
    return (h >> np.uint64(11)).astype(np.float64) / float(1 << 53)


def _value_noise(u: np.ndarray, v: np.ndarray, cell: float, period: int, salt: int) -> np.ndarray:
    """Smooth value noise in [-0.5, 0.5) on a lattice of `cell` metres, periodic in v with
    `period` cells (the lining closes on itself)."""
    fu, fv = u / cell, v / cell
    iu, iv = np.floor(fu), np.floor(fv)
    au, av = fu - iu, fv - iv
    au = au * au * (3 - 2 * au)
    av = av * av * (3 - 2 * av)
    iu = iu.astype(np.int64)
    iv = iv.astype(np.int64)
    v0, v1 = iv % period, (iv + 1) % period
    n00 = _hash01(iu, v0, salt)
    n10 = _hash01(iu + 1, v0, salt)
    n01 = _hash01(iu, v1, salt)
    n11 = _hash01(iu + 1, v1, salt)
    top = n00 + (n10 - n00) * au
    bottom = n01 + (n11 - n01) * au
    return top + (bottom - top) * av - 0.5


def _joint(x: np.ndarray, spacing: float, width: float, footprint: np.ndarray) -> np.ndarray:
    """Coverage (0..1) of dark joint lines every `spacing` metres, widened to the footprint
    so a thin joint does not alias."""
    d = np.abs(((x + spacing / 2) % spacing) - spacing / 2)
    half = np.maximum(width / 2, footprint / 2)
    return np.clip(1.0 - d / half, 0.0, 1.0) * np.minimum(1.0, width / np.maximum(footprint, 1e-9))


def lining_albedo(
    tunnel: TunnelModel,
    s: np.ndarray,
    theta_deg: np.ndarray,
    footprint_m: np.ndarray,
    dev_mm: np.ndarray | None = None,
) -> np.ndarray:
    """BGR albedo (…, 3) in 0..1 of lining points (chainage, angle; `dev_mm` their
    deviation if known), with octaves finer than `footprint_m` (the pixel's size on the
    lining) faded out."""
    r = tunnel.radius_m
    arc = np.radians(theta_deg) * r
    grey = np.full(s.shape, 0.52)
    for k, (cell, amp) in enumerate(zip(NOISE_CELLS_M, NOISE_AMPLITUDES, strict=True)):
        period = max(1, int(round(2 * math.pi * r / cell)))
        cell_v = 2 * math.pi * r / period
        fade = np.clip(1.5 - footprint_m / cell, 0.0, 1.0)  # 0 once a pixel spans 1.5 cells
        grey += amp * fade * _value_noise(s, arc, cell_v, period, salt=k + 1) * 2
    # formwork: ring joints, panel joints around and across, tie holes at panel centres
    ring = _joint(s, RING_JOINT_SPACING_M, 0.04, footprint_m)
    panel_around = _joint(arc, PANEL_ARC_M, JOINT_WIDTH_M, footprint_m)
    panel_along = _joint(s, PANEL_LENGTH_M, JOINT_WIDTH_M, footprint_m)
    ds = np.abs(((s + PANEL_LENGTH_M / 2) % PANEL_LENGTH_M) - PANEL_LENGTH_M / 2)
    da = np.abs((arc % PANEL_ARC_M) - PANEL_ARC_M / 2)
    tie = np.clip(1.0 - np.hypot(ds, da) / np.maximum(0.02, footprint_m), 0.0, 1.0)
    grey *= 1.0 - 0.55 * np.maximum(ring, 0.0)
    grey *= 1.0 - 0.35 * np.maximum(panel_around, panel_along)
    grey *= 1.0 - 0.5 * tie
    bgr = np.stack([grey * 1.03, grey, grey * 0.97], axis=-1)
    wet = np.abs(((theta_deg - 180.0 + 180.0) % 360.0) - 180.0) < 35.0
    bgr[wet] *= np.array([0.72, 0.74, 0.78])
    dev = tunnel.deviation_mm(s, theta_deg) if dev_mm is None else dev_mm
    spall = np.clip((dev - 5.0) / 5.0, 0.0, 1.0)[..., None]
    aggregate = np.stack([grey * 0.55, grey * 0.8, grey * 1.25], axis=-1)  # reddish (BGR)
    bgr = bgr * (1 - spall) + aggregate * spall
    return np.clip(bgr, 0.0, 1.0)


def cast_rays(
    tunnel: TunnelModel, station: float, origin: np.ndarray, rays: np.ndarray
) -> np.ndarray:
    """Ray parameter λ (…,) at which o + λ·d meets the lining (inf: never, e.g. parallel to
    the axis); `rays` (…, 3) world directions, not necessarily unit."""
    return _cast(tunnel, station, origin, rays)[0]


def _cast(
    tunnel: TunnelModel, station: float, origin: np.ndarray, rays: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(λ, chainage, angle, deviation mm) of each ray's hit, shaped like rays[..., 0]."""
    centre, tangent, _, _ = tunnel.frame_at(station)
    o = np.asarray(origin, dtype=np.float64) - centre
    o_perp = o - (o @ tangent) * tangent
    d_perp = rays - (rays @ tangent)[..., None] * tangent
    a = np.einsum("...k,...k->...", d_perp, d_perp)
    b = 2.0 * (d_perp @ o_perp)
    oo = float(o_perp @ o_perp)

    def solve(a: np.ndarray, b: np.ndarray, rho: np.ndarray | float) -> np.ndarray:
        disc = b * b - 4.0 * a * (oo - np.asarray(rho) ** 2)
        good = (a > 1e-12) & (disc >= 0)
        with np.errstate(invalid="ignore", divide="ignore"):
            root = (-b + np.sqrt(np.where(good, disc, 0.0))) / (2.0 * np.where(good, a, 1.0))
        return np.where(good & (root > 0), root, np.inf)

    lam = solve(a, b, tunnel.radius_m)
    # only rays landing near a defect need the fixed point on ρ = r + dev(s, θ)
    flat_lam, flat_rays = lam.reshape(-1), rays.reshape(-1, 3)
    flat_a, flat_b = a.reshape(-1), b.reshape(-1)
    hit = o + np.where(np.isfinite(flat_lam), flat_lam, 0.0)[:, None] * flat_rays + centre
    s, theta, _ = tunnel.surface_coords(station, hit)
    near = np.zeros(len(s), dtype=bool)
    for d in tunnel.defects:
        dth = np.abs((theta - d.angle_deg + 180.0) % 360.0 - 180.0)
        reach_deg = math.degrees(d.width_m / 2 / tunnel.radius_m) + 2.0
        near |= (np.abs(s - d.chainage_m) < d.length_m / 2 + 0.1) & (dth < reach_deg)
    idx = np.flatnonzero(near & np.isfinite(flat_lam))
    dev = np.zeros(len(s))
    if len(idx):
        sub_a, sub_b, sub_rays, sub = flat_a[idx], flat_b[idx], flat_rays[idx], flat_lam[idx]
        for _ in range(FIXED_POINT_ROUNDS):
            p = o + np.where(np.isfinite(sub), sub, 0.0)[:, None] * sub_rays + centre
            s_i, th_i, _ = tunnel.surface_coords(station, p)
            new = solve(sub_a, sub_b, tunnel.radius_m + tunnel.deviation_mm(s_i, th_i) / 1000.0)
            done = np.nanmax(np.abs(np.where(np.isfinite(new), new - sub, 0.0))) < 1e-9
            sub = new
            if done:
                break
        flat_lam = flat_lam.copy()
        flat_lam[idx] = sub
        p = o + np.where(np.isfinite(sub), sub, 0.0)[:, None] * sub_rays + centre
        s[idx], theta[idx], _ = tunnel.surface_coords(station, p)
        dev[idx] = tunnel.deviation_mm(s[idx], theta[idx])
    shape = lam.shape
    return flat_lam.reshape(shape), s.reshape(shape), theta.reshape(shape), dev.reshape(shape)


def render_rig_capture(
    *,
    station: float,
    seed: int,
    width: int = 320,
    height: int = 256,
    exposure_spread: float = 0.5,
    tunnel: TunnelModel | None = None,
    n_cameras: int = 7,
    hfov_deg: float = 90.0,
    ring_radius_m: float = 0.25,
    noise_sigma: float = 1.5,
    vignetting: float = 0.35,
    pose_jitter: bool = True,
) -> RenderedCapture:
    """Render one capture of a ring rig at chainage `station` (metres) of `tunnel` (default:
    the synthetic Blue Mountain tunnel, straight). The rig's axis follows the tunnel with a
    seeded offset (±0.15 m) and tilt (±2°) and roll, as a hand-carried rig (paper 000 Fig. 1).
    `exposure_spread`: each camera's exposure is 2^(±spread) stops around nominal (seeded).
    Deterministic in (station, seed and the arguments)."""
    if width < 8 or height < 8:
        raise ValueError("width and height must be at least 8 pixels")
    if not 10.0 <= hfov_deg <= 150.0:
        raise ValueError("hfov_deg must be in [10, 150]")
    if n_cameras < 2:
        raise ValueError("a rig needs at least 2 cameras")
    tunnel = tunnel or TunnelModel()
    rng = np.random.default_rng([seed, int(round(station * 1000))])
    f = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
    K = np.array([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])
    R_cr, t_cr, names = ring_rig(n_cameras, ring_radius_m=ring_radius_m)

    centre, tangent, crown, right = tunnel.frame_at(station)
    if pose_jitter:
        offset = rng.uniform(-0.15, 0.15, 2)
        tilt = np.radians(rng.uniform(-2.0, 2.0, 2))
        roll = rng.uniform(-8.0, 8.0)
    else:
        offset, tilt, roll = np.zeros(2), np.zeros(2), 0.0
    z_rig = tangent + tilt[0] * crown + tilt[1] * right
    z_rig /= np.linalg.norm(z_rig)
    r = math.radians(roll)
    x_rig = math.cos(r) * crown + math.sin(r) * right
    x_rig -= (x_rig @ z_rig) * z_rig
    x_rig /= np.linalg.norm(x_rig)
    y_rig = np.cross(z_rig, x_rig)
    R_world_from_rig = np.stack([x_rig, y_rig, z_rig], axis=1)
    C_rig = centre + offset[0] * crown + offset[1] * right
    R_rw = R_world_from_rig.T
    t_rw = -R_rw @ C_rig

    exposures = [float(2.0 ** (exposure_spread * u)) for u in rng.uniform(-1, 1, n_cameras)]
    rays_cam = _pixel_rays(K, width, height)
    uu = (np.arange(width) + 0.5 - K[0, 2]) / (width / 2)
    vv = (np.arange(height) + 0.5 - K[1, 2]) / (width / 2)
    r2 = uu[None, :] ** 2 + vv[:, None] ** 2
    vignette = 1.0 - vignetting * r2 / max(1.0, float(r2.max()))
    cos_px = 1.0 / np.linalg.norm(rays_cam, axis=-1)  # cos of the ray's angle off axis

    images, depths = [], []
    for i in range(n_cameras):
        R = R_cr[i] @ R_rw
        t = R_cr[i] @ t_rw + t_cr[i]
        cam_centre = -R.T @ t
        rays = rays_cam @ R  # world directions with camera z = 1
        lam, s, theta, dev = _cast(tunnel, station, cam_centre, rays)
        depth = lam.astype(np.float32)  # z = 1 rays: λ is the depth
        hit = cam_centre + rays * np.where(np.isfinite(lam), lam, 0.0)[..., None]
        # footprint: pixel size on the lining, grown by the incidence (normal ≈ radial)
        dist = np.where(np.isfinite(lam), lam, 1e3) / cos_px
        normal = hit - centre - ((hit - centre) @ tangent)[..., None] * tangent
        normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-9)
        unit = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
        cos_inc = np.clip(np.abs(np.einsum("...k,...k->...", unit, normal)), 0.2, 1.0)
        footprint = dist / f / cos_inc
        albedo = lining_albedo(tunnel, s, theta, footprint, dev)
        # the rig's LEDs: light falls off with the distance from the rig (paper 000 §2)
        to_rig = np.linalg.norm(hit - C_rig, axis=-1)
        light = 1.0 / (1.0 + (to_rig / 4.0) ** 2) * 2.0
        radiance = albedo * (light * cos_inc**0.5)[..., None]
        value = radiance * exposures[i] * vignette[..., None] * 255.0
        value = value + rng.normal(0.0, noise_sigma, value.shape)
        value[~np.isfinite(lam)] = 0.0
        images.append(np.clip(np.round(value), 0, 255).astype(np.uint8))
        depth[~np.isfinite(lam)] = np.inf
        depths.append(depth)
    truth = {
        "station": float(station),
        "rig_centre": C_rig.tolist(),
        "radius_m": tunnel.radius_m,
        "axis_point": centre.tolist(),
        "axis_direction": tangent.tolist(),
        "f_px": f,
        "hfov_deg": hfov_deg,
        "ring_radius_m": ring_radius_m,
    }
    return RenderedCapture(
        images=images,
        depth=depths,
        K=[K.copy() for _ in range(n_cameras)],
        R_cam_from_rig=R_cr,
        t_cam_from_rig=t_cr,
        R_rig_from_world=R_rw,
        t_rig_from_world=t_rw,
        exposures=exposures,
        station=float(station),
        tunnel=tunnel,
        names=names,
        truth=truth,
    )


# ------------------------------------------------------------------ helpers for the API/demo


def rig_spec(capture: RenderedCapture, name: str = "TunnelCAM (synthetic)") -> dict:
    """The `POST /sites/{id}/rigs` body of the rendered rig (intrinsics with the pixel-corner
    origin, `cam_from_rig` as rotation matrices)."""
    return {
        "name": name,
        "cameras": [
            {
                "name": capture.names[i] if capture.names else f"cam{i}",
                "intrinsics": {
                    "fx": float(K[0, 0]),
                    "fy": float(K[1, 1]),
                    "cx": float(K[0, 2]),
                    "cy": float(K[1, 2]),
                    "width": int(w),
                    "height": int(h),
                },
                "cam_from_rig": {"rotation_matrix": R.tolist(), "translation": t.tolist()},
            }
            for i, (K, R, t, (w, h)) in enumerate(
                zip(
                    capture.K,
                    capture.R_cam_from_rig,
                    capture.t_cam_from_rig,
                    capture.sizes,
                    strict=True,
                )
            )
        ],
    }


def observations(capture: RenderedCapture, *, per_camera: int = 12, seed: int = 0) -> list[dict]:
    """Exact 2D–3D observations (pixel ↔ lining point) in every camera, e.g. ground control
    targets on the lining, for `POST /rigs/{id}/captures` (joint registration, eq. 1)."""
    rng = np.random.default_rng(seed)
    out = []
    for i, depth in enumerate(capture.depth):
        h, w = depth.shape
        X = capture.world_points(i)
        rows = rng.integers(h // 10, h - h // 10, per_camera)
        cols = rng.integers(w // 10, w - w // 10, per_camera)
        for r, c in zip(rows.tolist(), cols.tolist(), strict=True):
            if not np.isfinite(X[r, c]).all():
                continue
            out.append(
                {
                    "camera": capture.names[i] if capture.names else f"cam{i}",
                    "x": c + 0.5,
                    "y": r + 0.5,
                    "X": float(X[r, c, 0]),
                    "Y": float(X[r, c, 1]),
                    "Z": float(X[r, c, 2]),
                }
            )
    return out


def encode_png(image: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise ValueError("cannot encode the image as PNG")
    return buf.tobytes()
