"""Joint estimation of the focal length and the pose of the paper's almost-ideal camera.

The camera is K = [[f, 0, w/2], [0, f, h/2], [0, 0, 1]] (paper 001 §3.2). Everything here works
in *centred* pixel coordinates uv_c = uv − (w/2, h/2), so K reduces to diag(f, f, 1); f is in
pixels. Poses are cam_from_world (R, t), x_cam = R·X + t.

- `focal_from_dlt`: closed-form f from the 3×4 DLT projection matrix (≥ 6 non-coplanar points).
- `focal_from_homography`: closed-form f from the plane-to-image homography (coplanar points,
  Zhang's two constraints with a known principal point and square pixels).
- `refine_focal_pose`: Levenberg–Marquardt on (f, rotation, t) with an analytic Jacobian, either
  least squares or, by iteratively reweighted least squares, the paper's own objective: the mean
  Euclidean reprojection distance d_pnp (eqs. 15–16), jointly over f and the pose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from services.geometry.camera import rotation_from_rvec


@dataclass(frozen=True)
class FocalPose:
    """f in px and a cam_from_world pose, with the iterations the refinement took."""

    f_px: float
    R_cam_from_world: np.ndarray  # (3, 3)
    t_cam_from_world: np.ndarray  # (3,), metres
    iterations: int = 0
    mean_error_px: float = float("nan")  # d_pnp (eq. 15) over the points refined on, px
    residual_norms: np.ndarray | None = None  # (m,) ‖reprojected − observed‖ of those points, px


def _similarity_normaliser(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Centroid, centred-and-scaled points, and the scale making their mean distance √dim
    (Hartley normalisation). pts (n, dim)."""
    n = pts.shape[0]
    c = np.ones(n) @ pts / n  # matmul: numpy's mean() costs several times more at this size
    d = pts - c
    mean_dist = float(np.sqrt((d * d) @ np.ones(pts.shape[1])).sum()) / n
    s = math.sqrt(pts.shape[1]) / mean_dist if mean_dist > 0 else 1.0
    return c, d * s, s


def _cross_norm(a: np.ndarray, b: np.ndarray) -> float:
    """‖a × b‖ for 3-vectors (np.cross costs more than this whole formula)."""
    ax, ay, az = float(a[0]), float(a[1]), float(a[2])
    bx, by, bz = float(b[0]), float(b[1]), float(b[2])
    return math.sqrt((ay * bz - az * by) ** 2 + (az * bx - ax * bz) ** 2 + (ax * by - ay * bx) ** 2)


def _smallest_eigenvector(S: np.ndarray) -> np.ndarray:
    """Unit eigenvector of the smallest eigenvalue of a symmetric matrix."""
    ok, _, vecs = cv2.eigen(S)  # descending eigenvalues, eigenvectors as rows
    if not ok:
        _, v = np.linalg.eigh(S)
        return v[:, 0]
    return vecs[-1]


def focal_from_dlt(points_world: np.ndarray, uv_c: np.ndarray) -> float | None:
    """f (px) from the normalised DLT projection matrix, or None if it is not usable.

    points_world (n, 3), n ≥ 6, not coplanar; uv_c (n, 2) centred px. With M = P[:, :3] and the
    principal point at the origin, M = s·diag(f, f, 1)·R, so ‖m1 × m3‖ = ‖m2 × m3‖ = f·‖m3‖²
    (this form ignores any principal-point offset the unconstrained DLT absorbs).
    """
    cX, Xn, sX = _similarity_normaliser(points_world)
    cu, un, su = _similarity_normaliser(uv_c)
    Xh = np.empty((Xn.shape[0], 4))
    Xh[:, :3] = Xn
    Xh[:, 3] = 1.0
    u, v = un[:, 0:1], un[:, 1:2]
    # AᵀA of the 2n×12 DLT system, assembled from 4×4 moment blocks: O(n), no 2n×12 matrix.
    S = Xh.T @ Xh
    Su = Xh.T @ (u * Xh)
    Sv = Xh.T @ (v * Xh)
    Suv = Xh.T @ ((u * u + v * v) * Xh)
    AtA = np.zeros((12, 12))
    AtA[0:4, 0:4] = S
    AtA[4:8, 4:8] = S
    AtA[0:4, 8:12] = -Su
    AtA[8:12, 0:4] = -Su.T
    AtA[4:8, 8:12] = -Sv
    AtA[8:12, 4:8] = -Sv.T
    AtA[8:12, 8:12] = Suv
    Pn = _smallest_eigenvector(AtA).reshape(3, 4)
    T_img_inv = np.array([[1 / su, 0, cu[0]], [0, 1 / su, cu[1]], [0, 0, 1]])
    T_world = np.array(
        [[sX, 0, 0, -sX * cX[0]], [0, sX, 0, -sX * cX[1]], [0, 0, sX, -sX * cX[2]], [0, 0, 0, 1]]
    )
    P = T_img_inv @ Pn @ T_world
    m1, m2, m3 = P[0, :3], P[1, :3], P[2, :3]
    m33 = float(m3 @ m3)
    if not np.isfinite(m33) or m33 <= 0.0:
        return None
    f = 0.5 * (_cross_norm(m1, m3) + _cross_norm(m2, m3)) / m33
    return float(f) if np.isfinite(f) and f > 0.0 else None


def plane_basis(points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroid (3,) and in-plane orthonormal axes (2, 3) of a (near-)coplanar point set."""
    c = points_world.mean(axis=0)
    _, _, vt = np.linalg.svd(points_world - c, full_matrices=False)
    return c, vt[:2]


def homography_plane_to_image(points_world: np.ndarray, uv_c: np.ndarray) -> np.ndarray:
    """H (3, 3), normalised DLT, mapping in-plane coordinates (see `plane_basis`) to uv_c."""
    c, axes = plane_basis(points_world)
    ab = (points_world - c) @ axes.T
    ca, abn, sa = _similarity_normaliser(ab)
    cu, un, su = _similarity_normaliser(uv_c)
    n = ab.shape[0]
    ah = np.hstack([abn, np.ones((n, 1))])
    A = np.zeros((2 * n, 9))
    A[0::2, 0:3] = ah
    A[0::2, 6:9] = -un[:, 0:1] * ah
    A[1::2, 3:6] = ah
    A[1::2, 6:9] = -un[:, 1:2] * ah
    Hn = _smallest_eigenvector(A.T @ A).reshape(3, 3)
    T_img_inv = np.array([[1 / su, 0, cu[0]], [0, 1 / su, cu[1]], [0, 0, 1]])
    T_plane = np.array([[sa, 0, -sa * ca[0]], [0, sa, -sa * ca[1]], [0, 0, 1]])
    return T_img_inv @ Hn @ T_plane


def focal_from_homography(H: np.ndarray, scale: float) -> float | None:
    """f (px) from a plane-to-image homography in centred px, or None if unobservable.

    With ω = diag(1/f², 1/f², 1), the columns h1, h2 of H satisfy h1ᵀωh2 = 0 and
    h1ᵀωh1 = h2ᵀωh2 (Zhang's constraints); both are linear in 1/f². `scale` (px, e.g. the image
    height) only conditions the arithmetic.
    """
    Hs = np.diag([1 / scale, 1 / scale, 1.0]) @ H
    Hs = Hs / np.linalg.norm(Hs)
    h1, h2 = Hs[:, 0], Hs[:, 1]
    a = np.array([h1[0] * h2[0] + h1[1] * h2[1], h1[0] ** 2 + h1[1] ** 2 - h2[0] ** 2 - h2[1] ** 2])
    b = np.array([h1[2] * h2[2], h1[2] ** 2 - h2[2] ** 2])
    den = float(a @ a)
    if den <= 0.0:
        return None
    inv_f2 = -float(a @ b) / den
    if not np.isfinite(inv_f2) or inv_f2 <= 0.0:
        return None
    return float(scale / np.sqrt(inv_f2))


def residuals(
    points_world: np.ndarray, uv_c: np.ndarray, f_px: float, R: np.ndarray, t: np.ndarray
) -> np.ndarray:
    """Reprojected − observed (n, 2), px, for K = diag(f, f, 1) in centred coordinates."""
    p = points_world @ R.T + t
    return f_px * p[:, :2] / p[:, 2:3] - uv_c


def _jacobian(q: np.ndarray, p: np.ndarray, f: float, fix_focal: bool) -> np.ndarray:
    """Transposed Jacobian (k, 2n) of the residuals [u-residuals; v-residuals] (2n,).

    Parameters [f, δω (3), t (3)] (k = 7), or [δω, t] (k = 6) with `fix_focal`. q = R·X and
    p = q + t are (3, n). The rotation is perturbed on the left, R ← exp([δω]×)·R, so
    dp/dδω = −[q]×, and d(u, v)/dp = f/z·[[1, 0, −x/z], [0, 1, −y/z]].
    """
    n = q.shape[1]
    iz = 1.0 / p[2]
    xn = p[0] * iz
    yn = p[1] * iz
    a = f * iz
    axn = a * xn
    ayn = a * yn
    qx, qy, qz = q[0], q[1], q[2]
    JT = np.empty((7, 2 * n))
    ju, jv = JT[:, :n], JT[:, n:]
    ju[0] = xn
    jv[0] = yn
    ju[1] = -axn * qy
    ju[2] = a * qz + axn * qx
    ju[3] = -a * qy
    jv[1] = -a * qz - ayn * qy
    jv[2] = ayn * qx
    jv[3] = a * qx
    ju[4] = a
    ju[5] = 0.0
    ju[6] = -axn
    jv[4] = 0.0
    jv[5] = a
    jv[6] = -ayn
    return JT[1:] if fix_focal else JT


OBJECTIVES = ("least_squares", "mean_distance", "huber")


def refine_focal_pose(
    points_world: np.ndarray,
    uv_c: np.ndarray,
    start: FocalPose,
    *,
    objective: str = "least_squares",
    loss_scale_px: float = 1.0,
    fix_focal: bool = False,
    f_limits_px: tuple[float, float] | None = None,
    max_iterations: int = 50,
    rel_tolerance: float = 1e-10,
) -> FocalPose:
    """Levenberg–Marquardt on (f, R, t) — or (R, t) with `fix_focal` — from `start`.

    objective "least_squares": Σ‖rᵢ‖² (maximum likelihood under Gaussian keypoint noise);
    "mean_distance": Σ‖rᵢ‖, the paper's d_pnp (eq. 15), by IRLS (weights 1/‖rᵢ‖ re-evaluated at
    every step: a majorise–minimise scheme in which every accepted step lowers d_pnp);
    "huber": Huber's loss on ‖rᵢ‖ with threshold `loss_scale_px`, also by IRLS. A step
    is accepted only if it lowers the cost, keeps every point in front of the camera and f
    inside `f_limits_px`. Stops when the decrease the linearised model predicts, or the one
    achieved, falls below `rel_tolerance` of the cost. points_world (n, 3) m, uv_c (n, 2)
    centred px.
    """
    if objective not in OBJECTIVES:
        raise ValueError(f"unknown objective {objective!r}")
    l1 = objective == "mean_distance"
    huber = objective == "huber"
    k = float(loss_scale_px)
    # (3, n) layout: every per-point quantity below is a contiguous row. This loop runs a few
    # times per calibration on a few dozen points, so numpy call overhead is what costs.
    XT = np.ascontiguousarray(points_world.T)
    obs = np.concatenate([uv_c[:, 0], uv_c[:, 1]])
    n = XT.shape[1]
    f = float(start.f_px)
    R = start.R_cam_from_world
    t = start.t_cam_from_world
    lo, hi = f_limits_px if f_limits_px is not None else (1e-9, np.inf)

    def evaluate(f_: float, R_: np.ndarray, t_: np.ndarray):
        q_ = R_ @ XT
        p_ = q_ + t_[:, None]
        if p_[2].min() <= 0.0:
            return None
        r_ = (f_ / p_[2]) * p_[:2]
        r_ = r_.reshape(-1) - obs
        sq_ = r_[:n] * r_[:n] + r_[n:] * r_[n:]
        if l1:
            cost_ = float(np.sqrt(sq_).sum())
        elif huber:  # ρ(s) = s for s ≤ k², 2k·√s − k² beyond (Huber on the residual norm)
            cost_ = float(np.where(sq_ <= k * k, sq_, 2.0 * k * np.sqrt(sq_) - k * k).sum())
        else:
            cost_ = float(sq_.sum())
        return q_, p_, r_, sq_, cost_

    state = evaluate(f, R, t)
    if state is None or not np.isfinite(state[4]):
        return FocalPose(f, R, t, 0, float("inf"))
    q, p, r, sq, cost = state
    lam = 1e-6
    it = 0
    while it < max_iterations:
        it += 1
        JT = _jacobian(q, p, f, fix_focal)
        if l1:
            # The floor (px) keeps an exactly fitted point from taking all the weight.
            w = 1.0 / np.maximum(np.sqrt(sq), 1e-9)
            JTw = JT * np.concatenate([w, w])
        elif huber:
            w = np.minimum(1.0, k / np.maximum(np.sqrt(sq), 1e-12))
            JTw = JT * np.concatenate([w, w])
        else:
            JTw = JT
        A = JTw @ JT.T
        g = JTw @ r
        d = A.diagonal() + 1e-12
        accepted = None
        for _ in range(8):
            ok, step = cv2.solve(A + np.diag(lam * d), -g, flags=cv2.DECOMP_CHOLESKY)
            if not ok:
                lam *= 10.0
                continue
            step = step.ravel()
            # Decrease of the (weighted) least-squares model; for IRLS, d_pnp falls by at least
            # half of it (majorisation), so both objectives share the stopping rule.
            predicted = -float(step @ g) * (1.0 if objective == "least_squares" else 0.5)
            if predicted <= rel_tolerance * cost:
                break
            if fix_focal:
                f_new, dw, dt = f, step[0:3], step[3:6]
            else:
                f_new, dw, dt = f + float(step[0]), step[1:4], step[4:7]
            if lo <= f_new <= hi:
                R_new = rotation_from_rvec(dw) @ R
                t_new = t + dt
                trial = evaluate(f_new, R_new, t_new)
                if trial is not None and trial[4] < cost:
                    accepted = (f_new, R_new, t_new, trial)
                    break
            lam *= 10.0
        if accepted is None:
            break
        f, R, t, (q, p, r, sq, new_cost) = accepted
        rel = (cost - new_cost) / cost
        cost = new_cost
        lam = max(lam * 0.1, 1e-12)
        if rel < rel_tolerance:
            break
    # No re-orthonormalisation: each update is an exact rotation (Rodrigues), so a few dozen
    # products drift from SO(3) by ~1e-15, far below anything measurable.
    norms = np.sqrt(sq)
    return FocalPose(f, R, t, it, float(norms.sum()) / n, norms)
