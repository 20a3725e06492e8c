"""Pose from 2D–3D correspondences with known intrinsics (paper 001 §3.3).

The paper uses OpenCV's iterative solver; it needs a decent DLT (≥ 6 non-coplanar points) or a
homography (coplanar points) to start from and can converge to a poor minimum, so `solve_pnp`
also tries SQPnP (globally optimal for the algebraic cost), IPPE (coplanar sets) and EPnP, keeps
the candidate with the lowest reprojection error whose points all lie in front of the camera,
and polishes it with Levenberg–Marquardt.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from services.geometry.camera import rotation_from_rvec
from services.geometry.errors import GeometryError

# A point set whose third singular value (centred) is below this fraction of the first is
# treated as coplanar (model coordinates are exact, so this only absorbs rounding).
PLANAR_TOLERANCE = 1e-6


@dataclass(frozen=True)
class PnPSolution:
    """A cam_from_world pose (x_cam = R·X + t) and how well it reprojects."""

    R_cam_from_world: np.ndarray  # (3, 3)
    t_cam_from_world: np.ndarray  # (3,), metres
    mean_error_px: float  # eq. 15: mean Euclidean reprojection distance, px
    solver: str  # which OpenCV solver produced it ("iterative", "sqpnp", "ippe", "epnp")


def is_planar(points_world: np.ndarray, tolerance: float = PLANAR_TOLERANCE) -> bool:
    """True when the points (n, 3) lie on one plane, up to `tolerance` relative to their spread.

    Compares the singular values of the centred points, s3 ≤ tolerance·s1, through the
    eigenvalues (s²) of their 3×3 scatter matrix.
    """
    X = np.asarray(points_world, dtype=float)
    D = X - np.ones(X.shape[0]) @ X / X.shape[0]
    ok, eig, _ = cv2.eigen(D.T @ D)  # descending
    if not ok:
        s = np.linalg.svd(D, compute_uv=False)
        return bool(s[0] > 0.0 and s[2] <= tolerance * s[0])
    e1, e3 = float(eig[0, 0]), max(float(eig[2, 0]), 0.0)
    return bool(e1 > 0.0 and e3 <= tolerance * tolerance * e1)


def _evaluate(
    X: np.ndarray, uv: np.ndarray, K: np.ndarray, rvec: np.ndarray, tvec: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float, int] | None:
    """(R, t, eq.-15 error, points in front) of an OpenCV pose, or None when it is not finite."""
    rvec = np.asarray(rvec, dtype=float).reshape(3)
    tvec = np.asarray(tvec, dtype=float).reshape(3)
    if not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
        return None
    R = rotation_from_rvec(rvec)
    p = X @ R.T + tvec
    z = p[:, 2]
    in_front = int(np.count_nonzero(z > 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = (p @ K.T)[:, :2] / z[:, None]
    err = np.sqrt(np.sum((proj - uv) ** 2, axis=1))
    mean_err = float(np.mean(err)) if np.all(np.isfinite(err)) else float("inf")
    return R, tvec, mean_err, in_front


def _run(flag: int, X: np.ndarray, uv: np.ndarray, K: np.ndarray):
    try:
        ok, rvec, tvec = cv2.solvePnP(X, uv, K, None, flags=flag)
    except cv2.error:
        return None
    return (rvec, tvec) if ok else None


def _as_inputs(points_world, points_image, K) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    X = np.ascontiguousarray(points_world, dtype=np.float64)
    uv = np.ascontiguousarray(points_image, dtype=np.float64)
    Kf = np.asarray(K, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 3 or uv.shape != (X.shape[0], 2) or Kf.shape != (3, 3):
        raise GeometryError(
            f"expected points_world (n, 3), points_image (n, 2), K (3, 3); got "
            f"{X.shape}, {uv.shape}, {Kf.shape}",
            field="keypoints",
        )
    if X.shape[0] < 4:
        raise GeometryError(f"PnP needs at least 4 keypoints, got {X.shape[0]}", field="keypoints")
    return X, uv, Kf


def solve_pnp_iterative(
    points_world: np.ndarray, points_image: np.ndarray, K: np.ndarray
) -> PnPSolution:
    """The paper's solver: `cv2.solvePnP` SOLVEPNP_ITERATIVE, nothing more.

    Falls back to `solve_pnp` only when OpenCV refuses (fewer than 6 non-coplanar points) or
    returns a non-finite pose or one with points behind the camera, so that Algorithm 1 always
    has an objective value. points_world (n, 3) m, points_image (n, 2) px, K (3, 3).
    """
    X, uv, Kf = _as_inputs(points_world, points_image, K)
    out = _run(cv2.SOLVEPNP_ITERATIVE, X, uv, Kf)
    if out is not None:
        ev = _evaluate(X, uv, Kf, *out)
        if ev is not None and ev[3] == X.shape[0] and np.isfinite(ev[2]):
            return PnPSolution(ev[0], ev[1], ev[2], "iterative")
    return solve_pnp(X, uv, Kf)


def solve_pnp(points_world: np.ndarray, points_image: np.ndarray, K: np.ndarray) -> PnPSolution:
    """Robust PnP: ITERATIVE, SQPnP, IPPE (coplanar) and, if all else fails, EPnP; then LM.

    points_world (n, 3) in metres, points_image (n, 2) in px, K (3, 3); no distortion.
    Returns the candidate with the lowest mean reprojection error (eq. 15) among those that put
    every point in front of the camera (or, if none does, the one with the most in front).
    Raises GeometryError if no solver produces a finite pose.
    """
    X, uv, Kf = _as_inputs(points_world, points_image, K)
    n = X.shape[0]
    flags = [("iterative", cv2.SOLVEPNP_ITERATIVE), ("sqpnp", cv2.SOLVEPNP_SQPNP)]
    if is_planar(X):
        flags.append(("ippe", cv2.SOLVEPNP_IPPE))
    best: tuple[tuple[int, float], str, np.ndarray, np.ndarray] | None = None

    def consider(name: str, rvec: np.ndarray, tvec: np.ndarray) -> None:
        nonlocal best
        ev = _evaluate(X, uv, Kf, rvec, tvec)
        if ev is None or not np.isfinite(ev[2]):
            return
        key = (-ev[3], ev[2])  # all points in front first, then lowest error
        if best is None or key < best[0]:
            best = (
                key,
                name,
                np.asarray(rvec, float).reshape(3, 1),
                np.asarray(tvec, float).reshape(3, 1),
            )

    for name, flag in flags:
        out = _run(flag, X, uv, Kf)
        if out is not None:
            consider(name, *out)
    if best is None or best[0][0] != -n:
        out = _run(cv2.SOLVEPNP_EPNP, X, uv, Kf)
        if out is not None:
            consider("epnp", *out)
    if best is None:
        raise GeometryError("no PnP solver found a pose for these keypoints", field="keypoints")
    _, name, rvec, tvec = best
    try:
        rvec_lm, tvec_lm = cv2.solvePnPRefineLM(X, uv, Kf, None, rvec.copy(), tvec.copy())
        consider(name, rvec_lm, tvec_lm)
    except cv2.error:
        pass
    _, name, rvec, tvec = best
    ev = _evaluate(X, uv, Kf, rvec, tvec)
    if ev is None:  # cannot happen: `best` was finite when stored
        raise GeometryError("PnP produced a non-finite pose", field="keypoints")
    return PnPSolution(ev[0], ev[1], ev[2], name)


def solve_pnp_quick(
    points_world: np.ndarray, points_image: np.ndarray, K: np.ndarray, *, planar: bool
) -> PnPSolution:
    """One fast solver (IPPE for coplanar sets, SQPnP otherwise) for starting values.

    Used where a pose only seeds a joint refinement, so its `mean_error_px` is not computed
    (nan); falls back to `solve_pnp` when that solver fails or leaves a point behind the camera.
    Same shapes and units as `solve_pnp`.
    """
    X, uv, Kf = _as_inputs(points_world, points_image, K)
    out = _run(cv2.SOLVEPNP_IPPE if planar else cv2.SOLVEPNP_SQPNP, X, uv, Kf)
    if out is not None:
        rvec, tvec = out
        R = rotation_from_rvec(rvec)
        t = np.asarray(tvec, dtype=float).reshape(3)
        z = X @ R[2] + t[2]
        if np.isfinite(z).all() and z.min() > 0.0:
            # The error is not needed by callers that only seed a refinement: skipped (nan).
            return PnPSolution(R, t, float("nan"), "ippe" if planar else "sqpnp")
    return solve_pnp(X, uv, Kf)
