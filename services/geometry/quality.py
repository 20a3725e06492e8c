"""Registration quality seen from a viewer camera: d_av, δx%, δy% (paper 001 eqs. 19–21).

The viewer is the VR camera (pose + vertical field of view + viewport). Both the model
keypoints and the overlay's keypoints (the photo keypoints mapped onto the overlay rectangle,
see ``overlay.overlay_points``) are projected into its viewport; at the teleport pose they
differ by the PnP residual only, elsewhere parallax separates them (paper §5.3).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from services.geometry.errors import GeometryError

FloatArray = NDArray[np.float64]

_ORTHONORMAL_TOL = 1e-6


def _points3(value: ArrayLike, field: str) -> FloatArray:
    try:
        p = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise GeometryError(f"{field} must be numeric", field=field) from exc
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0 or not np.all(np.isfinite(p)):
        raise GeometryError(f"{field} must have shape (n, 3), n ≥ 1, finite", field=field)
    return p


def _real(value: Any, field: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise GeometryError(f"{field} must be a number", field=field)
    v = float(value)
    if not math.isfinite(v):
        raise GeometryError(f"{field} must be finite", field=field)
    return v


def viewer_intrinsics(
    vertical_fov_deg: float, viewport_width: float, viewport_height: float
) -> FloatArray:
    """K (3, 3) of a viewer: fx = fy = (h/2) / tan(vfov/2), principal point at the centre."""
    fov = _real(vertical_fov_deg, "viewer.vertical_fov_deg")
    if not 0.0 < fov < 180.0:
        raise GeometryError("vertical_fov_deg must be in (0, 180)", "viewer.vertical_fov_deg")
    w = _real(viewport_width, "viewer.viewport.width")
    h = _real(viewport_height, "viewer.viewport.height")
    if w <= 0:
        raise GeometryError("viewport width must be positive", field="viewer.viewport.width")
    if h <= 0:
        raise GeometryError("viewport height must be positive", field="viewer.viewport.height")
    f = (h / 2.0) / math.tan(math.radians(fov) / 2.0)
    return np.array([[f, 0.0, w / 2.0], [0.0, f, h / 2.0], [0.0, 0.0, 1.0]])


def viewer_quality(
    points_model_world: ArrayLike,
    points_overlay_world: ArrayLike,
    R_world_from_viewer: ArrayLike,
    viewer_center: ArrayLike,
    vertical_fov_deg: float,
    viewport_width: float,
    viewport_height: float,
    names: Sequence[str] | None = None,
) -> dict[str, Any]:
    """d_av (eq. 19, px), dx_pct (eq. 20), dy_pct (eq. 21) seen by a viewer camera.

    ``points_model_world`` (n, 3) model keypoints and ``points_overlay_world`` (n, 3) the same
    keypoints on the overlay rectangle, world metres; ``R_world_from_viewer`` (3, 3) in OpenCV
    axes (x right, y down, z forward); ``viewer_center`` (3,) metres; ``vertical_fov_deg`` in
    (0, 180); viewport in pixels. Viewport pixels have their origin at the top-left corner,
    y down. A pair with either point on or behind the viewer's image plane is ``visible: False``
    and left out of the means (its pixels are ``None``); points off the viewport but in front
    still count, as Unity's WorldToScreenPoint reports them. ``GeometryError(field="viewer")``
    when no pair is visible.
    """
    model = _points3(points_model_world, "points_model_world")
    on_overlay = _points3(points_overlay_world, "points_overlay_world")
    if model.shape != on_overlay.shape:
        raise GeometryError(
            "model and overlay points must have the same count", field="points_overlay_world"
        )
    if names is not None and len(names) != len(model):
        raise GeometryError("names must have one entry per point", field="names")
    try:
        R = np.asarray(R_world_from_viewer, dtype=np.float64)
        C = np.asarray(viewer_center, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise GeometryError("viewer pose must be numeric", field="viewer") from exc
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise GeometryError("viewer rotation must be a finite 3×3 matrix", "viewer.rotation")
    if np.max(np.abs(R.T @ R - np.eye(3))) > _ORTHONORMAL_TOL or np.linalg.det(R) <= 0:
        raise GeometryError("viewer rotation must be a proper rotation", "viewer.rotation")
    if C.shape != (3,) or not np.all(np.isfinite(C)):
        raise GeometryError("viewer position must be 3 finite numbers", "viewer.position")
    K = viewer_intrinsics(vertical_fov_deg, viewport_width, viewport_height)
    w, h = K[0, 2] * 2.0, K[1, 2] * 2.0

    def project(X: FloatArray) -> tuple[FloatArray, FloatArray]:
        x_cam = (X - C) @ R  # R_viewer_from_world·(X − C), row-wise
        z = x_cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (x_cam @ K.T)[:, :2] / z[:, None]
        return uv, z

    q_model, z_model = project(model)
    q_overlay, z_overlay = project(on_overlay)
    visible = (z_model > 0) & (z_overlay > 0)
    if not np.any(visible):
        raise GeometryError("no keypoint is in front of the viewer", field="viewer")
    diff = q_overlay[visible] - q_model[visible]  # η(q_AV) − η(q_M)
    d_av = float(np.mean(np.linalg.norm(diff, axis=1)))  # eq. 19
    dx_pct = float(np.mean(np.abs(diff[:, 0])) / w * 100.0)  # eq. 20
    dy_pct = float(np.mean(np.abs(diff[:, 1])) / h * 100.0)  # eq. 21

    def pixel(q: FloatArray, z: float) -> dict[str, float] | None:
        return {"x": float(q[0]), "y": float(q[1])} if z > 0 else None

    points = [
        {
            "name": None if names is None else names[i],
            "model": pixel(q_model[i], z_model[i]),
            "overlay": pixel(q_overlay[i], z_overlay[i]),
            "visible": bool(visible[i]),
        }
        for i in range(len(model))
    ]
    return {
        "d_av": d_av,
        "dx_pct": dx_pct,
        "dy_pct": dy_pct,
        "n_visible": int(np.count_nonzero(visible)),
        "points": points,
    }
