"""Dense two-view stereo for calibrated pairs (paper 000 §3.3: "We leverage the Semi-Global
Matching (SGM) algorithm [7] on image pairs … This pair is rectified to obey epipolar
constraints … The subsequent depths for every respective pixel are then projected with the
intrinsic and extrinsic camera parameters to 3D world points").

1. Rectify from the calibration alone: `cv2.stereoRectify` on K₁, K₂ and cam2_from_cam1
   (R, t) (no distortion: rig cameras are pinhole, as services/inspection/rigs.py). A pair
   whose baseline is mostly vertical in the rectified frame (|Ty| > |Tx|: OpenCV's vertical
   stereo, e.g. one camera at two stations along the tunnel, as the paper pairs them) is
   matched transposed, so SGBM always searches along rows. Cameras are swapped when needed
   so the second one lies at +x (+y): disparities are then positive.
2. Disparity by OpenCV's semi-global block matching (Hirschmüller's SGM with a block cost;
   its P1, P2 penalties, uniqueness ratio, speckle filter exposed in `StereoParams`), on
   locally normalised images (`normalise_window`: (I − μ_w)/σ_w, 8 bits at ±4 σ): SGBM's
   cost compares raw intensities, so two captures' exposure and the rig's LED fall-off
   differences would otherwise cost matches (on the synthetic rig this halves the LR
   check's rejections and the score filter's, issue 16 §1).
3. Filters: left–right consistency (the right view's disparity by matching the mirrored
   pair, |d_L(x) − d_R(x − d_L)| ≤ `lr_max_diff_px`), SGBM's uniqueness ratio, speckles
   (`cv2.filterSpeckles` on the final map), and a minimum matching score.
4. Confidence per pixel from the consistency residual and the matching cost: the zero-mean
   normalised cross-correlation (ZNCC) of the `score_window` around the match,
   c = 10 · max(ZNCC, 0) · exp(−½ (Δ_LR / 1 px)²) in [0, 10] (the cloud pipeline's
   `min_confidence` acts on it).
5. Triangulation by Q (`cv2.reprojectImageTo3D`), back to camera 1's frame by R₁ᵀ.

Pixels: the house convention puts the origin at the top-left pixel's corner (DESIGN §4);
OpenCV's at its centre, so K is shifted by −½ px before any OpenCV call (`opencv_K`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np

from services.geometry.errors import GeometryError

INVALID = -1.0  # disparity marker of filtered pixels (after the minimum disparity shift)


@dataclass(frozen=True)
class StereoParams:
    """SGBM and filter settings. Defaults suit textured concrete at rig image sizes; P1 and
    P2 default to OpenCV's recommendation 8·cn·b², 32·cn·b² (cn = 1: grey)."""

    num_disparities: int = 0  # search range (px), a multiple of 16; 0: from min_depth_m
    min_depth_m: float = 1.5  # the nearest and farthest surface: the automatic search range
    max_depth_m: float = 10.0
    max_disparities: int = 512
    min_disparity: int = 0
    block_size: int = 7
    p1: int | None = None
    p2: int | None = None
    uniqueness_ratio: int = 10  # %; 0 = off
    speckle_window: int = 100  # px; 0 = off
    speckle_range: int = 2  # px of disparity within a speckle
    disp12_max_diff: int = -1  # OpenCV's own LR check (off: ours below is sub-pixel)
    pre_filter_cap: int = 31
    mode: str = "sgbm"  # sgbm | hh | 3way
    lr_check: bool = True
    lr_max_diff_px: float = 1.0
    score_window: int = 7
    min_score: float = 0.5  # minimum ZNCC of a kept match
    refine_iterations: int = 3  # sub-pixel refinement (0: SGBM's parabola alone)
    alpha: float = 1.0  # stereoRectify: 1 keeps every source pixel (the rest is masked)
    # px; > 0: SGBM matches locally normalised images (zero mean, unit deviation in this
    # window), so the cameras' exposure, vignetting and LED fall-off differences cancel
    normalise_window: int = 9

    @staticmethod
    def unfiltered(base: StereoParams | None = None) -> StereoParams:
        """The same SGBM on the images as they are, with every filter off (the benchmark's
        peer)."""
        return replace(
            base or StereoParams(),
            normalise_window=0,
            uniqueness_ratio=0,
            speckle_window=0,
            disp12_max_diff=-1,
            lr_check=False,
            min_score=-1.0,
            refine_iterations=0,
        )

    def check(self) -> StereoParams:
        if self.num_disparities < 0 or self.num_disparities % 16:
            raise GeometryError("num_disparities must be 0 (automatic) or a multiple of 16")
        if not (math.isfinite(self.min_depth_m) and self.min_depth_m > 0):
            raise GeometryError("min_depth_m must be a positive number")
        if self.block_size < 1 or self.block_size % 2 == 0 or self.block_size > 31:
            raise GeometryError("block_size must be odd, 1…31")
        if self.mode not in ("sgbm", "hh", "3way"):
            raise GeometryError("mode must be sgbm, hh or 3way")
        if self.normalise_window < 0 or (self.normalise_window and self.normalise_window % 2 == 0):
            raise GeometryError("normalise_window must be 0 (off) or odd")
        if self.score_window < 3 or self.score_window % 2 == 0:
            raise GeometryError("score_window must be odd and at least 3")
        if self.p1 is not None and self.p2 is not None and self.p2 <= self.p1:
            raise GeometryError("p2 must exceed p1")
        return self


def opencv_K(K: np.ndarray) -> np.ndarray:
    """K with the principal point moved by −½ px: OpenCV puts pixel (0, 0)'s centre at 0."""
    out = np.array(K, dtype=np.float64)
    out[0, 2] -= 0.5
    out[1, 2] -= 0.5
    return out


@dataclass(frozen=True)
class Rectification:
    """A rectified pair: `swapped` if camera 2 became the reference, `vertical` if it is
    matched transposed. R1 maps camera 1 (the reference after swapping) into its rectified
    frame; Q reprojects (x, y, d) of the rectified reference view."""

    size: tuple[int, int]
    maps1: tuple[np.ndarray, np.ndarray]
    maps2: tuple[np.ndarray, np.ndarray]
    R1: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    Q: np.ndarray
    source_size: tuple[int, int]
    swapped: bool
    vertical: bool
    baseline_m: float


MAX_RECTIFIED_AREA = 2.5  # × the source image's pixels: the rectified views' size cap


def _footprint(K: np.ndarray, R: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(m, 2) normalised rectified coordinates of the image border (x_rect = R·K⁻¹·p)."""
    w, h = size
    t = np.linspace(0.0, 1.0, 25)
    edge = (
        np.concatenate(
            [
                np.stack([t * w, np.zeros_like(t)], 1),
                np.stack([t * w, np.full_like(t, h)], 1),
                np.stack([np.zeros_like(t), t * h], 1),
                np.stack([np.full_like(t, w), t * h], 1),
            ]
        )
        - 0.5
    )  # pixel corners in OpenCV's centre convention
    rays = np.linalg.solve(K, np.vstack([edge.T, np.ones(len(edge))])).T @ R.T
    if np.any(rays[:, 2] <= 1e-3):
        raise GeometryError("the pair's views turn too far apart to rectify")
    return rays[:, :2] / rays[:, 2:3]


def rectify_pair(
    K1: np.ndarray,
    K2: np.ndarray,
    R_cam2_from_cam1: np.ndarray,
    t_cam2_from_cam1: np.ndarray,
    size: tuple[int, int],
    *,
    alpha: float = 0.0,
    depth_range_m: tuple[float, float] = (1.5, 20.0),
) -> Rectification:
    """Rectify a calibrated pair (house K: pixel-corner origin; size (w, h) of both).

    The rotations R₁, R₂ are `cv2.stereoRectify`'s; the new camera matrices are ours: the
    source focal length (no zoom: `alpha` cropping shrinks a converging or rolled pair to a
    sliver), and a window over the reference pixels that can have a match at a depth in
    `depth_range_m` along the baseline and the views' common range across it, at most
    MAX_RECTIFIED_AREA × the source pixels. Both views share the principal point, so
    disparities are zero at infinity (OpenCV's CALIB_ZERO_DISPARITY)."""
    R = np.asarray(R_cam2_from_cam1, dtype=np.float64)
    t = np.asarray(t_cam2_from_cam1, dtype=np.float64).reshape(3)
    baseline = float(np.linalg.norm(t))
    if not math.isfinite(baseline) or baseline < 1e-6:
        raise GeometryError("the two cameras share a centre: no stereo baseline")
    w, h = size
    k1, k2 = opencv_K(K1), opencv_K(K2)
    d0 = np.zeros(5)
    R1, R2, P1cv, P2cv, _, _, _ = cv2.stereoRectify(
        k1, d0, k2, d0, (w, h), R, t, flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha
    )
    vertical = bool(abs(P2cv[1, 3]) > abs(P2cv[0, 3]))
    shift = (P2cv[1, 3] if vertical else P2cv[0, 3]) / P2cv[0, 0]  # = T along the baseline
    if shift > 0:  # camera 2 lies at −x (−y): make it the reference instead
        inv = rectify_pair(K2, K1, R.T, -R.T @ t, size, alpha=alpha, depth_range_m=depth_range_m)
        return replace(inv, swapped=not inv.swapped)
    f1 = _footprint(k1, R1, size)
    f2 = _footprint(k2, R2, size)
    along, across = (1, 0) if vertical else (0, 1)
    # reference x sees the other view at x − b/z (normalised): z in the depth range
    z_near, z_far = depth_range_m
    b = abs(shift)
    lo_a = max(f1[:, along].min(), f2[:, along].min() + b / z_far)
    hi_a = min(f1[:, along].max(), f2[:, along].max() + b / z_near)
    if hi_a <= lo_a:
        raise GeometryError("the two views do not overlap within the depth range")
    lo_c = max(f1[:, across].min(), f2[:, across].min())
    hi_c = min(f1[:, across].max(), f2[:, across].max())
    if hi_c <= lo_c:
        raise GeometryError("the two views share no epipolar lines")
    f = float(np.mean([K1[0, 0], K1[1, 1], K2[0, 0], K2[1, 1]]))
    span = np.array([0.0, 0.0])
    span[along], span[across] = hi_a - lo_a, hi_c - lo_c
    scale = min(1.0, math.sqrt(MAX_RECTIFIED_AREA * w * h / (span[0] * span[1] * f * f)))
    f *= scale
    lo = np.array([0.0, 0.0])
    lo[along], lo[across] = lo_a, lo_c
    new_w, new_h = (int(math.ceil(v * f)) for v in span)
    cx, cy = -lo[0] * f, -lo[1] * f
    P1 = np.array([[f, 0, cx, 0], [0, f, cy, 0], [0, 0, 1, 0]], dtype=np.float64)
    P2 = P1.copy()
    P2[1 if vertical else 0, 3] = f * shift
    Q = np.array(
        [[1, 0, 0, -cx], [0, 1, 0, -cy], [0, 0, 0, f], [0, 0, -1.0 / shift, 0]], dtype=np.float64
    )
    m1 = cv2.initUndistortRectifyMap(k1, d0, R1, P1, (new_w, new_h), cv2.CV_32FC1)
    m2 = cv2.initUndistortRectifyMap(k2, d0, R2, P2, (new_w, new_h), cv2.CV_32FC1)
    return Rectification(
        size=(new_w, new_h),
        maps1=(m1[0], m1[1]),
        maps2=(m2[0], m2[1]),
        R1=R1,
        P1=P1,
        P2=P2,
        Q=Q,
        source_size=(w, h),
        swapped=False,
        vertical=vertical,
        baseline_m=baseline,
    )


def _sgbm(params: StereoParams, channels: int = 1) -> cv2.StereoSGBM:
    b = params.block_size
    mode = {
        "sgbm": cv2.STEREO_SGBM_MODE_SGBM,
        "hh": cv2.STEREO_SGBM_MODE_HH,
        "3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    }[params.mode]
    return cv2.StereoSGBM_create(
        minDisparity=params.min_disparity,
        numDisparities=params.num_disparities,
        blockSize=b,
        P1=params.p1 if params.p1 is not None else 8 * channels * b * b,
        P2=params.p2 if params.p2 is not None else 32 * channels * b * b,
        disp12MaxDiff=params.disp12_max_diff,
        preFilterCap=params.pre_filter_cap,
        uniquenessRatio=params.uniqueness_ratio,
        speckleWindowSize=0,  # ours runs after the LR check, on the final map
        speckleRange=params.speckle_range,
        mode=mode,
    )


def _grey(image: np.ndarray) -> np.ndarray:
    if image.ndim == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    return image


def _normalised(image: np.ndarray, window: int) -> np.ndarray:
    """Local zero-mean, unit-variance image (gain and offset between cameras cancel)."""
    a = image.astype(np.float32)
    k = (window, window)
    m = cv2.blur(a, k)
    sd = np.sqrt(np.maximum(cv2.blur(a * a, k) - m * m, 1.0))
    return (a - m) / sd


def _to_u8(z: np.ndarray) -> np.ndarray:
    """A normalised image (zero mean, unit deviation) as 8 bits: ±4 σ over 0…255."""
    return np.clip(np.round(z * 32.0 + 128.0), 0, 255).astype(np.uint8)


def refine_subpixel(
    left: np.ndarray, right: np.ndarray, disp: np.ndarray, window: int, iterations: int
) -> np.ndarray:
    """Sub-pixel disparity by 1-D Lucas–Kanade on locally normalised images: minimise
    Σ_w (L(x) − R(x − d))² over d by Gauss–Newton, d ← d + Σ g·e / Σ g² with g = ∂R(x − d)/∂d
    = −R'(x − d), e = L − R(x − d). SGBM's parabola fit on integer costs is biased towards
    integer disparities ("pixel locking", up to ¼ px); this removes most of that bias. Steps
    are clamped to ±1 px per iteration and the result to ±1.5 px of SGBM's."""
    if iterations <= 0:
        return disp
    ln, rn = _normalised(left, 15), _normalised(right, 15)
    grad = cv2.Sobel(rn, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    h, w = disp.shape
    ok = disp > INVALID
    d = np.where(ok, disp, 0.0).astype(np.float32)
    xs0 = np.arange(w, dtype=np.float32)[None, :]
    ys = np.repeat(np.arange(h, dtype=np.float32)[:, None], w, axis=1)
    k = (window, window)
    for _ in range(iterations):
        mapx = (xs0 - d).astype(np.float32)
        rw = cv2.remap(rn, mapx, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        gw = -cv2.remap(grad, mapx, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        e = ln - rw
        num = cv2.blur(gw * e, k)
        den = cv2.blur(gw * gw, k)
        step = np.where(den > 1e-3, num / np.maximum(den, 1e-3), 0.0)
        d = d + np.clip(step, -1.0, 1.0).astype(np.float32)
    d = np.clip(d, disp - 1.5, disp + 1.5)
    return np.where(ok, d, INVALID).astype(np.float32)


def zncc_at(left: np.ndarray, right: np.ndarray, disp: np.ndarray, window: int) -> np.ndarray:
    """ZNCC (−1…1) of each left pixel's window with the right window at x − d (bilinear)."""
    h, w = disp.shape
    xs = np.arange(w, dtype=np.float32)[None, :] - np.where(disp > INVALID, disp, 0.0)
    ys = np.repeat(np.arange(h, dtype=np.float32)[:, None], w, axis=1)
    warped = cv2.remap(
        right.astype(np.float32),
        xs.astype(np.float32),
        ys,
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REFLECT,
    )
    a = left.astype(np.float32)
    k = (window, window)
    ma, mb = cv2.blur(a, k), cv2.blur(warped, k)
    cov = cv2.blur(a * warped, k) - ma * mb
    va = cv2.blur(a * a, k) - ma * ma
    vb = cv2.blur(warped * warped, k) - mb * mb
    with np.errstate(invalid="ignore", divide="ignore"):
        z = cov / np.sqrt(np.maximum(va, 1e-6) * np.maximum(vb, 1e-6))
    return np.clip(np.nan_to_num(z, nan=-1.0), -1.0, 1.0)


# Why a pixel has no disparity (`Disparity.stage`): the first filter that dropped it.
STAGE_KEPT, STAGE_SGBM, STAGE_LR, STAGE_REFINE, STAGE_SCORE, STAGE_SPECKLE = range(6)
STAGE_NAMES = {STAGE_SGBM: "sgbm", STAGE_LR: "lr_check", STAGE_REFINE: "refine",
               STAGE_SCORE: "score", STAGE_SPECKLE: "speckle"}  # fmt: skip


@dataclass
class Disparity:
    """The reference view's disparity (px, INVALID where filtered), the confidence (0…10),
    the raw SGBM disparity, the counts of each filter and, per pixel, the stage that
    dropped it (STAGE_*; None from a matcher that does not say)."""

    disparity: np.ndarray  # (h, w) float32, in the matched orientation
    confidence: np.ndarray  # (h, w) float32
    raw: np.ndarray
    counts: dict = field(default_factory=dict)
    stage: np.ndarray | None = None  # (h, w) uint8


def _padded(sgbm: cv2.StereoSGBM, left: np.ndarray, right: np.ndarray, pad: int) -> np.ndarray:
    a = cv2.copyMakeBorder(np.ascontiguousarray(left), 0, 0, pad, 0, cv2.BORDER_CONSTANT, 0)
    b = cv2.copyMakeBorder(np.ascontiguousarray(right), 0, 0, pad, 0, cv2.BORDER_CONSTANT, 0)
    return sgbm.compute(a, b)[:, pad:].astype(np.float32) / 16.0


def match(left: np.ndarray, right: np.ndarray, params: StereoParams) -> Disparity:
    """SGBM on a rectified pair (rows are epipolar lines, the right camera at +x), then the
    filters and the confidence of the module docstring."""
    params.check()
    gl, gr = _grey(left), _grey(right)
    sgbm = _sgbm(params)
    ml, mr = gl, gr
    if params.normalise_window:
        ml, mr = (_to_u8(_normalised(g, params.normalise_window)) for g in (gl, gr))
    # SGBM leaves the first min + num disparity columns empty whatever their match: pad on
    # the left so those columns are matched too (a match into the padding is no match)
    pad = params.min_disparity + params.num_disparities
    raw = _padded(sgbm, ml, mr, pad)
    no_match = params.min_disparity - 1.0
    valid = raw > no_match + 0.5
    counts = {"pixels": int(raw.size), "sgbm_valid": int(valid.sum())}
    disp = np.where(valid, raw, INVALID).astype(np.float32)
    stage = np.where(valid, STAGE_KEPT, STAGE_SGBM).astype(np.uint8)
    lr_resid = np.zeros_like(disp)
    if params.lr_check:
        # the right view's disparity: match the mirrored pair (right becomes the left)
        rl = _padded(sgbm, mr[:, ::-1], ml[:, ::-1], pad)
        right_disp = rl[:, ::-1]
        h, w = disp.shape
        xr = np.arange(w)[None, :] - np.round(np.where(valid, disp, 0)).astype(int)
        inside = valid & (xr >= 0) & (xr < w)
        rows = np.repeat(np.arange(h)[:, None], w, axis=1)
        back = np.full_like(disp, np.inf)
        back[inside] = right_disp[rows[inside], xr[inside]]
        lr_resid = np.abs(disp - back)
        keep = inside & (back > no_match + 0.5) & (lr_resid <= params.lr_max_diff_px)
        disp[~keep] = INVALID
        stage[valid & ~keep] = STAGE_LR
        counts["lr_rejected"] = int((valid & ~keep).sum())
    disp = refine_subpixel(gl, gr, disp, params.score_window, params.refine_iterations)
    # the refinement may walk a match off the search range (below the minimum disparity)
    off = (stage == STAGE_KEPT) & (disp < params.min_disparity)
    disp[off] = INVALID
    stage[off] = STAGE_REFINE
    counts["refine_rejected"] = int(off.sum())
    score = zncc_at(gl, gr, disp, params.score_window)
    low = (disp > INVALID) & (score < params.min_score)
    disp[low] = INVALID
    stage[low] = STAGE_SCORE
    counts["score_rejected"] = int(low.sum())
    if params.speckle_window > 0:
        fixed = np.round(np.where(disp > INVALID, disp, -16.0) * 16).astype(np.int16)
        before = fixed >= 0
        cv2.filterSpeckles(fixed, -16, params.speckle_window, params.speckle_range * 16)
        speck = before & (fixed < 0)
        disp[speck] = INVALID
        stage[speck] = STAGE_SPECKLE
        counts["speckle_rejected"] = int(speck.sum())
    ok = disp > INVALID
    conf = np.where(
        ok, 10.0 * np.maximum(score, 0.0) * np.exp(-0.5 * np.minimum(lr_resid, 10.0) ** 2), 0.0
    ).astype(np.float32)
    counts["valid"] = int(ok.sum())
    return Disparity(disparity=disp, confidence=conf, raw=raw, counts=counts, stage=stage)


@dataclass
class PairCloud:
    """Points of one pair in the reference camera's frame (before any swap: see
    Rectification.swapped), with the rectified reference pixel they came from."""

    points_cam: np.ndarray  # (n, 3) metres
    colors: np.ndarray  # (n, 3) uint8 BGR
    confidence: np.ndarray  # (n,) float32
    pixels: np.ndarray  # (n, 2) rectified (x, y) of the reference view, OpenCV centre origin
    depth: np.ndarray  # (h, w) float32 rectified depth of the reference view (NaN: none)
    confidence_map: np.ndarray  # (h, w)
    disparity: Disparity
    rect: Rectification


def rectified_images(
    rect: Rectification, image1: np.ndarray, image2: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The pair resampled into the rectified frames (reference first, after any swap)."""
    a, b = (image2, image1) if rect.swapped else (image1, image2)
    ra = cv2.remap(a, rect.maps1[0], rect.maps1[1], cv2.INTER_LINEAR)
    rb = cv2.remap(b, rect.maps2[0], rect.maps2[1], cv2.INTER_LINEAR)
    return ra, rb


def reconstruct_pair(
    image1: np.ndarray,
    image2: np.ndarray,
    K1: np.ndarray,
    K2: np.ndarray,
    R_cam2_from_cam1: np.ndarray,
    t_cam2_from_cam1: np.ndarray,
    params: StereoParams | None = None,
    *,
    matcher: Any = None,
) -> PairCloud:
    """Rectify, match, filter and triangulate a pair; points in the frame of the camera
    that became the reference (`rect.swapped`: camera 2). `matcher(left, right, params)
    -> Disparity` replaces `match` (the benchmark's peers)."""
    matcher = matcher or match
    params = (params or StereoParams()).check()
    if image1.shape[:2] != image2.shape[:2]:
        raise GeometryError("both images of a pair must have the same size")
    h, w = image1.shape[:2]
    rect = rectify_pair(
        K1,
        K2,
        R_cam2_from_cam1,
        t_cam2_from_cam1,
        (w, h),
        alpha=params.alpha,
        depth_range_m=(params.min_depth_m, params.max_depth_m),
    )
    if params.num_disparities == 0:  # f·b/z over [min_depth_m, max_depth_m], 16 px steps
        fb = abs(rect.P2[1, 3] if rect.vertical else rect.P2[0, 3])
        lo = int(math.floor(fb / params.max_depth_m)) if math.isfinite(params.max_depth_m) else 0
        need = fb / params.min_depth_m - lo
        n = int(min(params.max_disparities, 16 * math.ceil(max(need, 16.0) / 16.0)))
        params = replace(params, num_disparities=n, min_disparity=lo)
    ra, rb = rectified_images(rect, image1, image2)
    mask_a = cv2.remap(
        np.full((h, w), 255, np.uint8), rect.maps1[0], rect.maps1[1], cv2.INTER_NEAREST
    )
    mask_a = cv2.erode(mask_a, np.ones((3, 3), np.uint8))  # not the resampled border
    if rect.vertical:
        ta, tb = np.ascontiguousarray(ra.swapaxes(0, 1)), np.ascontiguousarray(rb.swapaxes(0, 1))
        d = matcher(ta, tb, params)
        disp = np.ascontiguousarray(d.disparity.T)
        conf = np.ascontiguousarray(d.confidence.T)
    else:
        d = matcher(ra, rb, params)
        disp, conf = d.disparity, d.confidence
    ok = (disp > INVALID) & (mask_a > 0)
    ok &= disp > 0.5  # at infinity or behind: no depth
    xyz = cv2.reprojectImageTo3D(np.where(ok, disp, 1.0).astype(np.float32), rect.Q)
    depth = np.where(ok, xyz[..., 2], np.nan).astype(np.float32)
    ok &= np.isfinite(depth) & (depth > 0) & (depth < params.max_depth_m * 1.5)
    depth[~ok] = np.nan
    ys, xs = np.nonzero(ok)
    pts_rect = xyz[ys, xs].astype(np.float64)
    points_cam = pts_rect @ rect.R1  # x_cam = R1ᵀ · x_rect
    colors = ra[ys, xs] if ra.ndim == 3 else np.repeat(ra[ys, xs][:, None], 3, axis=1)
    conf_map = np.where(ok, conf, 0.0).astype(np.float32)
    return PairCloud(
        points_cam=points_cam,
        colors=colors.astype(np.uint8),
        confidence=conf_map[ys, xs],
        pixels=np.stack([xs, ys], axis=1).astype(np.float64),
        depth=depth,
        confidence_map=conf_map,
        disparity=d,
        rect=rect,
    )


def rectified_rays(rect: Rectification) -> np.ndarray:
    """(h, w, 3) rays (z = 1 in the rectified frame) of the reference view's rectified
    pixels, expressed in the reference camera's frame (for ground truth and overlap)."""
    w, h = rect.size
    P = rect.P1
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    x = (xs - P[0, 2]) / P[0, 0]
    y = (ys - P[1, 2]) / P[1, 1]
    rays_rect = np.stack([x, y, np.ones_like(x)], axis=-1)
    return rays_rect @ rect.R1


def voxel_fuse(points: np.ndarray, confidence: np.ndarray, voxel_m: float) -> np.ndarray:
    """Indices of the points kept by voxel fusion: in every `voxel_m` cube the observation
    with the highest confidence (the best view) survives."""
    if voxel_m <= 0 or not math.isfinite(voxel_m):
        raise GeometryError("voxel_m must be a positive number")
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    origin = points.min(axis=0)
    keys = np.floor((points - origin) / voxel_m).astype(np.int64)
    order = np.argsort(-confidence, kind="stable")
    span = keys.max(axis=0) + 1
    if np.prod(span.astype(np.float64)) < 2**62:
        flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
        _, first = np.unique(flat[order], return_index=True)
    else:
        _, first = np.unique(keys[order], axis=0, return_index=True)
    return np.sort(order[first])
