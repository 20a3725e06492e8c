"""Viewpoints as BCF keeps them: a camera centre, a view direction, an up vector, a vertical
field of view and an aspect ratio (BCF 3.0 PerspectiveCamera, WCS z up, metres), and their
conversions to OpenCV rotations and client frames (DESIGN §4)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from services.geometry.errors import GeometryError
from services.geometry.frames import FRAMES, GLTF_FROM_WORLD, AxisMapping

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Viewpoint:
    """``position`` (3,) camera centre, ``direction`` (3,) unit view direction, ``up`` (3,)
    unit, orthogonal to it (image up), all WCS; ``vertical_fov_deg`` degrees;
    ``aspect_ratio`` = width / height of the view."""

    position: FloatArray
    direction: FloatArray
    up: FloatArray
    vertical_fov_deg: float
    aspect_ratio: float

    def to_dict(self) -> dict[str, object]:
        return {
            "position": [float(v) for v in self.position],
            "direction": [float(v) for v in self.direction],
            "up": [float(v) for v in self.up],
            "vertical_fov_deg": float(self.vertical_fov_deg),
            "aspect_ratio": float(self.aspect_ratio),
        }

    @classmethod
    def from_dict(cls, data: dict[str, object]) -> Viewpoint:
        return make_viewpoint(
            data["position"],  # type: ignore[arg-type]
            data["direction"],  # type: ignore[arg-type]
            data["up"],  # type: ignore[arg-type]
            float(data["vertical_fov_deg"]),  # type: ignore[arg-type]
            float(data["aspect_ratio"]),  # type: ignore[arg-type]
        )

    @property
    def R_world_from_cam(self) -> FloatArray:
        """The OpenCV camera rotation (columns x right, y down, z forward in WCS)."""
        return R_world_from_cam_from_view(self.direction, self.up)


def _vec(value: ArrayLike, field: str) -> FloatArray:
    try:
        v = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise GeometryError(f"{field} must be numeric", field=field) from exc
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise GeometryError(f"{field} must be 3 finite numbers", field=field)
    return v


def make_viewpoint(
    position: ArrayLike,
    direction: ArrayLike,
    up: ArrayLike,
    vertical_fov_deg: float,
    aspect_ratio: float,
    *,
    field: str = "viewpoint",
) -> Viewpoint:
    """A validated viewpoint: direction normalised, up made orthogonal to it (Gram–Schmidt)
    and normalised. Refuses a zero direction, an up parallel to it, a field of view outside
    (0, 180) degrees and a non-positive aspect ratio."""
    p = _vec(position, f"{field}.position")
    d = _vec(direction, f"{field}.direction")
    u = _vec(up, f"{field}.up")
    # Only directions matter: scaling by the largest component first keeps ‖·‖ finite for
    # components near 1e308 (whose squares overflow); ordinary ones move by an ulp at most,
    # and the parallel-up test below becomes relative to ‖up‖.
    d = d / max(float(np.max(np.abs(d))), 1e-300)
    u = u / max(float(np.max(np.abs(u))), 1e-300)
    nd = float(np.linalg.norm(d))
    if nd < 1e-12:
        raise GeometryError("view direction must not be zero", field=f"{field}.direction")
    d = d / nd
    u = u - (u @ d) * d
    nu = float(np.linalg.norm(u))
    if nu < 1e-9:
        raise GeometryError("up vector is parallel to the view direction", field=f"{field}.up")
    fov = float(vertical_fov_deg)
    if not (math.isfinite(fov) and 0 < fov < 180):
        raise GeometryError("vertical_fov_deg must lie in (0, 180)", f"{field}.vertical_fov_deg")
    aspect = float(aspect_ratio)
    if not (math.isfinite(aspect) and aspect > 0):
        raise GeometryError("aspect_ratio must be positive", field=f"{field}.aspect_ratio")
    return Viewpoint(p, d + 0.0, u / nu + 0.0, fov, aspect)


def viewpoint_of_camera(
    K: ArrayLike,
    R_cam_from_world: ArrayLike,
    t_cam_from_world: ArrayLike,
    width: float,
    height: float,
) -> Viewpoint:
    """The photo's real viewpoint: centre ``−Rᵀt``, direction = the optical axis (camera +z),
    up = camera −y, vertical FoV ``2·atan(h / (2·fy))``, aspect ``(w/fx) / (h/fy)`` (the ratio
    of the view's tangent extents, ``w/h`` for square pixels)."""
    K = np.asarray(K, dtype=np.float64)
    R = np.asarray(R_cam_from_world, dtype=np.float64).reshape(3, 3)
    t = np.asarray(t_cam_from_world, dtype=np.float64).reshape(3)
    fx, fy = float(K[0, 0]), float(K[1, 1])
    fov = math.degrees(2.0 * math.atan(height / (2.0 * fy)))
    aspect = (width / fx) / (height / fy)
    return make_viewpoint(-R.T @ t, R[2], -R[1], fov, aspect)


def R_world_from_cam_from_view(direction: ArrayLike, up: ArrayLike) -> FloatArray:
    """OpenCV ``R_world_from_cam`` of a camera looking along ``direction`` with image-up
    ``up`` (WCS): columns x = y × z, y = −up, z = direction (a proper rotation)."""
    z = _vec(direction, "direction")
    z = z / np.linalg.norm(z)
    y = -_vec(up, "up")
    y = y - (y @ z) * z
    ny = float(np.linalg.norm(y))
    if ny < 1e-9:
        raise GeometryError("up vector is parallel to the view direction", field="up")
    y = y / ny
    x = np.cross(y, z)
    return np.column_stack([x, y, z])


def direction_in_frame(frame: str, directions_world: ArrayLike, mapping: AxisMapping) -> FloatArray:
    """World directions (3,) or (n, 3) in ``frame``: Unity ``S·d``, glTF ``G·d``, WCS as is
    (no offset: directions are not points)."""
    d = np.asarray(directions_world, dtype=np.float64)
    if frame not in FRAMES:
        raise GeometryError(f"frame must be one of {', '.join(FRAMES)}", field="frame")
    if frame == "unity":
        return d @ mapping.S.T
    if frame == "gltf":
        return d @ GLTF_FROM_WORLD.T
    return d.copy()


def world_direction_from_frame(
    frame: str, directions: ArrayLike, mapping: AxisMapping
) -> FloatArray:
    """Inverse of :func:`direction_in_frame` (S and G are orthogonal)."""
    d = np.asarray(directions, dtype=np.float64)
    if frame not in FRAMES:
        raise GeometryError(f"frame must be one of {', '.join(FRAMES)}", field="frame")
    if frame == "unity":
        return d @ mapping.S
    if frame == "gltf":
        return d @ GLTF_FROM_WORLD
    return d.copy()


__all__ = [
    "Viewpoint",
    "R_world_from_cam_from_view",
    "direction_in_frame",
    "make_viewpoint",
    "viewpoint_of_camera",
    "world_direction_from_frame",
]
