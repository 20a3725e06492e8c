"""Guided template matching of the render's edges in the photo (`detector="template"`).

The drift is bounded (paper 002: 1–90 px) and the render carries the world point of every
pixel, so no descriptor has to find a point anywhere in the image: each sampled render edge
point is looked for in a window around where the current pose predicts it, by normalised
cross-correlation of log-gradient-magnitude patches (polarity and lighting do not change where
an edge is; flat-shaded faces have nothing but edges). Coarse to fine:

1. image-shift priors: the phase-correlation shift where its peak is clear, the best peaks of a
   global log-gradient NCC at quarter resolution (`shift_candidates`: plain walls, where phase
   correlation locks on to nothing), and no shift;
2. half resolution, a ±`COARSE_SEARCH` px window around each prior (twice that around no
   shift) → pose → `alignment_score`; the best two again ±`COARSE_REFINE` px around their
   re-projection (the parallax of close walls an image shift cannot hold), the better kept;
3. full resolution, ±3 px around the points re-projected with that pose → pose, twice.

A point on a straight edge only fixes its position across the edge (the aperture problem), a
corner fixes both: every correspondence carries a 2×2 weight from the render patch's structure
tensor, and the pose is the robust weighted Gauss–Newton (IRLS) fit of all of them, started at
the drifted pose. P3P cannot use an edge point; this fit can, so a view of plain walls with a
few lines still localises when its lines fix all six degrees of freedom — and says so:
`rotation_std_deg` is the fit's rotation uncertainty for 1 px of matching noise, large when
the visible edges leave the pose undetermined (a single pilaster on a plain wall). The
pipeline also refuses a fit with which too few of the fine matches agree
(`Params.min_inlier_share`: a pose locked on to the neighbouring one of repeated bays).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from services.localization import lifting

# patch half-sizes (px) at full and half resolution, search half-widths, sampling step
FINE_HALF, COARSE_HALF = 10, 8
FINE_SEARCH = 3
COARSE_SEARCH = 20  # full-resolution px around the shift prior (doubled without one)
COARSE_FIRST = 400  # points matched for each prior (the corner-like ones first)
COARSE_REFINE = 8  # full-resolution px around the first coarse pose's re-projection
MIN_SCORE = 0.3  # normalised cross-correlation below this is no match
GLOBAL_SEARCH = 100  # px: the global shift is searched this far (the drift: 1–90 px)


@dataclass(frozen=True)
class EdgeSamples:
    """Render edge points (n, 2) px, their world points (n, 3), and the weight of a residual
    along each principal axis of the patch: `weights` (n, 2) ∈ [0, 1] on `axes` (n, 2, 2),
    whose columns are unit vectors (0 across an edge's tangent, 1 across it and at corners)."""

    xy: np.ndarray
    points_world: np.ndarray
    weights: np.ndarray
    axes: np.ndarray


def log_gradient(grey: np.ndarray, sigma: float = 1.2) -> np.ndarray:
    """float32 log(1 + |∇I|) of a grey image after a Gaussian blur of `sigma` px."""
    g = cv2.GaussianBlur(grey.astype(np.float32), (0, 0), sigma)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1)
    return np.log1p(cv2.magnitude(gx, gy))


def edge_samples(
    grey_render: np.ndarray,
    xyz: np.ndarray,
    camera_center_world: np.ndarray,
    *,
    step: int = 8,
    max_points: int = 800,
    block: int = 11,
) -> EdgeSamples:
    """The strongest Canny edge pixel of every `step`×`step` cell of the render (at most
    `max_points`), lifted through the XYZ map (no depth discontinuities, no NaN)."""
    g = cv2.GaussianBlur(grey_render.astype(np.float32), (0, 0), 1.0)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1)
    mag = cv2.magnitude(gx, gy)
    edges = cv2.Canny(np.clip(g, 0, 255).astype(np.uint8), 10, 30, L2gradient=True)
    ys, xs = np.nonzero(edges)
    empty = EdgeSamples(np.zeros((0, 2)), np.zeros((0, 3)), np.zeros((0, 2)), np.zeros((0, 2, 2)))
    if len(xs) == 0:
        return empty
    cell = (ys // step) * (grey_render.shape[1] // step + 1) + xs // step
    order = np.lexsort((-mag[ys, xs], cell))
    first = np.ones(len(order), bool)
    first[1:] = cell[order][1:] != cell[order][:-1]
    pick = order[first]
    pick = pick[np.argsort(-mag[ys[pick], xs[pick]], kind="stable")][:max_points]
    xy = np.stack([xs[pick], ys[pick]], 1).astype(np.float64) + 0.5  # pixel centres
    lifted = lifting.lift(xy, xyz, camera_center_world)
    xy = xy[lifted.keep]
    if len(xy) == 0:
        return empty
    # structure tensor over the template window: which directions the patch pins down
    box = (block, block)
    sxx, syy = cv2.boxFilter(gx * gx, -1, box), cv2.boxFilter(gy * gy, -1, box)
    sxy = cv2.boxFilter(gx * gy, -1, box)
    i, j = (xy[:, 1] - 0.5).astype(int), (xy[:, 0] - 0.5).astype(int)
    tensor = np.empty((len(xy), 2, 2))
    tensor[:, 0, 0], tensor[:, 1, 1] = sxx[i, j], syy[i, j]
    tensor[:, 0, 1] = tensor[:, 1, 0] = sxy[i, j]
    lam, axes = np.linalg.eigh(tensor)  # ascending: column 1 is across the edge
    ratio = np.clip(lam / np.maximum(lam[:, 1:2], 1e-9), 0.0, 1.0)
    weights = np.where(ratio < 0.05, 0.0, np.minimum(2.0 * ratio, 1.0))
    return EdgeSamples(xy, lifted.points_world, weights, axes)


def match_templates(
    photo_rep: np.ndarray,
    render_rep: np.ndarray,
    xy_render: np.ndarray,
    predicted: np.ndarray,
    *,
    half: int,
    search: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Where each render point `xy_render` (n, 2) is in the photo: the (2·half+1)² render
    patch around it correlated (zero-mean NCC) with the photo within ±`search` px of
    `predicted` (n, 2); sub-pixel by a parabola through the peak in x and in y.
    Returns positions (n, 2) (NaN where the window leaves the image) and peak scores (n,)."""
    h, w = render_rep.shape[:2]
    n = len(xy_render)
    out = np.full((n, 2), np.nan)
    scores = np.zeros(n)
    if n == 0:
        return out, scores
    size = 2 * half + 1
    xy = np.asarray(xy_render, float).reshape(-1, 2)
    pr = np.asarray(predicted, float).reshape(-1, 2)
    fin = np.all(np.isfinite(pr), axis=1) & np.all(np.isfinite(xy), axis=1)
    # the window arithmetic for every point at once (the loop below only correlates):
    # pixel-centre coordinates; the patch's centre moves with the point (predicted pixel of
    # (xi, yi)); rounding half to even, as Python's round
    x, y = np.where(fin, xy[:, 0], 0.0) - 0.5, np.where(fin, xy[:, 1], 0.0) - 0.5
    px, py = np.where(fin, pr[:, 0], 0.0) - 0.5, np.where(fin, pr[:, 1], 0.0) - 0.5
    xi, yi = np.rint(x).astype(np.int64), np.rint(y).astype(np.int64)
    big = 1e15  # far outside any image, still an exact int64
    cx = np.rint(np.clip(px + xi - x, -big, big)).astype(np.int64)
    cy = np.rint(np.clip(py + yi - y, -big, big)).astype(np.int64)
    x0, y0 = np.maximum(cx - half - search, 0), np.maximum(cy - half - search, 0)
    x1, y1 = np.minimum(cx + half + search + 1, w), np.minimum(cy + half + search + 1, h)
    ok = fin & (xi >= half) & (yi >= half) & (xi + half < w) & (yi + half < h)
    ok &= (x1 - x0 >= size + 2) & (y1 - y0 >= size + 2)
    idx = np.flatnonzero(ok)
    # per point: the peak (x, y), its score and its four neighbours (NaN at the map's border)
    nb = np.full((len(idx), 7), np.nan)
    cols = (x0[idx], x1[idx], y0[idx], y1[idx], xi[idx], yi[idx])
    for r, (a0, a1, b0, b1, i, j) in enumerate(zip(*(c.tolist() for c in cols), strict=True)):
        tpl = render_rep[j - half : j + half + 1, i - half : i + half + 1]
        res = cv2.matchTemplate(photo_rep[b0:b1, a0:a1], tpl, cv2.TM_CCOEFF_NORMED)
        _, _, _, (lx, ly) = cv2.minMaxLoc(res)
        rh, rw = res.shape
        row = nb[r]
        row[0], row[1], row[2] = lx, ly, res.item(ly, lx)
        if 0 < lx < rw - 1:
            row[3], row[4] = res.item(ly, lx - 1), res.item(ly, lx + 1)
        if 0 < ly < rh - 1:
            row[5], row[6] = res.item(ly - 1, lx), res.item(ly + 1, lx)
    b = nb[:, 2]
    dx = _parabolas(nb[:, 3], b, nb[:, 4])
    dy = _parabolas(nb[:, 5], b, nb[:, 6])
    ox = x0[idx] + nb[:, 0] + dx + half + x[idx] - xi[idx] + 0.5
    oy = y0[idx] + nb[:, 1] + dy + half + y[idx] - yi[idx] + 0.5
    out[idx] = np.stack([ox, oy], 1)
    scores[idx] = b
    return out, scores


def _parabolas(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """`_parabola` of arrays: the peak offset (−0.5..0.5), 0 where a neighbour is NaN (the
    peak on the map's border) or the three do not bend down."""
    den = a - 2.0 * b + c
    bends = np.isfinite(den) & (den < 0)
    safe = np.where(bends, den, -1.0)
    return np.where(bends, np.clip(0.5 * (np.nan_to_num(a) - np.nan_to_num(c)) / safe, -0.5,
                                   0.5), 0.0)  # fmt: skip


def _subpixel(res: np.ndarray, x: int, y: int) -> tuple[float, float]:
    """Offsets (−0.5..0.5) of a score map's peak at (x, y): a parabola in x and one in y."""
    h, w = res.shape
    b = res.item(y, x)
    dx = _parabola(res.item(y, x - 1), b, res.item(y, x + 1)) if 0 < x < w - 1 else 0.0
    dy = _parabola(res.item(y - 1, x), b, res.item(y + 1, x)) if 0 < y < h - 1 else 0.0
    return dx, dy


def _parabola(a: float, b: float, c: float) -> float:
    den = a - 2.0 * b + c
    if den >= 0:
        return 0.0
    return min(max(0.5 * (a - c) / den, -0.5), 0.5)


@dataclass(frozen=True)
class Fit:
    R_cam_from_world: np.ndarray
    t_cam_from_world: np.ndarray
    residuals: np.ndarray  # (n,) weighted reprojection error, px
    hessian: np.ndarray  # (6, 6) Jᵀ W J at the solution (rotation first, radians; metres)


def weighted_residuals(
    points_world: np.ndarray, uv: np.ndarray, weights: np.ndarray, axes: np.ndarray,
    K: np.ndarray, R: np.ndarray, t: np.ndarray,
) -> np.ndarray:  # fmt: skip
    """(n, 2) components of observed − projected along each point's axes, × √weight (px)."""
    pc = points_world @ R.T + t
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = (pc @ K.T)[:, :2] / pc[:, 2:3]
    r = uv - proj
    return np.einsum("nji,nj->ni", axes, r) * np.sqrt(weights)


def fit_pose(
    points_world: np.ndarray,
    uv: np.ndarray,
    weights: np.ndarray,
    axes: np.ndarray,
    K: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    scales: tuple[float, ...],
    kernel: str = "cauchy",
    iterations_per_scale: int = 2,
) -> Fit:
    """cam_from_world by iteratively reweighted Gauss–Newton on the weighted residuals from
    (R, t), the robust kernel's scale (px) shrinking along `scales` (graduated: far outliers
    lose their pull only as the fit closes in). `kernel`: "cauchy" or "tukey" (c = 2.5·scale,
    zero weight beyond)."""
    R, t = np.asarray(R, float).copy(), np.asarray(t, float).copy()
    X = np.asarray(points_world, float)
    fx, fy = K[0, 0], K[1, 1]
    sw = np.sqrt(weights)[:, :, None]
    H = np.zeros((6, 6))
    for s in scales:
        for _ in range(iterations_per_scale):
            e = weighted_residuals(X, uv, weights, axes, K, R, t)
            pc = X @ R.T + t
            z = np.where(pc[:, 2] > 1e-6, pc[:, 2], np.nan)
            jp = np.zeros((len(X), 2, 3))
            jp[:, 0, 0], jp[:, 1, 1] = fx / z, fy / z
            jp[:, 0, 2], jp[:, 1, 2] = -fx * pc[:, 0] / z**2, -fy * pc[:, 1] / z**2
            # x_cam' = exp(ω)·x_cam + v: ∂x_cam/∂ω = −[x_cam]×, ∂x_cam/∂v = I
            neg_skew = np.zeros((len(X), 3, 3))
            neg_skew[:, 0, 1], neg_skew[:, 0, 2] = pc[:, 2], -pc[:, 1]
            neg_skew[:, 1, 0], neg_skew[:, 1, 2] = -pc[:, 2], pc[:, 0]
            neg_skew[:, 2, 0], neg_skew[:, 2, 1] = pc[:, 1], -pc[:, 0]
            J = np.concatenate([jp @ neg_skew, jp], axis=2)
            Jw = np.einsum("nji,njk->nik", axes, J) * sw
            en = np.linalg.norm(e, axis=1)
            if kernel == "tukey":
                c = 2.5 * s
                rw = np.where(en < c, (1.0 - (en / c) ** 2) ** 2, 0.0)
            else:
                rw = 1.0 / (1.0 + (en / s) ** 2)
            good = np.isfinite(en) & np.all(np.isfinite(Jw), axis=(1, 2))
            rw = np.where(good, rw, 0.0)
            Jw, e = np.nan_to_num(Jw), np.nan_to_num(e)
            H = np.einsum("nik,nil,n->kl", Jw, Jw, rw)
            g = np.einsum("nik,ni,n->k", Jw, e, rw)
            delta = np.linalg.lstsq(H + 1e-9 * np.eye(6), g, rcond=None)[0]
            dR = cv2.Rodrigues(delta[:3])[0]
            R, t = dR @ R, dR @ t + delta[3:]
    e = weighted_residuals(X, uv, weights, axes, K, R, t)
    return Fit(R, t, np.linalg.norm(e, axis=1), H)


def rotation_std_deg(hessian: np.ndarray) -> float:
    """Largest standard deviation (°) of the rotation for 1 px of matching noise: from the
    rotation block of the inverse of the fit's Gauss–Newton Hessian; inf when singular."""
    try:
        cov = np.linalg.inv(hessian)
    except np.linalg.LinAlgError:
        return float("inf")
    ev = np.linalg.eigvalsh(0.5 * (cov[:3, :3] + cov[:3, :3].T))
    if not np.all(np.isfinite(ev)) or ev.max() <= 0:
        return float("inf")
    return float(np.degrees(np.sqrt(ev.max())))


def shift_candidates(
    grey_photo: np.ndarray, grey_render: np.ndarray, max_shift_px: float, count: int = 2
) -> list[np.ndarray]:
    """Up to `count` render → photo image shifts (2,) px, best first: the peaks of the
    zero-mean NCC of the render's log-gradient image (its centre, cropped by the bound) over
    the photo's, at quarter resolution, at least 16 px apart. The match priors of the coarse
    stage where phase correlation finds nothing (plain walls, whose few edges it cannot lock
    on to): each is tried and the best by `alignment_score` kept."""
    h, w = grey_render.shape[:2]
    scale = 4
    margin = int(min(max_shift_px, GLOBAL_SEARCH, 0.3 * min(h, w)) // scale)
    small = (w // scale, h // scale)
    a = log_gradient(cv2.resize(grey_render, small, interpolation=cv2.INTER_AREA), 1.0)
    b = log_gradient(cv2.resize(grey_photo, small, interpolation=cv2.INTER_AREA), 1.0)
    if margin < 1 or a.shape[0] <= 2 * margin + 4 or a.shape[1] <= 2 * margin + 4:
        return []
    res = cv2.matchTemplate(b, a[margin:-margin, margin:-margin], cv2.TM_CCOEFF_NORMED)
    out: list[np.ndarray] = []
    for _ in range(count):
        _, peak, _, (lx, ly) = cv2.minMaxLoc(res)
        if peak <= 0:
            break
        dx, dy = _subpixel(res, lx, ly)
        out.append(np.array([(lx + dx - margin) * w / small[0], (ly + dy - margin) * h / small[1]]))
        r = 16 // scale
        res[max(ly - r, 0) : ly + r + 1, max(lx - r, 0) : lx + r + 1] = -1.0
    return out


def alignment_score(
    photo_rep: np.ndarray, render_rep: np.ndarray, xy_render: np.ndarray, predicted: np.ndarray,
    *, half: int,
) -> float:  # fmt: skip
    """How well a pose lines the render up with the photo: the mean over the render points
    `xy_render` (n, 2) of the zero-mean NCC of their (2·half+1)² patches with the photo's at
    the pixel where the pose puts them (`predicted`, rounded), negative scores and points
    whose patch leaves either image counting 0."""
    h, w = render_rep.shape[:2]
    if len(xy_render) == 0:
        return 0.0
    src = np.round(np.asarray(xy_render, float) - 0.5)
    dst = np.round(np.nan_to_num(np.asarray(predicted, float), nan=-1e6) - 0.5)
    src, dst = (np.clip(c, -1e6, 1e6).astype(int) for c in (src, dst))

    def inside(c: np.ndarray) -> np.ndarray:
        return (c[:, 0] >= half) & (c[:, 1] >= half) & (c[:, 0] < w - half) & (c[:, 1] < h - half)

    ok = inside(src) & inside(dst)
    if not ok.any():
        return 0.0
    off = np.arange(-half, half + 1)
    dy, dx = np.meshgrid(off, off, indexing="ij")

    def patches(img: np.ndarray, c: np.ndarray) -> np.ndarray:
        p = img[c[:, 1, None, None] + dy, c[:, 0, None, None] + dx].reshape(len(c), -1)
        p = p - p.mean(1, keepdims=True)
        return p / np.maximum(np.linalg.norm(p, axis=1, keepdims=True), 1e-6)

    ncc = np.sum(patches(render_rep, src[ok]) * patches(photo_rep, dst[ok]), axis=1)
    return float(np.sum(np.maximum(ncc, 0.0)) / len(xy_render))
