"""PnP with known intrinsics: smoke, bad input, shape, accuracy."""

import numpy as np
import pytest

from services.geometry.camera import camera_center, depths_in_camera, rotation_angle_deg
from services.geometry.errors import GeometryError
from services.geometry.pnp import is_planar, solve_pnp, solve_pnp_iterative, solve_pnp_quick
from tests.services.geometry.scenes import synthetic_scene


@pytest.mark.parametrize("seed", range(4))
def test_solve_pnp_recovers_pose(seed):
    s = synthetic_scene(seed=seed, n=32)
    sol = solve_pnp(s.points_world, s.points_image, s.K)
    assert sol.R_cam_from_world.shape == (3, 3) and sol.t_cam_from_world.shape == (3,)
    assert rotation_angle_deg(sol.R_cam_from_world, s.R_cam_from_world) < 0.1
    dist = np.linalg.norm(s.center)
    assert np.linalg.norm(camera_center(sol.R_cam_from_world, sol.t_cam_from_world)
                          - s.center) < 0.005 * dist
    assert sol.mean_error_px < 1.0  # 0.5 px noise per axis: mean distance ≈ 0.63 px
    assert np.all(depths_in_camera(s.points_world, sol.R_cam_from_world,
                                   sol.t_cam_from_world) > 0)


def test_solve_pnp_is_exact_without_noise():
    s = synthetic_scene(seed=1, n=12, noise_px=0.0)
    sol = solve_pnp(s.points_world, s.points_image, s.K)
    np.testing.assert_allclose(sol.R_cam_from_world, s.R_cam_from_world, atol=1e-8)
    np.testing.assert_allclose(sol.t_cam_from_world, s.t_cam_from_world, atol=1e-6)
    assert sol.mean_error_px < 1e-6


def test_planar_points_recover_pose():
    exact = synthetic_scene(seed=2, n=10, planar="oblique", noise_px=0.0)
    assert is_planar(exact.points_world)
    sol = solve_pnp(exact.points_world, exact.points_image, exact.K)
    assert rotation_angle_deg(sol.R_cam_from_world, exact.R_cam_from_world) < 1e-4
    noisy = synthetic_scene(seed=2, n=20, planar="oblique")
    sol = solve_pnp(noisy.points_world, noisy.points_image, noisy.K)
    assert rotation_angle_deg(sol.R_cam_from_world, noisy.R_cam_from_world) < 0.3


@pytest.mark.parametrize("n", [4, 5])
def test_few_noncoplanar_points(n):
    # OpenCV's ITERATIVE needs 6 non-coplanar points for its DLT start (it refuses, or treats a
    # near-planar quadruple as a plane and lands in a poor minimum); the robust solver must
    # still find the exact pose, and the paper's solver must at least return one.
    s = synthetic_scene(seed=0, n=n, noise_px=0.0)
    robust = solve_pnp(s.points_world, s.points_image, s.K)
    assert robust.mean_error_px < 1e-3
    assert rotation_angle_deg(robust.R_cam_from_world, s.R_cam_from_world) < 1e-3
    paper = solve_pnp_iterative(s.points_world, s.points_image, s.K)
    assert np.isfinite(paper.mean_error_px)
    assert robust.mean_error_px <= paper.mean_error_px + 1e-9


def test_iterative_is_used_when_it_works():
    s = synthetic_scene(seed=0, n=20)
    assert solve_pnp_iterative(s.points_world, s.points_image, s.K).solver == "iterative"


def test_quick_solver_seeds_a_pose():
    s = synthetic_scene(seed=0, n=20)
    sol = solve_pnp_quick(s.points_world, s.points_image, s.K, planar=False)
    assert rotation_angle_deg(sol.R_cam_from_world, s.R_cam_from_world) < 0.5


def test_solve_pnp_refuses_bad_input():
    s = synthetic_scene(seed=0, n=8)
    with pytest.raises(GeometryError):
        solve_pnp(s.points_world[:3], s.points_image[:3], s.K)
    with pytest.raises(GeometryError):
        solve_pnp(s.points_world[:, :2], s.points_image, s.K)
    with pytest.raises(GeometryError):
        solve_pnp(s.points_world, s.points_image[:7], s.K)


def test_is_planar():
    assert not is_planar(synthetic_scene(seed=0, n=12).points_world)
    assert is_planar(synthetic_scene(seed=0, n=12, planar="fronto").points_world)
