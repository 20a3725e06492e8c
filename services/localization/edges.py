"""Model-based edge alignment (`detector="edges"`): drift correction across the photo ↔ render
gap of an untextured model.

A grey render of a textureless mesh shares almost nothing with a photo but *where the
geometry's edges are*: silhouettes (depth discontinuities) and creases (normal
discontinuities). Those are read off the XYZ map, not the render's shading, lifted to 3D, and
aligned to the photo's edges, coarse to fine, from several hypotheses:

1. model edges: Canny on the XYZ map's camera-frame normals and log-depth (the render's grey
   values are not used), with its image normal direction (structure tensor of the geometry
   image), each sampled pixel placed on the edge to a sub-pixel offset and lifted to 3D
   there (`SUBPIXEL_MODEL`): the XYZ map samples the mesh at pixel centres, so a
   silhouette's edge lies between its near and far pixel centres and a crease between two
   pixels; the offset is the vertex of a parabola through the geometry gradient (log-depth
   for silhouettes, normals for creases) at −1, 0, +1 px along the normal (the sub-pixel
   edge detector of Devernay 1995), and the 3D point is the ray through that position at
   the depth of the nearest pixel of the 3×3 block (the occluding side). Lifting the pixel
   itself put silhouettes 0.5–1.5 px and creases about 0.9 px (median) off the edge;
2. photo edges, coarse: Canny of the blurred grey photo at quarter and half resolution
   (`LEVELS`), split into `BINS` orientation bins mod 180°; per bin the distance transform
   of the photo edges of that bin and its two neighbours, with the nearest edge pixel
   (`cv2.distanceTransformWithLabels`);
3. hypotheses: the image shifts (±`SHIFT_RANGE` px) with the lowest truncated oriented
   chamfer cost at quarter resolution, each turned into a camera rotation;
4. coarse fit of each: point-to-line ICP on the nearest same-orientation photo edge, rotation
   only on the first levels (`fit_across`: Tukey-weighted Gauss–Newton on the distance across
   the model edge — paper 002 §4.7's reprojection error, §4.9, restricted to the edge normal
   since an edge point fixes nothing along its edge);
5. fine fit of the `REFINED` best: moving edges (RAPID; Harris 1990, Drummond & Cipolla
   2002: `normal_search`) — along each point's normal the strongest photo log-gradient
   pointing that way, to a sub-pixel offset, then the same Gauss–Newton step, over blurs and
   radii shrinking along `ME_STAGES`. The edge is chosen on the log-gradient (contrast
   invariant) and placed on the peak of the blurred linear intensity's gradient
   (`edge_gradients`, `SUBPIXEL_PHOTO`): the log-gradient's peak across a step sits toward
   its dark side (0.1–0.5 px for a 3–10× contrast at a photo's own blur), the linear one's
   on the step. Nearest-edge ICP stalls 1–2 px off on a textured
   facade (a nearby parallel edge wins), the strongest gradient along the normal does not;
6. the best by `edge_score` (share of points with a photo edge of their orientation within
   `SCORE_PX` along the normal). Refused (pipeline) when the share is low, the fit's rotation
   is uncertain (`dense.rotation_std_deg` of the Gauss–Newton Hessian: edges all parallel),
   or another hypothesis ends at a different pose almost as well;
7. the coherence climb: on real photos the share is flat within ±3 px of the truth (a textured
   facade has an edge of every orientation near most model points), so moving edges settle
   1.5–3 px off. `polish` climbs `coherence` — the gradient-orientation agreement along the
   projected model edges, Σ|∇L·n| / Σ|∇L| per orientation of the edges (vertical and
   horizontal apart, then a weighted mean), no edge detection, no window — by pattern search
   over the 6 pose parameters on the log-gradient blurred 3 then 2 px (`POLISH_PLAN`), into
   the truth's basin; then every moving-edges stage again for the precision (their optimum
   from the truth stays within 0.3–1.1 px; coherence's own drifts 1–2 px). The climb moves
   the camera centre too (`_moved`: along each camera axis, turned back onto the scene), so
   the coordinate search over the camera centre that ran before it (24 moving-edges fits,
   a third of the CPU) was dropped: on the 48 Sceaux drifts of seed set 2014 it changed
   neither the frames within 2 px (38) nor the median after (1.59 with, 1.56 px without).

Precision (issue 14 §1; Sceaux seed sets 2014 and 3014): started at the TRUE pose, the fine
path (steps 7 then 5) ended a median 1.47 / 1.44 px off the truth with pixel-lifted model
points, the log-gradient's peak and one coherence ratio; 1.14 / 1.02 px with the sub-pixel
model and photo edges and coherence per orientation. From the truth, the last moving-edges
stage alone (σ 1 px, ±2 px) holds 0.36–0.49 px, the whole of `ME_STAGES` ends 0.94 px off
(blur 3 px merges parallel edges) and the coherence climb 1.3 px off: what remains is the
optimum of those two, not the search.

Silhouettes where the mesh just ends (against nothing, on a surface seen within
acos(`BORDER_COS`) of face-on) are dropped in step 1: the reconstruction stops there, the
object does not, and the photo has no edge.

The result carries the photo and model edge points at the answer (`debug`), so a UI can draw
the overlay before and after.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from services.geometry.camera import project_points

BINS = 12  # orientation bins over 180°; a model point looks in its bin and both neighbours
ROT_DOF, ALL_DOF = (0, 1, 2), (0, 1, 2, 3, 4, 5)  # pose parameters fitted (`fit_across`)
# coarse nearest-edge ICP: (reduction, photo blur σ px at that size, truncation full-res px,
# parameters fitted) — rotation only while the matches are coarse (better conditioned)
LEVELS = ((4, 1.0, 24.0, ROT_DOF), (2, 1.5, 12.0, ROT_DOF), (2, 1.0, 6.0, ALL_DOF))
ICP_ITERATIONS = 5  # per level
# moving edges: (log-gradient blur σ px, normal search radius px, iterations)
ME_STAGES = ((3.0, 8, 4), (2.0, 5, 4), (1.0, 2, 5))
FINE_SIGMA, SCORE_RADIUS = 1.0, 3  # the score's normal search
ORIENT_COS = 0.85  # a photo gradient counts when within ≈ 32° of the model edge's normal
MIN_STRENGTH = 0.02  # log-intensity gradient per px: weaker is no edge
CONVERGED_PX = 0.05  # px: a moving-edges stage stops when its step moves no point more
SCORE_PX = 1.0  # px: a model point "on" a photo edge for the score (the share)
SHIFT_RANGE = 64  # px: image shifts searched for hypotheses (the drift: 1–3 % and 0.5–2°)
SHIFT_STEP = 4
HYPOTHESES = 3
REFINED = 2  # of the hypotheses after ICP (by its inlier share) refined by moving edges
INLIER_PX = 2.0
MATCH_PX = 2.0  # px: farthest photo edge point the overlay shows as a point's match
MAX_POINTS = 2500
# model_edges: a silhouette against nothing whose surface faces the camera more than this
# (|cos| of its normal with the viewing ray) is the mesh's border, not an occluding contour
BORDER_COS = 0.8
# `polish`: (log-gradient blur σ px, pattern-search steps px) maximising `coherence`
POLISH_PLAN = ((3.0, (4.0, 2.0, 1.0)), (2.0, (1.0, 0.5)))
POLISH_POINTS = 2500  # model points `polish` scores
STEP = 4  # px: one model edge point per STEP×STEP cell
# Canny thresholds on the Sobel of the geometry image (normals × 100, log-depth × 400)
CREASE_LOW, CREASE_HIGH = 60, 140
DEPTH_LOW, DEPTH_HIGH = 60, 120
NORMAL_BLUR, GEO_BLUR = 1.0, 0.6  # px: the XYZ map before normals, the geometry image
PHOTO_PERCENTILE, PHOTO_LOW = 80.0, 0.4  # photo Canny: high = this percentile of |∇|
SUBPIXEL_MODEL = True  # model edge points at the sub-pixel edge (else at the near pixel's centre)
SUBPIXEL_PHOTO = True  # photo edges placed on the linear gradient's peak (else the log's)
# `coherence`: its ratio per orientation of the model edge normals (bins of 180° / this),
# averaged with weights (gradient mass of the bin) ** COHERENCE_POWER — 1 is one ratio over
# all points (before), 0 the plain mean: edges of one orientation, the most numerous, hide
# less of the misalignment of the others. 0.75: of 0, ¼, ½, ¾ and 1 the smallest at which the
# climb from 3.7 px off on Sceaux photo 00001 stays in the truth's basin
# (test_polish_climbs_back_towards_the_true_pose; ½ and below end 3.3 px off there)
COHERENCE_BINS = 2
COHERENCE_POWER = 0.75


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


def model_edges(xyz: np.ndarray, R: np.ndarray, t: np.ndarray, *, K: np.ndarray | None = None,
                max_points: int = MAX_POINTS, step: int = STEP) -> ModelEdges:  # fmt: skip
    """Silhouette and crease edge points of the XYZ map seen from (R, t) (module docstring 1);
    `K` places the sub-pixel points (None: read off the XYZ map's own rays)."""
    h, w = xyz.shape[:2]
    valid = np.all(np.isfinite(xyz), axis=2)
    empty = ModelEdges(np.zeros((0, 2)), np.zeros((0, 3)), np.zeros((0, 2)), np.zeros(0, bool))
    if valid.sum() < 16:
        return empty
    # camera-frame XYZ, 0 where empty; per component, not a BLAS product (OpenBLAS threads
    # a product this tall and burns several times the CPU of one core on it)
    X0 = np.where(valid[..., None], xyz, 0.0).astype(np.float64)
    cam = np.empty_like(X0)
    for c in range(3):
        cam[..., c] = (X0[..., 0] * R[c, 0] + X0[..., 1] * R[c, 1] + X0[..., 2] * R[c, 2]
                       + t[c]) * valid  # fmt: skip
    depth = np.where(valid, cam[..., 2], np.nan)
    far = np.nanmax(depth) * 1.5
    logd = np.log(np.where(valid, np.maximum(depth, 1e-9), far))
    # normals from the smoothed camera-frame XYZ (the mesh is noisy at the pixel scale)
    sm = _nan_blur(cam.astype(np.float32), valid, NORMAL_BLUR)
    du = np.gradient(sm, axis=1)
    dv = np.gradient(sm, axis=0)
    n = np.empty_like(du)  # du × dv, written out (np.cross's formula, without its copies)
    n[..., 0] = du[..., 1] * dv[..., 2] - du[..., 2] * dv[..., 1]
    n[..., 1] = du[..., 2] * dv[..., 0] - du[..., 0] * dv[..., 2]
    n[..., 2] = du[..., 0] * dv[..., 1] - du[..., 1] * dv[..., 0]
    n /= np.maximum(np.sqrt(n[..., 0] ** 2 + n[..., 1] ** 2 + n[..., 2] ** 2), 1e-12)[..., None]
    n[~valid] = 0.0
    geo = np.empty((h, w, 4), np.float32)
    np.multiply(n, 100.0, out=geo[..., :3])
    geo[..., 3] = logd * 400.0
    geo = cv2.GaussianBlur(geo, (0, 0), GEO_BLUR)
    # per channel (3 normal components, log-depth), kept apart: no stacked copies
    gx = [cv2.Sobel(np.ascontiguousarray(geo[..., c]), cv2.CV_32F, 1, 0) for c in range(4)]
    gy = [cv2.Sobel(np.ascontiguousarray(geo[..., c]), cv2.CV_32F, 0, 1) for c in range(4)]
    # crease edges: Canny (hysteresis, non-maximum suppression) on the normal map;
    # silhouettes: on log-depth, a jump of more than a few % of the depth
    nx, ny = _dominant(gx[:3], gy[:3])
    e_n = cv2.Canny(nx, ny, CREASE_LOW, CREASE_HIGH, L2gradient=True)
    e_d = cv2.Canny(_i16(gx[3]), _i16(gy[3]), DEPTH_LOW, DEPTH_HIGH, L2gradient=True)
    edges = (e_n > 0) | (e_d > 0)
    ys, xs = np.nonzero(edges)
    border = 3
    keep = (xs >= border) & (ys >= border) & (xs < w - border) & (ys < h - border)
    ys, xs = ys[keep], xs[keep]
    if len(xs) == 0:
        return empty
    sil = e_d[ys, xs] > 0
    # structure tensor of the geometry image's gradient → the edge's normal direction
    sxx = gx[0] * gx[0] + gx[1] * gx[1] + gx[2] * gx[2] + gx[3] * gx[3]
    syy = gy[0] * gy[0] + gy[1] * gy[1] + gy[2] * gy[2] + gy[3] * gy[3]
    sxy = gx[0] * gy[0] + gx[1] * gy[1] + gx[2] * gy[2] + gx[3] * gy[3]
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
    # the mesh's own border: a silhouette against nothing (no mesh within 2 px beyond it) of
    # a surface seen well away from grazing (its normal within acos(BORDER_COS) of the
    # viewing ray, at the lifted pixel) is where the reconstruction stops, not an occluding
    # contour of the object (whose surface turns away from the camera there): the photo has
    # no edge there
    empty = cv2.dilate((~valid).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    ray = cam[by, bx]  # the viewing ray: the camera-frame point
    ray = ray / np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-12)
    facing = np.abs(np.sum(n[by, bx] * ray, axis=1))
    ok &= ~(sil & empty[ys, xs] & (facing > BORDER_COS))
    xy = np.stack([xs, ys], 1).astype(np.float64) + 0.5
    if SUBPIXEL_MODEL:
        # the edge between two pixel centres, not at the near one (module docstring 1):
        # the peak of the geometry gradient along the normal, to a parabola (log-depth for
        # silhouettes, normals for creases), and the point lifted there at the near side's
        # depth: the lifted pixel's camera-frame z along the ray through the sub-pixel
        # position (a silhouette's edge lies ≈ 0.5 px outward of its near pixel's centre)
        strength = [np.sqrt(gx[3] ** 2 + gy[3] ** 2),
                    np.sqrt(sum(gx[c] ** 2 + gy[c] ** 2 for c in range(3)))]  # fmt: skip
        # a crease pixel next to a depth edge is that silhouette's echo in the normals
        # (smoothed across the jump): placed on the depth jump too
        by_depth = sil | (cv2.dilate(e_d, np.ones((3, 3), np.uint8))[ys, xs] > 0)
        frac = np.zeros(len(xs))
        for k, img in enumerate(strength):
            sel = by_depth == (k == 0)
            if sel.any():
                frac[sel] = _peak_offset(img, xs[sel], ys[sel], normal[sel])
        xy = xy + frac[:, None] * normal
        if K is None:
            K = _intrinsics_of(cam, valid)
        z = cam[by, bx, 2]
        ray = np.stack([(xy[:, 0] - K[0, 2]) / K[0, 0], (xy[:, 1] - K[1, 2]) / K[1, 1],
                        np.ones(len(xy))], 1)  # fmt: skip
        X = (ray * z[:, None] - t) @ R  # world from camera: Rᵀ(x_cam − t)
        X = X[ok]
    else:
        X = xyz[by[ok], bx[ok]].astype(np.float64)
    return ModelEdges(xy[ok], X, normal[ok], sil[ok])


def _intrinsics_of(cam: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """K of the pinhole camera an XYZ map was cast with, from its rays: per pixel centre
    (u, v), x/z = (u − cx)/fx and y/z = (v − cy)/fy (least squares on ≤ 4,000 pixels)."""
    ys, xs = np.nonzero(valid)
    k = np.linspace(0, len(xs) - 1, min(len(xs), 4000)).astype(int)
    ys, xs = ys[k], xs[k]
    z = cam[ys, xs, 2]
    K = np.eye(3)
    for axis, pix in ((0, xs), (1, ys)):
        A = np.stack([cam[ys, xs, axis] / z, np.ones(len(z))], 1)
        (f, c), *_ = np.linalg.lstsq(A, pix + 0.5, rcond=None)
        K[axis, axis], K[axis, 2] = f, c
    return K


def _peak_offset(img: np.ndarray, xs: np.ndarray, ys: np.ndarray, normal: np.ndarray,
                 limit: float = 1.0) -> np.ndarray:  # fmt: skip
    """Sub-pixel offset (px, along `normal`) of the maximum of `img` through the pixels
    (xs, ys): the vertex of the parabola through the samples (bilinear) at −1, 0, +1 px
    along the normal; 0 where they do not peak, clipped to ±`limit`."""
    offs = np.array([-1.0, 0.0, 1.0], np.float32)
    base = np.stack([xs, ys], 1).astype(np.float32)
    maps = base[:, None, :] + offs[None, :, None] * normal[:, None, :].astype(np.float32)
    s = cv2.remap(np.ascontiguousarray(img, dtype=np.float32), maps, None, cv2.INTER_LINEAR,
                  borderMode=cv2.BORDER_REPLICATE)  # fmt: skip
    a, b, c = s[:, 0].astype(np.float64), s[:, 1].astype(np.float64), s[:, 2].astype(np.float64)
    den = a - 2.0 * b + c
    peak = den < -1e-9
    v = 0.5 * (a - c) / np.where(peak, den, -1.0)
    return np.where(peak, np.clip(v, -limit, limit), 0.0)


def _i16(g: np.ndarray) -> np.ndarray:
    """A gradient image as int16 for cv2.Canny's gradient input."""
    return np.clip(g, -32000, 32000).astype(np.int16)


def _dominant(gx: list[np.ndarray], gy: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel the gradient of the channel where it is largest (multi-channel Canny; the
    first of equals, as argmax)."""
    bx, by = gx[0], gy[0]
    best = gx[0] * gx[0] + gy[0] * gy[0]
    for cx, cy in zip(gx[1:], gy[1:], strict=True):
        m = cx * cx + cy * cy
        more = m > best
        bx, by, best = np.where(more, cx, bx), np.where(more, cy, by), np.maximum(m, best)
    return _i16(bx), _i16(by)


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


@dataclass(frozen=True)
class Alignment:
    R: np.ndarray
    t: np.ndarray
    inlier_share: float  # of the model points inside the image, within INLIER_PX
    inliers: int
    residuals: np.ndarray  # (n,) across-edge distance at the answer of every model point
    hessian: np.ndarray
    rmse_px: float  # over the inliers
    matches: np.ndarray | None = None  # (n, 2) photo edge point of each model point, NaN none


def icp(me: ModelEdges, levels: list[PhotoEdges], K: np.ndarray, R: np.ndarray, t: np.ndarray,
        truncations: tuple[float, ...], iterations: int = ICP_ITERATIONS,
        free: tuple[tuple[int, ...], ...] | None = None,
        ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Point-to-line ICP against each level in turn (module docstring 4): the nearest
    same-orientation photo edge of every projected model point, Tukey-weighted Gauss–Newton
    across the model edge; `free` per level: the pose parameters fitted (`fit_across`)."""
    bins = _bins(me.normal)
    for k, (pe, trunc) in enumerate(zip(levels, truncations, strict=True)):
        dof = free[k] if free is not None else ALL_DOF
        for _ in range(iterations):
            uv = project_points(me.points_world, K, R, t)
            d, q = _lookup(pe, uv, bins)
            ok = d <= trunc
            if ok.sum() < 12:
                break
            across = np.sum((q[ok] - uv[ok]) * me.normal[ok], axis=1)
            fit = fit_across(me.points_world[ok], me.normal[ok], across, K, R, t,
                             scale=trunc / 2.5, free=dof)  # fmt: skip
            if fit is None:
                break
            R, t = fit[0], fit[1]
    return R, t


def score(me: ModelEdges, pe: PhotoEdges, K: np.ndarray, R: np.ndarray, t: np.ndarray,
          H: np.ndarray | None = None) -> Alignment:  # fmt: skip
    """The nearest-edge inlier share of (R, t) on one level (the ICP's own measure)."""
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


def fit_across(X: np.ndarray, normal: np.ndarray, across: np.ndarray, K: np.ndarray,
               R: np.ndarray, t: np.ndarray, scale: float,
               free: tuple[int, ...] = (0, 1, 2, 3, 4, 5),
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:  # fmt: skip
    """One Tukey-weighted Gauss–Newton step (c = 2.5·`scale` px) of the point-to-line
    error: each model point X_i should move `across`_i px along its image normal n_i
    (paper 002 §4.9's reprojection error restricted to the edge normal). Jacobian of
    n·π(X) for x_cam' = exp(ω)·x_cam + v: with a = nᵀ ∂π/∂x_cam, ∂/∂ω = x_cam × a,
    ∂/∂v = a. `free`: the parameters fitted (0–2 rotation about the camera centre, 3–5
    camera-frame translation). → (R, t, Hessian 6×6 at 1 px noise) or None if degenerate."""
    pc = X @ R.T + t
    z = pc[:, 2]
    if len(z) < 6 or not np.all(z > 1e-6):
        keep = z > 1e-6
        if keep.sum() < 6:
            return None
        X, normal, across, pc, z = X[keep], normal[keep], across[keep], pc[keep], z[keep]
    fx, fy = K[0, 0], K[1, 1]
    nu, nv = normal[:, 0] * fx, normal[:, 1] * fy
    x, y = pc[:, 0], pc[:, 1]
    a0, a1 = nu / z, nv / z
    a2 = -(nu * x + nv * y) / (z * z)
    # J = [x_cam × a, a], written out (np.cross's own formula, without its axis shuffling)
    J = np.empty((len(z), 6))
    J[:, 0] = y * a2 - z * a1
    J[:, 1] = z * a0 - x * a2
    J[:, 2] = x * a1 - y * a0
    J[:, 3], J[:, 4], J[:, 5] = a0, a1, a2
    c = 2.5 * scale
    r = np.abs(across)
    w = np.where(r < c, (1.0 - (r / c) ** 2) ** 2, 0.0)
    if np.count_nonzero(w) < 6:
        return None
    Jw = J * w[:, None]
    H = Jw.T @ J
    g = Jw.T @ across
    f = list(free)
    delta = np.zeros(6)
    try:
        delta[f] = np.linalg.solve(H[np.ix_(f, f)] + 1e-9 * np.eye(len(f)), g[f])
    except np.linalg.LinAlgError:
        return None
    if not np.all(np.isfinite(delta)):
        return None
    dR = cv2.Rodrigues(delta[:3])[0]
    return dR @ R, dR @ t + delta[3:], H


def gradients(grey: np.ndarray, sigma: float) -> np.ndarray:
    """Gradient (h, w, 2: x, y) of the blurred log-intensity: contrast-invariant edge
    strength (a shadowed and a sunlit edge of the same step weigh alike)."""
    f = cv2.GaussianBlur(np.log1p(grey.astype(np.float32)), (0, 0), sigma)
    gx = cv2.Sobel(f, cv2.CV_32F, 1, 0, scale=0.125)
    return np.dstack([gx, cv2.Sobel(f, cv2.CV_32F, 0, 1, scale=0.125)])


def edge_gradients(grey: np.ndarray, sigma: float) -> np.ndarray:
    """`gradients` (channels 0–1) and the gradient of the blurred linear intensity (2–3):
    the log-gradient's peak across a step sits toward its dark side (0.1–0.5 px for a 3–10×
    contrast at the photo's own blur), the linear one's on the step, so `normal_search`
    picks the edge on the first and places it on the second."""
    out = np.empty(grey.shape[:2] + (4,), np.float32)
    out[..., :2] = gradients(grey, sigma)
    f = cv2.GaussianBlur(grey.astype(np.float32), (0, 0), sigma)
    out[..., 2] = cv2.Sobel(f, cv2.CV_32F, 1, 0, scale=0.125)
    out[..., 3] = cv2.Sobel(f, cv2.CV_32F, 0, 1, scale=0.125)
    return out


def normal_search(me: ModelEdges, grad: np.ndarray, K: np.ndarray,
                  R: np.ndarray, t: np.ndarray, radius: int):  # noqa: ANN201  # fmt: skip
    """Moving edges (RAPID; Harris 1990, Drummond & Cipolla 2002): along each projected
    model point's image normal, ±`radius` px in 1 px steps, the photo's log-gradient
    component along that normal (bilinear); the strongest sample whose gradient points
    along the normal (within ORIENT_COS) is the point's photo edge, its offset refined by a
    parabola through its neighbours (sub-pixel). → (uv (n, 2) projections, offset (n,) px
    along the normal, strength (n,), interior (n,) bool: a true peak inside the window)."""
    grad2 = grad
    uv = project_points(me.points_world, K, R, t)
    n = me.normal
    offs = np.arange(-radius, radius + 1, dtype=np.float32)
    fin = np.all(np.isfinite(uv), axis=1)
    base = np.where(fin[:, None], uv, -1e4).astype(np.float32) - 0.5  # pixel centres
    maps = base[:, None, :] + offs[None, :, None] * n[:, None, :].astype(np.float32)
    sxy = cv2.remap(grad2, maps, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=0)  # fmt: skip
    sx, sy = sxy[..., 0], sxy[..., 1]
    along = np.abs(sx * n[:, None, 0] + sy * n[:, None, 1])
    resp = np.where(along * along >= ORIENT_COS**2 * (sx * sx + sy * sy), along, 0.0)
    k = np.argmax(resp, axis=1)
    rows = np.arange(len(k))
    kk = np.clip(k, 1, len(offs) - 2)
    a, b, c = resp[rows, kk - 1], resp[rows, kk], resp[rows, kk + 1]
    den = a - 2.0 * b + c
    safe = np.where(np.abs(den) > 1e-9, den, 1.0)
    frac = np.where(np.abs(den) > 1e-9, np.clip(0.5 * (a - c) / safe, -0.5, 0.5), 0.0)
    at = offs[kk] + frac
    if grad.shape[2] == 4 and SUBPIXEL_PHOTO:
        # the edge chosen on the log-gradient, placed on the linear gradient's peak: the
        # largest of its samples next to the log peak, to a parabola (`edge_gradients`)
        lin = np.abs(sxy[..., 2] * n[:, None, 0] + sxy[..., 3] * n[:, None, 1])
        near = np.stack([lin[rows, kk - 1], lin[rows, kk], lin[rows, kk + 1]], 1)
        j = np.clip(kk + np.argmax(near, axis=1) - 1, 1, len(offs) - 2)
        a, b, c = lin[rows, j - 1], lin[rows, j], lin[rows, j + 1]
        den = a - 2.0 * b + c
        peak = den < -1e-9
        v = np.clip(0.5 * (a - c) / np.where(peak, den, -1.0), -0.5, 0.5)
        at = np.where(peak, offs[j] + v, at)
    h, w = grad2.shape[:2]
    inside = fin & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < w) & (uv[:, 1] < h)
    interior = inside & (k > 0) & (k < len(offs) - 1)
    return uv, at, resp[rows, k], interior, inside


def refine(me: ModelEdges, grads: dict[float, np.ndarray], K: np.ndarray,
           R: np.ndarray, t: np.ndarray, stages: tuple[tuple[float, int, int], ...] = None,
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """Moving-edges alignment: at each (blur σ, search radius, iterations) of `stages`, the
    normal search's photo edge of every point, then a Tukey-weighted Gauss–Newton step on
    the across-edge offsets (`fit_across`, scale radius/3 px) → (R, t, Hessian)."""
    H = np.zeros((6, 6))
    for sigma, radius, iters in stages or ME_STAGES:
        for _ in range(iters):
            _, off, strength, interior, _ = normal_search(me, grads[sigma], K, R, t, radius)
            ok = interior & (strength > MIN_STRENGTH)
            fit = fit_across(me.points_world[ok], me.normal[ok], off[ok], K, R, t,
                             scale=max(radius / 3.0, 0.7))  # fmt: skip
            if fit is None:
                break
            moved = _motion_px(me, K, R, t, fit[0], fit[1])
            R, t, H = fit
            if moved < CONVERGED_PX:
                break
    return R, t, H


def _motion_px(me: ModelEdges, K: np.ndarray, R0: np.ndarray, t0: np.ndarray, R1: np.ndarray,
               t1: np.ndarray) -> float:  # fmt: skip
    """Largest image motion (px) of a few model points between two poses."""
    X = me.points_world[:: max(1, len(me.points_world) // 32)]
    d = project_points(X, K, R1, t1) - project_points(X, K, R0, t0)
    m = np.max(np.abs(d)) if len(d) else 0.0
    return float(m) if np.isfinite(m) else float("inf")


def edge_score(me: ModelEdges, grads: dict[float, np.ndarray],
               K: np.ndarray, R: np.ndarray, t: np.ndarray, H: np.ndarray | None = None,
               ) -> Alignment:  # fmt: skip
    """The answer's measure: the share of model points in view with a photo edge of their
    orientation (strength > MIN_STRENGTH) within SCORE_PX along their normal at σ = 1 px;
    every point's offset is its residual (inf: none found), the inliers are those within
    INLIER_PX."""
    uv, off, strength, interior, inside = normal_search(me, grads[FINE_SIGMA], K, R, t,
                                                        SCORE_RADIUS)  # fmt: skip
    found = interior & (strength > MIN_STRENGTH)
    across = np.where(found, np.abs(off), np.inf)
    inl = across <= INLIER_PX
    n_in = max(int(inside.sum()), 1)
    rmse = float(np.sqrt(np.mean(across[inl] ** 2))) if inl.any() else float("nan")
    q = np.where(found[:, None], uv + off[:, None] * me.normal, np.nan)
    share = float(np.count_nonzero(across <= SCORE_PX) / n_in)
    return Alignment(R, t, share, int(inl.sum()), across,
                     H if H is not None else np.zeros((6, 6)), rmse, q)  # fmt: skip


def move_centre(R: np.ndarray, t: np.ndarray, step_cam: np.ndarray, centroid_cam: np.ndarray):  # noqa: ANN201
    """The camera centre moved by `step_cam` (camera axes) and turned so that the point
    `centroid_cam` (camera axes) stays where it was in the image: a translation hypothesis
    whose image effect is only the parallax (the rotation a drift's translation is mistaken
    for is taken out)."""
    C = -R.T @ t
    moved = centroid_cam - step_cam
    axis = np.cross(moved, centroid_cam)
    s = float(np.linalg.norm(axis))
    w = np.zeros(3) if s < 1e-12 else axis / s * math.atan2(s, float(moved @ centroid_cam))
    Rn = cv2.Rodrigues(w)[0] @ R
    return Rn, -Rn @ (C + R.T @ step_cam)


def _subsample(me: ModelEdges, count: int) -> ModelEdges:
    if len(me.xy) <= count:
        return me
    k = np.linspace(0, len(me.xy) - 1, count).astype(int)
    return ModelEdges(me.xy[k], me.points_world[k], me.normal[k], me.silhouette[k])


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
    runner_up: Alignment | None  # the best hypothesis ending elsewhere (> 3 × INLIER_PX away)
    edges: ModelEdges
    hypotheses: int
    photo_edges: int = 0  # edge pixels of the photo (Canny, the finest ICP level)


def align(grey_photo: np.ndarray, xyz: np.ndarray, K: np.ndarray, R: np.ndarray,
          t: np.ndarray) -> Answer:  # fmt: skip
    """Steps 1–6 of the module docstring (no refusal: that is the caller's)."""
    me = model_edges(xyz, R, t, K=K)
    if len(me.xy) < 12:
        return Answer(None, None, me, 0)
    cache: dict[tuple[int, float], PhotoEdges] = {}
    for scale, sigma, _, _ in LEVELS:
        if (scale, sigma) not in cache:
            cache[(scale, sigma)] = photo_edges(grey_photo, sigma, scale)
    levels = [cache[(sc, sg)] for sc, sg, _, _ in LEVELS]
    truncs = tuple(lv[2] for lv in LEVELS)
    free = tuple(lv[3] for lv in LEVELS)
    sigmas = {sg for sg, _, _ in ME_STAGES} | {sg for sg, _ in POLISH_PLAN} | {FINE_SIGMA}
    grads = {sg: edge_gradients(grey_photo, sg) for sg in sigmas}
    # the coherence climb reads the log-gradient alone (contiguous, half the samples)
    log_grads = {sg: np.ascontiguousarray(grads[sg][..., :2]) for sg, _ in POLISH_PLAN}
    shifts = shift_hypotheses(me, levels[0], K, R, t)
    if not any(np.hypot(*s) < SHIFT_STEP for s in shifts):
        shifts.append(np.zeros(2))
    coarse = []
    for s in shifts:
        R0, t0 = rotate_for_shift(K, R, t, s)
        R1, t1 = icp(me, levels, K, R0, t0, truncs, free=free)
        coarse.append(score(me, levels[-1], K, R1, t1))
    coarse.sort(key=lambda a: -a.inlier_share)
    results = []
    for c in coarse[:REFINED]:
        R2, t2, H = refine(me, grads, K, c.R, c.t)
        results.append(edge_score(me, grads, K, R2, t2, H))
    results.sort(key=lambda a: -a.inlier_share)
    best = results[0]
    # the share is flat within ±3 px of the truth on real photos: climb the gradient
    # orientation agreement (`coherence`, coarse to fine blur) into the truth's basin, then
    # moving edges again, every stage, for their precision
    R4, t4 = best.R, best.t
    sub = _subsample(me, POLISH_POINTS)
    for sigma, steps in POLISH_PLAN:
        R4, t4, _ = polish(sub, log_grads[sigma], K, R4, t4, steps)
    R4, t4, H = refine(me, grads, K, R4, t4)
    best = edge_score(me, grads, K, R4, t4, H)
    runner = next((a for a in results if pose_distance_px(me, K, a, best) > 3 * INLIER_PX), None)
    n_photo = int(np.count_nonzero(levels[-1].mask))
    return Answer(best, runner, me, len(results), n_photo)


def overlay(ans: Answer, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> dict[str, list]:
    """The edge overlay before and after correction, JSON-ready (px, origin at the top-left
    corner): every model edge point projected at the drifted pose (`model_before`) and at
    the answer (`model_after`), the photo edge point it is matched with at the answer
    (`photo_match`: the normal search's edge, null unless within MATCH_PX along the
    normal), and whether it is a silhouette (else a crease)."""
    me = ans.edges
    if ans.best is None or ans.best.matches is None:
        return {"model_before": [], "model_after": [], "photo_match": [], "silhouette": []}

    def pts(a: np.ndarray) -> list:
        return [[round(float(x), 2), round(float(y), 2)] if np.isfinite(x) and np.isfinite(y)
                else None for x, y in a]  # fmt: skip

    after = project_points(me.points_world, K, ans.best.R, ans.best.t)
    q = np.where((ans.best.residuals <= MATCH_PX)[:, None], ans.best.matches, np.nan)
    return {
        "model_before": pts(project_points(me.points_world, K, R, t)),
        "model_after": pts(after),
        "photo_match": pts(q),
        "silhouette": [bool(b) for b in me.silhouette],
    }


def coherence(me: ModelEdges, grad: np.ndarray, K: np.ndarray, R: np.ndarray,
              t: np.ndarray) -> float:  # fmt: skip
    """Gradient-orientation agreement along the projected model edges: Σ|∇L·n| / Σ|∇L| of
    the photo's log-gradient ∇L (blur of `grad`) sampled where (R, t) puts every model point,
    n its edge normal, per orientation of n (`COHERENCE_BINS`, `COHERENCE_POWER`) and
    averaged. 1 when every
    photo gradient under the model edges points across them, ≈ 2/π for gradients of random
    orientation. It needs no edge detection nor search window, so it varies smoothly with
    the pose and peaks where the edges line up; the thresholded share (`edge_score`) is flat
    within ±3 px of the truth on real photos (bench/localize.py). Per orientation: a point
    moved off its edge mostly loses weight from both sums, so in one ratio over all points
    the most numerous orientation (the facade's verticals) hides a misalignment across the
    others (the synthetic corridor with sub-pixel model edges: 4 px down scored within
    0.0027 of the truth in one ratio, 0.0067 below it per orientation)."""
    uv = project_points(me.points_world, K, R, t).astype(np.float32) - 0.5
    uv = np.where(np.isfinite(uv), uv, -1e4)
    g = cv2.remap(grad, uv[:, None, :], None, cv2.INTER_LINEAR,
                  borderMode=cv2.BORDER_CONSTANT, borderValue=0)[:, 0]  # fmt: skip
    along = np.abs(g[:, 0] * me.normal[:, 0] + g[:, 1] * me.normal[:, 1])
    # per orientation bin of the normals (COHERENCE_BINS, centred on 0°: normals along x,
    # then y), bins of at least 5 % of the points, their ratios averaged with weights
    # (bin's Σ|∇L|) ** COHERENCE_POWER
    nb = COHERENCE_BINS
    b = np.floor(np.mod(np.arctan2(me.normal[:, 1], me.normal[:, 0]), math.pi) / math.pi * nb
                 + 0.5).astype(int) % nb  # fmt: skip
    num = np.bincount(b, along, nb)
    den = np.bincount(b, np.hypot(g[:, 0], g[:, 1]), nb)
    use = (den > 1e-9) & (np.bincount(b, None, nb) >= 0.05 * len(b))
    if not use.any():
        return 0.0
    wb = den[use] ** COHERENCE_POWER
    return float(np.sum(wb * num[use] / den[use]) / np.sum(wb))


def _moved(K: np.ndarray, R: np.ndarray, t: np.ndarray, k: int, step: float, centroid: np.ndarray,
           depth: float) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Pose parameter `k` moved by `step` px of image motion (k 0–2: rotation about the camera
    x, y axes and the optical axis; 3–5: the camera centre along its axes, by step × 1/400 of
    the depth, turned back onto `centroid`)."""
    if k < 3:
        w = np.zeros(3)
        w[k] = step / (K[1, 1], K[0, 0], 0.5 * math.hypot(K[0, 2], K[1, 2]) * 2.0)[k]
        dR = cv2.Rodrigues(w)[0]
        return dR @ R, dR @ t
    dc = np.zeros(3)
    dc[k - 3] = step * depth / 400.0
    return move_centre(R, t, dc, centroid)


def polish(me: ModelEdges, grad: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray,
           steps: tuple[float, ...] = (2.0, 1.0, 0.5), rounds: int = 4):  # noqa: ANN201  # fmt: skip
    """Pattern search of the 6 pose parameters maximising `coherence` (steps in px of image
    motion, halving): → (R, t, coherence)."""
    pc = me.points_world @ R.T + t
    centroid = np.median(pc, axis=0)
    depth = float(np.median(pc[:, 2]))
    cur = coherence(me, grad, K, R, t)
    for step in steps:
        for _ in range(rounds):
            improved = False
            for k in range(6):
                for sign in (1.0, -1.0):
                    R1, t1 = _moved(K, R, t, k, sign * step, centroid, depth)
                    c = coherence(me, grad, K, R1, t1)
                    if c > cur + 1e-5:
                        R, t, cur, improved = R1, t1, c, True
                        break
            if not improved:
                break
    return R, t, cur
