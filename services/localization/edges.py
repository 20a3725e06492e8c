"""Model-based edge alignment (`detector="edges"`): drift correction across the photo ↔ render
gap of an untextured model.

A grey render of a textureless mesh shares almost nothing with a photo but *where the
geometry's edges are*: silhouettes (depth discontinuities) and creases (normal
discontinuities). Those are read off the XYZ map, not the render's shading, lifted to 3D, and
aligned to the photo's edges by an oriented distance transform (chamfer matching with edge
orientation, point-to-line ICP), coarse to fine, from several hypotheses:

1. model edges: Canny on the XYZ map's camera-frame normals and log-depth (the render's grey
   values are not used), each sampled pixel lifted to the world point of its nearer side, with
   its image normal direction (structure tensor of the geometry image);
2. photo edges: Canny of the blurred grey photo at three blurs (`LEVELS`: σ = 1.5 px at half
   resolution, then 2 and 1.2 px at full resolution), split into
   `BINS` orientation bins mod 180°; per bin the distance transform of the photo edges of that
   bin and its two neighbours, with the nearest edge pixel (`cv2.distanceTransformWithLabels`);
3. hypotheses: the image shifts (±`SHIFT_RANGE` px) with the lowest truncated oriented chamfer
   cost at the coarsest blur, each turned into a camera rotation;
4. each hypothesis: point-to-line ICP at each blur (the nearest same-orientation photo edge of
   every projected model point, Tukey-weighted Gauss–Newton on the distance across the model
   edge, `dense.fit_pose` — paper 002 §4.7's reprojection error, eq. of §4.9, restricted to
   the edge normal since an edge point fixes nothing along its edge);
5. the best hypothesis by inlier share at the finest level, then local restarts (the fine
   levels again from it turned ±`REFINE_STEP` px, kept while the share grows); refused
   (pipeline) when the share is low,
   the fit's rotation is uncertain (`dense.rotation_std_deg` of the Gauss–Newton Hessian:
   edges all parallel), or another hypothesis ends at a different pose almost as well.

The result carries the photo and model edge points at the answer (`debug`), so a UI can draw
the overlay before and after.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from services.geometry.camera import project_points
from services.localization import dense

BINS = 12  # orientation bins over 180°; a model point looks in its bin and both neighbours
# (reduction, photo blur σ px at that size, ICP truncation full-resolution px), coarse to fine
LEVELS = ((2, 1.5, 16.0), (1, 2.0, 8.0), (1, 1.2, 4.0), (1, 1.2, 2.5))
REFINE_STEP = 3.0  # px: image shifts tried around the best pose while they raise its share
SHIFT_RANGE = 64  # px: image shifts searched for hypotheses (the drift: 1–3 % and 0.5–2°)
SHIFT_STEP = 4
HYPOTHESES = 4
ICP_ITERATIONS = 4  # per level
INLIER_PX = 2.0
MATCH_PX = 3.0  # px: farthest photo edge pixel the overlay shows as a point's match
MAX_POINTS = 1500
STEP = 4  # px: one model edge point per STEP×STEP cell
# Canny thresholds on the Sobel of the geometry image (normals × 100, log-depth × 400)
CREASE_LOW, CREASE_HIGH = 60, 140
DEPTH_LOW, DEPTH_HIGH = 60, 120
NORMAL_BLUR, GEO_BLUR = 1.0, 0.6  # px: the XYZ map before normals, the geometry image
PHOTO_PERCENTILE, PHOTO_LOW = 80.0, 0.4  # photo Canny: high = this percentile of |∇|


@dataclass(frozen=True)
class ModelEdges:
    xy: np.ndarray  # (n, 2) px at the drifted pose
    points_world: np.ndarray  # (n, 3)
    normal: np.ndarray  # (n, 2) unit image normal of the edge (mod sign)
    silhouette: np.ndarray  # (n,) bool: depth discontinuity (else a crease)


@dataclass(frozen=True)
class PhotoEdges:
    """One level: per orientation bin, the nearest photo edge pixel of that orientation (±1
    bin) to every pixel, as an index into `points`; `scale` is this level's pixel size in
    full-resolution pixels."""

    labels: np.ndarray  # (BINS, h, w) int32 index into points (0: none)
    points: np.ndarray  # (m, 2) float32 edge pixel centres, full-resolution px; row 0 NaN
    mask: np.ndarray  # (h, w) uint8 edge map
    scale: int


def _nan_blur(img: np.ndarray, valid: np.ndarray, sigma: float) -> np.ndarray:
    w = cv2.GaussianBlur(valid.astype(np.float32), (0, 0), sigma)
    out = np.empty_like(img, dtype=np.float32)
    for c in range(img.shape[2]):
        out[..., c] = cv2.GaussianBlur(np.where(valid, img[..., c], 0).astype(np.float32),
                                       (0, 0), sigma)  # fmt: skip
    return out / np.maximum(w, 1e-6)[..., None]


def model_edges(xyz: np.ndarray, R: np.ndarray, t: np.ndarray, *, max_points: int = MAX_POINTS,
                step: int = STEP) -> ModelEdges:  # fmt: skip
    """Silhouette and crease edge points of the XYZ map seen from (R, t) (module docstring 1)."""
    h, w = xyz.shape[:2]
    valid = np.all(np.isfinite(xyz), axis=2)
    empty = ModelEdges(np.zeros((0, 2)), np.zeros((0, 3)), np.zeros((0, 2)), np.zeros(0, bool))
    if valid.sum() < 16:
        return empty
    cam = np.where(valid[..., None], np.nan_to_num(xyz).astype(np.float64) @ R.T + t, 0.0)
    depth = np.where(valid, cam[..., 2], np.nan)
    far = np.nanmax(depth) * 1.5
    logd = np.log(np.where(valid, np.maximum(depth, 1e-9), far))
    # normals from the smoothed camera-frame XYZ (the mesh is noisy at the pixel scale)
    sm = _nan_blur(cam.astype(np.float32), valid, NORMAL_BLUR)
    du = np.gradient(sm, axis=1)
    dv = np.gradient(sm, axis=0)
    n = np.cross(du, dv)
    n /= np.maximum(np.linalg.norm(n, axis=2, keepdims=True), 1e-12)
    n = np.where(valid[..., None], n, 0.0)
    geo = np.concatenate([n * 100.0, (logd * 400.0)[..., None]], axis=2).astype(np.float32)
    geo = cv2.GaussianBlur(geo, (0, 0), GEO_BLUR)
    gx = np.stack([cv2.Sobel(geo[..., c], cv2.CV_32F, 1, 0) for c in range(4)], 2)
    gy = np.stack([cv2.Sobel(geo[..., c], cv2.CV_32F, 0, 1) for c in range(4)], 2)
    # crease edges: Canny (hysteresis, non-maximum suppression) on the normal map;
    # silhouettes: on log-depth, a jump of more than a few % of the depth
    nx, ny = _dominant(gx[..., :3], gy[..., :3])
    e_n = cv2.Canny(nx, ny, CREASE_LOW, CREASE_HIGH, L2gradient=True)
    e_d = cv2.Canny(_i16(gx[..., 3]), _i16(gy[..., 3]), DEPTH_LOW, DEPTH_HIGH, L2gradient=True)
    edges = (e_n > 0) | (e_d > 0)
    ys, xs = np.nonzero(edges)
    border = 3
    keep = (xs >= border) & (ys >= border) & (xs < w - border) & (ys < h - border)
    ys, xs = ys[keep], xs[keep]
    if len(xs) == 0:
        return empty
    sil = e_d[ys, xs] > 0
    # structure tensor of the geometry image's gradient → the edge's normal direction
    sxx = (gx * gx).sum(2)
    syy = (gy * gy).sum(2)
    sxy = (gx * gy).sum(2)
    box = (5, 5)
    sxx, syy, sxy = (cv2.boxFilter(a, -1, box) for a in (sxx, syy, sxy))
    mag = sxx + syy
    # one point per cell, the strongest
    cell = (ys // step) * (w // step + 1) + xs // step
    order = np.lexsort((-mag[ys, xs], cell))
    first = np.ones(len(order), bool)
    first[1:] = cell[order][1:] != cell[order][:-1]
    pick = order[first]
    if len(pick) > max_points:
        pick = pick[np.linspace(0, len(pick) - 1, max_points).astype(int)]
    ys, xs, sil = ys[pick], xs[pick], sil[pick]
    theta = 0.5 * np.arctan2(2 * sxy[ys, xs], sxx[ys, xs] - syy[ys, xs])
    normal = np.stack([np.cos(theta), np.sin(theta)], 1)
    # lift: the nearest valid pixel of the 3×3 block (the occluding side of a silhouette)
    d = np.where(valid, depth, np.inf)
    best = np.full(len(xs), np.inf)
    bx, by = xs.copy(), ys.copy()
    for oy in (-1, 0, 1):
        for ox in (-1, 0, 1):
            dd = d[ys + oy, xs + ox]
            better = dd < best
            best = np.where(better, dd, best)
            bx, by = np.where(better, xs + ox, bx), np.where(better, ys + oy, by)
    ok = np.isfinite(best)
    X = xyz[by[ok], bx[ok]].astype(np.float64)
    xy = np.stack([xs[ok], ys[ok]], 1).astype(np.float64) + 0.5
    return ModelEdges(xy, X, normal[ok], sil[ok])


def _i16(g: np.ndarray) -> np.ndarray:
    """A gradient image as int16 for cv2.Canny's gradient input."""
    return np.clip(g, -32000, 32000).astype(np.int16)


def _dominant(gx: np.ndarray, gy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel the gradient of the channel where it is largest (multi-channel Canny)."""
    k = np.argmax(gx * gx + gy * gy, axis=2)[..., None]
    return (_i16(np.take_along_axis(gx, k, 2)[..., 0]),
            _i16(np.take_along_axis(gy, k, 2)[..., 0]))  # fmt: skip


def photo_edges(grey: np.ndarray, sigma: float, scale: int = 1) -> PhotoEdges:
    """The photo's edges at blur `sigma` (px of this level) on the image reduced `scale`×, as
    oriented nearest-edge maps (module docstring 2)."""
    if scale > 1:
        h0, w0 = grey.shape[:2]
        grey = cv2.resize(grey, (w0 // scale, h0 // scale), interpolation=cv2.INTER_AREA)
    g = cv2.GaussianBlur(grey.astype(np.float32), (0, 0), sigma)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1)
    mag = cv2.magnitude(gx, gy)
    hi = float(np.percentile(mag, PHOTO_PERCENTILE))
    edges = cv2.Canny(_i16(gx), _i16(gy), PHOTO_LOW * hi, hi, L2gradient=True)
    ey, ex = np.nonzero(edges)
    ang = np.mod(np.arctan2(gy[ey, ex], gx[ey, ex]), math.pi)
    b = np.floor(ang / math.pi * BINS).astype(int) % BINS
    h, w = grey.shape[:2]
    labels = np.zeros((BINS, h, w), np.int32)
    pts = [np.full((1, 2), np.nan, np.float32)]
    offset = 1
    for k in range(BINS):
        sel = (b == k) | (b == (k + 1) % BINS) | (b == (k - 1) % BINS)
        if not sel.any():
            continue
        src = np.full((h, w), 255, np.uint8)
        src[ey[sel], ex[sel]] = 0
        _, lab = cv2.distanceTransformWithLabels(src, cv2.DIST_L2, 5, cv2.DIST_LABEL_PIXEL)
        lut = np.zeros((int(lab.max()) + 1, 2), np.float32)
        lut[lab[ey[sel], ex[sel]]] = np.stack([ex[sel], ey[sel]], 1) + 0.5
        labels[k] = lab + (offset - 1)  # label l ≥ 1 of this bin → row offset + l − 1
        pts.append(lut[1:] * scale)
        offset += len(lut) - 1
    return PhotoEdges(labels, np.concatenate(pts), edges, scale)


def _bins(normal: np.ndarray) -> np.ndarray:
    ang = np.mod(np.arctan2(normal[:, 1], normal[:, 0]), math.pi)
    return np.floor(ang / math.pi * BINS).astype(int) % BINS


def _lookup(pe: PhotoEdges, uv: np.ndarray, bins: np.ndarray):  # noqa: ANN202
    """(distance (n,), nearest same-orientation photo edge pixel (n, 2)), both in
    full-resolution px, for projected points `uv` (n, 2); inf / NaN outside the image."""
    h, w = pe.labels.shape[1:]
    f = uv / pe.scale
    finite = np.all(np.isfinite(f), axis=1)
    f = np.where(finite[:, None], f, -1.0)
    j, i = np.floor(f[:, 0]).astype(np.int64), np.floor(f[:, 1]).astype(np.int64)
    inside = finite & (j >= 0) & (i >= 0) & (j < w) & (i < h)
    lab = pe.labels[bins, np.where(inside, i, 0), np.where(inside, j, 0)]
    q = pe.points[np.where(inside, lab, 0)]
    d = np.linalg.norm(q - uv, axis=1)
    return np.where(np.isfinite(d), d, np.inf), q


def _axes(normal: np.ndarray) -> np.ndarray:
    """(n, 2, 2) columns: tangent, normal (dense.fit_pose's weighted axes)."""
    tangent = np.stack([-normal[:, 1], normal[:, 0]], 1)
    return np.stack([tangent, normal], axis=2)


@dataclass(frozen=True)
class Alignment:
    R: np.ndarray
    t: np.ndarray
    inlier_share: float  # of the model points inside the image, within INLIER_PX
    inliers: int
    residuals: np.ndarray  # (n,) across-edge distance at the answer of every model point
    hessian: np.ndarray
    rmse_px: float  # over the inliers


def icp(me: ModelEdges, levels: list[PhotoEdges], K: np.ndarray, R: np.ndarray, t: np.ndarray,
        truncations: tuple[float, ...], iterations: int = ICP_ITERATIONS) -> Alignment:  # fmt: skip
    """Point-to-line ICP against each level in turn (module docstring 4)."""
    bins = _bins(me.normal)
    weights = np.tile([0.0, 1.0], (len(me.xy), 1))
    axes = _axes(me.normal)
    H = np.zeros((6, 6))
    for pe, trunc in zip(levels, truncations, strict=True):
        for _ in range(iterations):
            uv = project_points(me.points_world, K, R, t)
            d, q = _lookup(pe, uv, bins)
            ok = d <= trunc
            if ok.sum() < 12:
                break
            fit = dense.fit_pose(me.points_world[ok], q[ok], weights[ok], axes[ok], K, R, t,
                                 scales=(trunc / 2.5,), kernel="tukey",
                                 iterations_per_scale=1)  # fmt: skip
            if not (np.all(np.isfinite(fit.R_cam_from_world))
                    and np.all(np.isfinite(fit.t_cam_from_world))):  # fmt: skip
                break
            R, t, H = fit.R_cam_from_world, fit.t_cam_from_world, fit.hessian
    return score(me, levels[-1], K, R, t, H)


def score(me: ModelEdges, pe: PhotoEdges, K: np.ndarray, R: np.ndarray, t: np.ndarray,
          H: np.ndarray | None = None) -> Alignment:  # fmt: skip
    uv = project_points(me.points_world, K, R, t)
    d, q = _lookup(pe, uv, _bins(me.normal))
    across = np.abs(np.sum((q - uv) * me.normal, axis=1))
    across = np.where(np.isfinite(d), across, np.inf)
    inside = np.isfinite(d)
    inl = across <= INLIER_PX
    n_in = max(int(inside.sum()), 1)
    rmse = float(np.sqrt(np.mean(across[inl] ** 2))) if inl.any() else float("nan")
    if H is None:
        H = np.zeros((6, 6))
    return Alignment(R, t, float(inl.sum() / n_in), int(inl.sum()), across, H, rmse)


def shift_hypotheses(me: ModelEdges, pe: PhotoEdges, K: np.ndarray, R: np.ndarray,
                     t: np.ndarray, count: int = HYPOTHESES,
                     search: float = SHIFT_RANGE) -> list[np.ndarray]:  # fmt: skip
    """The `count` image shifts (2,) px of the model edges with the lowest truncated oriented
    chamfer cost on `pe`, at least 3 steps apart, best first (module docstring 3)."""
    uv = project_points(me.points_world, K, R, t)
    bins = _bins(me.normal)
    sel = np.arange(len(uv))
    if len(sel) > 400:
        sel = sel[np.linspace(0, len(sel) - 1, 400).astype(int)]
    uv, bins = uv[sel], bins[sel]
    r = int(search // SHIFT_STEP)
    offs = np.arange(-r, r + 1) * SHIFT_STEP
    dx, dy = np.meshgrid(offs, offs)
    shifts = np.stack([dx.ravel(), dy.ravel()], 1).astype(float)
    moved = (uv[None, :, :] + shifts[:, None, :]).reshape(-1, 2)
    d, _ = _lookup(pe, moved, np.tile(bins, len(shifts)))
    cost = np.minimum(d, 10.0).reshape(len(shifts), -1).mean(1).reshape(dx.shape)
    out = []
    c = cost.copy()
    for _ in range(count):
        a, b = np.unravel_index(np.argmin(c), c.shape)
        if not np.isfinite(c[a, b]):
            break
        out.append(np.array([offs[b], offs[a]], float))
        c[max(a - 3, 0) : a + 4, max(b - 3, 0) : b + 4] = np.inf
    return out


def rotate_for_shift(K: np.ndarray, R: np.ndarray, t: np.ndarray, shift: np.ndarray):  # noqa: ANN201
    """The camera turned about its centre so the image moves by `shift` (dx, dy) px at its
    principal point: ω = (−dy/fy, dx/fx, 0) in camera axes."""
    w = np.array([-shift[1] / K[1, 1], shift[0] / K[0, 0], 0.0])
    dR = cv2.Rodrigues(w)[0]
    return dR @ R, dR @ t


def pose_distance_px(me: ModelEdges, K: np.ndarray, a: Alignment, b: Alignment) -> float:
    """RMS image distance (px) between the model edge points under two poses."""
    ua = project_points(me.points_world, K, a.R, a.t)
    ub = project_points(me.points_world, K, b.R, b.t)
    d = np.sum((ua - ub) ** 2, axis=1)
    d = d[np.isfinite(d)]
    return float(np.sqrt(np.mean(d))) if len(d) else float("inf")


@dataclass(frozen=True)
class Answer:
    best: Alignment | None
    runner_up: Alignment | None  # the best hypothesis ending elsewhere (> 2 px away)
    edges: ModelEdges
    photo: PhotoEdges | None  # the finest level
    hypotheses: int
    photo_edges: int = 0  # edge pixels of the photo at the finest level


def align(grey_photo: np.ndarray, xyz: np.ndarray, K: np.ndarray, R: np.ndarray,
          t: np.ndarray) -> Answer:  # fmt: skip
    """Steps 1–5 of the module docstring (no refusal: that is the caller's)."""
    me = model_edges(xyz, R, t)
    if len(me.xy) < 12:
        return Answer(None, None, me, None, 0)
    cache: dict[tuple[int, float], PhotoEdges] = {}
    for scale, sigma, _ in LEVELS:
        if (scale, sigma) not in cache:
            cache[(scale, sigma)] = photo_edges(grey_photo, sigma, scale)
    levels = [cache[(sc, sg)] for sc, sg, _ in LEVELS]
    truncs = tuple(tr for _, _, tr in LEVELS)
    shifts = shift_hypotheses(me, levels[0], K, R, t)
    if not any(np.hypot(*s) < SHIFT_STEP for s in shifts):
        shifts.append(np.zeros(2))
    results = []
    for s in shifts:
        R0, t0 = rotate_for_shift(K, R, t, s)
        results.append(icp(me, levels, K, R0, t0, truncs))
    results.sort(key=lambda a: -a.inlier_share)
    best = results[0]
    # local restarts: the fine levels again from the best pose turned by a few px each way,
    # kept while the share grows (nearest-edge ICP stalls a few px short on texture)
    fine, fine_t = levels[1:], truncs[1:]
    for _ in range(3):
        improved = False
        for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            R0, t0 = rotate_for_shift(K, best.R, best.t, REFINE_STEP * np.array([dx, dy]))
            a = icp(me, fine, K, R0, t0, fine_t)
            if a.inlier_share > best.inlier_share + 1e-3:
                best, improved = a, True
        if not improved:
            break
    runner = next((a for a in results if pose_distance_px(me, K, a, best) > 3 * INLIER_PX), None)
    n_photo = int(np.count_nonzero(levels[-1].mask))
    return Answer(best, runner, me, levels[-1], len(results), n_photo)


def overlay(ans: Answer, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> dict[str, list]:
    """The edge overlay before and after correction, JSON-ready (px, origin at the top-left
    corner): every model edge point projected at the drifted pose (`model_before`) and at
    the answer (`model_after`), the photo edge point it is matched with at the answer
    (`photo_match`: its nearest photo edge pixel of its orientation, null unless that lies
    within MATCH_PX and within INLIER_PX across the edge), and whether it is a
    silhouette (else a crease)."""
    me = ans.edges
    if ans.best is None or ans.photo is None:
        return {"model_before": [], "model_after": [], "photo_match": [], "silhouette": []}

    def pts(a: np.ndarray) -> list:
        return [[round(float(x), 2), round(float(y), 2)] if np.isfinite(x) and np.isfinite(y)
                else None for x, y in a]  # fmt: skip

    after = project_points(me.points_world, K, ans.best.R, ans.best.t)
    d, q = _lookup(ans.photo, after, _bins(me.normal))
    q = np.where(((ans.best.residuals <= INLIER_PX) & (d <= MATCH_PX))[:, None], q, np.nan)
    return {
        "model_before": pts(project_points(me.points_world, K, R, t)),
        "model_after": pts(after),
        "photo_match": pts(q),
        "silhouette": [bool(b) for b in me.silhouette],
    }
