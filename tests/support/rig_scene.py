"""A small rendered rig capture for panorama tests: the ring rig of
services/inspection/synthetic.make_rig_capture inside its 3.5 m tunnel (axis along world x
through the origin), each camera's image rendered exactly by casting its pixels onto the
lining, textured with a pattern of known colour, times a per-camera exposure gain."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.geometry.panorama import PanoCamera
from services.inspection.synthetic import make_rig_capture

RADIUS_M = 3.5


def lining_colour(X: np.ndarray) -> np.ndarray:
    """BGR float (n, 3) of lining points (n, 3): stripes along and around the tunnel."""
    ang = np.arctan2(X[:, 2], X[:, 1])
    a = np.sin(2 * np.pi * X[:, 0] / 0.35)
    b = np.sin(ang * 23.0)
    c = np.sin(2 * np.pi * (X[:, 0] * 0.7 + ang * 2.0) / 0.9)
    return np.stack([120 + 50 * a, 120 + 50 * b, 120 + 40 * c], axis=1)


@dataclass
class RenderedRig:
    images: list[np.ndarray]
    cams: list[PanoCamera]
    center: np.ndarray  # rig centre, WCS
    depth: list[np.ndarray]  # distance along the optical axis per pixel (m)
    exposures: list[float]


def render_rig(
    scale: float = 0.25, exposures: tuple[float, ...] | None = None, vignetting: float = 0.0
) -> RenderedRig:
    scene = make_rig_capture(points_per_camera=1, noise_px=0.0)
    n = len(scene.K)
    exposures = exposures or tuple(1.0 + 0.12 * ((i % 3) - 1) for i in range(n))
    C = -scene.R_rig_from_world.T @ scene.t_rig_from_world
    images, cams, depths = [], [], []
    for i in range(n):
        w, h = (int(round(s * scale)) for s in scene.sizes[i])
        K = scene.K[i].copy()
        K[:2] *= scale
        R = scene.R_cam_from_rig[i] @ scene.R_rig_from_world
        t = scene.R_cam_from_rig[i] @ scene.t_rig_from_world + scene.t_cam_from_rig[i]
        cams.append(PanoCamera(K, R, t, w, h))
        xs, ys = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        rays = np.stack([xs.ravel(), ys.ravel(), np.ones(w * h)], axis=1) @ np.linalg.inv(K).T
        d = rays @ R  # world directions (not unit): Rᵀ·ray
        o = -R.T @ t
        a2 = d[:, 1] ** 2 + d[:, 2] ** 2
        b2 = 2 * (o[1] * d[:, 1] + o[2] * d[:, 2])
        c2 = o[1] ** 2 + o[2] ** 2 - RADIUS_M**2
        lam = (-b2 + np.sqrt(b2 * b2 - 4 * a2 * c2)) / (2 * a2)
        X = o + lam[:, None] * d
        col = lining_colour(X) * exposures[i]
        if vignetting:
            half = (w / 2) ** 2 + (h / 2) ** 2
            rho2 = ((xs.ravel() - K[0, 2]) ** 2 + (ys.ravel() - K[1, 2]) ** 2) / half
            col *= (1.0 - vignetting * rho2)[:, None]
        images.append(np.clip(np.rint(col), 0, 255).astype(np.uint8).reshape(h, w, 3))
        depths.append(lam.reshape(h, w))  # rays have z = 1: λ is the depth
    return RenderedRig(images, cams, C, depths, list(exposures))


def world_point_at(rig: RenderedRig, i: int, x: float, y: float) -> np.ndarray:
    """The true world point at pixel (x, y) of camera i, from its depth (nearest pixel)."""
    cam = rig.cams[i]
    z = rig.depth[i][int(y), int(x)]
    ray = np.linalg.solve(cam.K, np.array([x, y, 1.0]))
    return cam.R_cam_from_world.T @ (z * ray - cam.t_cam_from_world)
