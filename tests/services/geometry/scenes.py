"""Seeded synthetic scenes with known ground truth for the geometry tests and the bench.

A disconnector-like object (three phases 3 m apart, two insulator posts each, a steel structure
below), a few metres across, seen 10–30 m away by the paper's almost-ideal camera
(fx = fy = f·h, principal point at the image centre). World frame: right-handed, z up, metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.geometry.camera import intrinsics_from_focal_scale, project_points


@dataclass(frozen=True)
class Scene:
    """Ground truth and observations of one synthetic view."""

    points_world: np.ndarray  # (n, 3) m
    points_image: np.ndarray  # (n, 2) px, noisy (and corrupted where `outliers`)
    points_image_true: np.ndarray  # (n, 2) px, exact projections
    width: int
    height: int
    focal_scale: float
    K: np.ndarray  # (3, 3)
    R_cam_from_world: np.ndarray  # (3, 3)
    t_cam_from_world: np.ndarray  # (3,)
    outliers: np.ndarray  # (n,) bool, True where the image point was replaced

    @property
    def center(self) -> np.ndarray:
        return -self.R_cam_from_world.T @ self.t_cam_from_world


def disconnector_keypoints() -> np.ndarray:
    """The object's 40 named-keypoint positions (40, 3), metres, centred near the origin."""
    pts = []
    for x in (-3.0, 0.0, 3.0):  # phases A, B, C
        for y in (-1.0, 1.0):  # the two insulator posts of a phase
            pts += [[x, y, 2.0], [x, y, 3.3], [x, y, 4.5]]  # post base, mid, top
        pts += [[x - 0.2, -0.9, 4.8], [x + 0.2, 0.9, 4.8]]  # blade ends
        pts += [[x - 0.6, 0.0, 4.7]]  # blade hinge arm
    for x in (-3.6, 3.6):  # steel structure: legs and beam ends
        for y in (-1.3, 1.3):
            pts += [[x, y, 0.0], [x, y, 1.9]]
    pts += [[-1.5, -1.3, 1.9], [1.5, 1.3, 1.9], [-1.5, 1.3, 0.6], [1.5, -1.3, 0.6],
            [0.0, 0.0, 0.0]]
    return np.asarray(pts, dtype=float)


def look_at(center: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """cam_from_world (R, t) of an OpenCV camera at `center` looking at `target`, z up."""
    z = target - center
    z = z / np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ center


def synthetic_scene(
    *,
    seed: int,
    n: int = 32,
    width: int = 1280,
    height: int = 1024,
    focal_scale: float = 1.8,
    noise_px: float = 0.5,
    outlier_fraction: float = 0.0,
    azimuth_deg: float | None = None,
    elevation_deg: float | None = None,
    fill: float = 0.6,
    planar: str | None = None,
) -> Scene:
    """One seeded view of the disconnector (or of a plane, for degeneracy tests).

    n keypoints: a random subset of `disconnector_keypoints` (random points in its bounding box
    beyond 40). The camera sits at the azimuth/elevation given (random if None) and at the
    distance where the object spans about `fill` of the image width, clamped to 10–30 m.
    `planar`: None (the 3D object), "oblique" (points on a vertical plane seen at ~40°) or
    "fronto" (the same plane seen head-on). Outliers: that share of image points moved by 5–40 %
    of the larger image side in a random direction (kept inside the image).
    """
    rng = np.random.default_rng(seed)
    if planar is None:
        cand = disconnector_keypoints()
        if n <= len(cand):
            X = cand[rng.choice(len(cand), size=n, replace=False)]
        else:
            lo, hi = cand.min(axis=0), cand.max(axis=0)
            X = np.vstack([cand, rng.uniform(lo, hi, size=(n - len(cand), 3))])
        target = np.array([0.0, 0.0, 2.4])
        extent = 8.0
    else:
        ab = rng.uniform([-4.0, 0.0], [4.0, 5.0], size=(n, 2))
        X = np.column_stack([ab[:, 0], np.zeros(n), ab[:, 1]])  # the plane y = 0
        target = np.array([0.0, 0.0, 2.5])
        extent = 8.0
    if azimuth_deg is None:
        azimuth_deg = float(rng.uniform(-150.0, -30.0))
    if elevation_deg is None:
        elevation_deg = float(rng.uniform(5.0, 25.0))
    if planar == "fronto":
        azimuth_deg, elevation_deg = -90.0, 0.0
    elif planar == "oblique":
        azimuth_deg = -90.0 + 40.0 * (1 if rng.uniform() < 0.5 else -1)
    K = intrinsics_from_focal_scale(focal_scale, width, height)
    dist = float(np.clip(K[0, 0] * extent / (fill * width), 10.0, 30.0))
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    for _ in range(20):
        direction = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        C = target + dist * direction
        R, t = look_at(C, target)
        uv_true = project_points(X, K, R, t)
        margin = 0.02 * width
        if (np.all(uv_true > margin) and np.all(uv_true[:, 0] < width - margin)
                and np.all(uv_true[:, 1] < height - margin)):
            break
        dist *= 1.15
    else:  # pragma: no cover - the object always fits within 20 widenings
        raise RuntimeError("could not fit the object into the image")
    uv = uv_true + rng.normal(0.0, noise_px, size=uv_true.shape)
    outliers = np.zeros(n, dtype=bool)
    n_out = int(round(outlier_fraction * n))
    if n_out:
        idx = rng.choice(n, size=n_out, replace=False)
        outliers[idx] = True
        side = max(width, height)
        for i in idx:
            while True:
                ang = rng.uniform(0.0, 2.0 * np.pi)
                mag = rng.uniform(0.05, 0.4) * side
                cand_uv = uv_true[i] + mag * np.array([np.cos(ang), np.sin(ang)])
                if 0.0 < cand_uv[0] < width and 0.0 < cand_uv[1] < height:
                    uv[i] = cand_uv
                    break
    return Scene(X, uv, uv_true, width, height, focal_scale, K, R, t, outliers)


def focal_crlb_pct(scene: Scene, mask: np.ndarray | None = None, noise_px: float = 0.5) -> float:
    """Cramér–Rao bound on the standard deviation of f, % of f, for this view.

    The lowest spread any unbiased estimator of (f, R, t) can reach from the keypoints in
    `mask` (all by default) with isotropic Gaussian noise of `noise_px` per axis: what the
    geometry allows, independent of the solver.
    """
    from services.geometry.joint import _jacobian

    m = np.ones(len(scene.points_world), dtype=bool) if mask is None else mask
    q = scene.R_cam_from_world @ scene.points_world[m].T
    p = q + scene.t_cam_from_world[:, None]
    JT = _jacobian(q, p, float(scene.K[0, 0]), False)
    cov = np.linalg.inv(JT @ JT.T) * noise_px**2
    return float(np.sqrt(cov[0, 0]) / scene.K[0, 0] * 100.0)
