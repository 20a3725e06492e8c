"""World points projected into a registered camera's image (pins drawn on photos).

A registered camera ``x_cam = R·X + t`` with intrinsics ``K`` sees a world point ``X`` at the
pixel ``(fx·x/z + cx, fy·y/z + cy)`` of ``x_cam = (x, y, z)`` (DESIGN §4: origin at the
top-left pixel corner, x right, y down) when ``z > 0``; a point with ``z ≤ 0`` is behind the
camera (or on its centre's plane) and has no pixel. This is the inverse of
:func:`services.geometry.rays.pixel_ray`: a pin cast from a pixel projects back onto it.

"In the image" is ``[0, width] × [0, height]`` widened by ``BORDER_TOLERANCE_PX``: a pin cast
from the border pixel (0, 0) comes back as, say, y = −1.1e-13 after the round trip through the
pose, and how far off depends on the CPU's floating-point paths (issue 13 §4), so an exact
comparison at the border would call the pin outside on some machines and inside on others.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from services.geometry.errors import GeometryError

FloatArray = NDArray[np.float64]

MIN_DEPTH = 1e-9  # metres along the optical axis: nearer (or behind) has no pixel
# Pixels: far above a round trip's rounding (~1e-13 px at 1e3 px), far below anything visible.
BORDER_TOLERANCE_PX = 1e-6


@dataclass(frozen=True)
class Reprojection:
    """One point in the image: ``x``, ``y`` pixels (``None`` behind the camera), ``depth``
    metres along the optical axis (negative behind), ``in_front`` (depth > 0) and
    ``in_image`` (in front and inside ``[0, width] × [0, height]``, give or take
    ``BORDER_TOLERANCE_PX``)."""

    x: float | None
    y: float | None
    depth: float
    in_front: bool
    in_image: bool


def project_points(
    K: ArrayLike,
    R_cam_from_world: ArrayLike,
    t_cam_from_world: ArrayLike,
    points_world: ArrayLike,
    width: float,
    height: float,
) -> list[Reprojection]:
    """Project world points ``(n, 3)`` (or one ``(3,)``) through ``K`` (3, 3) and the pose
    ``x_cam = R·X + t``; the image is ``width × height`` pixels."""
    K = np.asarray(K, dtype=np.float64)
    R = np.asarray(R_cam_from_world, dtype=np.float64).reshape(3, 3)
    t = np.asarray(t_cam_from_world, dtype=np.float64).reshape(3)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise GeometryError("K must be a finite 3×3 matrix with fx, fy > 0", field="K")
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise GeometryError("the pose must be finite", field="R_cam_from_world")
    X = np.asarray(points_world, dtype=np.float64)
    if X.ndim == 1:
        X = X.reshape(1, 3)
    if X.ndim != 2 or X.shape[1] != 3 or not np.all(np.isfinite(X)):
        raise GeometryError("points must be finite, shape (n, 3)", field="points")
    cam = X @ R.T + t
    out: list[Reprojection] = []
    for xc, yc, zc in cam:
        depth = float(zc)
        if not depth > MIN_DEPTH:
            out.append(Reprojection(None, None, depth, False, False))
            continue
        u = float(K[0, 0] * xc / zc + K[0, 1] * yc / zc + K[0, 2])
        v = float(K[1, 1] * yc / zc + K[1, 2])
        out.append(Reprojection(u, v, depth, True, in_image(u, v, width, height)))
    return out


def in_image(x: float, y: float, width: float, height: float) -> bool:
    """Whether pixel ``(x, y)`` lies in the ``width × height`` image, borders included, give
    or take ``BORDER_TOLERANCE_PX`` (see the module's docstring)."""
    tol = BORDER_TOLERANCE_PX
    return -tol <= x <= float(width) + tol and -tol <= y <= float(height) + tol


__all__ = ["BORDER_TOLERANCE_PX", "MIN_DEPTH", "Reprojection", "in_image", "project_points"]
