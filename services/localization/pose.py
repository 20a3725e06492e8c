"""Robust PnP on photo ↔ model correspondences (paper 002 §4.7) and its error (§4.9).

Estimators (all followed by Levenberg–Marquardt on the inliers, re-scored, twice):

* ``p3p`` — P3P minimal samples with OpenCV's RANSAC: the paper's MATLAB
  `estimateWorldCameraPose` (P3P + MSAC, 2 px, 2000 iterations, 99 %) as closely as OpenCV has it;
* ``usac`` — OpenCV's USAC framework (MSAC score, local optimisation, PROSAC-free);
* ``magsac`` — USAC with MAGSAC++ scoring (σ-consensus: no hard threshold inside the score);
* ``pycolmap`` — COLMAP's LO-MSAC absolute pose estimator with its own refinement.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from services.errors import InvalidInput
from services.geometry.camera import project_points, rotation_from_rvec, rvec_from_rotation

ESTIMATORS = ("p3p", "usac", "magsac", "pycolmap")
_USAC = {"usac": cv2.USAC_DEFAULT, "magsac": cv2.USAC_MAGSAC}


@dataclass(frozen=True)
class PoseEstimate:
    R_cam_from_world: np.ndarray  # (3, 3)
    t_cam_from_world: np.ndarray  # (3,) metres
    inliers: np.ndarray  # (k,) indices into the correspondences


def rmse_px(
    points_image: np.ndarray, points_world: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray
) -> float:
    """Paper 002 §4.9: sqrt(1/N Σ ‖P_i^C − P_i‖²) with P_i the projection of the i-th 3D
    point through (R, t) and P_i^C its 2D correspondence (N: the inliers)."""
    if len(points_world) == 0:
        return float("nan")
    uv = project_points(points_world, K, R, t)
    return float(np.sqrt(np.mean(np.sum((uv - points_image) ** 2, axis=1))))


def _residuals(X: np.ndarray, uv: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray):
    p = X @ R.T + t
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = (p @ K.T)[:, :2] / p[:, 2:3]
    err = np.linalg.norm(proj - uv, axis=1)
    return np.where(p[:, 2] > 1e-6, err, np.inf)


def _refine(
    X: np.ndarray, uv: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray, threshold: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """LM on the inliers, re-scored at `threshold`, twice (inliers may grow after a polish)."""
    inl = np.flatnonzero(_residuals(X, uv, K, R, t) <= threshold)
    for _ in range(2):
        if len(inl) < 4:
            break
        rvec, tvec = rvec_from_rotation(R).reshape(3, 1), t.reshape(3, 1).copy()
        criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 1e-10)
        rvec, tvec = cv2.solvePnPRefineLM(X[inl], uv[inl], K, None, rvec, tvec, criteria=criteria)
        R, t = rotation_from_rvec(rvec.reshape(3)), tvec.reshape(3)
        new = np.flatnonzero(_residuals(X, uv, K, R, t) <= threshold)
        if np.array_equal(new, inl):
            break
        inl = new
    return R, t, inl


def estimate(
    points_world: np.ndarray,
    points_image: np.ndarray,
    K: np.ndarray,
    *,
    estimator: str = "p3p",
    threshold_px: float = 2.0,
    max_iterations: int = 2000,
    confidence: float = 0.99,
    seed: int = 0,
) -> PoseEstimate | None:
    """cam_from_world from ≥ 4 correspondences (world metres (n, 3), pixels (n, 2)), or None
    when the estimator finds no model."""
    X = np.ascontiguousarray(points_world, dtype=np.float64)
    uv = np.ascontiguousarray(points_image, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    if len(X) < 4:
        return None
    if estimator == "pycolmap":
        found = _pycolmap(X, uv, K, threshold_px, max_iterations, confidence)
    elif estimator == "p3p" or estimator in _USAC:
        cv2.setRNGSeed(seed)
        flags = cv2.SOLVEPNP_P3P if estimator == "p3p" else _USAC[estimator]
        # OpenCV's P3P / RANSAC works in pixel-centre coordinates, same K semantics: a shift
        # of both the points and the principal point cancels, so no conversion is needed.
        ok, rvec, tvec, _ = cv2.solvePnPRansac(
            X, uv, K, None, iterationsCount=int(max_iterations),
            reprojectionError=float(threshold_px), confidence=float(confidence), flags=flags,
        )  # fmt: skip
        found = (rotation_from_rvec(rvec.reshape(3)), tvec.reshape(3)) if ok else None
    else:
        raise InvalidInput(
            f"unknown estimator {estimator!r}; use one of {', '.join(ESTIMATORS)}",
            field="estimator",
        )
    if found is None or not (np.all(np.isfinite(found[0])) and np.all(np.isfinite(found[1]))):
        return None
    R, t, inl = _refine(X, uv, K, found[0], found[1], threshold_px)
    return PoseEstimate(R, t, inl)


def _pycolmap(X, uv, K, threshold_px, max_iterations, confidence):  # noqa: ANN001, ANN202
    import pycolmap

    w, h = int(round(2 * K[0, 2])), int(round(2 * K[1, 2]))
    camera = pycolmap.Camera(
        model="PINHOLE", width=max(w, 1), height=max(h, 1),
        params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]],
    )  # fmt: skip
    options = pycolmap.AbsolutePoseEstimationOptions()
    options.ransac.max_error = float(threshold_px)
    options.ransac.max_num_trials = int(max_iterations)
    options.ransac.confidence = float(confidence)
    # COLMAP's pixel convention puts the first pixel's centre at (0.5, 0.5), as ours.
    answer = pycolmap.estimate_and_refine_absolute_pose(uv, X, camera, options)
    if not answer:
        return None
    rigid = answer["cam_from_world"]
    return np.asarray(rigid.rotation.matrix()), np.asarray(rigid.translation)
