"""A coarse 3D model of the demo substation, built from its model keypoints with trimesh:
the ground, per phase a steel base, two insulator columns and two half blades. Written as
GLB in glTF's frame (y up, DESIGN §4), as a modelling tool would deliver it."""

from __future__ import annotations

import numpy as np
import trimesh

from services.demo.substation import STRUCTURE_HEIGHT, SubstationScene
from services.geometry.frames import gltf_from_world

GROUND_MARGIN = 20.0  # metres of yard around the assets


def _bar(a: np.ndarray, b: np.ndarray, width: float, depth: float) -> trimesh.Trimesh:
    """A box from a to b (its long axis), width across in the ground plane, depth vertical."""
    axis = b - a
    length = float(np.linalg.norm(axis))
    x = axis / length
    y = np.cross([0.0, 0.0, 1.0], x)
    y = y / np.linalg.norm(y) if np.linalg.norm(y) > 1e-9 else np.array([0.0, 1.0, 0.0])
    z = np.cross(x, y)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, y, z])
    T[:3, 3] = (a + b) / 2
    return trimesh.creation.box(extents=(length, width, depth), transform=T)


def substation_meshes(scene: SubstationScene) -> list[trimesh.Trimesh]:
    """World-frame (z up) meshes of the yard."""
    pts = np.array([p for a in scene.assets for p in a.model_keypoints.values()])
    lo, hi = pts.min(axis=0) - GROUND_MARGIN, pts.max(axis=0) + GROUND_MARGIN
    ground = trimesh.Trimesh(
        vertices=[[lo[0], lo[1], 0], [hi[0], lo[1], 0], [hi[0], hi[1], 0], [lo[0], hi[1], 0]],
        faces=[[0, 1, 2], [0, 2, 3]],
        process=False,
    )
    meshes = [ground]
    for asset in scene.assets:
        kp = asset.model_keypoints
        for line in "ABC":
            p = {k: np.asarray(kp[f"{line}{k}"], dtype=float) for k in range(1, 13)}
            left, right = p[9].copy(), p[10].copy()
            base_a = np.array([left[0], left[1], STRUCTURE_HEIGHT / 2])
            base_b = np.array([right[0], right[1], STRUCTURE_HEIGHT / 2])
            along = (base_b - base_a) / np.linalg.norm(base_b - base_a)  # 0.3 m past each column
            meshes.append(
                _bar(
                    base_a - 0.3 * along,
                    base_b + 0.3 * along,
                    0.5,
                    STRUCTURE_HEIGHT,
                )
            )
            for bottom, top in ((p[9], p[7]), (p[10], p[8])):
                meshes.append(
                    trimesh.creation.cylinder(radius=0.12, segment=[bottom, top], sections=16)
                )
            meshes.append(_bar(p[3], p[5], 0.08, 0.08))
            meshes.append(_bar(p[4], p[6], 0.08, 0.08))
    return meshes


def substation_glb(scene: SubstationScene) -> bytes:
    """The yard as one GLB (glTF frame: (x, z, −y) of WCS)."""
    world = trimesh.util.concatenate(substation_meshes(scene))
    mesh = trimesh.Trimesh(gltf_from_world(world.vertices), world.faces, process=False)
    return trimesh.Scene(mesh).export(file_type="glb")
