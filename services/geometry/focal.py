"""Focal length scale autoset and pose from keypoints (paper 001 §4, DESIGN §5).

Three ways to get (f, R, t) from matched keypoints:

- "ternary": Algorithm 1 of the paper, exactly: a ternary search of f ∈ [f_min, f_max] whose
  objective is d_pnp (eq. 15) with the pose from `cv2.solvePnP` ITERATIVE at fx = fy = f·h1.
- "auto" (default): the same objective minimised jointly over f and the pose (eq. 16 without
  the pose held at the PnP least-squares optimum), started in closed form (DLT, or a plane
  homography), with P4Pf LO-RANSAC (pycolmap) when the residuals show gross outliers.
- "fixed": K (and optionally the lens distortion) is known, so only the pose: LO-RANSAC P3P
  with refinement and outlier re-scoring (services/geometry/calibrated.py).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np
import pycolmap

from services.geometry.calibrated import (
    distortion_vector,
    pose_with_known_intrinsics,
    project_distorted,
)
from services.geometry.camera import intrinsics_from_focal_scale
from services.geometry.errors import GeometryError
from services.geometry.joint import (
    FocalPose,
    focal_from_dlt,
    focal_from_homography,
    homography_plane_to_image,
    plane_basis,
    refine_focal_pose,
    residuals,
)
from services.geometry.pnp import (
    PLANAR_TOLERANCE,
    is_planar,
    solve_pnp_iterative,
    solve_pnp_quick,
)
from services.geometry.principal import IntrinsicsFit, estimate_principal_point

METHODS = ("auto", "ternary")
PRINCIPAL_POINT_MODES = ("auto", "centred")

# Degeneracy thresholds (relative, so independent of units and image size).
COLLINEAR_TOLERANCE = 1e-6  # second singular value / first, centred 3D or 2D points
# Relative spread of the depths of a coplanar set, as seen through the plane-to-image
# homography, below which the plane is taken as fronto-parallel and f as unobservable. Keypoint
# noise of 0.5 px on a few hundred px yields ~1e-3, a 10° tilt across a 4 m set at 20 m ~3e-2.
FRONTO_PARALLEL_TOLERANCE = 1e-2

# Outliers. Nobody calls a keypoint an outlier within INLIER_FLOOR_FRACTION of the larger image
# side (3.6 px at 720 px, 16 px at 3264 px: the residual a pinhole fit leaves on a real lens
# with radial distortion), nor within K_SIGMA robust standard deviations of the fit's own
# residuals (so a uniformly poor fit like the paper's T3, d_pnp ≈ 10 px, keeps its keypoints).
INLIER_FLOOR_FRACTION = 0.005
K_SIGMA = 3.5
RANSAC_THRESHOLD_FACTOR = 2.0  # P4Pf RANSAC inlier threshold, in units of the floor
MIN_POINTS_FOR_OUTLIERS = 6  # P4Pf is minimal at 4; two more to tell an outlier at all
POLISH_ITERATIONS = 1  # IRLS steps on d_pnp at the final f: the first gives most of the gain
RAYLEIGH_MEDIAN = float(np.sqrt(2.0 * np.log(2.0)))  # median of ‖r‖ / σ for 2D Gaussian noise


@dataclass(frozen=True)
class CalibrationResult:
    """Focal length scale, pose and the paper's metrics for one camera view."""

    method: str  # "ternary" | "auto" | "fixed" (K given)
    focal_length_scale: float  # fx / height
    K: np.ndarray  # (3, 3)
    R_cam_from_world: np.ndarray  # (3, 3)
    t_cam_from_world: np.ndarray  # (3,), metres
    inliers: np.ndarray  # (n,) bool, True for keypoints kept
    residuals: np.ndarray  # (n, 2) reprojected − observed, px, for every keypoint
    d_pnp: float  # eq. 15 over inliers, px
    ex_pct: float  # eq. 17 over inliers
    ey_pct: float  # eq. 18 over inliers
    elapsed_ms: float  # wall time of the focal-and-pose solve alone
    iterations: int
    search_trace: tuple[tuple[float, float], ...]  # (focal_scale, d_pnp) pairs evaluated
    # "auto" with many keypoints: the principal-point step's outcome (services/geometry/
    # principal.py); None when it was not asked for (method "ternary", "fixed", "centred").
    intrinsics_fit: IntrinsicsFit | None = None
    distortion: dict[str, float] | None = None  # {"k1": …} when k1 was estimated and kept


# --------------------------------------------------------------------------- validation


def _as_correspondences(points_world, points_image) -> tuple[np.ndarray, np.ndarray]:
    try:
        X = np.array(points_world, dtype=np.float64)
        uv = np.array(points_image, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise GeometryError(f"keypoints are not numeric arrays: {exc}", field="keypoints") from exc
    if X.ndim != 2 or X.shape[1] != 3:
        raise GeometryError(
            f"points_world must have shape (n, 3), got {X.shape}", field="keypoints"
        )
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise GeometryError(
            f"points_image must have shape (n, 2), got {uv.shape}", field="keypoints"
        )
    if X.shape[0] != uv.shape[0]:
        raise GeometryError(
            f"{X.shape[0]} world points but {uv.shape[0]} image points", field="keypoints"
        )
    return X, uv


def _check_image_size(width, height) -> tuple[int, int]:
    try:
        w, h = int(width), int(height)
    except (TypeError, ValueError) as exc:
        raise GeometryError(
            f"image size must be integers, got {width!r}×{height!r}", field="image"
        ) from exc
    if w <= 0 or h <= 0 or w != width or h != height:
        raise GeometryError(
            f"image size must be positive integers, got {width!r}×{height!r}", field="image"
        )
    return w, h


def _singular_values(pts: np.ndarray) -> np.ndarray:
    return np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False)


def _relative_depth_spread(points_world: np.ndarray, uv_c: np.ndarray) -> float:
    """(max − min)/mean of the depths of a coplanar set, from its plane-to-image homography.

    With H = λ·K·[r1 r2 t] in centred pixels the third row of H applied to in-plane coordinates
    is λ times the depth, so its relative spread is the perspective foreshortening across the
    set: 0 for a plane seen head-on, where f and the distance trade off exactly.
    """
    H = homography_plane_to_image(points_world, uv_c)
    c, axes = plane_basis(points_world)
    ab = (points_world - c) @ axes.T
    depth = ab @ H[2, :2] + H[2, 2]
    mean = float(np.mean(depth))
    if mean == 0.0:
        return 0.0
    return float((depth.max() - depth.min()) / abs(mean))


def validate_correspondences(
    points_world: np.ndarray,
    points_image: np.ndarray,
    width: int,
    height: int,
    *,
    focal_unknown: bool,
) -> None:
    """Raise GeometryError (field "keypoints") for input no calibration can work with.

    points_world (n, 3) m, points_image (n, 2) px in a width × height image. Refused: wrong
    shapes, n < 4, NaN or infinite values, all world points collinear (or coincident), all
    image points collinear, and — when the focal length is unknown — a coplanar world set seen
    head-on (fronto-parallel), where f is unobservable. Duplicate names are the caller's check.
    """
    X, uv = _as_correspondences(points_world, points_image)
    _check_image_size(width, height)
    n = X.shape[0]
    if n < 4:
        raise GeometryError(f"at least 4 keypoints are needed, got {n}", field="keypoints")
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(uv))):
        raise GeometryError("keypoints contain NaN or infinite coordinates", field="keypoints")
    s3 = _singular_values(X)
    if s3[0] == 0.0 or s3[1] <= COLLINEAR_TOLERANCE * s3[0]:
        raise GeometryError(
            "all world keypoints are collinear (or coincide): the pose is undetermined",
            field="keypoints",
        )
    s2 = _singular_values(uv)
    if s2[0] == 0.0 or s2[1] <= COLLINEAR_TOLERANCE * s2[0]:
        raise GeometryError(
            "all image keypoints are collinear (or coincide): the camera centre "
            "lies in a plane with the points",
            field="keypoints",
        )
    if focal_unknown and s3[2] <= PLANAR_TOLERANCE * s3[0]:
        uv_c = uv - np.array([width / 2.0, height / 2.0])
        spread = _relative_depth_spread(X, uv_c)
        if spread < FRONTO_PARALLEL_TOLERANCE:
            raise GeometryError(
                "the keypoints lie on a plane seen head-on (fronto-parallel, relative depth "
                f"spread {spread:.1e}): the focal length is unobservable; add keypoints off the "
                "plane or give the intrinsics",
                field="keypoints",
            )


def _check_options(
    method: str, f_min: float, f_max: float, max_iterations: int, epsilon: float
) -> None:
    if method not in METHODS:
        raise GeometryError(f"method must be one of {METHODS}, got {method!r}", field="method")
    if not (np.isfinite(f_min) and np.isfinite(f_max)) or f_min <= 0.0:
        raise GeometryError(f"f_min must be positive and finite, got {f_min!r}", field="f_min")
    if f_min >= f_max:
        raise GeometryError(f"f_min ({f_min}) must be below f_max ({f_max})", field="f_min")
    if int(max_iterations) != max_iterations or max_iterations < 1:
        raise GeometryError(
            f"max_iterations must be a positive integer, got {max_iterations!r}",
            field="max_iterations",
        )
    if not np.isfinite(epsilon) or epsilon <= 0.0:
        raise GeometryError(f"epsilon must be positive, got {epsilon!r}", field="epsilon")


def _check_K(K) -> np.ndarray:
    Kf = np.asarray(K, dtype=np.float64)
    if Kf.shape != (3, 3) or not np.all(np.isfinite(Kf)):
        raise GeometryError("K must be a finite (3, 3) matrix", field="K")
    if Kf[0, 0] <= 0.0 or Kf[1, 1] <= 0.0 or Kf[2, 2] != 1.0 or Kf[1, 0] or Kf[2, 0] or Kf[2, 1]:
        raise GeometryError("K must be upper triangular with fx, fy > 0 and K[2, 2] = 1", field="K")
    return Kf


# --------------------------------------------------------------------------- metrics


def _metrics(res: np.ndarray, inliers: np.ndarray, width: int, height: int):
    """d_pnp (eq. 15), ex% (eq. 17) and ey% (eq. 18) over the inliers."""
    r = res[inliers]
    d_pnp = float(np.mean(np.sqrt(np.sum(r**2, axis=1))))  # eq. 15
    ex_pct = float(np.mean(np.abs(r[:, 0])) / width * 100.0)  # eq. 17
    ey_pct = float(np.mean(np.abs(r[:, 1])) / height * 100.0)  # eq. 18
    return d_pnp, ex_pct, ey_pct


def _result(method, K, R, t, X, uv, inliers, width, height, elapsed_ms, iterations, trace):
    p = X @ R.T + t
    q = p @ K.T
    res = q[:, :2] / q[:, 2:3] - uv
    d_pnp, ex_pct, ey_pct = _metrics(res, inliers, width, height)
    return CalibrationResult(
        method=method,
        focal_length_scale=float(K[0, 0] / height),
        K=K,
        R_cam_from_world=R,
        t_cam_from_world=t,
        inliers=inliers,
        residuals=res,
        d_pnp=d_pnp,
        ex_pct=ex_pct,
        ey_pct=ey_pct,
        elapsed_ms=elapsed_ms,
        iterations=iterations,
        search_trace=tuple(trace),
    )


# --------------------------------------------------------------------------- ternary search


def _ternary(X, uv, width, height, f_min, f_max, max_iterations, epsilon):
    """Algorithm 1: returns (f, PnP solution at f, iterations, trace)."""

    def evaluate(f: float):
        return solve_pnp_iterative(X, uv, intrinsics_from_focal_scale(f, width, height))

    f1, f4 = f_min, f_max  # Algorithm 1, line 2
    iterations = 0
    trace: list[tuple[float, float]] = []
    f2 = f1 + (f4 - f1) / 3.0
    f3 = f1 + 2.0 * (f4 - f1) / 3.0
    sol2 = sol3 = None
    while f4 - f1 > epsilon and iterations < max_iterations:  # line 3
        f2 = f1 + (f4 - f1) / 3.0  # line 4
        f3 = f1 + 2.0 * (f4 - f1) / 3.0  # line 5
        sol2 = evaluate(f2)  # line 6: d_pnp (eq. 15) with R2, T2
        sol3 = evaluate(f3)  # line 7
        trace += [(f2, sol2.mean_error_px), (f3, sol3.mean_error_px)]
        if sol2.mean_error_px < sol3.mean_error_px:  # line 8
            f4 = f3  # line 9
        else:
            f1 = f2  # line 11
        iterations += 1
    if sol2 is None or sol3 is None:  # bracket already below epsilon: evaluate once, no narrowing
        sol2, sol3 = evaluate(f2), evaluate(f3)
        trace += [(f2, sol2.mean_error_px), (f3, sol3.mean_error_px)]
    if sol2.mean_error_px < sol3.mean_error_px:  # lines 14–18
        return f2, sol2, iterations, trace
    return f3, sol3, iterations, trace


# --------------------------------------------------------------------------- auto


def _focal_by_scan(X, uv, width, height, f_min, f_max, planar) -> float:
    """f (px) with the lowest d_pnp on a log grid over [f_min, f_max]: the fallback start when
    no closed form applies (4–5 non-coplanar points) or it gives nonsense."""
    uv_c = uv - np.array([width / 2.0, height / 2.0])
    best_f, best_err = f_min * height, np.inf
    for f in np.geomspace(f_min, f_max, 13) * height:
        K = np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])
        try:
            sol = solve_pnp_quick(X, uv, K, planar=planar)
        except GeometryError:
            continue
        err = float(
            np.mean(_norms(X, uv_c, FocalPose(f, sol.R_cam_from_world, sol.t_cam_from_world)))
        )
        if err < best_err:
            best_f, best_err = float(f), err
    return best_f


def _closed_form_focal(X, uv_c, height, f_min, f_max, planar) -> float | None:
    """f (px) from the plane homography or the DLT, or None when neither applies or the value
    is far outside [f_min, f_max] (a sign of outliers or of too few points)."""
    f0 = None
    if planar:
        f0 = focal_from_homography(homography_plane_to_image(X, uv_c), float(height))
    elif X.shape[0] >= 6:
        f0 = focal_from_dlt(X, uv_c)
    if f0 is None or not (0.5 * f_min * height <= f0 <= 2.0 * f_max * height):
        return None
    return f0


def _start_at(X, uv, width, height, f_px, planar) -> FocalPose:
    """A starting (f, pose): the pose by one fast PnP solver at f."""
    K = np.array([[f_px, 0.0, width / 2.0], [0.0, f_px, height / 2.0], [0.0, 0.0, 1.0]])
    sol = solve_pnp_quick(X, uv, K, planar=planar)
    return FocalPose(f_px, sol.R_cam_from_world, sol.t_cam_from_world)


def inlier_floor_px(width: int, height: int) -> float:
    """Residual (px) below which a keypoint is never called an outlier."""
    return INLIER_FLOOR_FRACTION * max(width, height)


def _median(values: np.ndarray) -> float:
    """Median of a 1-D array (np.median's overhead is most of this module's budget)."""
    v = np.sort(values)
    m = v.shape[0]
    return float(v[m // 2]) if m % 2 else 0.5 * float(v[m // 2 - 1] + v[m // 2])


def _outlier_threshold(norms: np.ndarray, floor_px: float) -> float:
    """max(floor, K_SIGMA·σ̂) with σ̂ from the median residual norm (robust to < 50 % outliers)."""
    return max(floor_px, K_SIGMA * _median(norms) / RAYLEIGH_MEDIAN)


def _outliers_suspected(norms: np.ndarray | None, floor_px: float) -> bool:
    """Whether a fit to all keypoints shows gross outliers.

    Either some residual stands out from the others (beyond `_outlier_threshold`), or the
    typical residual is itself above the floor: a least-squares fit dragged by 25 % gross
    outliers spreads its error over every keypoint, so nothing stands out.
    """
    if norms is None:
        return False
    median = _median(norms)
    return median > floor_px or float(norms.max()) > max(
        floor_px, K_SIGMA * median / RAYLEIGH_MEDIAN
    )


def _norms(X, uv_c, fit: FocalPose) -> np.ndarray:
    r = residuals(X, uv_c, fit.f_px, fit.R_cam_from_world, fit.t_cam_from_world)
    return np.sqrt(np.sum(r**2, axis=1))


def _robust_fit(X, uv, uv_c, width, height, f_guess: float, floor_px, limits, seed):
    """P4Pf LO-RANSAC with focal refinement (pycolmap) on the inliers it finds.
    Returns (fit, inliers, iterations) or None."""
    f_init = float(np.clip(f_guess, limits[0], limits[1]))
    camera = pycolmap.Camera(
        model="SIMPLE_PINHOLE",
        width=width,
        height=height,
        params=[f_init, width / 2.0, height / 2.0],
    )
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.estimate_focal_length = True
    est.ransac.max_error = RANSAC_THRESHOLD_FACTOR * floor_px
    est.ransac.random_seed = int(seed)
    ref = pycolmap.AbsolutePoseRefinementOptions()
    ref.refine_focal_length = True
    out = pycolmap.estimate_and_refine_absolute_pose(uv, X, camera, est, ref)
    if out is None:
        return None
    mask = np.asarray(out["inlier_mask"], dtype=bool)
    if np.count_nonzero(mask) < 4 or not (limits[0] <= camera.params[0] <= limits[1]):
        return None
    rig = out["cam_from_world"]
    fit = FocalPose(
        float(camera.params[0]),
        np.asarray(rig.rotation.matrix()),
        np.asarray(rig.translation, dtype=float),
    )
    # pycolmap's own refinement (focal and pose on its inliers) is kept as is: measured
    # against a joint Huber refit with re-classification, it is as accurate on the 25 %-outlier
    # study, matches the reference estimator on the real berlin photos by construction, and
    # takes half the time (bench/RESULTS.md).
    iterations = int(out.get("num_inliers", 0) > 0)
    norms = _norms(X[mask], uv_c[mask], fit)
    fit = FocalPose(
        fit.f_px,
        fit.R_cam_from_world,
        fit.t_cam_from_world,
        mean_error_px=float(np.mean(norms)),
        residual_norms=norms,
    )
    return fit, mask, iterations


def _auto(X, uv, width, height, f_min, f_max, seed):
    """Returns (fit, inliers, iterations, trace)."""
    n = X.shape[0]
    uv_c = uv - np.array([width / 2.0, height / 2.0])
    # LM may leave [f_min, f_max] so that an optimum outside it is reported, not hidden.
    limits = (0.5 * f_min * height, 2.0 * f_max * height)
    planar = is_planar(X)
    floor_px = inlier_floor_px(width, height)
    trace: list[tuple[float, float]] = []
    iterations = 0
    inliers = np.ones(n, dtype=bool)
    fit = None
    suspect = True  # no closed form: outliers (or too few points) until shown otherwise
    f0 = _closed_form_focal(X, uv_c, height, f_min, f_max, planar)
    if f0 is not None:
        # Joint least squares on (f, R, t): the maximum-likelihood f under Gaussian keypoint
        # noise, on average closer to the truth than the d_pnp-argmin of Algorithm 1.
        fit = refine_focal_pose(
            X, uv_c, _start_at(X, uv, width, height, f0, planar), f_limits_px=limits
        )
        trace.append((fit.f_px / height, fit.mean_error_px))
        iterations += fit.iterations
        # An optimum outside [f_min, f_max] is also a reason to look for outliers.
        suspect = not (f_min * height <= fit.f_px <= f_max * height) or _outliers_suspected(
            fit.residual_norms, floor_px
        )
    robust = None
    if suspect and n >= MIN_POINTS_FOR_OUTLIERS:
        f_guess = fit.f_px if fit is not None else float(np.sqrt(f_min * f_max)) * height
        robust = _robust_fit(X, uv, uv_c, width, height, f_guess, floor_px, limits, seed)
        if robust is not None:
            fit, inliers, its = robust
            iterations += its
            trace.append((fit.f_px / height, fit.mean_error_px))
    if fit is None:  # 4–5 non-coplanar points, or RANSAC found nothing: scan, then refine
        f0 = _focal_by_scan(X, uv, width, height, f_min, f_max, planar)
        fit = refine_focal_pose(
            X, uv_c, _start_at(X, uv, width, height, f0, planar), f_limits_px=limits
        )
        trace.append((fit.f_px / height, fit.mean_error_px))
        iterations += fit.iterations
    # At that f, nudge the pose towards the minimum of the paper's own metric d_pnp (eq. 15)
    # over the inliers: Algorithm 1 picks f by d_pnp, so this keeps auto's d_pnp at its level.
    Xi, uvi = (X, uv_c) if inliers.all() else (X[inliers], uv_c[inliers])
    polished = refine_focal_pose(
        Xi, uvi, fit, objective="mean_distance", fix_focal=True, max_iterations=POLISH_ITERATIONS
    )
    iterations += polished.iterations
    trace.append((polished.f_px / height, polished.mean_error_px))
    return polished, inliers, iterations, trace


# --------------------------------------------------------------------------- public API


def calibrate(
    points_world: np.ndarray,
    points_image: np.ndarray,
    width: int,
    height: int,
    *,
    method: str = "auto",
    f_min: float = 0.4,
    f_max: float = 4.0,
    max_iterations: int = 50,
    epsilon: float = 1e-5,
    K: np.ndarray | None = None,
    distortion: dict[str, float] | None = None,
    seed: int = 0,
    principal_point: str = "auto",
    estimate_k1: bool = False,
) -> CalibrationResult:
    """Focal length scale and cam_from_world pose from n ≥ 4 keypoints.

    points_world (n, 3) in metres (WCS), points_image (n, 2) in px of a width × height image.
    `K` given: known intrinsics, pose only (method "fixed"): LO-RANSAC P3P with refinement and
    outlier re-scoring (`services.geometry.calibrated`); `distortion` ({k1, k2, p1, p2, k3},
    OpenCV's model, missing names 0) is the lens's, and residuals are then in the photo's own
    distorted pixels. Otherwise f = fx/height is searched
    in [f_min, f_max] by `method`: "ternary" (Algorithm 1; max_iterations, epsilon apply) or
    "auto" (joint d_pnp minimisation with outlier rejection; `seed` seeds RANSAC). "auto"
    refuses (GeometryError, field "f_min"/"f_max") when the optimum lies outside the range.
    With "auto", `principal_point="auto"` also estimates the principal point (and k1 when
    `estimate_k1`) where the keypoints carry it (services/geometry/principal.py); "centred"
    keeps the paper's camera.
    Raises GeometryError for degenerate input (see `validate_correspondences`).
    """
    X, uv = _as_correspondences(points_world, points_image)
    w, h = _check_image_size(width, height)
    if K is not None:
        Kf = _check_K(K)
        dist = distortion_vector(distortion) if distortion is not None else None
        validate_correspondences(X, uv, w, h, focal_unknown=False)
        pose = pose_with_known_intrinsics(X, uv, Kf, dist, w, h, seed=seed)
        d_pnp, ex_pct, ey_pct = _metrics(pose.residuals, pose.inliers, w, h)
        return CalibrationResult(
            method="fixed",
            focal_length_scale=float(Kf[0, 0] / h),
            K=Kf,
            R_cam_from_world=pose.R_cam_from_world,
            t_cam_from_world=pose.t_cam_from_world,
            inliers=pose.inliers,
            residuals=pose.residuals,
            d_pnp=d_pnp,
            ex_pct=ex_pct,
            ey_pct=ey_pct,
            elapsed_ms=pose.elapsed_ms,
            iterations=pose.iterations,
            search_trace=(),
        )
    _check_options(method, f_min, f_max, max_iterations, epsilon)
    validate_correspondences(X, uv, w, h, focal_unknown=True)
    f_min, f_max = float(f_min), float(f_max)
    if method == "ternary":
        t0 = time.perf_counter()
        f, sol, iterations, trace = _ternary(
            X, uv, w, h, f_min, f_max, int(max_iterations), float(epsilon)
        )
        elapsed = (time.perf_counter() - t0) * 1e3
        inliers = np.ones(X.shape[0], dtype=bool)
        return _result(
            "ternary",
            intrinsics_from_focal_scale(f, w, h),
            sol.R_cam_from_world,
            sol.t_cam_from_world,
            X,
            uv,
            inliers,
            w,
            h,
            elapsed,
            iterations,
            trace,
        )
    if principal_point not in PRINCIPAL_POINT_MODES:
        raise GeometryError(
            f"principal_point must be one of {PRINCIPAL_POINT_MODES}", field="principal_point"
        )
    t0 = time.perf_counter()
    fit, inliers, iterations, trace = _auto(X, uv, w, h, f_min, f_max, seed)
    intr_fit = None
    if principal_point == "auto":
        intr_fit = estimate_principal_point(
            X[inliers],
            uv[inliers],
            intrinsics_from_focal_scale(fit.f_px / h, w, h),
            fit.R_cam_from_world,
            fit.t_cam_from_world,
            w,
            h,
            estimate_k1=estimate_k1,
        )
    elapsed = (time.perf_counter() - t0) * 1e3
    if intr_fit is not None and intr_fit.estimated:
        return _estimated_result(
            intr_fit, X, uv, inliers, w, h, f_min, f_max, elapsed, iterations, trace
        )
    f_scale = fit.f_px / h
    _check_focal_range(f_scale, f_min, f_max)
    result = _result(
        "auto",
        intrinsics_from_focal_scale(f_scale, w, h),
        fit.R_cam_from_world,
        fit.t_cam_from_world,
        X,
        uv,
        inliers,
        w,
        h,
        elapsed,
        iterations,
        trace,
    )
    return dataclasses.replace(result, intrinsics_fit=intr_fit)


def _check_focal_range(f_scale: float, f_min: float, f_max: float) -> None:
    if f_scale < f_min:
        raise GeometryError(
            f"the best focal length scale ({f_scale:.4g}) lies below f_min "
            f"({f_min}); lower f_min or check the keypoints",
            field="f_min",
        )
    if f_scale > f_max:
        raise GeometryError(
            f"the best focal length scale ({f_scale:.4g}) lies above f_max "
            f"({f_max}); raise f_max or check the keypoints",
            field="f_max",
        )


def _estimated_result(fit, X, uv, inliers, w, h, f_min, f_max, elapsed, iterations, trace):
    """The result with the principal point (and k1) of `fit` (an estimated IntrinsicsFit)."""
    K = np.array([[fit.K[0, 0], 0.0, fit.K[0, 2]], [0.0, fit.K[1, 1], fit.K[1, 2]], [0, 0, 1.0]])
    _check_focal_range(K[0, 0] / h, f_min, f_max)
    dist = np.array([fit.k1, 0.0, 0.0, 0.0, 0.0])
    res = project_distorted(X, K, dist, fit.R_cam_from_world, fit.t_cam_from_world) - uv
    d_pnp, ex_pct, ey_pct = _metrics(res, inliers, w, h)
    return CalibrationResult(
        method="auto",
        focal_length_scale=float(K[0, 0] / h),
        K=K,
        R_cam_from_world=fit.R_cam_from_world,
        t_cam_from_world=fit.t_cam_from_world,
        inliers=inliers,
        residuals=res,
        d_pnp=d_pnp,
        ex_pct=ex_pct,
        ey_pct=ey_pct,
        elapsed_ms=elapsed,
        iterations=iterations + 1,
        search_trace=tuple(trace) + ((float(K[0, 0] / h), d_pnp),),
        intrinsics_fit=fit,
        distortion={"k1": fit.k1} if fit.k1 else None,
    )


def d_pnp_curve(
    points_world: np.ndarray,
    points_image: np.ndarray,
    width: int,
    height: int,
    focal_scales: np.ndarray,
) -> np.ndarray:
    """d_pnp (eq. 15, px) at each focal scale (m,), the pose re-solved by PnP ITERATIVE at each
    (the objective of Algorithm 1; paper Fig. 14). Same shape as `focal_scales`."""
    validate_correspondences(points_world, points_image, width, height, focal_unknown=False)
    X, uv = _as_correspondences(points_world, points_image)
    fs = np.asarray(focal_scales, dtype=float)
    if not np.all(np.isfinite(fs)) or np.any(fs <= 0.0):
        raise GeometryError("focal_scales must be positive and finite", field="focal_scales")
    out = np.empty(fs.shape)
    for idx, f in np.ndenumerate(fs):
        K = intrinsics_from_focal_scale(float(f), width, height)
        out[idx] = solve_pnp_iterative(X, uv, K).mean_error_px
    return out
