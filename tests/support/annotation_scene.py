"""A small site with known 3D truth for annotation tests and the bench: a ground plane and a
box (a cabinet) seen from about 10 m, its GLB in glTF's frame (y up), the camera's keypoints
(the box corners, projected with optional noise) and visible surface points to mark."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from services.geometry.frames import gltf_from_world
from tests.support.scenes import look_at

BOX_CENTER = np.array([0.0, 0.0, 1.5])
BOX_EXTENTS = np.array([2.0, 1.6, 3.0])


@dataclass(frozen=True)
class MarkScene:
    mesh_world: trimesh.Trimesh
    glb: bytes  # the mesh in glTF's frame
    K: np.ndarray
    R_cam_from_world: np.ndarray
    t_cam_from_world: np.ndarray
    width: int
    height: int
    keypoint_names: list[str]
    keypoints_world: np.ndarray  # (n, 3)
    keypoints_image: np.ndarray  # (n, 2), with noise
    truth_world: np.ndarray  # (m, 3) visible surface points
    truth_image: np.ndarray  # (m, 2), exact projections
    truth_on: list[str]  # "box" | "ground"

    @property
    def eye(self) -> np.ndarray:
        return -self.R_cam_from_world.T @ self.t_cam_from_world


def _project(K: np.ndarray, R: np.ndarray, t: np.ndarray, X: np.ndarray) -> np.ndarray:
    cam = X @ R.T + t
    return (cam[:, :2] / cam[:, 2:]) * [K[0, 0], K[1, 1]] + K[:2, 2]


def build_scene(
    *, seed: int = 0, distance: float = 10.0, noise_px: float = 0.0, n_truth: int = 24
) -> MarkScene:
    rng = np.random.default_rng(seed)
    width, height = 1280, 1024
    box = trimesh.creation.box(extents=BOX_EXTENTS)
    box.apply_translation(BOX_CENTER)
    ground = trimesh.Trimesh(
        vertices=[[-12, -12, 0], [12, -12, 0], [12, 12, 0], [-12, 12, 0]],
        faces=[[0, 1, 2], [0, 2, 3]],
        process=False,
    )
    world = trimesh.util.concatenate([ground, box])
    az = np.radians(-55.0)
    horizontal = np.array([np.cos(az), np.sin(az), 0.0])
    eye = BOX_CENTER + distance * (horizontal * np.cos(0.3) + np.array([0, 0, np.sin(0.3)]))
    R, t = look_at(eye, np.array([0.0, 0.0, 1.0]))
    f = 1.0 * height
    K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])

    corners = np.array(
        [
            BOX_CENTER + BOX_EXTENTS / 2 * np.array([sx, sy, sz])
            for sx in (-1, 1)
            for sy in (-1, 1)
            for sz in (-1, 1)
        ]
    )
    extra = np.array([[2.5, -2.0, 0.0], [-2.5, -2.0, 0.0], [2.5, 2.0, 0.0], [-1.0, -2.5, 0.0]])
    kp_world = np.vstack([corners, extra])
    kp_exact = _project(K, R, t, kp_world)
    keep = np.all((kp_exact > 5) & (kp_exact < [width - 5, height - 5]), axis=1)
    kp_world = kp_world[keep]
    kp_image = kp_exact[keep] + rng.normal(0, noise_px, (len(kp_world), 2))
    names = [f"K{i + 1}" for i in range(len(kp_world))]

    truth, on = [], []
    half = BOX_EXTENTS / 2
    # Box faces that face the camera (the top included).
    for axis in range(3):
        for sign in (-1.0, 1.0):
            n = np.zeros(3)
            n[axis] = sign
            face_center = BOX_CENTER + n * half
            if n @ (eye - face_center) <= 0 or (axis == 2 and sign < 0):
                continue
            for _ in range(n_truth // 4):
                p = face_center.copy()
                for other in range(3):
                    if other != axis:
                        p[other] += rng.uniform(-0.9, 0.9) * half[other]
                truth.append(p)
                on.append("box")
    # Ground between the box and the camera (nothing can hide it).
    towards = (eye - BOX_CENTER)[:2] / np.linalg.norm((eye - BOX_CENTER)[:2])
    side = np.array([-towards[1], towards[0]])
    for _ in range(n_truth // 3):
        p2 = BOX_CENTER[:2] + towards * rng.uniform(1.8, 3.0) + side * rng.uniform(-1.5, 1.5)
        truth.append(np.array([p2[0], p2[1], 0.0]))
        on.append("ground")
    truth_world = np.array(truth)
    truth_image = _project(K, R, t, truth_world)
    inside = (
        (truth_image[:, 0] > 2)
        & (truth_image[:, 0] < width - 2)
        & (truth_image[:, 1] > 2)
        & (truth_image[:, 1] < height - 2)
    )
    gltf_mesh = trimesh.Trimesh(gltf_from_world(world.vertices), world.faces, process=False)
    glb = trimesh.Scene(gltf_mesh).export(file_type="glb")
    return MarkScene(
        mesh_world=world,
        glb=glb,
        K=K,
        R_cam_from_world=R,
        t_cam_from_world=t,
        width=width,
        height=height,
        keypoint_names=names,
        keypoints_world=kp_world,
        keypoints_image=kp_image,
        truth_world=truth_world[inside],
        truth_image=truth_image[inside],
        truth_on=[o for o, k in zip(on, inside, strict=True) if k],
    )
