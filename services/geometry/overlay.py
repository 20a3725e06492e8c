"""The overlay rectangle: where a registered photo is shown in the 3D scene (paper 001 eqs. 5–14).

Every pixel ``q = (u, v, 1)`` back-projects to the line ``p(λ) = a·λ − b`` with
``a = Rᵀ·K⁻¹·q`` and ``−b = −Rᵀ·t`` the camera centre (eqs. 5–8). The photo is shown on a
rectangle perpendicular to the optical axis at distance ``h3`` from the centre, whose corners lie
on the four image-corner lines, so that seen from the camera centre it covers exactly the photo.
Its axes are the camera's axes (eqs. 12–14).

For a centred principal point, the paper's construction applies verbatim:
``k = w2 / ‖â00 − âw0‖`` (eq. 9), ``h3 = sqrt(‖k·â00‖² − (d/2)²)`` with ``d = sqrt(w2² + h2²)``
(eq. 10) and centre ``u = −b + h3·âcc`` (eq. 11) — see :func:`paper_overlay_parameters`.
:func:`overlay_rectangle` builds the same rectangle directly in camera coordinates (the corner
of pixel ``(x, y)`` is ``h3·K⁻¹·(x, y, 1)``), which stays right when the principal point is off
centre: the plane is still perpendicular to the optical axis at ``h3``, but its centre (the mean
of the four corners) lies on the ray of pixel ``(w/2, h/2)``, not on the optical axis, and
eq. 11 would put it off the plane.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from services.geometry.camera import camera_center
from services.geometry.errors import GeometryError

FloatArray = NDArray[np.float64]

_ORTHONORMAL_TOL = 1e-6


@dataclass(frozen=True, eq=False)
class OverlayRect:
    """The photo's rectangle in world coordinates.

    ``center`` (3,) metres; ``R_world_from_overlay`` (3, 3) equals ``R_world_from_cam``
    (columns: the camera's x right, y down, z forward axes in the world, eqs. 12–14);
    ``width``, ``height`` metres (aspect ``w1/h1`` for square pixels); ``distance`` = h3, metres
    along the optical axis from the camera centre to the plane; ``corners`` (4, 3) world points
    of the pixel corners (0, 0), (w, 0), (w, h), (0, h): top-left, top-right, bottom-right,
    bottom-left.
    """

    center: FloatArray
    R_world_from_overlay: FloatArray
    width: float
    height: float
    distance: float
    corners: FloatArray


def _camera(
    K: ArrayLike, R_cam_from_world: ArrayLike, t_cam_from_world: ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Validated ``(K, R, t)``."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise GeometryError("K must be a finite 3×3 matrix", field="K")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], (0.0, 0.0, 1.0)):
        raise GeometryError("K must have fx, fy > 0 and last row (0, 0, 1)", field="K")
    R = np.asarray(R_cam_from_world, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise GeometryError(
            "R_cam_from_world must be a finite 3×3 matrix", field="R_cam_from_world"
        )
    if np.max(np.abs(R.T @ R - np.eye(3))) > _ORTHONORMAL_TOL or np.linalg.det(R) <= 0:
        raise GeometryError("R_cam_from_world must be a proper rotation", field="R_cam_from_world")
    t = np.asarray(t_cam_from_world, dtype=np.float64).reshape(-1)
    if t.shape != (3,) or not np.all(np.isfinite(t)):
        raise GeometryError("t_cam_from_world must be 3 finite numbers", field="t_cam_from_world")
    return K, R, t


def _image_size(width_px: float, height_px: float) -> tuple[float, float]:
    for name, v in (("width_px", width_px), ("height_px", height_px)):
        if isinstance(v, bool) or not isinstance(v, numbers.Real):
            raise GeometryError(f"{name} must be a number", field=name)
        if not (math.isfinite(v) and v > 0):
            raise GeometryError(f"{name} must be a positive number", field=name)
    return float(width_px), float(height_px)


def _image_corners(width_px: float, height_px: float) -> FloatArray:
    """Pixel corners (4, 2): top-left, top-right, bottom-right, bottom-left."""
    return np.array([[0.0, 0.0], [width_px, 0.0], [width_px, height_px], [0.0, height_px]])


def _pixel_rays(K: FloatArray, R: FloatArray, points_image: FloatArray) -> FloatArray:
    """Directions ``a = Rᵀ·K⁻¹·q`` (n, 3) of pixels (n, 2), not normalised (eq. 7)."""
    q = np.column_stack([points_image, np.ones(len(points_image))])
    return np.linalg.solve(K, q.T).T @ R  # (Rᵀ·K⁻¹·q)ᵀ = (K⁻¹·q)ᵀ·R


def _positive(value: float, field: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise GeometryError(f"{field} must be a number", field=field)
    if not (math.isfinite(value) and value > 0):
        raise GeometryError(f"{field} must be positive and finite", field=field)
    return float(value)


def overlay_rectangle(
    K: ArrayLike,
    R_cam_from_world: ArrayLike,
    t_cam_from_world: ArrayLike,
    width_px: float,
    height_px: float,
    *,
    overlay_width: float | None = None,
    depth: float | None = None,
) -> OverlayRect:
    """The rectangle that shows a ``width_px × height_px`` photo exactly where it was taken.

    ``K`` (3, 3) pixels; ``R_cam_from_world`` (3, 3), ``t_cam_from_world`` (3,) metres
    (x_cam = R·X + t). Give exactly one of ``overlay_width`` (w2, metres: the rectangle's width,
    eq. 9) or ``depth`` (metres along the optical axis: h3, e.g. the median depth of the inlier
    keypoints); ``GeometryError(field="overlay_width")`` otherwise.
    """
    K, R, t = _camera(K, R_cam_from_world, t_cam_from_world)
    w1, h1 = _image_size(width_px, height_px)
    if (overlay_width is None) == (depth is None):
        raise GeometryError("give exactly one of overlay_width or depth", field="overlay_width")
    fx, fy = K[0, 0], K[1, 1]
    if overlay_width is not None:
        w2 = _positive(overlay_width, "overlay_width")
        h3 = w2 * fx / w1  # the corner rays spread w1/fx per metre of depth (eqs. 9–10)
    else:
        h3 = _positive(depth, "depth")  # type: ignore[arg-type]
        w2 = h3 * w1 / fx
    h2 = h3 * h1 / fy  # = w2·h1/w1 for square pixels: the paper's w1/h1 = w2/h2

    R_world_from_cam = R.T
    center_cam = camera_center(R, t)  # −b = −Rᵀt (eq. 7)
    pixels = np.vstack([_image_corners(w1, h1), [[w1 / 2.0, h1 / 2.0]]])
    q = np.column_stack([pixels, np.ones(len(pixels))])
    on_plane_cam = h3 * np.linalg.solve(K, q.T).T  # points of depth h3 on each pixel's ray
    on_plane_world = on_plane_cam @ R_world_from_cam.T + center_cam
    corners = on_plane_world[:4]
    # The pixel-centre ray meets the plane at the mean of the corners (the plane is affine in
    # pixels), which for a centred principal point is eq. 11: u = −b + h3·âcc.
    center = on_plane_world[4]
    return OverlayRect(
        center=center,
        R_world_from_overlay=R_world_from_cam.copy(),
        width=float(w2),
        height=float(h2),
        distance=float(h3),
        corners=corners,
    )


def paper_overlay_parameters(
    K: ArrayLike,
    R_cam_from_world: ArrayLike,
    t_cam_from_world: ArrayLike,
    width_px: float,
    height_px: float,
    overlay_width: float,
) -> dict[str, FloatArray | float]:
    """Paper 001 eqs. 9–14 verbatim, for a centred principal point (the paper's setting).

    Returns ``k`` (eq. 9), ``h3`` (eq. 10), ``u`` (3,) the rectangle centre (eq. 11) and
    ``theta_x``, ``theta_y``, ``theta_z`` (3,) its axes (eqs. 12–14). Kept as the reference that
    :func:`overlay_rectangle` is checked against; raises ``GeometryError(field="K")`` when the
    principal point is not the image centre, where these equations do not hold.
    """
    K, R, t = _camera(K, R_cam_from_world, t_cam_from_world)
    w1, h1 = _image_size(width_px, height_px)
    w2 = _positive(overlay_width, "overlay_width")
    if not np.allclose(K[:2, 2], (w1 / 2.0, h1 / 2.0), rtol=0.0, atol=1e-9 * max(w1, h1)):
        raise GeometryError("the paper's eqs. 9–11 need a centred principal point", field="K")
    h2 = w2 * h1 / w1
    minus_b = camera_center(R, t)  # −b (eq. 7)
    a = _pixel_rays(K, R, np.array([[0.0, 0.0], [w1, 0.0], [0.0, h1], [w1 / 2.0, h1 / 2.0]]))
    a_hat = a / np.linalg.norm(a, axis=1, keepdims=True)
    a00, aw0, a0h, acc = a_hat
    k = w2 / float(np.linalg.norm(a00 - aw0))  # eq. 9
    d = math.hypot(w2, h2)
    h3 = math.sqrt(float(np.linalg.norm(k * a00)) ** 2 - (d / 2.0) ** 2)  # eq. 10
    u = minus_b + h3 * acc  # eq. 11
    theta_x = (aw0 - a00) / np.linalg.norm(aw0 - a00)  # eq. 12
    theta_y = (a0h - a00) / np.linalg.norm(a0h - a00)  # eq. 13
    theta_z = acc  # eq. 14
    return {"k": k, "h3": h3, "u": u, "theta_x": theta_x, "theta_y": theta_y, "theta_z": theta_z}


def overlay_points(
    K: ArrayLike,
    R_cam_from_world: ArrayLike,
    t_cam_from_world: ArrayLike,
    overlay: OverlayRect,
    points_image: ArrayLike,
) -> FloatArray:
    """Photo pixels (n, 2) mapped onto the overlay rectangle's plane → world points (n, 3).

    Each pixel's ray from the camera centre (eqs. 5–8) is intersected with the overlay plane
    (through ``overlay.center``, normal ``overlay.R_world_from_overlay[:, 2]``). These are the
    invisible children of the paper's rectangle used for d_av (eq. 19). Points outside the
    image are allowed (the plane extends beyond the rectangle).
    """
    K, R, t = _camera(K, R_cam_from_world, t_cam_from_world)
    try:
        q = np.asarray(points_image, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise GeometryError("points_image must be numeric", field="points_image") from exc
    if q.ndim != 2 or q.shape[1] != 2 or not np.all(np.isfinite(q)):
        raise GeometryError("points_image must have shape (n, 2) and be finite", "points_image")
    center_cam = camera_center(R, t)
    normal = np.asarray(overlay.R_world_from_overlay, dtype=np.float64)[:, 2]
    a = _pixel_rays(K, R, q)
    denom = a @ normal
    numer = float(normal @ (np.asarray(overlay.center, dtype=np.float64) - center_cam))
    if numer <= 0:
        raise GeometryError("the camera is behind the overlay plane", field="overlay")
    if np.any(denom <= 1e-12 * np.linalg.norm(a, axis=1)):
        raise GeometryError("a pixel ray does not meet the overlay plane", field="points_image")
    lam = numer / denom
    return center_cam + lam[:, None] * a  # eq. 8 at the plane's λ
