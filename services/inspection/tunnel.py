"""A tunnel's axis: one straight cylinder, or chained straight segments for curved tunnels,
and the cylindrical coordinates of every point (paper 000 §Primitive Fitting: "all points
are then remapped into cylindrical coordinates to form a 2D cylindrical image").

Conventions (API contract, issue 7):
- chainage: metres along the axis from `axis_point` (the axis point at the low end of the
  cloud), growing along `axis_direction`; on a chained axis, the segments' lengths add up;
- angle: degrees in [0, 360) from the crown (the direction around the axis closest to world
  +z), growing clockwise when looking along the axis direction (towards the crown's right,
  d × crown);
- deviation: distance from the axis − radius, millimetres; positive outward (a spall: lining
  missing), negative inward (a bulge or a deposit).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from services.errors import InvalidInput
from services.inspection.cylinder import (
    Cylinder,
    CylinderFit,
    basis,
    fit_cylinder,
    initial_cylinder,
    mad_sigma,
    refine_cylinder,
    residuals,
)

AXIS_MODES = ("auto", "straight", "piecewise")
# points per block of `coordinates`: its float64 temporaries (about 120 bytes a point) stay
# near 30 MB whatever the cloud (issue 17: the streamed fit's 2 M-point sample)
COORD_CHUNK = 1 << 18
_Z = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class Segment:
    fit: CylinderFit
    start: np.ndarray  # (3,) axis point at the segment's first chainage (local metres)
    end: np.ndarray  # (3,) axis point at its last chainage
    chainage_start: float
    gap: float  # metres between the previous segment's end and this start (0 for the first)

    @property
    def direction(self) -> np.ndarray:
        return self.fit.cylinder.direction

    @property
    def length(self) -> float:
        return float((self.end - self.start) @ self.direction)


@dataclass(frozen=True)
class TunnelFit:
    mode: str  # "straight" or "piecewise"
    segments: list[Segment]
    segment_length: float | None
    straightness_mm: float  # rms of the per-section axis offsets from one straight axis
    reference: Cylinder  # the straight fit the sections were cut along
    bounds: np.ndarray  # (k + 1,) section boundaries, chainage along `reference`

    @property
    def axis_point(self) -> np.ndarray:
        return self.segments[0].start

    @property
    def axis_direction(self) -> np.ndarray:
        if len(self.segments) == 1:
            return self.segments[0].direction
        chord = self.segments[-1].end - self.segments[0].start
        return chord / np.linalg.norm(chord)

    @property
    def n_points(self) -> int:
        return sum(s.fit.n_points for s in self.segments)

    @property
    def n_inliers(self) -> int:
        return sum(s.fit.n_inliers for s in self.segments)

    @property
    def radius(self) -> float:
        w = np.array([s.fit.n_inliers for s in self.segments], dtype=float)
        r = np.array([s.fit.cylinder.radius for s in self.segments])
        return float(r @ w / w.sum()) if w.sum() else float(r.mean())

    @property
    def rms(self) -> float:
        w = np.array([s.fit.n_inliers for s in self.segments], dtype=float)
        rms = np.array([s.fit.rms for s in self.segments])
        return float(math.sqrt((rms**2) @ w / w.sum())) if w.sum() else float("nan")

    @property
    def sigma(self) -> float:
        w = np.array([s.fit.n_inliers for s in self.segments], dtype=float)
        sig = np.array([s.fit.sigma for s in self.segments])
        return float(sig @ w / w.sum()) if w.sum() else float("nan")

    @property
    def length(self) -> float:
        last = self.segments[-1]
        return last.chainage_start + last.length


def _axis_at_plane(cyl: Cylinder, plane_point: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Where the cylinder's axis crosses the plane through plane_point with this normal."""
    t = float((plane_point - cyl.point) @ normal) / float(cyl.direction @ normal)
    return cyl.point + t * cyl.direction


def section_offsets(
    X: np.ndarray, cyl: Cylinder, section_length: float, rng: np.random.Generator
) -> np.ndarray:
    """Centre offset (metres, (k,)) of each cross-section `section_length` long from the
    straight axis: a robust circle fit (Kåsa, trimmed) in the plane ⟂ the axis, on a
    subsample of about 150k points."""
    sample = X if len(X) <= 150_000 else X[np.unique(rng.integers(0, len(X), 150_000))]
    Y = np.asarray(sample, dtype=np.float64) - cyl.point
    u, v = basis(cyl.direction)
    a, b, s = Y @ u, Y @ v, Y @ cyl.direction
    keep = np.abs(np.hypot(a, b) - cyl.radius) < 0.3 * cyl.radius
    a, b, s = a[keep], b[keep], s[keep]
    if len(s) < 100:
        return np.zeros(1)
    lo, hi = np.quantile(s, [1e-4, 1 - 1e-4])
    k = max(1, int(round((hi - lo) / section_length)))
    idx = np.clip(((s - lo) / max(hi - lo, 1e-9) * k).astype(np.int64), 0, k - 1)
    order = np.argsort(idx, kind="stable")
    starts = np.searchsorted(idx[order], np.arange(k + 1))
    offsets = np.zeros(k)
    for j in range(k):
        sel = order[starts[j] : starts[j + 1]]
        aa, bb = a[sel], b[sel]
        ca = cb = 0.0
        for _ in range(3):
            if len(aa) < 20:
                break
            A = np.stack([aa, bb, np.ones_like(aa)], axis=1)
            sol, *_ = np.linalg.lstsq(A, aa * aa + bb * bb, rcond=None)
            ca, cb = sol[0] / 2, sol[1] / 2
            r = math.sqrt(max(sol[2] + ca * ca + cb * cb, 0.0))
            e = np.hypot(aa - ca, bb - cb) - r
            good = np.abs(e) < 4 * max(mad_sigma(e), 1e-6)
            aa, bb = aa[good], bb[good]
        offsets[j] = math.hypot(ca, cb)
    return offsets


def _chain(fits: list[CylinderFit], bounds: np.ndarray, axis: Cylinder) -> list[Segment]:
    """Segments from per-section fits: each starts and ends where its axis crosses the
    section's boundary planes (⟂ the straight axis); the first starts at its inliers' low
    end, the last ends at their high end."""
    d = axis.direction
    segs: list[Segment] = []
    chainage = 0.0
    for i, f in enumerate(fits):
        cyl = f.cylinder
        if i == 0:
            start = cyl.point + f.chainage_min * cyl.direction
        else:
            start = _axis_at_plane(cyl, axis.point + bounds[i] * d, d)
        if i == len(fits) - 1:
            end = cyl.point + f.chainage_max * cyl.direction
        else:
            end = _axis_at_plane(cyl, axis.point + bounds[i + 1] * d, d)
        gap = float(np.linalg.norm(start - segs[-1].end)) if segs else 0.0
        seg = Segment(f, start, end, chainage, gap)
        segs.append(seg)
        chainage += seg.length
    return segs


def fit_tunnel(
    X: np.ndarray,
    rng: np.random.Generator,
    *,
    axis: str = "auto",
    segment_length_m: float = 10.0,
) -> TunnelFit:
    """Fit the tunnel's axis to X (n, 3) local metres.

    `axis`: "straight" (one cylinder), "piecewise" (chained segments about
    `segment_length_m` long, for curved tunnels) or "auto": piecewise when the cross-sections'
    centres stray from one straight axis by more than half the noise (rms), which would
    otherwise inflate the residual.
    """
    if axis not in AXIS_MODES:
        raise InvalidInput(f"axis must be one of {', '.join(AXIS_MODES)}", field="axis")
    if not segment_length_m > 0:
        raise InvalidInput("segment_length_m must be positive", field="segment_length_m")
    initial, sigma = initial_cylinder(X, rng)
    offsets = section_offsets(X, initial, segment_length_m, rng)
    straightness = float(np.sqrt(np.mean(offsets**2)))
    use_piecewise = len(offsets) > 2 and (
        axis == "piecewise" or (axis == "auto" and straightness > 0.5 * sigma)
    )
    if not use_piecewise:
        straight = refine_cylinder(X, initial, sigma, rng)
        segs = _chain([straight], np.array([0.0]), straight.cylinder)
        bounds = np.array([straight.chainage_min, straight.chainage_max])
        return TunnelFit("straight", segs, None, straightness * 1000, straight.cylinder, bounds)
    return _fit_piecewise(X, initial, segment_length_m, rng, straightness)


def _fit_piecewise(
    X: np.ndarray,
    axis: Cylinder,
    segment_length_m: float,
    rng: np.random.Generator,
    straightness: float,
) -> TunnelFit:
    d = axis.direction
    s = residuals_free_chainage(X, axis)
    lo, hi = np.quantile(s, [1e-5, 1 - 1e-5])
    k = max(1, int(round((hi - lo) / segment_length_m)))
    bounds = lo + (hi - lo) * np.arange(k + 1) / k
    order = np.argsort(s, kind="stable")
    s_sorted = s[order]
    margin = 0.05 * (hi - lo) / k
    fits: list[CylinderFit] = []
    direction = d
    for i in range(k):
        i0 = np.searchsorted(s_sorted, bounds[i] - (margin if i else np.inf))
        i1 = np.searchsorted(s_sorted, bounds[i + 1] + (margin if i < k - 1 else np.inf))
        part = X[np.sort(order[i0:i1])]
        if len(part) < 50:
            raise InvalidInput(
                f"section {i} of the tunnel holds only {len(part)} points; use a longer "
                "segment_length_m",
                field="segment_length_m",
            )
        f = fit_cylinder(part, rng, init_direction=direction, n_hypotheses=100, score_points=2000)
        fits.append(f)
        direction = f.cylinder.direction
    segs = _chain(fits, bounds, axis)
    return TunnelFit("piecewise", segs, (hi - lo) / k, straightness * 1000, axis, bounds)


def residuals_free_chainage(X: np.ndarray, cyl: Cylinder) -> np.ndarray:
    """Chainage (n,) of each point along a cylinder's axis from its axis point, metres."""
    out = np.empty(len(X))
    for i in range(0, len(X), COORD_CHUNK):
        out[i : i + COORD_CHUNK] = (
            np.asarray(X[i : i + COORD_CHUNK], dtype=np.float64) - cyl.point
        ) @ (cyl.direction)
    return out


def crown_and_right(direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The crown (unit, ⟂ d, closest to world +z) and the clockwise-90° direction d × crown.
    A vertical axis has no crown: world +y (projected) stands in for +z."""
    d = np.asarray(direction, dtype=float)
    up = _Z if abs(d @ _Z) < 0.999 else np.array([0.0, 1.0, 0.0])
    crown = up - (up @ d) * d
    crown /= np.linalg.norm(crown)
    return crown, np.cross(d, crown)


@dataclass
class Coordinates:
    chainage: np.ndarray  # (n,) float64 metres
    angle_deg: np.ndarray  # (n,) float32 [0, 360)
    deviation_mm: np.ndarray  # (n,) float32
    segment: np.ndarray  # (n,) int16


def coordinates(X: np.ndarray, fit: TunnelFit) -> Coordinates:
    """Chainage, angle from the crown and deviation of every point (blocks of COORD_CHUNK).

    Per segment, one 3 × 3 product gives a point's frame coordinates (along the axis d, along
    the crown c, along d × c): the chainage is the first plus the segment's start, the
    distance from the axis is the norm of the other two (they span the plane ⟂ d), the angle
    their atan2 (paper 000: the remap into cylindrical coordinates)."""
    n = len(X)
    out = Coordinates(
        np.empty(n), np.empty(n, np.float32), np.empty(n, np.float32), np.empty(n, np.int16)
    )
    frames = _SegmentFrames(fit)
    for i in range(0, n, COORD_CHUNK):
        # float64 columns: products of (n, 3) by 3 × 3 are slow in BLAS, columns are not
        cols = [np.asarray(X[i : i + COORD_CHUNK, j], dtype=np.float64) for j in range(3)]
        frames.fill(cols, out, i)
    return out


def coordinates_of_columns(cols: list[np.ndarray], fit: TunnelFit) -> Coordinates:
    """`coordinates` of one block given as its three float64 columns (local metres: a
    streamed range's chunk, which never builds the (n, 3) array); the same numbers."""
    n = len(cols[0])
    out = Coordinates(
        np.empty(n), np.empty(n, np.float32), np.empty(n, np.float32), np.empty(n, np.int16)
    )
    _SegmentFrames(fit).fill(cols, out, 0)
    return out


class _SegmentFrames:
    """Each segment's axis point, frame (rows d, crown, d × crown), radius and start
    chainage, and the bisector planes at the joints, for `coordinates`."""

    def __init__(self, fit: TunnelFit) -> None:
        segs = fit.segments
        self.fit = fit
        self.k = k = len(segs)
        self.P = P = np.array([s.fit.cylinder.point for s in segs])
        D = np.array([s.direction for s in segs])
        self.R = np.array([s.fit.cylinder.radius for s in segs])
        S = np.array([s.start for s in segs])
        C0 = np.array([s.chainage_start for s in segs])
        # rows d, crown, d × crown: orthonormal, so |q|² − (q·d)² = (q·c)² + (q·r)²
        self.frames = np.array(
            [np.stack([s.direction, *crown_and_right(s.direction)]) for s in segs]
        )
        self.start_chainage = C0 + np.einsum("ij,ij->i", P - S, D)  # chainage of P on each segment
        # Boundaries between consecutive segments: bisector planes through the joint.
        M = np.array([(segs[i].end + segs[i + 1].start) / 2 for i in range(k - 1)]).reshape(-1, 3)
        self.Nrm = np.array(
            [(D[i] + D[i + 1]) / np.linalg.norm(D[i] + D[i + 1]) for i in range(k - 1)]
        ).reshape(-1, 3)
        self.mn = np.einsum("ij,ij->i", M, self.Nrm)  # the joint planes: x·N = M·N

    def fill(self, cols: list[np.ndarray], out: Coordinates, i: int) -> None:
        """The coordinates of the block `cols` (three float64 columns) into out[i : i + m]."""
        k, P, R, frames, fit = self.k, self.P, self.R, self.frames, self.fit
        Nrm, mn = self.Nrm, self.mn
        m = len(cols[0])
        if k == 1:
            groups: list[tuple[int, Any]] = [(0, slice(0, m))]
            idx: Any = 0
        else:
            # the section along the reference axis, then the bisector planes at the joints
            rp, rd = fit.reference.point, fit.reference.direction
            s_ref = sum((cols[j] - rp[j]) * rd[j] for j in range(3))
            idx = np.searchsorted(fit.bounds[1:-1], s_ref, side="right")
            for _ in range(2):
                j = np.maximum(idx - 1, 0)
                below = (idx > 0) & (sum(cols[a] * Nrm[j, a] for a in range(3)) < mn[j])
                j = np.minimum(idx, k - 2)
                above = (idx < k - 1) & (sum(cols[a] * Nrm[j, a] for a in range(3)) >= mn[j])
                idx = idx - below + above
            order = np.argsort(idx.astype(np.int16), kind="stable")
            cuts = np.searchsorted(idx[order], np.arange(k + 1))
            groups = [(g, order[cuts[g] : cuts[g + 1]]) for g in range(k) if cuts[g + 1] > cuts[g]]
        dev = out.deviation_mm[i : i + m]
        chain = out.chainage[i : i + m]
        angle = out.angle_deg[i : i + m]
        for g, sel in groups:
            u = [cols[j][sel] - P[g, j] for j in range(3)]
            F = frames[g]
            along, across, right = (
                F[r, 0] * u[0] + F[r, 1] * u[1] + F[r, 2] * u[2] for r in range(3)
            )
            rho = np.sqrt(across * across + right * right)
            dev[sel] = (rho - R[g]) * 1000.0
            chain[sel] = along + self.start_chainage[g]
            a = np.arctan2(right, across)
            a *= 180.0 / math.pi
            a[a < 0] += 360.0
            angle[sel] = a
        out.segment[i : i + m] = idx
        angle[angle >= 360.0] = 0.0


def segment_stats(fit: TunnelFit, coords: Coordinates) -> tuple[np.ndarray, ...]:
    """Per segment: points, inliers and the inliers' sum of squared deviations (mm²); sums
    over chunks of a cloud add up to the whole cloud's (fit_summary's `stats`)."""
    k = len(fit.segments)
    thresholds = np.array([s.fit.inlier_threshold for s in fit.segments]) * 1000
    inl = np.abs(coords.deviation_mm) < thresholds[coords.segment]
    n_seg = np.bincount(coords.segment, minlength=k)
    n_in = np.bincount(coords.segment, weights=inl, minlength=k).astype(np.int64)
    dev = coords.deviation_mm.astype(np.float64)
    sq = np.bincount(coords.segment, weights=np.where(inl, dev * dev, 0.0), minlength=k)
    return n_seg, n_in, sq


def fit_summary(
    fit: TunnelFit,
    offset: np.ndarray,
    coords: Coordinates | None = None,
    *,
    stats: tuple[np.ndarray, ...] | None = None,
) -> dict:
    """The API's `fit` (WCS: the survey offset added back in float64). With `coords` (or
    their `segment_stats`, summed over chunks), the rms and inlier ratios count every point
    once, in the segment it was assigned to."""
    if coords is not None:
        stats = segment_stats(fit, coords)
    if stats is not None:
        n_seg, n_in, sq = stats
    else:
        n_seg = np.array([s.fit.n_points for s in fit.segments])
        n_in = np.array([s.fit.n_inliers for s in fit.segments])
        sq = np.array([(s.fit.rms * 1000) ** 2 * s.fit.n_inliers for s in fit.segments])

    def seg_dict(i: int, s: Segment) -> dict:
        return {
            "index": i,
            "chainage_start_m": s.chainage_start,
            "chainage_end_m": s.chainage_start + s.length,
            "axis_point": (s.start + offset).tolist(),
            "axis_direction": s.direction.tolist(),
            "radius": s.fit.cylinder.radius,
            "rms_mm": math.sqrt(sq[i] / n_in[i]) if n_in[i] else None,
            "inlier_ratio": float(n_in[i] / n_seg[i]) if n_seg[i] else 0.0,
            "noise_mm": s.fit.sigma * 1000,
            "n_points": int(n_seg[i]),
            "n_inliers": int(n_in[i]),
            "gap_mm": s.gap * 1000,
        }

    total, total_in = int(n_seg.sum()), int(n_in.sum())
    radii = np.array([s.fit.cylinder.radius for s in fit.segments])
    return {
        "mode": fit.mode,
        "axis_point": (fit.axis_point + offset).tolist(),
        "axis_direction": fit.axis_direction.tolist(),
        "radius": float(radii @ n_in / total_in) if total_in else float(radii.mean()),
        "rms_mm": math.sqrt(sq.sum() / total_in) if total_in else None,
        "inlier_ratio": total_in / total if total else 0.0,
        "noise_mm": fit.sigma * 1000,
        "length_m": fit.length,
        "n_points": total,
        "n_inliers": total_in,
        "segment_length_m": fit.segment_length,
        "straightness_mm": fit.straightness_mm,
        "segments": [seg_dict(i, s) for i, s in enumerate(fit.segments)],
    }


def _cyl_dict(c: Cylinder) -> dict:
    return {"point": c.point.tolist(), "direction": c.direction.tolist(), "radius": c.radius}


def _cyl(d: dict) -> Cylinder:
    return Cylinder(np.asarray(d["point"], float), np.asarray(d["direction"], float), d["radius"])


def fit_to_dict(fit: TunnelFit) -> dict:
    """The fit as JSON-able numbers (a streamed cloud's range jobs get it from the database);
    floats round-trip exactly through JSON (shortest repr), so `fit_from_dict` gives the same
    coordinates."""
    return {
        "mode": fit.mode,
        "segment_length": fit.segment_length,
        "straightness_mm": fit.straightness_mm,
        "reference": _cyl_dict(fit.reference),
        "bounds": np.asarray(fit.bounds, float).tolist(),
        "segments": [
            {
                "cylinder": _cyl_dict(s.fit.cylinder),
                "sigma": s.fit.sigma,
                "rms": s.fit.rms,
                "n_points": int(s.fit.n_points),
                "n_inliers": int(s.fit.n_inliers),
                "inlier_threshold": s.fit.inlier_threshold,
                "chainage_min": s.fit.chainage_min,
                "chainage_max": s.fit.chainage_max,
                "start": s.start.tolist(),
                "end": s.end.tolist(),
                "chainage_start": s.chainage_start,
                "gap": s.gap,
            }
            for s in fit.segments
        ],
    }


def fit_from_dict(d: dict) -> TunnelFit:
    segments = [
        Segment(
            fit=CylinderFit(
                cylinder=_cyl(s["cylinder"]),
                sigma=float(s["sigma"]),
                rms=float(s["rms"]),
                n_points=int(s["n_points"]),
                n_inliers=int(s["n_inliers"]),
                inlier_threshold=float(s["inlier_threshold"]),
                chainage_min=float(s["chainage_min"]),
                chainage_max=float(s["chainage_max"]),
            ),
            start=np.asarray(s["start"], float),
            end=np.asarray(s["end"], float),
            chainage_start=float(s["chainage_start"]),
            gap=float(s["gap"]),
        )
        for s in d["segments"]
    ]
    return TunnelFit(
        mode=d["mode"],
        segments=segments,
        segment_length=d["segment_length"],
        straightness_mm=float(d["straightness_mm"]),
        reference=_cyl(d["reference"]),
        bounds=np.asarray(d["bounds"], float),
    )


__all__ = [
    "AXIS_MODES",
    "Coordinates",
    "Segment",
    "TunnelFit",
    "coordinates",
    "crown_and_right",
    "fit_from_dict",
    "fit_summary",
    "fit_to_dict",
    "fit_tunnel",
    "residuals",
    "segment_stats",
]
