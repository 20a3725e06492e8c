"""d_pnp as a function of the focal length scale over a range (paper 001 Fig. 14).

The curve an operator looks at to see whether the search range of Algorithm 1 holds one clear
minimum: the objective of the ternary search, d_pnp (eq. 15) with the pose from PnP ITERATIVE at
fx = fy = f·h1, evaluated on an even grid of f.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.geometry.errors import GeometryError
from services.geometry.focal import d_pnp_curve

MIN_POINTS = 2
MAX_POINTS = 400
MAX_FOCAL_SCALE = 100.0


@dataclass(frozen=True)
class FocalScan:
    """d_pnp at each focal scale of an even grid over [f_min, f_max]."""

    focal_scales: np.ndarray  # (n,) dimensionless f = fx / height, increasing
    d_pnp: np.ndarray  # (n,) px, eq. 15 at each focal scale
    f_min: float
    f_max: float

    @property
    def best_index(self) -> int:
        """Index of the grid point with the lowest d_pnp."""
        return int(np.argmin(self.d_pnp))


def check_scan_range(f_min: float, f_max: float, n: int) -> tuple[float, float, int]:
    """The validated (f_min, f_max, n); GeometryError naming the field otherwise."""
    try:
        lo, hi = float(f_min), float(f_max)
    except (TypeError, ValueError) as exc:
        raise GeometryError(f"f_min and f_max must be numbers: {exc}", field="f_min") from exc
    if not np.isfinite(lo) or not 0.0 < lo <= MAX_FOCAL_SCALE:
        raise GeometryError(
            f"f_min must be positive, finite and at most {MAX_FOCAL_SCALE:g}, got {f_min!r}",
            field="f_min",
        )
    if not np.isfinite(hi) or not 0.0 < hi <= MAX_FOCAL_SCALE:
        raise GeometryError(
            f"f_max must be positive, finite and at most {MAX_FOCAL_SCALE:g}, got {f_max!r}",
            field="f_max",
        )
    if lo >= hi:
        # The same field as the calibration names for the same mistake (services/registration).
        raise GeometryError(f"f_min ({lo:g}) must be below f_max ({hi:g})", field="f_min")
    if isinstance(n, bool) or int(n) != n or not MIN_POINTS <= n <= MAX_POINTS:
        raise GeometryError(
            f"n must be an integer in [{MIN_POINTS}, {MAX_POINTS}], got {n!r}", field="n"
        )
    return lo, hi, int(n)


def focal_scan(
    points_world: np.ndarray,
    points_image: np.ndarray,
    width: int,
    height: int,
    *,
    f_min: float = 0.4,
    f_max: float = 4.0,
    n: int = 60,
) -> FocalScan:
    """d_pnp (eq. 15, px) at n focal scales evenly spaced over [f_min, f_max], both included.

    points_world (m, 3) metres (WCS), points_image (m, 2) px of a width × height image, m ≥ 4.
    At every f the pose is re-solved by PnP ITERATIVE, as in Algorithm 1, so the curve is the
    ternary search's objective (its trace points lie on it). Raises GeometryError naming
    "f_min", "f_max", "n" or "keypoints" for bad input.
    """
    lo, hi, count = check_scan_range(f_min, f_max, n)
    scales = np.linspace(lo, hi, count)
    values = d_pnp_curve(points_world, points_image, width, height, scales)
    return FocalScan(focal_scales=scales, d_pnp=values, f_min=lo, f_max=hi)
