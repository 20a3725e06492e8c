"""Drift correction of one frame (paper 002 §3, §4.6–4.9; DESIGN §8).

photo + model render at the drifted pose + the render's XYZ map + K + the drifted pose →
domain adapter → then one of two matchers:

* `detector="auto"` (the default): "template" first; when it refuses the frame although
  its fit fixed the pose (`template_hands_over`: enough matches, a certain rotation, too
  few of them agreeing), "edges". The template matcher is the more precise where the
  render looks like the photo (the synthetic benchmark) and refuses real photos against
  untextured renders, where edges work;
* `detector="edges"` (services/localization/edges.py): model-based edge
  alignment — silhouette and crease edges of the XYZ map aligned to the photo's edges,
  coarse (oriented distance transforms, several hypotheses) to fine (moving edges along
  the normals, a camera-centre search) (real photos against untextured renders:
  bench/localize.py's Sceaux section);
* `detector="template"` (services/localization/dense.py): render edge points
  lifted through the XYZ map, found in the photo by normalised cross-correlation in windows
  around their predicted positions, coarse to fine, with a robust weighted pose fit;
* a descriptor detector (KAZE as the paper, SIFT, ORB, AKAZE): features → ratio/mutual
  matching (within the drift's search radius) → lifting of the render keypoints → robust PnP +
  LM → guided re-matching at the corrected pose (one more PnP + LM on the larger set);

→ corrected pose and the paper's RMSE before/after on the inliers.
"""

from __future__ import annotations

import io
import time
from dataclasses import dataclass, field
from typing import IO, Any

import cv2
import numpy as np

from services.errors import InvalidInput, PayloadTooLarge
from services.geometry.camera import camera_center, project_points
from services.geometry.frames import AxisMapping, posed_camera
from services.localization import adapters, dense, lifting, matching, pose
from services.localization import edges as edges_mod

# Defaults chosen by measurement: bench/localize.py, real Sceaux photos against grey renders
# of their untextured mesh (edges; template localised none) and the synthetic 300-frame walk.
DEFAULT_DETECTOR = "auto"
DEFAULT_ADAPTER = "none"  # of edges and template: they build their own gradient images
DESCRIPTOR_ADAPTER = "gradient"  # of the descriptor detectors (the best of them for KAZE)
DEFAULT_ESTIMATOR = "p3p"  # of the descriptor detectors; edges and template fit their own
# edges' refusal thresholds, calibrated on the Sceaux photos with drifts of seed sets 2014 and
# 3014 (96 frames; not the bench's 1014): their 3 wrong answers had shares ≤ 0.2204, every
# other answer ≥ 0.2296; the share gate is the middle of that gap. Re-checked after the
# sub-pixel model and photo edges (edges.py steps 1 and 5) on seed sets 2014–5014 (192
# frames, refusals off): 2 wrong answers, shares 0.2021 and 0.2118; every right one ≥ 0.2284
EDGE_MIN_SHARE, EDGE_MIN_MARGIN = 0.225, 0.01
# detector="auto": the template matcher's best coarse pose (dense.alignment_score at half
# resolution) below this means the render does not look like the photo (an untextured model
# against a real photo: at most 0.145 on the 48 Sceaux drifts of seed set 2014; every frame
# the template localised on the synthetic walk scored ≥ 0.327): no fine stage, edges answer
TEMPLATE_MIN_COARSE = 0.22


@dataclass(frozen=True)
class Params:
    """Everything `localize` can be told besides the images (paper 002 §4.7 defaults)."""

    detector: str = DEFAULT_DETECTOR
    adapter: str | None = None  # None: DEFAULT_ADAPTER for "template", else DESCRIPTOR_ADAPTER
    estimator: str = DEFAULT_ESTIMATOR
    ransac_threshold_px: float = 2.0
    max_iterations: int = 2000
    confidence: float = 0.99
    min_inliers: int = 10
    ratio: float = 0.8
    mutual: bool = True
    search_radius_px: float | None = 200.0
    # global image shift between photo and render (phase correlation) as the match prior,
    # then a tighter window around it
    shift_prior: bool = True
    shifted_radius_px: float = 48.0
    max_features: int = 3000
    guided: bool = True
    guided_radius_px: float = 3.0
    onnx_model: str | None = None
    onnx_range: str = "tanh"
    seed: int = 0
    # template matcher: a fit whose rotation is this uncertain (° for 1 px of matching noise)
    # is not a localisation — the visible edges do not fix the pose
    max_rotation_std_deg: float = 0.25
    # …nor is one where fewer than this share of the fine matches agree with the fitted pose
    # (a pose locked on to the wrong one of repeated bays leaves a quarter or more astray)
    min_inlier_share: float = 0.75
    # edges: refuse when fewer than this share of the model edge points in view have a photo
    # edge of their orientation within 1 px along their normal at the answer…
    min_edge_share: float = EDGE_MIN_SHARE
    # …or when a hypothesis ending elsewhere (> 6 px away) scores within this of the best
    min_share_margin: float = EDGE_MIN_MARGIN
    # edges: the answer carries the model edge points before/after and their photo matches
    debug_edges: bool = False
    # auto: the template matcher stops after its coarse stage and hands over to edges when
    # its best coarse pose lines the render's edge patches up with the photo this poorly
    # (the appearance gap of an untextured render; bench/localize.py)
    min_coarse_alignment: float = TEMPLATE_MIN_COARSE

    def adapter_name(self) -> str:
        if self.adapter is not None:
            return self.adapter
        dense_ones = ("auto", "edges", "template")
        return DEFAULT_ADAPTER if self.detector in dense_ones else DESCRIPTOR_ADAPTER


@dataclass
class Result:
    status: str  # "ok" | "insufficient_matches"
    R_cam_from_world: np.ndarray
    t_cam_from_world: np.ndarray
    rmse_before_px: float | None
    rmse_after_px: float | None
    inliers: int
    matches: int
    keypoints_photo: int
    keypoints_render: int
    lifted: int
    elapsed_ms: float
    timings_ms: dict[str, float] = field(default_factory=dict)
    rotation_std_deg: float | None = None  # template matcher: the fit's rotation uncertainty
    alignment_score: float | None = None  # template matcher: dense.alignment_score at the pose
    edge_share: float | None = None  # edges: share of model edge points on a photo edge
    edge_margin: float | None = None  # edges: best share − the runner-up hypothesis' share
    edges: dict[str, Any] | None = None  # edges with debug_edges: the overlay's points
    method: str | None = None  # which matcher answered (detector "auto": template or edges)
    # template under auto: stopped after the coarse stage, the render unlike the photo
    appearance_gap: bool = False


# ----------------------------------------------------------------------------- validation


def decode_image(data: bytes, field_name: str) -> np.ndarray:
    """RGB uint8 H×W×3 of PNG/JPEG bytes (8-bit; grey is expanded), 422 naming the field."""
    if not data:
        raise InvalidInput(f"{field_name} is empty", field=field_name)
    buf = np.frombuffer(data, np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    if img is None:
        raise InvalidInput(f"{field_name} is not a readable PNG or JPEG image", field=field_name)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def load_xyz(data: bytes, shape: tuple[int, int], field_name: str = "xyz") -> np.ndarray:
    """The XYZ map of an .npy file: float32 (H, W, 3) matching `shape`, finite or NaN, not all
    NaN; 422 naming the field otherwise. Never unpickles."""
    try:
        arr = np.load(io.BytesIO(data), allow_pickle=False)
    except Exception as exc:  # noqa: BLE001  (numpy raises ValueError, EOFError, OSError…)
        raise InvalidInput(f"{field_name} is not a readable .npy array", field=field_name) from exc
    if not isinstance(arr, np.ndarray):
        raise InvalidInput(f"{field_name} must hold one array, not an archive", field=field_name)
    if arr.dtype != np.float32:
        raise InvalidInput(f"{field_name} must be float32, not {arr.dtype}", field=field_name)
    h, w = shape
    if arr.shape != (h, w, 3):
        raise InvalidInput(
            f"{field_name} must have shape ({h}, {w}, 3) like the image, not {arr.shape}",
            field=field_name,
        )
    if np.isinf(arr).any():
        raise InvalidInput(
            f"{field_name} holds infinite values (use NaN where empty)", field=field_name
        )
    if np.isnan(arr).all(axis=-1).all():
        raise InvalidInput(
            f"{field_name} is NaN everywhere: the render shows nothing", field=field_name
        )
    return arr


def check_xyz_header(stream: IO[bytes], shape: tuple[int, int], field_name: str) -> None:
    """`load_xyz`'s dtype and shape rules from the .npy header alone (nothing else read)."""
    try:
        fmt = np.lib.format
        version = fmt.read_magic(stream)
        read = fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0
        arr_shape, _, dtype = read(stream)
    except Exception as exc:  # noqa: BLE001  (numpy raises ValueError, EOFError, OSError…)
        raise InvalidInput(f"{field_name} is not a readable .npy array", field=field_name) from exc
    if dtype != np.float32:
        raise InvalidInput(f"{field_name} must be float32, not {dtype}", field=field_name)
    h, w = shape
    if tuple(arr_shape) != (h, w, 3):
        raise InvalidInput(
            f"{field_name} must have shape ({h}, {w}, 3) like the image, not {tuple(arr_shape)}",
            field=field_name,
        )


def check_intrinsics(K: Any, width: int, height: int, field_name: str = "params.K") -> np.ndarray:
    try:
        K = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInput("K must be a 3×3 matrix of numbers", field=field_name) from exc
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise InvalidInput("K must be a finite 3×3 matrix", field=field_name)
    if not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0.0:
        raise InvalidInput("K's last row must be [0, 0, 1] and K[1][0] zero", field=field_name)
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InvalidInput("K must have positive focal lengths fx, fy", field=field_name)
    if not (0 < K[0, 2] < width and 0 < K[1, 2] < height):
        raise InvalidInput("K's principal point must lie inside the image", field=field_name)
    return K


def check_pose(
    R: Any, t: Any, prefix: str = "params.cam_from_world"
) -> tuple[np.ndarray, np.ndarray]:
    try:
        R = np.asarray(R, dtype=np.float64)
        t = np.asarray(t, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise InvalidInput("cam_from_world must hold numbers", field=prefix) from exc
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise InvalidInput("R must be a finite 3×3 matrix", field=f"{prefix}.R")
    if np.max(np.abs(R.T @ R - np.eye(3))) > 1e-4 or np.linalg.det(R) <= 0:
        raise InvalidInput("R must be a rotation (orthonormal, det +1)", field=f"{prefix}.R")
    if t.shape != (3,) or not np.all(np.isfinite(t)):
        raise InvalidInput("t must be 3 finite numbers", field=f"{prefix}.t")
    return R, t


def check_pair(photo: np.ndarray, render: np.ndarray) -> None:
    if photo.shape[:2] != render.shape[:2]:
        raise InvalidInput(
            f"render is {render.shape[1]}×{render.shape[0]} but image is "
            f"{photo.shape[1]}×{photo.shape[0]}: they must be the same size",
            field="render",
        )
    if min(photo.shape[:2]) < 16:
        raise InvalidInput("image must be at least 16×16 pixels", field="image")


# ----------------------------------------------------------------------------- the pipeline


def localize(
    photo: np.ndarray,
    render: np.ndarray,
    xyz: np.ndarray,
    K: np.ndarray,
    R_cam_from_world: np.ndarray,
    t_cam_from_world: np.ndarray,
    params: Params | None = None,
) -> Result:
    """Correct the drifted pose `cam_from_world` (R, t) of `photo` (RGB uint8 H×W×3) against
    `render` (RGB uint8, same size, rendered at that pose) whose pixels carry world points
    `xyz` (float32 H×W×3, NaN where empty). Inputs are assumed validated (`check_*`)."""
    p = params or Params()
    result = _localize(photo, render, xyz, K, R_cam_from_world, t_cam_from_world, p)
    if result.method is None:
        result.method = p.detector
    return result


def _localize(
    photo: np.ndarray, render: np.ndarray, xyz: np.ndarray, K: np.ndarray,
    R_cam_from_world: np.ndarray, t_cam_from_world: np.ndarray, p: Params,
) -> Result:  # fmt: skip
    if p.detector not in matching.DETECTORS:
        raise InvalidInput(f"unknown detector {p.detector!r}", field="params.detector")
    t0 = time.perf_counter()
    timings: dict[str, float] = {}

    def lap(name: str, since: float) -> float:
        now = time.perf_counter()
        timings[name] = round((now - since) * 1000.0, 2)
        return now

    g_photo, g_render = adapters.adapt(
        p.adapter_name(), photo, render, onnx_model=p.onnx_model, onnx_range=p.onnx_range
    )
    t1 = lap("adapter", t0)
    if p.detector == "auto":
        first = _localize_template(g_photo, g_render, xyz, K, R_cam_from_world,
                                   t_cam_from_world, p, t0, t1, lap, timings,
                                   gap_exit=True)  # fmt: skip
        first.method = "template"
        if first.status == "ok" or not template_hands_over(first, p):
            return first
        t1 = time.perf_counter()
        second = _localize_edges(g_photo, xyz, K, R_cam_from_world, t_cam_from_world, p, t0,
                                 t1, lap, timings)  # fmt: skip
        second.method = "edges"
        return second
    if p.detector == "edges":
        return _localize_edges(g_photo, xyz, K, R_cam_from_world, t_cam_from_world, p, t0, t1,
                               lap, timings)  # fmt: skip
    if p.detector == "template":
        return _localize_template(
            g_photo, g_render, xyz, K, R_cam_from_world, t_cam_from_world, p, t0, t1, lap, timings
        )
    f_photo = matching.detect(g_photo, p.detector, p.max_features)
    f_render = matching.detect(g_render, p.detector, p.max_features)
    t1 = lap("features", t1)
    C_drift = camera_center(R_cam_from_world, t_cam_from_world)
    lifted = lifting.lift(f_render.xy, xyz, C_drift)
    render_3d = np.full((len(f_render.xy), 3), np.nan)
    render_3d[lifted.keep] = lifted.points_world
    # only liftable render features can serve: match against those alone, so the ratio test
    # is not spoilt by features that could never become correspondences
    liftable = matching.Features(
        f_render.xy[lifted.keep], f_render.descriptors[lifted.keep], f_render.binary
    )
    radius, prior = p.search_radius_px, liftable
    if p.shift_prior and radius is not None:
        shift = _global_shift(g_photo, g_render, radius)
        if shift is not None:
            prior = matching.Features(liftable.xy + shift, liftable.descriptors, liftable.binary)
            radius = p.shifted_radius_px
            timings["shift_px"] = round(float(np.hypot(*shift)), 1)
    m = matching.match(f_photo, prior, ratio=p.ratio, mutual=p.mutual, search_radius_px=radius)
    t1 = lap("matching", t1)
    uv = f_photo.xy[m.photo]
    X = lifted.points_world[m.render]
    est = None
    if len(X) >= max(4, p.min_inliers):
        est = pose.estimate(
            X, uv, K, estimator=p.estimator, threshold_px=p.ransac_threshold_px,
            max_iterations=p.max_iterations, confidence=p.confidence, seed=p.seed,
        )  # fmt: skip
    t1 = lap("pnp", t1)
    if est is not None and p.guided and len(est.inliers) >= p.min_inliers:
        # Guided re-matching: at the corrected pose each liftable render feature projects
        # within a few pixels of its photo feature, so accept nearest descriptors inside that
        # small window (ratio test among the few candidates there) and solve again.
        proj = project_points(lifted.points_world, K, est.R_cam_from_world, est.t_cam_from_world)
        moved = matching.Features(proj, liftable.descriptors, liftable.binary)
        g = matching.match(
            f_photo, moved, ratio=0.9, mutual=True, search_radius_px=p.guided_radius_px
        )
        if len(g.photo) > len(est.inliers):
            est2 = pose.estimate(
                lifted.points_world[g.render], f_photo.xy[g.photo], K, estimator=p.estimator,
                threshold_px=p.ransac_threshold_px, max_iterations=p.max_iterations,
                confidence=p.confidence, seed=p.seed,
            )  # fmt: skip
            if est2 is not None and len(est2.inliers) >= len(est.inliers):
                est, uv, X = est2, f_photo.xy[g.photo], lifted.points_world[g.render]
                m = g
        t1 = lap("guided", t1)
    counts = {
        "matches": int(len(m.photo)),
        "keypoints_photo": int(len(f_photo.xy)),
        "keypoints_render": int(len(f_render.xy)),
        "lifted": int(len(lifted.keep)),
    }
    if est is None or len(est.inliers) < p.min_inliers:
        rmse_b = rmse_px(uv, X, K, R_cam_from_world, t_cam_from_world) if len(X) else None
        return Result(
            "insufficient_matches", np.asarray(R_cam_from_world, float),
            np.asarray(t_cam_from_world, float), rmse_b, None,
            0 if est is None else int(len(est.inliers)),
            elapsed_ms=(time.perf_counter() - t0) * 1000.0, timings_ms=timings, **counts,
        )  # fmt: skip
    inl = est.inliers
    return Result(
        "ok", est.R_cam_from_world, est.t_cam_from_world,
        pose.rmse_px(uv[inl], X[inl], K, R_cam_from_world, t_cam_from_world),
        pose.rmse_px(uv[inl], X[inl], K, est.R_cam_from_world, est.t_cam_from_world),
        int(len(inl)), elapsed_ms=(time.perf_counter() - t0) * 1000.0, timings_ms=timings,
        **counts,
    )  # fmt: skip


rmse_px = pose.rmse_px


def _localize_template(
    g_photo: np.ndarray, g_render: np.ndarray, xyz: np.ndarray, K: np.ndarray,
    R_drift: np.ndarray, t_drift: np.ndarray, p: Params, t0: float, t1: float, lap: Any,
    timings: dict[str, float], gap_exit: bool = False,
) -> Result:  # fmt: skip
    """`detector="template"` (services/localization/dense.py): edge points of the render
    found in the photo coarse to fine — one coarse pose per image-shift prior, the best by
    `dense.alignment_score` — robust weighted pose fit, re-projection and re-matching in a
    ±3 px window twice. Residuals are weighted (`dense.EdgeSamples`): on an edge only the
    part across it counts, in RMSE and inlier test alike. `gap_exit` (detector "auto"):
    refuse after the coarse stage, `appearance_gap` set, when the best coarse pose's
    alignment score is below `min_coarse_alignment` (the fine stage cannot succeed there:
    the render does not look like the photo)."""
    R0, tv0 = np.asarray(R_drift, float), np.asarray(t_drift, float)
    samples = dense.edge_samples(g_render, xyz, camera_center(R0, tv0))
    n = len(samples.xy)
    t1 = lap("features", t1)
    counts = {"keypoints_render": n, "lifted": n}

    def give_up(matches: int, located: int, inliers: int = 0, rmse_b: float | None = None,
                std: float | None = None, aligned: float | None = None) -> Result:  # fmt: skip
        return Result(
            "insufficient_matches", R0, tv0, rmse_b, None, inliers, matches, located,
            elapsed_ms=(time.perf_counter() - t0) * 1000.0, timings_ms=timings,
            rotation_std_deg=std, alignment_score=aligned, **counts,
        )  # fmt: skip

    if n < max(6, p.min_inliers):
        return give_up(0, 0)
    cap = p.search_radius_px if p.search_radius_px is not None else np.inf

    def half(img: np.ndarray) -> np.ndarray:
        small = cv2.resize(img, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
        return dense.log_gradient(small, 1.0)

    photo_half, render_half = half(g_photo), half(g_render)
    usable = samples.weights.sum(1) > 0
    # coarse: the corner-like half of the points at half resolution, around each prior
    coarse = np.argsort(-samples.weights.sum(1), kind="stable")[:400]
    coarse = coarse[usable[coarse]]
    priors = _shift_priors(g_photo, g_render, cap) if p.shift_prior else []
    priors.append((np.zeros(2), min(2 * dense.COARSE_SEARCH, cap)))

    def coarse_fit(pts: np.ndarray, predicted: np.ndarray, search: float, R: np.ndarray,
                   t: np.ndarray, scales: tuple[float, ...]) -> dense.Fit | None:  # fmt: skip
        m, score = dense.match_templates(
            photo_half, render_half, samples.xy[pts] / 2, predicted / 2,
            half=dense.COARSE_HALF, search=int(np.ceil(search / 2)),
        )  # fmt: skip
        ok = np.isfinite(m[:, 0]) & (score > dense.MIN_SCORE)
        if ok.sum() < 6:
            return None
        sel = pts[ok]
        fit = dense.fit_pose(samples.points_world[sel], 2 * m[ok], samples.weights[sel],
                             samples.axes[sel], K, R, t, scales=scales)  # fmt: skip
        good = np.all(np.isfinite(fit.R_cam_from_world)) & np.all(np.isfinite(fit.t_cam_from_world))
        return fit if good else None

    def verdict(fit: dense.Fit) -> float:
        predicted = project_points(samples.points_world[coarse], K, fit.R_cam_from_world,
                                   fit.t_cam_from_world)  # fmt: skip
        return dense.alignment_score(photo_half, render_half, samples.xy[coarse] / 2,
                                     predicted / 2, half=dense.COARSE_HALF)  # fmt: skip

    # each prior: the strongest points in its window → pose → its alignment score; then the
    # best two again with all coarse points around their re-projection (the parallax an image
    # shift cannot hold) and the better of those kept
    first = coarse[: dense.COARSE_FIRST]
    candidates: list[tuple[float, dense.Fit, np.ndarray]] = []
    tried: list[np.ndarray] = []
    for shift, search in priors:
        if any(np.hypot(*(shift - s)) < 8.0 for s in tried):
            continue
        tried.append(shift)
        fit = coarse_fit(first, samples.xy[first] + shift, search, R0, tv0, (16.0, 8.0, 4.0, 4.0))
        if fit is not None:
            candidates.append((verdict(fit), fit, shift))
    candidates.sort(key=lambda c: -c[0])
    if gap_exit and candidates and candidates[0][0] < p.min_coarse_alignment:
        lap("coarse", t1)
        gap = give_up(0, 0, aligned=candidates[0][0])
        gap.appearance_gap = True
        return gap
    best: tuple[float, dense.Fit, np.ndarray] | None = None
    for _, fit, shift in candidates[:2]:
        predicted = project_points(samples.points_world[coarse], K, fit.R_cam_from_world,
                                   fit.t_cam_from_world)  # fmt: skip
        fit = coarse_fit(coarse, predicted, dense.COARSE_REFINE, fit.R_cam_from_world,
                         fit.t_cam_from_world, (4.0, 2.0, 2.0)) or fit  # fmt: skip
        v = verdict(fit)
        if best is None or v > best[0]:
            best = (v, fit, shift)
    if best is None:
        return give_up(0, 0)
    fit = best[1]
    timings["shift_px"] = round(float(np.hypot(*best[2])), 1)
    t1 = lap("coarse", t1)
    # fine: every point, at full resolution, where the coarse pose puts it; twice
    rep_photo, rep_render = dense.log_gradient(g_photo), dense.log_gradient(g_render)
    for _ in range(2):
        predicted = project_points(samples.points_world, K, fit.R_cam_from_world,
                                   fit.t_cam_from_world)  # fmt: skip
        m, score = dense.match_templates(
            rep_photo, rep_render, samples.xy, predicted, half=dense.FINE_HALF,
            search=dense.FINE_SEARCH,
        )  # fmt: skip
        ok = np.isfinite(m[:, 0]) & (score > dense.MIN_SCORE) & usable
        if ok.sum() < 6:
            return give_up(int(ok.sum()), int(ok.sum()))
        fit = dense.fit_pose(
            samples.points_world[ok], m[ok], samples.weights[ok], samples.axes[ok], K,
            fit.R_cam_from_world, fit.t_cam_from_world, scales=(3.0, 2.0, 1.5, 1.5),
            kernel="tukey",
        )  # fmt: skip
    t1 = lap("fine", t1)
    X, uv, w, V = samples.points_world[ok], m[ok], samples.weights[ok], samples.axes[ok]
    inl = np.flatnonzero(fit.residuals <= p.ransac_threshold_px)
    before = np.linalg.norm(dense.weighted_residuals(X, uv, w, V, K, R0, tv0), axis=1)
    rmse_b = float(np.sqrt(np.mean(before[inl] ** 2))) if len(inl) else None
    std = dense.rotation_std_deg(fit.hessian)
    predicted = project_points(samples.points_world[usable], K, fit.R_cam_from_world,
                               fit.t_cam_from_world)  # fmt: skip
    aligned = dense.alignment_score(rep_photo, rep_render, samples.xy[usable], predicted,
                                    half=dense.FINE_HALF)  # fmt: skip
    finite = np.all(np.isfinite(fit.R_cam_from_world)) and np.all(np.isfinite(fit.t_cam_from_world))
    refused = (
        not finite
        or len(inl) < p.min_inliers
        or not std <= p.max_rotation_std_deg
        or len(inl) < p.min_inlier_share * ok.sum()
    )
    if refused:
        return give_up(int(ok.sum()), int(ok.sum()), int(len(inl)), rmse_b,
                       std if np.isfinite(std) else None, aligned)  # fmt: skip
    return Result(
        "ok", fit.R_cam_from_world, fit.t_cam_from_world, rmse_b,
        float(np.sqrt(np.mean(fit.residuals[inl] ** 2))), int(len(inl)), int(ok.sum()),
        int(ok.sum()), elapsed_ms=(time.perf_counter() - t0) * 1000.0, timings_ms=timings,
        rotation_std_deg=std, alignment_score=aligned, **counts,
    )  # fmt: skip


def _localize_edges(
    g_photo: np.ndarray, xyz: np.ndarray, K: np.ndarray, R_drift: np.ndarray,
    t_drift: np.ndarray, p: Params, t0: float, t1: float, lap: Any, timings: dict[str, float],
) -> Result:  # fmt: skip
    """`detector="edges"` (services/localization/edges.py), with its refusals: too few model
    edges, a low share of them on photo edges (`min_edge_share`), an uncertain rotation
    (`max_rotation_std_deg`: the edges are all parallel), or a hypothesis ending elsewhere
    nearly as good (`min_share_margin`: the scene does not tell the poses apart)."""
    R0, tv0 = np.asarray(R_drift, float), np.asarray(t_drift, float)
    ans = edges_mod.align(g_photo, xyz, K, R0, tv0)
    t1 = lap("edges", t1)
    n = len(ans.edges.xy)
    counts = {"keypoints_render": n, "lifted": n, "keypoints_photo": ans.photo_edges}
    best = ans.best
    if best is None:
        return Result("insufficient_matches", R0, tv0, None, None, 0, 0, elapsed_ms=(
            time.perf_counter() - t0) * 1000.0, timings_ms=timings, **counts)  # fmt: skip
    inl = np.flatnonzero(best.residuals <= edges_mod.INLIER_PX)
    # RMSE before (paper 002 §4.9) over the answer's inliers: their distance across the edge
    # to the photo edge point each is matched with, at the drifted pose
    uv0 = project_points(ans.edges.points_world[inl], K, R0, tv0)
    rb = np.abs(np.sum((best.matches[inl] - uv0) * ans.edges.normal[inl], axis=1))
    rb = rb[np.isfinite(rb)]
    rmse_b = float(np.sqrt(np.mean(np.minimum(rb, 1e3) ** 2))) if len(rb) else None
    std = dense.rotation_std_deg(best.hessian)
    margin = best.inlier_share - ans.runner_up.inlier_share if ans.runner_up else 1.0
    overlay = edges_mod.overlay(ans, K, R0, tv0) if p.debug_edges else None
    finite = bool(np.all(np.isfinite(best.R)) and np.all(np.isfinite(best.t)))
    refused = edges_refused(finite, len(inl), best.inlier_share, std, margin, p)
    status = "insufficient_matches" if refused else "ok"
    R, t = (R0, tv0) if refused else (best.R, best.t)
    return Result(
        status, R, t, rmse_b, None if refused else best.rmse_px, int(len(inl)), int(
            np.isfinite(best.residuals).sum()), elapsed_ms=(time.perf_counter() - t0) * 1000.0,
        timings_ms=timings, rotation_std_deg=std if np.isfinite(std) else None,
        edge_share=best.inlier_share, edge_margin=margin, edges=overlay, **counts,
    )  # fmt: skip


def template_hands_over(result: Result, p: Params) -> bool:
    """`detector="auto"`: whether the template matcher's refusal goes on to edges. Only when
    it found the scene's structure (at least `min_inliers` fine matches) and its fit fixed
    the pose (rotation uncertainty within `max_rotation_std_deg`) but too few of its matches
    agreed: the appearance gap of a photo against an untextured render. A refusal because
    the visible geometry does not fix the pose (edges all parallel), or because nothing
    matched, is final: edge alignment sees the same geometry, and on the synthetic walk
    answered such frames wrongly (bench/localize.py). And when it stopped after its coarse
    stage because the render does not look like the photo (`appearance_gap`)."""
    if result.appearance_gap:
        return True
    std = result.rotation_std_deg
    return result.matches >= p.min_inliers and std is not None and std <= p.max_rotation_std_deg


def edges_refused(finite: bool, inliers: int, share: float, rotation_std_deg: float,
                  margin: float, p: Params) -> bool:  # fmt: skip
    """`detector="edges"`'s refusal of an answer (the bench applies it to recorded answers)."""
    return (
        not finite
        or inliers < p.min_inliers
        or not share >= p.min_edge_share
        or not rotation_std_deg <= p.max_rotation_std_deg
        or margin < p.min_share_margin
    )


def _shift_priors(
    photo: np.ndarray, render: np.ndarray, cap: float
) -> list[tuple[np.ndarray, float]]:
    """(shift, search half-width) priors of the template matcher's coarse stage: the phase
    correlation's shift where its peak is clear, then the peaks of the global NCC."""
    priors = []
    shift = _global_shift(photo, render, cap)
    if shift is not None:
        priors.append((shift, float(dense.COARSE_SEARCH)))
    for s in dense.shift_candidates(photo, render, cap):
        priors.append((s, float(dense.COARSE_SEARCH)))
    return priors


def _global_shift(photo: np.ndarray, render: np.ndarray, max_shift: float) -> np.ndarray | None:
    """The render → photo image shift (2,) in pixels from phase correlation of gradient
    magnitudes at half resolution (most of a drift is a rotation, which moves the whole view),
    or None when the peak is weak or beyond `max_shift`."""

    def grad(img: np.ndarray) -> np.ndarray:
        small = cv2.resize(img, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
        g = cv2.GaussianBlur(small.astype(np.float32), (0, 0), 2.0)
        mag = cv2.magnitude(cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1))
        return np.log1p(mag)

    a, b = grad(render), grad(photo)
    window = cv2.createHanningWindow(a.shape[::-1], cv2.CV_32F)
    (dx, dy), response = cv2.phaseCorrelate(a, b, window)
    shift = np.array([dx, dy]) * 2.0
    if response < 0.05 or np.hypot(*shift) > max_shift:
        return None
    return shift


def result_dict(result: Result, K: np.ndarray, width: int, height: int) -> dict[str, Any]:
    """The API's answer: the corrected pose in OpenCV convention and in Unity (DESIGN §4
    default mapping), the paper's RMSE before/after, counts and timings."""
    R, t = result.R_cam_from_world, result.t_cam_from_world
    unity = posed_camera("unity", R.T, camera_center(R, t), K, width, height, AxisMapping.DEFAULT)
    return {
        "status": result.status,
        "method": result.method,
        "cam_from_world": {
            "R": [[float(v) + 0.0 for v in row] for row in R],
            "t": [float(v) + 0.0 for v in t],
        },  # fmt: skip
        "unity": {
            "position": unity["position"],
            "rotation": unity["rotation"],
            "vertical_fov_deg": unity["vertical_fov_deg"],
            "axis_mapping": unity["axis_mapping"],
        },
        "rmse_before_px": _num(result.rmse_before_px),
        "rmse_after_px": _num(result.rmse_after_px),
        "inliers": result.inliers,
        "matches": result.matches,
        "keypoints_photo": result.keypoints_photo,
        "keypoints_render": result.keypoints_render,
        "lifted": result.lifted,
        "elapsed_ms": round(result.elapsed_ms, 2),
        "timings_ms": result.timings_ms,
        "rotation_std_deg": _num(result.rotation_std_deg),
        "alignment_score": _num(result.alignment_score),
        "edge_share": _num(result.edge_share),
        "edge_margin": _num(result.edge_margin),
        **({"edges": result.edges} if result.edges is not None else {}),
    }


def _num(v: float | None) -> float | None:
    return None if v is None or not np.isfinite(v) else float(v)


def image_size(source: bytes | IO[bytes], field_name: str) -> tuple[int, int]:
    """(width, height) from the header alone (no decoding), 422 naming the field. `source`
    is the bytes or a readable file (a zip member: only its first bytes are inflated)."""
    from PIL import Image, UnidentifiedImageError

    stream = io.BytesIO(source) if isinstance(source, bytes | bytearray) else source
    try:
        with Image.open(stream) as im:
            return im.size
    except Image.DecompressionBombError as exc:  # when Pillow's own limit is switched on
        raise PayloadTooLarge(f"{field_name} has too many pixels", field=field_name) from exc
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as exc:
        raise InvalidInput(
            f"{field_name} is not a readable PNG or JPEG image", field=field_name
        ) from exc


def check_image_pixels(
    source: bytes | IO[bytes], field_name: str, max_pixels: int
) -> tuple[int, int]:
    """(width, height) from the header, 413 naming the field when there are more than
    `max_pixels` (LOCALIZE_MAX_PIXELS): refused before anything is decoded."""
    w, h = image_size(source, field_name)
    if w * h > max_pixels:
        raise PayloadTooLarge(
            f"{field_name} has {w}×{h} pixels, more than {max_pixels}", field=field_name
        )
    return w, h


def localize_upload(
    image: bytes,
    render: bytes,
    xyz: bytes,
    spec: dict[str, Any],
    *,
    max_pixels: int,
    onnx_model: str | None = None,
    onnx_range: str = "tanh",
) -> dict[str, Any]:
    """POST /localize: validate the three files and the parameters, localise, answer."""
    for data, name in ((image, "image"), (render, "render")):
        check_image_pixels(data, name, max_pixels)
    photo = decode_image(image, "image")
    model = decode_image(render, "render")
    check_pair(photo, model)
    h, w = photo.shape[:2]
    xyz_map = load_xyz(xyz, (h, w))
    K = check_intrinsics(spec["K"], w, h)
    R, t = check_pose(spec["cam_from_world"]["R"], spec["cam_from_world"]["t"])
    known = set(Params.__dataclass_fields__) - {"onnx_model", "onnx_range"}
    kw = {k: v for k, v in spec.items() if k in known and v is not None}
    params = Params(**kw, onnx_model=onnx_model, onnx_range=onnx_range)
    result = localize(photo, model, xyz_map, K, R, t, params)
    return result_dict(result, K, w, h)
