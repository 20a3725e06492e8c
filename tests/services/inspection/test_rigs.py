"""Rig registration (paper 000 eq. 1) against camera-by-camera PnP on a synthetic rig."""

from __future__ import annotations

import numpy as np
import pytest

from services.errors import InvalidInput
from services.inspection import rigs
from services.inspection.synthetic import make_rig_capture


def _model(scene):
    return rigs.RigModel(scene.K, scene.sizes, scene.R_cam_from_rig, scene.t_cam_from_rig)


def _truth(scene):
    return rigs.Pose(scene.R_rig_from_world, scene.t_rig_from_world)


def test_joint_beats_single_camera_and_uses_sparse_cameras():
    errs_joint, errs_single = [], []
    for seed in range(5):
        scene = make_rig_capture(seed=seed, points_per_camera=(8, 8, 8, 3, 2, 8, 8), noise_px=1.0)
        model = _model(scene)
        joint = rigs.register_joint(model, scene.uv, scene.X, scene.cam)
        rot, pos = rigs.pose_difference(joint.rig_from_world, _truth(scene))
        errs_joint.append(pos)
        assert rot < 0.2 and pos < 0.02
        single = rigs.register_single(model, scene.uv, scene.X, scene.cam)
        assert 3 not in single and 4 not in single  # too few keypoints for PnP alone
        for i, pose in single.items():
            implied = rigs.rig_from_camera_pose(model, i, pose)
            errs_single.append(rigs.pose_difference(implied, _truth(scene))[1])
    assert np.mean(errs_joint) < 0.5 * np.mean(errs_single)


def test_outliers_and_vio_start():
    scene = make_rig_capture(seed=7, points_per_camera=15, noise_px=0.5, outlier_ratio=0.2)
    model = _model(scene)
    joint = rigs.register_joint(model, scene.uv, scene.X, scene.cam)
    assert rigs.pose_difference(joint.rig_from_world, _truth(scene))[1] < 0.02
    # a drifted VIO pose (30 cm, 2°) as the start converges to the same answer
    truth = _truth(scene).inverse()  # world_from_rig
    from services.inspection.synthetic import _rot

    vio = rigs.Pose(truth.R @ _rot("z", 2.0), truth.t + [0.3, -0.1, 0.1]).inverse()
    started = rigs.register_joint(model, scene.uv, scene.X, scene.cam, initial_rig_from_world=vio)
    assert rigs.pose_difference(started.rig_from_world, _truth(scene))[1] < 0.02


def test_cam_from_world_composition_round_trip():
    scene = make_rig_capture(seed=1)
    model = _model(scene)
    pose = rigs.cam_from_world(model, 2, _truth(scene))
    back = rigs.rig_from_camera_pose(model, 2, pose)
    assert np.allclose(back.R, scene.R_rig_from_world) and np.allclose(
        back.t, scene.t_rig_from_world
    )
    err = rigs.reprojection_errors(model, _truth(scene), scene.uv, scene.X, scene.cam)
    assert np.sqrt(np.mean(err**2)) < 2.0


def test_too_few_observations():
    scene = make_rig_capture(seed=2)
    with pytest.raises(InvalidInput) as exc:
        rigs.register_joint(_model(scene), scene.uv[:2], scene.X[:2], scene.cam[:2])
    assert exc.value.field == "observations"
