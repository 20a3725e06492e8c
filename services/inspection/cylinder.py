"""Cylinder fitting without normals (paper 000 §Primitive Fitting), pure numpy.

Pipeline for one cylinder: the axis is initialised by PCA of the points, MLESAC (Torr &
Zisserman, the paper's [15]) picks the best of many hypotheses, each made from two
three-point circles in cross-sections far apart along the PCA axis (6 points, no normals);
iteratively reweighted least squares (Tukey's biweight) pulls it onto the inliers and a final
Levenberg–Marquardt minimises the true point-to-cylinder distance over them.

A cylinder is (`point` on the axis, unit `direction`, `radius`); the signed distance of x is
`‖(x − p) − ((x − p)·d)·d‖ − r`: positive outside, negative inside (paper 000: "the cylinder
equation is used to calculate a point-to-cylinder distance for every point").

All coordinates here are local (the caller subtracts a survey offset first, point_io.py) and
in metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.errors import InvalidInput

# Points processed per chunk in passes over big clouds (float64 temporaries of ~100 MB).
CHUNK = 1 << 21
# row-wise passes (residuals) in smaller blocks: ~100 bytes of float64 temporaries a point,
# so a 2 M-point streamed sample's residuals take ~25 MB at once, not ~200 (issue 17)
ROW_CHUNK = 1 << 18


@dataclass(frozen=True)
class Cylinder:
    point: np.ndarray  # (3,) on the axis, metres
    direction: np.ndarray  # (3,) unit
    radius: float  # metres


@dataclass(frozen=True)
class CylinderFit:
    cylinder: Cylinder
    sigma: float  # robust noise estimate of the inlier residuals, metres
    rms: float  # over the inliers, metres
    n_points: int  # points the fit looked at
    n_inliers: int
    inlier_threshold: float  # metres: |residual| below this is an inlier
    chainage_min: float  # inlier extent along the axis, from `point`, metres
    chainage_max: float

    @property
    def inlier_ratio(self) -> float:
        return self.n_inliers / self.n_points if self.n_points else 0.0


def basis(direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors u, v with (u, v, d) right-handed and orthonormal."""
    d = np.asarray(direction, dtype=float)
    helper = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(helper, d)
    u /= np.linalg.norm(u)
    return u, np.cross(d, u)


def canonical_direction(direction: np.ndarray) -> np.ndarray:
    """The axis sign is free; pick the one whose largest component is positive, so that a
    tunnel laid along +x gets chainage growing with x."""
    d = np.asarray(direction, dtype=float)
    d = d / np.linalg.norm(d)
    return d if d[int(np.argmax(np.abs(d)))] > 0 else -d


def _frame(cyl: Cylinder) -> tuple[np.ndarray, np.ndarray]:
    """B = [u v d] (3, 3) and the axis point in that frame, so that X @ B − p_B gives each
    point's (q·u, q·v, s) with q = x − p; q·u and q·v are the components of w (both ⟂ d)."""
    u, v = basis(cyl.direction)
    B = np.stack([u, v, cyl.direction], axis=1)
    return B, cyl.point @ B


def residuals(points: np.ndarray, cylinder: Cylinder) -> np.ndarray:
    """Signed point-to-cylinder distance (n,) in metres, in chunks (any float dtype in) of
    ROW_CHUNK points: each row's own numbers, so the chunk only bounds the temporaries."""
    out = np.empty(len(points), dtype=np.float64)
    B, pB = _frame(cylinder)
    for i in range(0, len(points), ROW_CHUNK):
        Q = np.asarray(points[i : i + ROW_CHUNK], dtype=np.float64) @ B - pB
        out[i : i + ROW_CHUNK] = np.hypot(Q[:, 0], Q[:, 1]) - cylinder.radius
    return out


def pca_axis(points: np.ndarray, rng: np.random.Generator, max_points: int = 200_000):
    """(centroid (3,), unit direction of largest spread (3,), spread ratio) of a subsample."""
    n = len(points)
    if n < 10:
        raise InvalidInput(f"a cylinder needs at least 10 points, got {n}", field="file")
    X = np.asarray(_subsample(points, max_points, rng), dtype=np.float64)
    centroid = X.mean(axis=0)
    D = X - centroid
    evals, evecs = np.linalg.eigh(D.T @ D / len(D))
    if not np.all(np.isfinite(evals)) or evals[-1] <= 0:
        raise InvalidInput("the points are degenerate (no spread)", field="file")
    return centroid, canonical_direction(evecs[:, -1]), float(evals[-1] / max(evals[1], 1e-30))


def _circles(uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Circles through three 2-D points each: uv (H, 3, 2) → centres (H, 2), radii (H,).
    Collinear triples get an infinite radius (rejected by the caller)."""
    a, b, c = uv[:, 0], uv[:, 1], uv[:, 2]
    bx, by = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    cx, cy = c[:, 0] - a[:, 0], c[:, 1] - a[:, 1]
    den = 2.0 * (bx * cy - by * cx)
    with np.errstate(divide="ignore", invalid="ignore"):
        ux = (cy * (bx * bx + by * by) - by * (cx * cx + cy * cy)) / den
        uy = (bx * (cx * cx + cy * cy) - cx * (bx * bx + by * by)) / den
    centres = np.stack([ux + a[:, 0], uy + a[:, 1]], axis=1)
    radii = np.hypot(ux, uy)
    radii[~np.isfinite(radii)] = np.inf
    return centres, radii


def _hypotheses(
    X: np.ndarray,
    s: np.ndarray,
    centroid: np.ndarray,
    d0: np.ndarray,
    n: int,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cylinder hypotheses from 6 points: two circles in thin cross-sections (perpendicular to
    the PCA axis d0) at least a third of the extent apart. X sorted by chainage s."""
    u, v = basis(d0)
    lo, hi = s[0], s[-1]
    extent = hi - lo
    window = max(extent / 200.0, 1e-6)  # cross-section thickness
    pts, dirs, radii = [], [], []
    for _ in range(4):  # draw until enough valid hypotheses (collinear triples are dropped)
        m = 4 * n
        sa = rng.uniform(lo, lo + extent * 0.5, m)
        sb = np.minimum(sa + extent * rng.uniform(1 / 3, 1.0, m), hi)
        centres3 = []
        rads = []
        for sc in (sa, sb):
            i0 = np.searchsorted(s, sc - window)
            i1 = np.maximum(np.searchsorted(s, sc + window), i0 + 3)
            i1 = np.minimum(i1, len(s))
            i0 = np.minimum(i0, i1 - 3)
            pick = i0[:, None] + (rng.random((m, 3)) * (i1 - i0)[:, None]).astype(np.int64)
            Q = X[pick] - centroid  # (m, 3, 3)
            uv = np.stack([Q @ u, Q @ v], axis=-1)
            c2, r = _circles(uv)
            along = (Q @ d0).mean(axis=1)
            with np.errstate(invalid="ignore", over="ignore"):  # collinear triples: inf, dropped
                centres3.append(centroid + c2[:, :1] * u + c2[:, 1:] * v + along[:, None] * d0)
            rads.append(r)
        with np.errstate(invalid="ignore", over="ignore"):
            axis = centres3[1] - centres3[0]
            length = np.linalg.norm(axis, axis=1)
        with np.errstate(invalid="ignore"):
            similar = np.abs(rads[0] - rads[1]) < 0.2 * np.minimum(rads[0], rads[1])
        ok = np.isfinite(rads[0]) & np.isfinite(rads[1]) & (length > 0) & similar
        pts.append(centres3[0][ok])
        dirs.append(axis[ok] / length[ok, None])
        radii.append(0.5 * (rads[0][ok] + rads[1][ok]))
        if sum(len(p) for p in pts) >= n:
            break
    P, D, R = np.concatenate(pts)[:n], np.concatenate(dirs)[:n], np.concatenate(radii)[:n]
    if len(P) == 0:
        raise InvalidInput("no cylinder hypothesis could be formed from these points", field="file")
    return P, D, R


def _mlesac_cost(
    X: np.ndarray, P: np.ndarray, D: np.ndarray, R: np.ndarray, sigma: float, nu: float
) -> np.ndarray:
    """MLESAC negative log-likelihood of each hypothesis (Torr & Zisserman 2000): residuals
    are a mixture of inlier Gaussians (σ) and uniform outliers over ν, with the mixing ratio γ
    estimated per hypothesis by a few EM steps."""
    sq = np.einsum("ij,ij->i", X, X)[:, None]
    s = X @ D.T - np.einsum("hj,hj->h", P, D)[None, :]
    q2 = sq - 2.0 * (X @ P.T) + np.einsum("hj,hj->h", P, P)[None, :]
    e = np.sqrt(np.maximum(q2 - s * s, 0.0)) - R[None, :]
    p_in = np.exp(-0.5 * (e / sigma) ** 2) / (math.sqrt(2 * math.pi) * sigma)
    p_out = 1.0 / nu
    gamma = np.full(len(R), 0.5)
    for _ in range(3):
        z = gamma * p_in
        gamma = np.mean(z / (z + (1 - gamma) * p_out), axis=0)
    return -np.sum(np.log(gamma * p_in + (1 - gamma) * p_out), axis=0)


def mlesac(
    X: np.ndarray,
    centroid: np.ndarray,
    d0: np.ndarray,
    rng: np.random.Generator,
    *,
    n_hypotheses: int = 300,
    score_points: int = 6000,
    sigma: float | None = None,
) -> Cylinder:
    """The best hypothesis by MLESAC cost. X (n, 3) local metres."""
    s_all = (np.asarray(X, dtype=np.float64) - centroid) @ d0
    order = np.argsort(s_all)
    Xs = np.asarray(X, dtype=np.float64)[order]
    s = s_all[order]
    P, D, R = _hypotheses(Xs, s, centroid, d0, n_hypotheses, rng)
    k = min(len(Xs), score_points)
    score = Xs[rng.choice(len(Xs), size=k, replace=False)] - centroid
    median_r = float(np.median(R))
    sig = sigma or max(0.005 * median_r, 1e-4)
    nu = 2.0 * median_r  # outlier residuals spread over the tunnel's diameter
    costs = np.concatenate(
        [
            _mlesac_cost(score, P[i : i + 64] - centroid, D[i : i + 64], R[i : i + 64], sig, nu)
            for i in range(0, len(R), 64)
        ]
    )
    best = int(np.argmin(costs))
    return Cylinder(P[best], canonical_direction(D[best]) * 1.0, float(R[best]))


def _normal_equations(X: np.ndarray, cyl: Cylinder, weights: np.ndarray | None):
    """JᵀWJ (5, 5), JᵀWe (5,), Σ w e² of the point-to-cylinder distance, with the local
    parameters (tilt of d along u and v, shift of p along u and v, radius).

    e = ρ − r with q = x − p, s = q·d, w = q − s·d, ρ = ‖w‖, n = w/ρ:
    ∂e/∂(a, b, c, e', r) = (−s·n·u, −s·n·v, −n·u, −n·v, −1).
    """
    B, pB = _frame(cyl)
    JtJ = np.zeros((5, 5))
    Jte = np.zeros(5)
    cost = 0.0
    for i in range(0, len(X), CHUNK):
        Q = np.asarray(X[i : i + CHUNK], dtype=np.float64) @ B - pB
        rho = np.maximum(np.hypot(Q[:, 0], Q[:, 1]), 1e-12)
        Jt = np.empty((5, len(Q)))
        np.divide(Q[:, 0], rho, out=Jt[2])
        np.divide(Q[:, 1], rho, out=Jt[3])
        np.multiply(Jt[2], Q[:, 2], out=Jt[0])
        np.multiply(Jt[3], Q[:, 2], out=Jt[1])
        Jt[4] = 1.0
        Jt *= -1.0
        e = rho - cyl.radius
        if weights is not None:
            wt = weights[i : i + CHUNK]
            JtJ += (Jt * wt) @ Jt.T
            we = wt * e
            Jte += Jt @ we
            cost += float(we @ e)
        else:
            JtJ += Jt @ Jt.T
            Jte += Jt @ e
            cost += float(e @ e)
    return JtJ, Jte, cost


def _step(cyl: Cylinder, delta: np.ndarray) -> Cylinder:
    u, v = basis(cyl.direction)
    d = cyl.direction + delta[0] * u + delta[1] * v
    d /= np.linalg.norm(d)
    p = cyl.point + delta[2] * u + delta[3] * v
    return Cylinder(p, d, float(cyl.radius + delta[4]))


def recentre(cyl: Cylinder, X: np.ndarray) -> Cylinder:
    """Move the axis point along the axis to the points' mean chainage (conditioning)."""
    sample = np.asarray(X[:: max(1, len(X) // 100_000)], dtype=np.float64)
    s = float(np.mean((sample - cyl.point) @ cyl.direction))
    return Cylinder(cyl.point + s * cyl.direction, cyl.direction, cyl.radius)


def mad_sigma(e: np.ndarray) -> float:
    """σ from the median absolute deviation; NaN for no residuals (a start so far off that
    no point lies near it), said without numpy's empty-slice warning."""
    if len(e) == 0:
        return math.nan
    return float(1.4826 * np.median(np.abs(e - np.median(e))))


def irls(X: np.ndarray, cyl: Cylinder, *, iterations: int = 8) -> tuple[Cylinder, float]:
    """Robust least squares: Gauss–Newton steps with Tukey biweights (c = 4.685 σ, σ from the
    MAD of the residuals near the surface). Returns the cylinder and σ (metres)."""
    cyl = recentre(cyl, X)
    e = residuals(X, cyl)
    near = np.abs(e) < max(0.05 * abs(cyl.radius), 10 * mad_sigma(e[np.abs(e) < 0.1 * cyl.radius]))
    sigma = max(mad_sigma(e[near]), 1e-6)
    for _ in range(iterations):
        c = 4.685 * sigma
        wts = np.where(np.abs(e) < c, (1.0 - (e / c) ** 2) ** 2, 0.0)
        if np.count_nonzero(wts) < 10:
            break
        JtJ, Jte, _ = _normal_equations(X, cyl, wts)
        try:
            delta = np.linalg.solve(JtJ + 1e-12 * np.eye(5), -Jte)
        except np.linalg.LinAlgError:
            break
        cyl = _step(cyl, delta)
        e = residuals(X, cyl)
        sigma = max(mad_sigma(e[np.abs(e) < 4.685 * sigma * 2]), 1e-6)
        if np.max(np.abs(delta)) < 1e-7:
            break
    return cyl, sigma


def levenberg_marquardt(X: np.ndarray, cyl: Cylinder, *, max_iterations: int = 10) -> Cylinder:
    """Plain least squares of the true point-to-cylinder distance over X (the inliers)."""
    lam = 1e-6
    JtJ, Jte, cost = _normal_equations(X, cyl, None)
    for _ in range(max_iterations):
        A = JtJ + lam * np.diag(np.diag(JtJ))
        try:
            delta = np.linalg.solve(A, -Jte)
        except np.linalg.LinAlgError:
            break
        trial = _step(cyl, delta)
        JtJ_t, Jte_t, cost_t = _normal_equations(X, trial, None)
        if cost_t <= cost:
            cyl, JtJ, Jte = trial, JtJ_t, Jte_t
            converged = cost - cost_t <= 1e-7 * max(cost, 1e-30) or np.max(np.abs(delta)) < 1e-10
            cost = cost_t
            lam = max(lam / 10, 1e-12)
            if converged:
                break
        else:
            lam *= 10
            if lam > 1e6:
                break
    return cyl


def _subsample(X: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """About k random rows, in order (drawn with replacement, duplicates dropped: a full
    permutation of a 10M-point cloud would cost more than the fit stage it feeds)."""
    if len(X) <= k:
        return X
    return X[np.unique(rng.integers(0, len(X), k))]


AMBIGUOUS_SPREAD = 2.0  # PCA's largest / second variance under this: the axis is not clear


def initial_cylinder(
    X: np.ndarray,
    rng: np.random.Generator,
    *,
    init_direction: np.ndarray | None = None,
    mlesac_points: int = 200_000,
    irls_points: int = 60_000,
    n_hypotheses: int = 200,
    score_points: int = 4000,
) -> tuple[Cylinder, float]:
    """PCA → MLESAC → robust least squares on subsamples: (cylinder, σ in metres).

    `init_direction` replaces the PCA axis (segments of a curved tunnel are too short for PCA
    to find their axis)."""
    n = len(X)
    if n < 20:
        raise InvalidInput(f"a cylinder needs at least 20 points, got {n}", field="file")
    if init_direction is None:
        centroid, d0, spread = pca_axis(X, rng)
        starts = [d0]
        if spread < AMBIGUOUS_SPREAD:
            # a section not much longer than the tunnel is wide (or seen unevenly around, as
            # a ring rig's stereo sees it): the largest spread may run across the tunnel, so
            # every principal direction is tried and the tightest fit (least σ) kept
            D = np.asarray(_subsample(X, 200_000, rng), dtype=np.float64) - centroid
            _, evecs = np.linalg.eigh(D.T @ D / len(D))
            starts = [canonical_direction(evecs[:, k]) for k in (2, 1, 0)]
    else:
        centroid = np.asarray(_subsample(X, 50_000, rng), dtype=np.float64).mean(axis=0)
        starts = [canonical_direction(init_direction)]
    fits = []
    for d0 in starts:
        cyl = mlesac(
            _subsample(X, mlesac_points, rng),
            centroid,
            d0,
            rng,
            n_hypotheses=n_hypotheses,
            score_points=score_points,
        )
        fits.append(irls(_subsample(X, irls_points, rng), cyl))
    # a start across the tunnel may end with no point near it (σ NaN), or hugging a small
    # patch with a tiny σ (a 0.4 m cylinder at σ 6 mm on the demo's dense cloud): keep the
    # fit that most points support within one band for all (3 × the geometric mean of the
    # fits' σ, on one sample): neither the tightest fit nor the one with the widest own band
    finite = [fit for fit in fits if math.isfinite(fit[1]) and fit[1] > 0]
    if not finite:
        raise InvalidInput("too few points lie on any cylinder", field="file")
    if len(finite) == 1:
        return finite[0]
    band = 3.0 * math.exp(float(np.mean(np.log([sg for _, sg in finite]))))
    S = _subsample(X, irls_points, rng)
    support = [int(np.count_nonzero(np.abs(residuals(S, c)) < band)) for c, _ in finite]
    return finite[int(np.argmax(support))]


def refine_cylinder(
    X: np.ndarray,
    cyl: Cylinder,
    sigma: float,
    rng: np.random.Generator,
    *,
    lm_points: int = 600_000,
    inlier_sigmas: float = 3.0,
) -> CylinderFit:
    """Levenberg–Marquardt on the true point-to-cylinder distance over the inliers
    (|residual| < `inlier_sigmas`·σ) of up to `lm_points` points, then the statistics."""
    n = len(X)
    threshold = inlier_sigmas * sigma
    big = _subsample(X, lm_points, rng)
    inl = big[np.abs(residuals(big, cyl)) < threshold]
    if len(inl) < 10:
        raise InvalidInput("too few points lie on any cylinder", field="file")
    cyl = levenberg_marquardt(inl, recentre(cyl, inl))
    e = residuals(X, cyl)
    mask = np.abs(e) < threshold
    n_in = int(np.count_nonzero(mask))
    e_in = e[mask]
    sigma_final = max(mad_sigma(e_in), 1e-9) if n_in else sigma
    rms = float(np.sqrt(np.mean(e_in**2))) if n_in else float("nan")
    d = canonical_direction(cyl.direction)
    s_in = (np.asarray(X[mask], dtype=np.float64) @ d) - cyl.point @ d
    cyl = Cylinder(cyl.point, d, abs(cyl.radius))
    return CylinderFit(
        cylinder=cyl,
        sigma=sigma_final,
        rms=rms,
        n_points=n,
        n_inliers=n_in,
        inlier_threshold=threshold,
        chainage_min=float(s_in.min()) if n_in else 0.0,
        chainage_max=float(s_in.max()) if n_in else 0.0,
    )


def fit_cylinder(
    X: np.ndarray,
    rng: np.random.Generator,
    *,
    init_direction: np.ndarray | None = None,
    n_hypotheses: int = 200,
    score_points: int = 4000,
    lm_points: int = 600_000,
) -> CylinderFit:
    """PCA → MLESAC → robust least squares → Levenberg–Marquardt, for X (n, 3) local metres.

    Each robust stage looks at a random subsample (it only needs to land in the basin of the
    optimum); the final LM uses up to `lm_points` inliers."""
    cyl, sigma = initial_cylinder(
        X, rng, init_direction=init_direction, n_hypotheses=n_hypotheses, score_points=score_points
    )
    return refine_cylinder(X, cyl, sigma, rng, lm_points=lm_points)
