from __future__ import annotations

import pytest

from services.demo.substation import build_substation
from services.inference.geometry import ImageGeometry, blades_from_keypoints, project_blades


@pytest.fixture(scope="session")
def scene():
    return build_substation(seed=0)


@pytest.fixture(scope="session")
def true_geometry(scene):
    """Camera name → its image geometry through the true pose (what a registration gives)."""

    def make(name: str) -> ImageGeometry:
        cam = scene.camera(name)
        blades = blades_from_keypoints(scene.asset(cam.asset_name).model_keypoints)
        return project_blades(
            blades,
            cam.K_true,
            cam.R_cam_from_world_true,
            cam.t_cam_from_world_true,
            cam.width,
            cam.height,
        )

    return make
