"""Pose of a camera whose intrinsics (and lens distortion) are known (issue 14 §2).

With K known only the pose (R, t) is unknown, and the minimal solver is P3P. The pose is found
by LO-RANSAC over P3P (Chum, Matas & Kittler 2003: each new best minimal model is re-fitted
on its inliers) and a final non-linear refinement: COLMAP's absolute pose estimator (P3P
inside LO-RANSAC, then Levenberg–Marquardt on the inliers with a Cauchy loss), called through
pycolmap with the camera held fixed. Then the inliers are re-scored against this module's own
rule, the one `services.geometry.focal` uses for unknown f, so that a calibrated and an
uncalibrated run of the same keypoints call the same points outliers:

    outlier ⇔ ‖r_i‖ > max(floor, K_SIGMA · σ̂),  σ̂ = median ‖r‖ / sqrt(2 ln 2)

(floor = INLIER_FLOOR_FRACTION of the larger image side; σ̂ is the Rayleigh scale of the 2-D
residual norms), and the pose is refined again on the re-scored inliers until the set is
stable (at most `MAX_RESCORE` times). The RANSAC threshold is the same floor times
RANSAC_THRESHOLD_FACTOR as for unknown f.

Distortion: OpenCV's model (Brown–Conrady), `k1, k2, p1, p2[, k3]` on normalised coordinates
(x, y) = (X/Z, Y/Z), r² = x² + y²:

    x_d = x (1 + k1 r² + k2 r⁴ + k3 r⁶) + 2 p1 x y + p2 (r² + 2 x²)
    y_d = y (1 + k1 r² + k2 r⁴ + k3 r⁶) + p1 (r² + 2 y²) + 2 p2 x y
    u = fx x_d + cx,  v = fy y_d + cy

which is COLMAP's OPENCV camera (FULL_OPENCV when k3 ≠ 0), so pycolmap scores and refines
residuals in the photo's own (distorted) pixels, and so are the residuals reported here.
Below `MIN_POINTS_FOR_OUTLIERS` keypoints no point can be told an outlier: the pose is the
robust PnP of `services.geometry.pnp` on undistorted keypoints, polished by LM in distorted
pixels (`cv2.solvePnPRefineLM` with the distortion coefficients).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np
import pycolmap

from services.geometry.camera import rotation_from_rvec, rvec_from_rotation
from services.geometry.errors import GeometryError
from services.geometry.pnp import solve_pnp

DISTORTION_NAMES = ("k1", "k2", "p1", "p2", "k3")
# Sane ranges of OpenCV distortion coefficients (the API refuses others): strong fisheye-like
# lenses reach |k1| ≈ 1; tangential terms are tiny on any real lens.
DISTORTION_LIMITS = {"k1": 2.0, "k2": 5.0, "p1": 0.1, "p2": 0.1, "k3": 10.0}

INLIER_FLOOR_FRACTION = 0.005  # as services.geometry.focal
K_SIGMA = 3.5
RANSAC_THRESHOLD_FACTOR = 2.0
MIN_POINTS_FOR_OUTLIERS = 6
MAX_RESCORE = 3
RAYLEIGH_MEDIAN = float(np.sqrt(2.0 * np.log(2.0)))


@dataclass(frozen=True)
class CalibratedPose:
    """cam_from_world (x_cam = R·X + t) of a camera with known K and distortion."""

    R_cam_from_world: np.ndarray  # (3, 3)
    t_cam_from_world: np.ndarray  # (3,), metres
    inliers: np.ndarray  # (n,) bool
    residuals: np.ndarray  # (n, 2) reprojected − observed, distorted pixels
    elapsed_ms: float  # the pose solve alone
    iterations: int  # refinements run after RANSAC
    robust: bool  # True when LO-RANSAC ran (n ≥ MIN_POINTS_FOR_OUTLIERS)


def distortion_vector(distortion: dict[str, float] | None) -> np.ndarray:
    """OpenCV's (k1, k2, p1, p2, k3) from a mapping (missing names are 0); shape (5,)."""
    d = distortion or {}
    out = np.array([float(d.get(k, 0.0) or 0.0) for k in DISTORTION_NAMES])
    if not np.all(np.isfinite(out)):
        raise GeometryError("distortion coefficients must be finite", field="intrinsics")
    for name, value in zip(DISTORTION_NAMES, out, strict=True):
        if abs(value) > DISTORTION_LIMITS[name]:
            raise GeometryError(
                f"{name} = {value} is outside ±{DISTORTION_LIMITS[name]}",
                field=f"intrinsics.{name}",
            )
    return out


def has_distortion(dist: np.ndarray | None) -> bool:
    return dist is not None and bool(np.any(np.asarray(dist) != 0.0))


def project_distorted(
    points_world: np.ndarray,
    K: np.ndarray,
    dist: np.ndarray | None,
    R_cam_from_world: np.ndarray,
    t_cam_from_world: np.ndarray,
) -> np.ndarray:
    """Pixels (n, 2) in the photo's own (distorted) image of world points (n, 3), metres."""
    X = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    R = np.asarray(R_cam_from_world, dtype=np.float64)
    t = np.asarray(t_cam_from_world, dtype=np.float64).reshape(3)
    p = X @ R.T + t
    with np.errstate(divide="ignore", invalid="ignore"):
        x, y = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
    if has_distortion(dist):
        k1, k2, p1, p2, k3 = np.asarray(dist, dtype=float)
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        x, y = (
            x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
            y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
        )
    Kf = np.asarray(K, dtype=np.float64)
    return np.stack([Kf[0, 0] * x + Kf[0, 1] * y + Kf[0, 2], Kf[1, 1] * y + Kf[1, 2]], axis=1)


def undistort_pixels(
    points_image: np.ndarray, K: np.ndarray, dist: np.ndarray | None
) -> np.ndarray:
    """Pixels (n, 2) of the ideal pinhole camera with the same K (the undistorted photo)."""
    uv = np.asarray(points_image, dtype=np.float64).reshape(-1, 2)
    if not has_distortion(dist):
        return uv.copy()
    Kf = np.asarray(K, dtype=np.float64)
    out = cv2.undistortPointsIter(
        uv.reshape(-1, 1, 2),
        Kf,
        np.asarray(dist, dtype=np.float64),
        None,
        Kf,
        (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10),
    )
    return out.reshape(-1, 2)


def colmap_camera(K: np.ndarray, dist: np.ndarray | None, width: int, height: int):
    """The pycolmap camera of (K, distortion): PINHOLE, OPENCV, or FULL_OPENCV (k3 ≠ 0)."""
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    if not has_distortion(dist):
        return pycolmap.Camera(model="PINHOLE", width=width, height=height, params=[fx, fy, cx, cy])
    k1, k2, p1, p2, k3 = (float(v) for v in dist)
    if k3 == 0.0:
        return pycolmap.Camera(
            model="OPENCV", width=width, height=height, params=[fx, fy, cx, cy, k1, k2, p1, p2]
        )
    return pycolmap.Camera(
        model="FULL_OPENCV",
        width=width,
        height=height,
        params=[fx, fy, cx, cy, k1, k2, p1, p2, k3, 0.0, 0.0, 0.0],
    )


def _outlier_threshold(norms: np.ndarray, floor_px: float) -> float:
    return max(floor_px, K_SIGMA * float(np.median(norms)) / RAYLEIGH_MEDIAN)


def _refine_lm(X, uv, K, dist, R, t) -> tuple[np.ndarray, np.ndarray]:
    rvec, tvec = rvec_from_rotation(R).reshape(3, 1), np.asarray(t, float).reshape(3, 1)
    try:
        rvec, tvec = cv2.solvePnPRefineLM(X, uv, K, dist, rvec, tvec)
    except cv2.error:
        return R, t
    if not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
        return R, t
    return rotation_from_rvec(rvec), np.asarray(tvec, float).reshape(3)


def pose_with_known_intrinsics(
    points_world: np.ndarray,
    points_image: np.ndarray,
    K: np.ndarray,
    dist: np.ndarray | None,
    width: int,
    height: int,
    *,
    seed: int = 0,
) -> CalibratedPose:
    """Robust pose from n ≥ 4 correspondences with K (3, 3) and OpenCV distortion (5,) known.

    points_world (n, 3) metres, points_image (n, 2) pixels of the distorted photo. See the
    module docstring for the estimator; `seed` seeds RANSAC. Raises GeometryError when no
    pose is found.
    """
    X = np.ascontiguousarray(points_world, dtype=np.float64)
    uv = np.ascontiguousarray(points_image, dtype=np.float64)
    Kf = np.asarray(K, dtype=np.float64)
    d = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64).reshape(5)
    n = X.shape[0]
    floor_px = INLIER_FLOOR_FRACTION * max(width, height)
    t0 = time.perf_counter()
    iterations = 0
    inliers = np.ones(n, dtype=bool)
    robust = False
    R = t = None
    if n >= MIN_POINTS_FOR_OUTLIERS:
        camera = colmap_camera(Kf, d, width, height)
        est = pycolmap.AbsolutePoseEstimationOptions()
        est.estimate_focal_length = False
        est.ransac.max_error = RANSAC_THRESHOLD_FACTOR * floor_px
        est.ransac.random_seed = int(seed)
        ref = pycolmap.AbsolutePoseRefinementOptions()
        ref.refine_focal_length = False
        ref.refine_extra_params = False
        out = pycolmap.estimate_and_refine_absolute_pose(uv, X, camera, est, ref)
        if out is not None and int(np.count_nonzero(out["inlier_mask"])) >= 4:
            robust = True
            rig = out["cam_from_world"]
            R = np.asarray(rig.rotation.matrix(), dtype=float)
            t = np.asarray(rig.translation, dtype=float)
            inliers = np.asarray(out["inlier_mask"], dtype=bool).reshape(n)
            # Re-score (LO step): every keypoint against the refined pose, the same rule as
            # for unknown f, and refine again while the inlier set changes.
            for _ in range(MAX_RESCORE):
                norms = np.linalg.norm(project_distorted(X, Kf, d, R, t) - uv, axis=1)
                finite = np.isfinite(norms)
                thr = _outlier_threshold(norms[inliers & finite], floor_px)
                mask = finite & (norms <= thr)
                if np.array_equal(mask, inliers) or np.count_nonzero(mask) < 4:
                    break
                inliers = mask
                again = pycolmap.refine_absolute_pose(
                    pycolmap.Rigid3d(pycolmap.Rotation3d(R), t), uv, X, inliers, camera, ref
                )
                iterations += 1
                if again is None:
                    break
                rig = again["cam_from_world"]
                R = np.asarray(rig.rotation.matrix(), dtype=float)
                t = np.asarray(rig.translation, dtype=float)
    if R is None:
        sol = solve_pnp(X, undistort_pixels(uv, Kf, d), Kf)
        R, t = _refine_lm(X, uv, Kf, d, sol.R_cam_from_world, sol.t_cam_from_world)
        iterations += 1
        inliers = np.ones(n, dtype=bool)
    elapsed = (time.perf_counter() - t0) * 1e3
    res = project_distorted(X, Kf, d, R, t) - uv
    if not np.all(np.isfinite(res[inliers])):
        raise GeometryError("no pose puts the keypoints in front of the camera", field="keypoints")
    return CalibratedPose(R, t, inliers, res, elapsed, iterations, robust)


def undistort_image(image: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """The photo as the ideal pinhole camera with the same K would have taken it.

    `cv2.initUndistortRectifyMap` with the new camera matrix equal to K (not
    `getOptimalNewCameraMatrix`): a pixel of the result is where K·[R|t] projects a world
    point, so a pinhole Unity / three.js camera (DESIGN §4) lines it up; parts of the view
    that fall outside the original frame are black. OpenCV indexes pixel centres at integers
    while our pixels have their origin at the top-left corner (centre at i + ½): K is shifted
    by ½ px for OpenCV so that both conventions name the same point. image (h, w[, c]) of any
    depth OpenCV remaps (8- or 16-bit); bilinear.
    """
    h, w = image.shape[:2]
    K_cv = np.asarray(K, dtype=np.float64).copy()
    K_cv[0, 2] -= 0.5
    K_cv[1, 2] -= 0.5
    map_x, map_y = cv2.initUndistortRectifyMap(
        K_cv, np.asarray(dist, dtype=np.float64), None, K_cv, (w, h), cv2.CV_32FC1
    )
    return cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
