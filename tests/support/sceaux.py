"""The real-photo drift-correction problem on the Sceaux castle data (../shared/data/sceaux-mesh,
see its README; never copied into the repo): the photo at its calibrated pose, a grey
Lambertian render of the untextured mesh + its XYZ map at a drifted pose, and the true
reprojection RMSE of the mesh vertices the true pose sees.

Rendering casts one ray per pixel centre with Embree (`embreex`, via trimesh), so a 708×532
frame of the 175 k-face mesh takes a fraction of a second. Test and bench tooling: the
product receives renders, it does not make them.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from tests.support.data import data_dir

NAME = "sceaux-mesh"
# the light of the grey render: from above-left-front of the camera (camera axes), plus ambient
LIGHT_CAM = np.array([-0.4, -0.6, -0.7])
AMBIENT, ALBEDO = 0.25, 0.70


def available() -> bool:
    d = data_dir(NAME)
    return (d / "mesh.npz").is_file() and (d / "cameras.json").is_file()


@dataclass(frozen=True)
class View:
    name: str
    photo: np.ndarray  # RGB uint8 H×W×3
    K: np.ndarray
    R: np.ndarray  # true cam_from_world
    t: np.ndarray


@dataclass(frozen=True)
class Drifted:
    view: View
    R: np.ndarray  # drifted cam_from_world: the pose the render is made at
    t: np.ndarray
    render: np.ndarray  # RGB uint8
    xyz: np.ndarray  # float32 H×W×3, NaN where empty
    drift_deg: float
    drift_share: float  # camera-centre move / distance to the scene
    rmse_before_px: float


class Scene:
    """The mesh with an Embree intersector, the four views and their visible vertices."""

    def __init__(self, root: Path | None = None) -> None:
        import trimesh

        root = root or data_dir(NAME)
        z = np.load(root / "mesh.npz")
        self.vertices = z["vertices"].astype(np.float64)
        self.faces = z["faces"].astype(np.int64)
        self.mesh = trimesh.Trimesh(self.vertices, self.faces, process=False)
        self.normals = self.mesh.face_normals
        from trimesh.ray.ray_pyembree import RayMeshIntersector

        self.rays = RayMeshIntersector(self.mesh)
        cams = json.loads((root / "cameras.json").read_text())
        self.width, self.height = int(cams["width"]), int(cams["height"])
        K = np.asarray(cams["K"], float)
        self.views = []
        for ph in cams["photos"]:
            bgr = cv2.imread(str(root / ph["image"]), cv2.IMREAD_COLOR)
            rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            R, t = np.asarray(ph["R"], float), np.asarray(ph["t"], float)
            self.views.append(View(ph["name"], rgb, K, R, t))
        self._visible: dict[str, np.ndarray] = {}

    def cast(self, K: np.ndarray, R: np.ndarray, t: np.ndarray):  # noqa: ANN201
        """(xyz float32 H×W×3 NaN-empty, face index H×W (−1 empty)) of the view (R, t)."""
        w, h = self.width, self.height
        u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], 1)
        d = pix @ np.linalg.inv(K).T @ R  # world directions (Rᵀ K⁻¹ q)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        C = -R.T @ t
        o = np.broadcast_to(C, d.shape)
        loc, ray, tri = self.rays.intersects_location(o, d, multiple_hits=False)
        xyz = np.full((h * w, 3), np.nan, np.float32)
        face = np.full(h * w, -1, np.int64)
        xyz[ray] = loc
        face[ray] = tri
        return xyz.reshape(h, w, 3), face.reshape(h, w)

    def render(self, K: np.ndarray, R: np.ndarray, t: np.ndarray):  # noqa: ANN201
        """(grey Lambertian render RGB uint8, XYZ map) at (R, t): one light fixed to the
        camera, two-sided faces, black where the mesh is not."""
        xyz, face = self.cast(K, R, t)
        hit = face >= 0
        n_cam = self.normals[face[hit]] @ R.T
        light = LIGHT_CAM / np.linalg.norm(LIGHT_CAM)
        shade = AMBIENT + ALBEDO * np.abs(n_cam @ -light)
        img = np.zeros(face.shape, np.float32)
        img[hit] = 255.0 * np.clip(shade, 0, 1)
        grey = img.round().astype(np.uint8)
        return np.repeat(grey[:, :, None], 3, axis=2), xyz

    def visible_vertices(self, view: View, limit: int = 6000) -> np.ndarray:
        """Up to `limit` mesh vertices (k, 3) the true pose sees: inside the image and not
        hidden (the ray to each meets the mesh at its distance), evenly subsampled."""
        if view.name in self._visible:
            return self._visible[view.name]
        pc = self.vertices @ view.R.T + view.t
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (pc @ view.K.T)[:, :2] / pc[:, 2:3]
        inside = (pc[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < self.width)
        inside &= (uv[:, 1] >= 0) & (uv[:, 1] < self.height)
        idx = np.flatnonzero(inside)
        idx = idx[:: max(1, len(idx) // (3 * limit))]
        C = -view.R.T @ view.t
        d = self.vertices[idx] - C
        dist = np.linalg.norm(d, axis=1)
        d /= dist[:, None]
        loc, ray, _ = self.rays.intersects_location(
            np.broadcast_to(C, d.shape), d, multiple_hits=False
        )
        first = np.full(len(idx), np.inf)
        first[ray] = np.linalg.norm(loc - C, axis=1)
        keep = idx[first >= dist * (1 - 2e-3)]
        keep = keep[:: max(1, len(keep) // limit)]
        self._visible[view.name] = self.vertices[keep]
        return self._visible[view.name]

    def true_rmse_px(self, view: View, R: np.ndarray, t: np.ndarray) -> float:
        """Reprojection RMSE (px) between (R, t) and the true pose over the visible vertices."""
        X = self.visible_vertices(view)

        def proj(Rm: np.ndarray, tv: np.ndarray) -> np.ndarray:
            pc = X @ np.asarray(Rm).T + np.asarray(tv)
            return (pc @ view.K.T)[:, :2] / pc[:, 2:3]

        return float(np.sqrt(np.mean(np.sum((proj(R, t) - proj(view.R, view.t)) ** 2, 1))))

    def scene_distance(self, view: View) -> float:
        X = self.visible_vertices(view)
        return float(np.median(np.linalg.norm(X - (-view.R.T @ view.t), axis=1)))

    def drift(self, view: View, rng: np.random.Generator, deg: tuple[float, float] = (0.5, 2.0),
              share: tuple[float, float] = (0.01, 0.03)) -> Drifted:  # fmt: skip
        """A drifted pose of `view`: a rotation of U(deg)° about a random axis and a camera
        centre moved U(share) of the distance to the scene in a random direction, rendered."""
        a, s = rng.uniform(*deg), rng.uniform(*share)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        dR = cv2.Rodrigues(axis * math.radians(a))[0]
        step = rng.normal(size=3)
        step /= np.linalg.norm(step)
        C = -view.R.T @ view.t + step * s * self.scene_distance(view)
        R = dR @ view.R
        t = -R @ C
        render, xyz = self.render(view.K, R, t)
        return Drifted(view, R, t, render, xyz, a, s, self.true_rmse_px(view, R, t))


@lru_cache(maxsize=1)
def scene() -> Scene:
    return Scene()
