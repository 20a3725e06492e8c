"""Pinhole camera model in the OpenCV convention (DESIGN §4).

Camera frame: x right, y down, z forward. Pixels: origin at the top-left pixel's corner, so the
image centre is (w/2, h/2). Poses are `cam_from_world` = (R, t) with x_cam = R·X + t.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from services.geometry.errors import GeometryError


def intrinsics_from_focal_scale(focal_scale: float, width: int, height: int) -> np.ndarray:
    """K (3, 3) of the paper's almost-ideal camera (paper 001 §3.2).

    fx = fy = focal_scale · height (f·h1, in px), principal point at the image centre
    (width/2, height/2), no skew. `focal_scale` is dimensionless; width, height in px.
    """
    f = float(focal_scale)
    if not np.isfinite(f) or f <= 0.0:
        raise GeometryError(
            f"focal_scale must be a positive finite number, got {focal_scale!r}",
            field="focal_length_scale",
        )
    if int(width) <= 0 or int(height) <= 0:
        raise GeometryError(f"image size must be positive, got {width}×{height}", field="image")
    fx = f * float(height)
    return np.array([[fx, 0.0, width / 2.0], [0.0, fx, height / 2.0], [0.0, 0.0, 1.0]])


def project_points(
    points_world: np.ndarray,
    K: np.ndarray,
    R_cam_from_world: np.ndarray,
    t_cam_from_world: np.ndarray,
) -> np.ndarray:
    """Pixels (n, 2) of world points (n, 3) in metres through K (3, 3) and cam_from_world (R, t).

    Eq. 4 followed by the homogeneous normalisation η (eq. 1); no distortion. Points on or
    behind the camera plane (z_cam ≤ 0) give non-finite or mirrored pixels: callers that care
    check depths themselves (see `depths_in_camera`).
    """
    X = np.asarray(points_world, dtype=float)
    if X.ndim != 2 or X.shape[1] != 3:
        raise GeometryError(
            f"points_world must have shape (n, 3), got {X.shape}", field="keypoints"
        )
    p = X @ np.asarray(R_cam_from_world, dtype=float).T + np.asarray(t_cam_from_world, dtype=float)
    q = p @ np.asarray(K, dtype=float).T
    with np.errstate(divide="ignore", invalid="ignore"):
        return q[:, :2] / q[:, 2:3]


def depths_in_camera(
    points_world: np.ndarray, R_cam_from_world: np.ndarray, t_cam_from_world: np.ndarray
) -> np.ndarray:
    """z of each world point (n, 3) in the camera frame, metres (n,); positive means in front."""
    X = np.asarray(points_world, dtype=float)
    return X @ np.asarray(R_cam_from_world, dtype=float)[2] + float(t_cam_from_world[2])


def camera_center(R_cam_from_world: np.ndarray, t_cam_from_world: np.ndarray) -> np.ndarray:
    """Camera centre in the world, metres (3,): C = −Rᵀt (the paper's −b, eq. 7)."""
    R = np.asarray(R_cam_from_world, dtype=float)
    t = np.asarray(t_cam_from_world, dtype=float).reshape(3)
    return -R.T @ t


def rotation_from_rvec(rvec: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of an axis-angle vector (3,) in radians (Rodrigues' formula)."""
    # Scalar arithmetic: this runs inside every Levenberg–Marquardt step, where numpy's
    # per-call overhead on 3×3 matrices would dominate.
    x, y, z = (float(v) for v in np.asarray(rvec, dtype=float).reshape(3))
    theta2 = x * x + y * y + z * z
    if theta2 < 1e-24:
        a, b = 1.0, 0.5
    else:
        theta = math.sqrt(theta2)
        a = math.sin(theta) / theta
        b = (1.0 - math.cos(theta)) / theta2
    return np.array(
        [
            [1.0 - b * (y * y + z * z), b * x * y - a * z, b * x * z + a * y],
            [b * x * y + a * z, 1.0 - b * (x * x + z * z), b * y * z - a * x],
            [b * x * z - a * y, b * y * z + a * x, 1.0 - b * (x * x + y * y)],
        ]
    )


def rvec_from_rotation(R: np.ndarray) -> np.ndarray:
    """Axis-angle vector (3,) in radians of a rotation matrix (3, 3)."""
    rvec, _ = cv2.Rodrigues(np.asarray(R, dtype=float))
    return rvec.reshape(3)


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle of the relative rotation R_aᵀ·R_b, degrees; 0 when the two agree."""
    c = (np.trace(np.asarray(R_a).T @ np.asarray(R_b)) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
