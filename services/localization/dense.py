"""Guided template matching of the render's edges in the photo (`detector="template"`).

The drift is bounded (paper 002: 1–90 px) and the render carries the world point of every
pixel, so no descriptor has to find a point anywhere in the image: each sampled render edge
point is looked for in a window around where the current pose predicts it, by normalised
cross-correlation of log-gradient-magnitude patches (polarity and lighting do not change where
an edge is; flat-shaded faces have nothing but edges). Coarse to fine:

1. global render → photo shift by phase correlation (the drift is mostly a rotation);
2. half resolution, a ±`search` px window around the shifted positions → pose;
3. full resolution, ±3 px around the points re-projected with that pose → pose, twice.

A point on a straight edge only fixes its position across the edge (the aperture problem), a
corner fixes both: every correspondence carries a 2×2 weight from the render patch's structure
tensor, and the pose is the robust weighted Gauss–Newton (IRLS) fit of all of them, started at
the drifted pose. P3P cannot use an edge point; this fit can, so a view of plain walls with a
few lines still localises when its lines fix all six degrees of freedom — and says so:
`rotation_std_deg` is the fit's rotation uncertainty for 1 px of matching noise, large when
the visible edges leave the pose undetermined (a single pilaster on a plain wall).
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
MIN_SCORE = 0.3  # normalised cross-correlation below this is no match
RIDGE = 0.1  # eigenvalue ratio of the global score's peak below which it is a ridge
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
    out = np.full((len(xy_render), 2), np.nan)
    scores = np.zeros(len(xy_render))
    size = 2 * half + 1
    for k in range(len(xy_render)):
        x, y = xy_render[k] - 0.5  # pixel-centre coordinates
        px, py = predicted[k] - 0.5
        if not (np.isfinite(px) and np.isfinite(py)):
            continue
        xi, yi = int(round(x)), int(round(y))
        if xi < half or yi < half or xi + half >= w or yi + half >= h:
            continue
        # the patch's centre moves with the point: predicted pixel of (xi, yi)
        cx, cy = int(round(px + xi - x)), int(round(py + yi - y))
        x0, y0 = max(cx - half - search, 0), max(cy - half - search, 0)
        x1, y1 = min(cx + half + search + 1, w), min(cy + half + search + 1, h)
        if x1 - x0 < size + 2 or y1 - y0 < size + 2:
            continue
        tpl = render_rep[yi - half : yi + half + 1, xi - half : xi + half + 1]
        res = cv2.matchTemplate(photo_rep[y0:y1, x0:x1], tpl, cv2.TM_CCOEFF_NORMED)
        _, peak, _, (lx, ly) = cv2.minMaxLoc(res)
        dx = (
            _parabola(res[ly, lx - 1], res[ly, lx], res[ly, lx + 1])
            if 0 < lx < res.shape[1] - 1
            else 0.0
        )
        dy = (
            _parabola(res[ly - 1, lx], res[ly, lx], res[ly + 1, lx])
            if 0 < ly < res.shape[0] - 1
            else 0.0
        )
        out[k] = (x0 + lx + dx + half + x - xi + 0.5, y0 + ly + dy + half + y - yi + 0.5)
        scores[k] = peak
    return out, scores


def _subpixel(res: np.ndarray, x: int, y: int) -> tuple[float, float]:
    """Offsets (−0.5..0.5) of a score map's peak at (x, y): a parabola in x and one in y."""
    dx = _parabola(res[y, x - 1], res[y, x], res[y, x + 1]) if 0 < x < res.shape[1] - 1 else 0.0
    dy = _parabola(res[y - 1, x], res[y, x], res[y + 1, x]) if 0 < y < res.shape[0] - 1 else 0.0
    return dx, dy


def _parabola(a: float, b: float, c: float) -> float:
    den = a - 2.0 * b + c
    return float(np.clip(0.5 * (a - c) / den, -0.5, 0.5)) if den < 0 else 0.0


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


def global_shift(
    grey_photo: np.ndarray, grey_render: np.ndarray, max_shift_px: float
) -> tuple[np.ndarray, float]:
    """The render → photo image shift (2,) px that best aligns the whole log-gradient images
    at quarter resolution (zero-mean NCC of the render's centre, cropped by the bound, over
    the photo), and its score. Most of a drift is a rotation, which moves the whole view."""
    h, w = grey_render.shape[:2]
    scale = 4
    margin = int(min(max_shift_px, GLOBAL_SEARCH, 0.3 * min(h, w)) // scale)
    small = (w // scale, h // scale)
    a = log_gradient(cv2.resize(grey_render, small, interpolation=cv2.INTER_AREA), 1.0)
    b = log_gradient(cv2.resize(grey_photo, small, interpolation=cv2.INTER_AREA), 1.0)
    if margin < 1 or a.shape[0] <= 2 * margin + 4 or a.shape[1] <= 2 * margin + 4:
        return np.zeros(2), 0.0
    res = cv2.matchTemplate(b, a[margin:-margin, margin:-margin], cv2.TM_CCOEFF_NORMED)
    _, peak, _, (lx, ly) = cv2.minMaxLoc(res)
    dx, dy = _subpixel(res, lx, ly)
    shift = np.array([(lx + dx - margin) * w / small[0], (ly + dy - margin) * h / small[1]])
    # Along a ridge of the score (views of vertical edges only: walls, pilasters, door
    # frames) the peak's position is arbitrary: keep the drifted pose's prediction there.
    if 1 < lx < res.shape[1] - 2 and 1 < ly < res.shape[0] - 2:
        p = res[ly - 2 : ly + 3, lx - 2 : lx + 3].astype(np.float64)
        hxx = (p[2, 4] - 2 * p[2, 2] + p[2, 0]) / 4.0
        hyy = (p[4, 2] - 2 * p[2, 2] + p[0, 2]) / 4.0
        hxy = (p[4, 4] - p[4, 0] - p[0, 4] + p[0, 0]) / 16.0
        lam, vec = np.linalg.eigh(-np.array([[hxx, hxy], [hxy, hyy]]))
        if lam[1] > 0 and lam[0] < RIDGE * lam[1]:
            strong = vec[:, 1]
            shift = strong * float(strong @ shift)
    return shift, float(peak)
