"""Principal point (and optionally k1) with the focal length, when the keypoints carry it
(issue 14 §2, unknown intrinsics with many keypoints).

The paper's camera has its principal point at the image centre (paper 001 §3.2). A real one is
off by up to a few per cent of the width; with the centred model a fit then tilts the pose to
absorb the offset (≈ 0.9° for 1 % at f = h on a 1280×1024 view) and biases f. With hundreds of
keypoints spread in depth the offset is observable: a non-linear least-squares refinement over
θ = (f, cx, cy[, k1], R, t), started from the centred fit, finds it. It is OpenCV's single-view
`cv2.calibrateCameraExtended` (Levenberg–Marquardt on the reprojection error, square pixels
(fixed aspect ratio), no tangential distortion, k2 = k3 = 0, k1 fixed at 0 unless asked),
which also returns the standard deviations of the intrinsics from the covariance
Σ = (JᵀJ)⁻¹ σ̂², σ̂² = Σ‖r‖² / (2n − p).

The refinement is only tried when the data can support it — at least `MIN_POINTS` keypoints,
not coplanar, depths spread by `MIN_DEPTH_SPREAD` (std/mean) — and its principal point only
kept when it is both well determined (σ of cx and cy ≤ `MAX_SIGMA_FRACTION` of the width) and
far enough from the centre to matter (≥ `MIN_OFFSET_FRACTION` of the width and ≥ `MIN_SIGMAS`
σ). The last rule is what keeps real photos honest: on the OpenSfM berlin photos, whose
reference principal point is the centre, the unmodelled radial distortion (k1 ≈ 0.09,
k2 ≈ −0.23) pulls the estimate 0.1–0.4 % of the width away with σ ≈ 1 px, and keeping it would
tilt the rotation by 0.2°; below that offset the centred model is as good for an overlay.
Otherwise the centred model stays, and only σ_f of that model is reported. To keep that
common case cheap, the decision is first taken on a two-step Gauss–Newton probe from the
centred fit (numeric Jacobian, same covariance formula); OpenCV's refinement runs, and is
judged again by the same rules, only when the probe finds an offset worth keeping.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from services.geometry.pnp import is_planar

MIN_POINTS = 100
MIN_DEPTH_SPREAD = 0.1  # std / mean of the inliers' depths
MAX_SIGMA_FRACTION = 0.002  # of the width
MIN_OFFSET_FRACTION = 0.006  # of the width
MIN_SIGMAS = 5.0
MAX_ITERATIONS = 100


@dataclass(frozen=True)
class IntrinsicsFit:
    """The outcome of the principal-point step (see the module docstring)."""

    estimated: bool  # True: K's principal point (and k1, if asked) were estimated and kept
    reason: str  # why (not): a sentence for the registration response
    K: np.ndarray | None = None  # (3, 3) when estimated
    k1: float = 0.0
    R_cam_from_world: np.ndarray | None = None
    t_cam_from_world: np.ndarray | None = None
    sigma: dict[str, float] = field(default_factory=dict)  # f_px, cx_px, cy_px[, k1]


def _refine(X, uv, K0, R, t, width, height, *, fix_pp: bool, k1: bool):
    centre = X.mean(axis=0)  # float32 below: centre the world so its precision is enough
    Xc = (X - centre).astype(np.float32)
    rvec, _ = cv2.Rodrigues(np.asarray(R, dtype=np.float64))
    flags = (
        cv2.CALIB_USE_INTRINSIC_GUESS
        | cv2.CALIB_FIX_ASPECT_RATIO
        | cv2.CALIB_ZERO_TANGENT_DIST
        | cv2.CALIB_FIX_K2
        | cv2.CALIB_FIX_K3
    )
    if fix_pp:
        flags |= cv2.CALIB_FIX_PRINCIPAL_POINT
    if not k1:
        flags |= cv2.CALIB_FIX_K1
    try:
        out = cv2.calibrateCameraExtended(
            [Xc],
            [np.asarray(uv, dtype=np.float32)],
            (int(width), int(height)),
            np.asarray(K0, dtype=np.float64).copy(),
            np.zeros(5),
            flags=flags,
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, MAX_ITERATIONS, 1e-12),
        )
    except cv2.error:
        return None
    _, K, dist, rvecs, tvecs, sd_intr, _, _ = out
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(sd_intr))):
        return None
    Rn, _ = cv2.Rodrigues(rvecs[0])
    tn = np.asarray(tvecs[0], dtype=float).reshape(3) - Rn @ centre
    sd = sd_intr.ravel()
    # With the aspect ratio fixed OpenCV reports the free focal parameter's σ as fy's.
    sigma = {"f_px": float(max(sd[0], sd[1])), "cx_px": float(sd[2]), "cy_px": float(sd[3])}
    if k1:
        sigma["k1"] = float(sd[4])
    return K, float(dist.ravel()[0]), Rn, tn, sigma


def estimate_principal_point(
    points_world: np.ndarray,
    points_image: np.ndarray,
    K_centred: np.ndarray,
    R_cam_from_world: np.ndarray,
    t_cam_from_world: np.ndarray,
    width: int,
    height: int,
    *,
    estimate_k1: bool = False,
) -> IntrinsicsFit:
    """Try (f, cx, cy[, k1], R, t) from the centred fit of the inliers (n, 3) m / (n, 2) px."""
    X = np.asarray(points_world, dtype=np.float64)
    uv = np.asarray(points_image, dtype=np.float64)
    n = X.shape[0]
    if n < MIN_POINTS:
        return IntrinsicsFit(
            False, f"{n} inlier keypoints; the principal point needs {MIN_POINTS} or more"
        )
    if is_planar(X):
        return IntrinsicsFit(
            False, "coplanar keypoints cannot separate the principal point from the pose"
        )
    z = X @ np.asarray(R_cam_from_world)[2] + float(np.asarray(t_cam_from_world)[2])
    spread = float(np.std(z) / np.mean(z))
    if spread < MIN_DEPTH_SPREAD:
        return IntrinsicsFit(
            False, f"depth spread {spread:.3f} (std/mean) is below {MIN_DEPTH_SPREAD}"
        )
    # A cheap probe first: two Gauss–Newton steps from the centred fit (numeric Jacobian),
    # enough to see whether the offset is there at all; OpenCV's full refinement runs only
    # when it is (most views with many keypoints keep the centred model).
    probe = _gauss_newton_probe(X, uv, K_centred, R_cam_from_world, t_cam_from_world)
    verdict = _verdict(probe[0], probe[1], width, height)
    if verdict is not None:
        return IntrinsicsFit(False, verdict, sigma={"f_px": probe[2]})
    free = _refine(
        X,
        uv,
        K_centred,
        R_cam_from_world,
        t_cam_from_world,
        width,
        height,
        fix_pp=False,
        k1=estimate_k1,
    )
    if free is None:
        return IntrinsicsFit(False, "the refinement with a free principal point failed")
    K, k1, R, t, sigma = free
    verdict = _verdict(K, sigma, width, height)
    if verdict is not None:
        return IntrinsicsFit(False, verdict, sigma={"f_px": probe[2]})
    offset = float(np.hypot(K[0, 2] - width / 2.0, K[1, 2] - height / 2.0))
    sig = max(sigma["cx_px"], sigma["cy_px"])
    return IntrinsicsFit(
        True,
        f"principal point {offset:.1f} px from the centre, σ {sig:.2f} px",
        K,
        k1 if estimate_k1 else 0.0,
        R,
        t,
        sigma,
    )


def _verdict(K: np.ndarray, sigma: dict[str, float], width: int, height: int) -> str | None:
    """Why the centred model stays (None: keep the estimated principal point)."""
    offset = float(np.hypot(K[0, 2] - width / 2.0, K[1, 2] - height / 2.0))
    sig = max(sigma["cx_px"], sigma["cy_px"])
    if not np.isfinite(sig) or sig > MAX_SIGMA_FRACTION * width:
        return f"principal point too uncertain (σ {sig:.2f} px)"
    if offset < max(MIN_OFFSET_FRACTION * width, MIN_SIGMAS * sig):
        return (
            f"estimated principal point {offset:.1f} px from the centre (σ {sig:.2f} px): "
            f"below {MIN_OFFSET_FRACTION:.1%} of the width, the centred model is kept"
        )
    return None


def _pixels(X, params):
    """Pinhole pixels (n, 2) for params (f, cx, cy, ωx, ωy, ωz, tx, ty, tz), the rotation as
    a left perturbation exp([ω]×)·R0 applied by the caller through X_rot = X·R0ᵀ."""
    f, cx, cy = params[:3]
    R = cv2.Rodrigues(np.asarray(params[3:6], dtype=np.float64))[0]
    p = X @ R.T + params[6:9]
    return np.stack([f * p[:, 0] / p[:, 2] + cx, f * p[:, 1] / p[:, 2] + cy], axis=1)


_STEPS = np.array([1e-4, 1e-3, 1e-3, 1e-7, 1e-7, 1e-7, 1e-6, 1e-6, 1e-6])


def _gauss_newton_probe(X, uv, K0, R0, t0, iterations: int = 2):
    """(K, σ {f_px, cx_px, cy_px} of the free model, σ_f of the centred model): Gauss–Newton
    on θ = (f, cx, cy, ω, t) from the centred fit, covariance (JᵀJ)⁻¹ σ̂², σ̂² = Σr²/(2n − 9)."""
    Xr = X @ np.asarray(R0, dtype=np.float64).T  # rotation as a perturbation of R0
    theta = np.array([K0[0, 0], K0[0, 2], K0[1, 2], 0, 0, 0, *np.asarray(t0, float)])
    steps = _STEPS * np.maximum(1.0, np.abs(theta))
    dof = 2 * X.shape[0] - theta.size

    def jacobian(th):
        r0 = (_pixels(Xr, th) - uv).ravel()
        J = np.empty((r0.size, th.size))
        for i in range(th.size):
            d = th.copy()
            d[i] += steps[i]
            J[:, i] = ((_pixels(Xr, d) - uv).ravel() - r0) / steps[i]
        return r0, J

    r, J = jacobian(theta)
    # The centred model's σ_f: the same Jacobian without the cx, cy columns, at its optimum.
    keep = [0, 3, 4, 5, 6, 7, 8]
    Jc = J[:, keep]
    try:
        cov_c = np.linalg.inv(Jc.T @ Jc) * float(r @ r) / (dof + 2)
        sigma_f_centred = float(np.sqrt(max(cov_c[0, 0], 0.0)))
    except np.linalg.LinAlgError:
        sigma_f_centred = float("nan")
    for it in range(iterations):
        try:
            theta = theta - np.linalg.solve(J.T @ J, J.T @ r)
        except np.linalg.LinAlgError:
            return K0, {"cx_px": float("inf"), "cy_px": float("inf")}, sigma_f_centred
        if it < iterations - 1:
            r, J = jacobian(theta)
    r, J = jacobian(theta)
    try:
        cov = np.linalg.inv(J.T @ J) * float(r @ r) / dof
    except np.linalg.LinAlgError:
        return K0, {"cx_px": float("inf"), "cy_px": float("inf")}, sigma_f_centred
    sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    K = np.array([[theta[0], 0.0, theta[1]], [0.0, theta[0], theta[2]], [0.0, 0.0, 1.0]])
    return (
        K,
        {"f_px": float(sd[0]), "cx_px": float(sd[1]), "cy_px": float(sd[2])},
        (sigma_f_centred),
    )
