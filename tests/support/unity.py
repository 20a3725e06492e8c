"""What a Unity client does with a registration, written from Unity's documented behaviour
and nothing of ours: `transform.SetPositionAndRotation(p, q)`, `camera.fieldOfView` (vertical,
degrees), WorldToScreenPoint (screen origin bottom-left, y up; camera looks along +z)."""

from __future__ import annotations

import numpy as np


def quat_to_matrix(q: dict[str, float]) -> np.ndarray:
    x, y, z, w = q["x"], q["y"], q["z"], q["w"]
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def world_to_screen(
    points_unity: np.ndarray,
    position: dict[str, float],
    rotation: dict[str, float],
    vertical_fov_deg: float,
    width: int,
    height: int,
) -> np.ndarray:
    """Unity screen pixels (y up, from the bottom) of Unity-world points, shape (n, 2)."""
    R = quat_to_matrix(rotation)
    p = np.array([position["x"], position["y"], position["z"]])
    local = (points_unity - p) @ R  # R columns are the camera's right, up, forward
    f = (height / 2) / np.tan(np.radians(vertical_fov_deg) / 2)
    xs = width / 2 + f * local[:, 0] / local[:, 2]
    ys = height / 2 + f * local[:, 1] / local[:, 2]
    return np.stack([xs, ys], axis=1)


def to_image_pixels(screen: np.ndarray, height: int) -> np.ndarray:
    """Unity screen (y up) → image pixels (y down, origin top-left corner)."""
    return np.stack([screen[:, 0], height - screen[:, 1]], axis=1)


def unity_from_world(
    points_world: np.ndarray, matrix: np.ndarray, offset: np.ndarray
) -> np.ndarray:
    return points_world @ np.asarray(matrix, float).T + np.asarray(offset, float)


def quad_corners(overlay: dict) -> np.ndarray:
    """A Quad scaled (width, height, 1): local (−½, +½) is the top-left corner."""
    R = quat_to_matrix(overlay["rotation"])
    c = np.array([overlay["position"][k] for k in "xyz"])
    local = np.array([[-0.5, 0.5, 0], [0.5, 0.5, 0], [0.5, -0.5, 0], [-0.5, -0.5, 0]])
    local = local * np.array([overlay["width"], overlay["height"], 1.0])
    return c + local @ R.T
