"""Synthetic tunnels with known truth: paper 000's Blue Mountain dam outflow tunnel (300 m,
7 m diameter) as the default, with noise, outliers, an optional gentle horizontal curve and
placed defects (a spall: lining missing, deviation > 0; a bulge or deposit: deviation < 0).

The centreline starts at `origin` (survey coordinates, e.g. UTM) heading `azimuth_deg`
(from +x towards +y) with a small `slope`; the crown is the direction around the axis closest
to world +z and angles grow clockwise looking along the tunnel (as in services/inspection).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Defect:
    chainage_m: float  # centre, metres along the centreline from its start
    angle_deg: float  # centre, degrees clockwise from the crown
    length_m: float  # along the tunnel
    width_m: float  # around the tunnel (arc length)
    depth_mm: float  # signed like the deviation: + outward (spall), − inward (bulge)


BLUE_MOUNTAIN_DEFECTS = (
    Defect(chainage_m=87.0, angle_deg=60.0, length_m=1.6, width_m=1.1, depth_mm=25.0),
    Defect(chainage_m=205.0, angle_deg=250.0, length_m=2.0, width_m=1.4, depth_mm=-35.0),
)


@dataclass
class Tunnel:
    points: np.ndarray  # (n, 3) float64, survey coordinates (metres)
    colors: np.ndarray  # (n, 3) uint8
    confidence: np.ndarray  # (n,) float32: pairs that saw the point (paper 000)
    is_outlier: np.ndarray  # (n,) bool
    chainage: np.ndarray  # (n,) true chainage of surface points (outliers: their slice)
    angle_deg: np.ndarray  # (n,) true angle
    deviation_mm: np.ndarray  # (n,) true deviation from the design cylinder (no noise)
    truth: dict = field(default_factory=dict)


def centreline(
    s: np.ndarray,
    *,
    origin: np.ndarray,
    azimuth_deg: float,
    slope: float,
    curve_radius_m: float | None,
) -> tuple[np.ndarray, np.ndarray]:
    """Centre (n, 3) and unit tangent (n, 3) at arc lengths s (n,) of the horizontal path."""
    a = math.radians(azimuth_deg)
    h = np.array([math.cos(a), math.sin(a), 0.0])
    left = np.array([-math.sin(a), math.cos(a), 0.0])
    z = np.array([0.0, 0.0, 1.0])
    s = np.asarray(s, dtype=np.float64)
    if curve_radius_m:
        phi = s / curve_radius_m
        along = curve_radius_m * np.sin(phi)
        side = curve_radius_m * (1.0 - np.cos(phi))
        tangent_h = np.cos(phi)[:, None] * h + np.sin(phi)[:, None] * left
    else:
        along, side = s, np.zeros_like(s)
        tangent_h = np.broadcast_to(h, (len(s), 3))
    centre = origin + along[:, None] * h + side[:, None] * left + (slope * s)[:, None] * z
    tangent = tangent_h + slope * z
    tangent = tangent / np.linalg.norm(tangent, axis=1, keepdims=True)
    return centre, tangent


def _defect_depth(s: np.ndarray, theta_deg: np.ndarray, radius: float, defects) -> np.ndarray:
    """Deviation (mm) of the lining: flat-bottomed patches with cosine edges 15 % wide."""
    dev = np.zeros_like(s)
    for d in defects:
        ds = np.abs(s - d.chainage_m) / (d.length_m / 2)
        dth = np.abs((theta_deg - d.angle_deg + 180.0) % 360.0 - 180.0)
        dt = np.radians(dth) * radius / (d.width_m / 2)
        t = np.maximum(ds, dt)  # 0 at the centre, 1 at the rim
        taper = np.where(t <= 0.85, 1.0, 0.5 * (1 + np.cos(np.pi * (t - 0.85) / 0.15)))
        dev += np.where(t < 1.0, taper, 0.0) * d.depth_mm
    return dev


def make_tunnel(
    n_points: int,
    *,
    length_m: float = 300.0,
    radius_m: float = 3.5,
    noise_mm: float = 5.0,
    outlier_ratio: float = 0.2,
    curve_radius_m: float | None = None,
    defects: tuple[Defect, ...] = BLUE_MOUNTAIN_DEFECTS,
    origin: tuple[float, float, float] = (500_000.0, 7_000_000.0, 120.0),
    azimuth_deg: float = 20.0,
    slope: float = 0.004,
    seed: int = 0,
) -> Tunnel:
    """A tunnel point cloud: surface points uniform in (chainage, angle), Gaussian radial
    noise, and outliers uniform in the tunnel's volume (radius 0.2r…1.2r), as dense stereo
    leaves them. Confidence is higher on the surface than on outliers, so a threshold helps."""
    rng = np.random.default_rng(seed)
    n_out = int(round(n_points * outlier_ratio))
    s = rng.uniform(0.0, length_m, n_points)
    theta = rng.uniform(0.0, 360.0, n_points)
    dev = _defect_depth(s, theta, radius_m, defects)
    is_out = np.zeros(n_points, dtype=bool)
    is_out[rng.choice(n_points, n_out, replace=False)] = True
    rad = radius_m + dev / 1000.0 + rng.normal(0.0, noise_mm / 1000.0, n_points)
    rad[is_out] = rng.uniform(0.2 * radius_m, 1.2 * radius_m, n_out)
    centre, tangent = centreline(
        s,
        origin=np.asarray(origin, dtype=np.float64),
        azimuth_deg=azimuth_deg,
        slope=slope,
        curve_radius_m=curve_radius_m,
    )
    z = np.array([0.0, 0.0, 1.0])
    crown = z - (tangent @ z)[:, None] * tangent
    crown /= np.linalg.norm(crown, axis=1, keepdims=True)
    right = np.cross(tangent, crown)
    th = np.radians(theta)[:, None]
    radial = np.cos(th) * crown + np.sin(th) * right
    points = centre + rad[:, None] * radial
    # Concrete grey, darker rings at every 10 m construction joint, a wet invert, noise.
    grey = 150 + 20 * np.sin(theta / 9.0) + rng.normal(0, 8, n_points)
    grey -= 60 * (np.abs(((s + 5.0) % 10.0) - 5.0) > 4.9)
    wet = np.abs(theta - 180.0) < 35.0
    rgb = np.stack([grey, grey, grey + 6], axis=1)
    rgb[wet] *= np.array([0.7, 0.75, 0.85])
    rgb[dev > 5.0] = [200, 120, 90]  # exposed aggregate
    colors = np.clip(rgb, 0, 255).astype(np.uint8)
    confidence = np.where(
        is_out, rng.uniform(1.0, 4.0, n_points), rng.uniform(3.0, 12.0, n_points)
    ).astype(np.float32)
    dev[is_out] = 0.0
    c0, t0 = centreline(
        np.array([0.0]),
        origin=np.asarray(origin, dtype=np.float64),
        azimuth_deg=azimuth_deg,
        slope=slope,
        curve_radius_m=curve_radius_m,
    )
    truth = {
        "length_m": length_m,
        "radius_m": radius_m,
        "noise_mm": noise_mm,
        "outlier_ratio": outlier_ratio,
        "curve_radius_m": curve_radius_m,
        "origin": list(origin),
        "axis_point": c0[0].tolist(),
        "axis_direction": t0[0].tolist(),
        "defects": [d.__dict__ for d in defects],
    }
    return Tunnel(points, colors, confidence, is_out, s, theta, dev, truth)


def load_tunnel_demo(
    session: Any,
    storage: Any,
    site_id: int,
    *,
    n_points: int = 300_000,
    seed: int = 7,
    curve_radius_m: float | None = 1500.0,
    created_by: str | None = "demo",
) -> Any:
    """The demo tunnel on a site: a 300 m, 7 m-diameter tunnel with 5 mm noise, 20 %
    outliers, a gentle curve (radius `curve_radius_m`), a 25 mm spall and a 35 mm bulge,
    stored as LAZ and processed at once (no job queue). Returns the PointCloud (flushed)."""
    import tempfile
    from pathlib import Path

    from services.inspection import point_clouds, point_io

    t = make_tunnel(n_points, curve_radius_m=curve_radius_m, seed=seed)
    with tempfile.TemporaryDirectory(prefix="tunnel-demo-") as tmp:
        path = Path(tmp) / "blue-mountain.laz"
        offset = np.floor(t.points.min(axis=0))
        point_io.write_las(
            path,
            (t.points - offset).astype(np.float32),
            offset,
            colors=t.colors,
            confidence=t.confidence,
            compress=True,
        )
        import hashlib

        data = path.read_bytes()
        pc, _ = point_clouds.create_point_cloud(
            session,
            storage,
            None,
            site_id,
            path,
            size=len(data),
            sha256=hashlib.sha256(data).hexdigest(),
            name="Blue Mountain dam outflow tunnel (synthetic, paper 000)",
            params={"min_confidence": 2.0},
            created_by=created_by,
        )
    point_clouds.process_point_cloud(session, storage, pc.id)
    return pc


@dataclass
class RigScene:
    """A TunnelCAM-like rig (cameras on a ring looking outward) in a 7 m tunnel."""

    K: list[np.ndarray]
    sizes: list[tuple[int, int]]
    R_cam_from_rig: list[np.ndarray]
    t_cam_from_rig: list[np.ndarray]
    R_rig_from_world: np.ndarray
    t_rig_from_world: np.ndarray
    uv: np.ndarray  # (m, 2) px, noisy
    X: np.ndarray  # (m, 3) world metres
    cam: np.ndarray  # (m,) camera index


def _rot(axis: str, deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def make_rig_capture(
    *,
    n_cameras: int = 7,
    points_per_camera: tuple[int, ...] | int = 12,
    noise_px: float = 1.0,
    outlier_ratio: float = 0.0,
    seed: int = 0,
) -> RigScene:
    """Cameras on a 0.25 m ring around the rig's z axis, looking outward at the lining of a
    3.5 m-radius tunnel along world +x; keypoints on the lining seen by each camera."""
    rng = np.random.default_rng(seed)
    counts = (
        [points_per_camera] * n_cameras
        if isinstance(points_per_camera, int)
        else list(points_per_camera)
    )
    w, h, f = 1280, 1024, 900.0
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    Rc, tc = [], []
    for i in range(n_cameras):
        # camera i looks along rig direction (cos a, sin a, 0); its y axis is rig −z
        a = 2 * math.pi * i / n_cameras
        z_cam = np.array([math.cos(a), math.sin(a), 0.0])
        y_cam = np.array([0.0, 0.0, -1.0])
        x_cam = np.cross(y_cam, z_cam)
        R = np.stack([x_cam, y_cam, z_cam])  # rows: camera axes in rig coordinates
        centre = 0.25 * z_cam
        Rc.append(R)
        tc.append(-R @ centre)
    # the rig's frame: its z along the tunnel (world +x), at the tunnel centre, perturbed
    R_world_from_rig = _rot("z", 3.0) @ _rot("y", 90.0) @ _rot("z", 10.0)
    C = np.array([120.0, 0.3, -0.2])
    R_rw = R_world_from_rig.T
    t_rw = -R_rw @ C
    uv, X, cam = [], [], []
    for i in range(n_cameras):
        got = 0
        while got < counts[i]:
            px = np.array([rng.uniform(40, w - 40), rng.uniform(40, h - 40)])
            ray_cam = np.linalg.solve(K, np.array([px[0], px[1], 1.0]))
            ray_world = R_world_from_rig @ (Rc[i].T @ ray_cam)
            origin = R_world_from_rig @ (Rc[i].T @ (-tc[i])) + C
            # intersect with the cylinder y² + z² = 3.5² (axis along world x)
            a2 = ray_world[1] ** 2 + ray_world[2] ** 2
            b2 = 2 * (origin[1] * ray_world[1] + origin[2] * ray_world[2])
            c2 = origin[1] ** 2 + origin[2] ** 2 - 3.5**2
            disc = b2 * b2 - 4 * a2 * c2
            if a2 < 1e-9 or disc < 0:
                continue
            s = (-b2 + math.sqrt(disc)) / (2 * a2)
            if s <= 0.5:
                continue
            X.append(origin + s * ray_world)
            obs = px + rng.normal(0, noise_px, 2)
            if rng.random() < outlier_ratio:
                obs = obs + rng.normal(0, 60, 2)
            uv.append(obs)
            cam.append(i)
            got += 1
    return RigScene(
        K=[K] * n_cameras,
        sizes=[(w, h)] * n_cameras,
        R_cam_from_rig=Rc,
        t_cam_from_rig=tc,
        R_rig_from_world=R_rw,
        t_rig_from_world=t_rw,
        uv=np.array(uv),
        X=np.array(X),
        cam=np.array(cam, dtype=np.int64),
    )


def _tunnel_chunk(args: tuple[int, dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """One chunk of `write_tunnel_las` (a worker's share): local points (float64), colours,
    confidence and the truth."""
    m, kw = args
    offset = kw.pop("offset")
    t = make_tunnel(m, **kw)
    return t.points - offset, t.colors, t.confidence, t.truth


def write_tunnel_las(
    path: Any,
    n_points: int,
    *,
    chunk_points: int = 2_000_000,
    compress: bool = True,
    length_m: float = 300.0,
    radius_m: float = 3.5,
    noise_mm: float = 5.0,
    outlier_ratio: float = 0.2,
    curve_radius_m: float | None = None,
    defects: tuple[Defect, ...] = BLUE_MOUNTAIN_DEFECTS,
    origin: tuple[float, float, float] = (500_000.0, 7_000_000.0, 120.0),
    azimuth_deg: float = 20.0,
    slope: float = 0.004,
    seed: int = 0,
    distinct_chunks: int | None = None,
    workers: int = 1,
) -> dict:
    """The tunnel of `make_tunnel` written to LAS/LAZ `chunk_points` at a time (issue 17: a
    402 M-point cloud is never held): each chunk is an independent draw from the same
    distribution (its own seed from `seed`), so any prefix is a uniform sample. The file's
    offset is the origin's floor minus the tunnel's reach. `distinct_chunks`: draw only that
    many chunks and write them again in turn (a cheap cloud of any size for a benchmark: the
    same distribution, each point repeated). `workers` > 1 draws the chunks on that many
    processes (the same file as one process writes: each chunk has its own seed). Returns the
    truth."""
    from services.inspection import point_io

    reach = length_m + 2 * radius_m
    offset = np.floor(np.asarray(origin, dtype=np.float64)) - np.array([reach, reach, reach])
    seeds = np.random.SeedSequence(seed).spawn(max(1, math.ceil(n_points / chunk_points)))
    sizes = [min(chunk_points, n_points - i * chunk_points) for i in range(len(seeds))]
    n_draw = min(len(seeds), distinct_chunks) if distinct_chunks else len(seeds)
    kw = {
        "length_m": length_m,
        "radius_m": radius_m,
        "noise_mm": noise_mm,
        "outlier_ratio": outlier_ratio,
        "curve_radius_m": curve_radius_m,
        "defects": defects,
        "origin": origin,
        "azimuth_deg": azimuth_deg,
        "slope": slope,
        "offset": offset,
    }
    tasks = [(sizes[i], {**kw, "seed": int(seeds[i].generate_state(1)[0])}) for i in range(n_draw)]
    truth: dict = {}
    pool = None
    if workers > 1 and n_draw > 1:
        import multiprocessing as mp

        pool = mp.get_context("spawn").Pool(workers)
        drawn_iter = pool.imap(_tunnel_chunk, tasks)
    else:
        drawn_iter = map(_tunnel_chunk, tasks)
    try:
        with point_io.LasWriter(
            path,
            offset,
            colors=True,
            confidence=True,
            intensity=False,
            extra={},
            compress=compress,
            point_format=7,  # a scanner's LAS 1.4 layout, as before (the bench's input)
        ) as writer:
            drawn: list[Any] = []
            for i, m in enumerate(sizes):
                if i < n_draw:
                    local, colors, confidence, truth = next(drawn_iter)
                    if distinct_chunks:
                        drawn.append((local, colors, confidence))
                else:
                    local, colors, confidence = drawn[i % distinct_chunks]
                writer.write(local[:m], colors=colors[:m], confidence=confidence[:m])
    finally:
        if pool is not None:
            pool.terminate()
    return truth
