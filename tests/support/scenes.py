"""Seeded synthetic scenes with known ground truth, independent of the demo's generator."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Scene:
    names: list[str]
    points_world: np.ndarray  # (n, 3)
    points_image: np.ndarray  # (n, 2) observed (noisy)
    K: np.ndarray
    R_cam_from_world: np.ndarray
    t_cam_from_world: np.ndarray
    width: int
    height: int

    @property
    def focal_scale(self) -> float:
        return float(self.K[1, 1] / self.height)


def look_at(
    eye: np.ndarray, target: np.ndarray, up: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """cam_from_world for an OpenCV camera at `eye` looking at `target` (world z up)."""
    up = np.array([0.0, 0.0, 1.0]) if up is None else up
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world
    return R, -R @ eye


def disconnector_scene(
    *,
    seed: int = 0,
    n: int = 32,
    width: int = 1280,
    height: int = 1024,
    focal_scale: float = 1.8,
    noise_px: float = 0.5,
    distance: float = 20.0,
) -> Scene:
    """Points on a switch-like object (a few metres across, up to 6 m high) seen obliquely."""
    rng = np.random.default_rng(seed)
    centre = np.array([3.0, -2.0, 3.0])
    for _ in range(100):
        pts = centre + rng.uniform([-4, -1.5, -3], [4, 1.5, 3], size=(n, 3))
        az = rng.uniform(0, 2 * np.pi)
        eye = centre + distance * np.array([np.cos(az), np.sin(az), 0.35])
        R, t = look_at(eye, centre + rng.normal(0, 0.3, 3))
        K = np.array(
            [[focal_scale * height, 0, width / 2], [0, focal_scale * height, height / 2], [0, 0, 1]]
        )
        cam = pts @ R.T + t
        uv = cam[:, :2] / cam[:, 2:] * K[0, 0] + K[:2, 2]
        inside = (uv[:, 0] > 5) & (uv[:, 0] < width - 5) & (uv[:, 1] > 5) & (uv[:, 1] < height - 5)
        if inside.all():
            noisy = uv + rng.normal(0, noise_px, uv.shape)
            noisy = np.clip(noisy, 0, [width, height])
            names = [f"P{i + 1}" for i in range(n)]
            return Scene(names, pts, noisy, K, R, t, width, height)
    raise RuntimeError("could not place the camera")
