"""Ray casting on known geometry: exact points (paper 001 eqs. 7–8 for the pixel ray)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from services.geometry import rays
from services.geometry.errors import GeometryError
from services.geometry.rays import (
    TriangleMesh,
    intersect_cylinder,
    intersect_plane,
    pixel_ray,
)
from tests.support.scenes import look_at


def box_mesh(center=(0.0, 0.0, 0.0), extents=(2.0, 2.0, 2.0)) -> TriangleMesh:
    box = trimesh.creation.box(extents=extents)
    box.apply_translation(center)
    return TriangleMesh(box.vertices, box.faces)


# ---- pixel rays --------------------------------------------------------------------------


def test_pixel_ray_goes_through_the_projected_point():
    K = np.array([[1000.0, 0, 640], [0, 1000.0, 512], [0, 0, 1]])
    eye = np.array([10.0, -3.0, 4.0])
    R, t = look_at(eye, np.array([0.0, 0.0, 1.0]))
    X = np.array([0.7, 0.4, 1.9])
    x_cam = R @ X + t
    uv = (K @ x_cam)[:2] / x_cam[2]
    origin, direction = pixel_ray(K, R, t, uv)
    assert np.allclose(origin, eye, atol=1e-12)
    assert abs(np.linalg.norm(direction) - 1) < 1e-12
    lam = np.linalg.norm(X - eye)
    assert np.allclose(origin + lam * direction, X, atol=1e-9)


def test_pixel_ray_refuses_bad_input():
    K = np.eye(3)
    with pytest.raises(GeometryError):
        pixel_ray(K, np.eye(3) * 2, np.zeros(3), (0, 0))
    with pytest.raises(GeometryError) as err:
        pixel_ray(K, np.eye(3), np.zeros(3), (math.nan, 0))
    assert err.value.field == "pixel"


# ---- meshes ------------------------------------------------------------------------------


@pytest.mark.parametrize("engine", ["embree", "numpy"])
def test_box_hit_is_exact(engine, monkeypatch):
    if engine == "embree" and not rays.HAVE_EMBREE:
        pytest.skip("embreex is not installed")
    monkeypatch.setattr(rays, "HAVE_EMBREE", engine == "embree")
    mesh = box_mesh(center=(5.0, 0.0, 1.0), extents=(2.0, 2.0, 2.0))
    hit = mesh.intersect((0.0, 0.3, 1.2), (1.0, 0.0, 0.0))
    assert hit is not None and hit.surface == "mesh"
    # Exact up to float64 rounding: the last bit of t·d differs with numpy's SIMD paths
    # (AVX2 vs AVX-512) from one CPU to another (issue 13 §4).
    np.testing.assert_allclose(hit.point, [4.0, 0.3, 1.2], rtol=0, atol=1e-12)
    assert hit.distance == pytest.approx(4.0, abs=1e-12)
    assert np.allclose(hit.normal, [-1, 0, 0])
    # Oblique: the face x = 4 at (4, y, z) on the line from (0, -1, 0) towards (4, 0.5, 1.5).
    target = np.array([4.0, 0.5, 1.5])
    o = np.array([0.0, -1.0, 0.0])
    hit = mesh.intersect(o, target - o)
    assert np.allclose(hit.point, target, atol=1e-12)
    assert hit.distance == pytest.approx(np.linalg.norm(target - o), abs=1e-12)


@pytest.mark.parametrize("engine", ["embree", "numpy"])
def test_far_survey_coordinates_keep_sub_millimetre(engine, monkeypatch):
    if engine == "embree" and not rays.HAVE_EMBREE:
        pytest.skip("embreex is not installed")
    monkeypatch.setattr(rays, "HAVE_EMBREE", engine == "embree")
    base = np.array([512_345.678, 5_401_234.567, 312.25])  # UTM-like: float32 keeps ~0.5 m
    mesh = box_mesh(center=base, extents=(4.0, 4.0, 4.0))
    o = base + np.array([-12.0, 0.37, 0.11])
    hit = mesh.intersect(o, (1.0, 0.0, 0.0))
    assert np.allclose(hit.point, base + np.array([-2.0, 0.37, 0.11]), atol=1e-7)


def test_inside_a_box_hits_the_far_wall_and_behind_is_no_hit():
    mesh = box_mesh(extents=(2.0, 2.0, 2.0))
    hit = mesh.intersect((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    assert np.allclose(hit.point, [0, 0, 1]) and hit.distance == pytest.approx(1.0)
    assert mesh.intersect((0.0, 0.0, 5.0), (0.0, 0.0, 1.0)) is None  # box behind the ray
    assert mesh.intersect((0.0, 5.0, 0.0), (1.0, 0.0, 0.0)) is None  # passes beside


def test_nearest_of_two_boxes():
    a = trimesh.creation.box(extents=(1, 1, 1))
    a.apply_translation((3, 0, 0))
    b = trimesh.creation.box(extents=(1, 1, 1))
    b.apply_translation((6, 0, 0))
    both = trimesh.util.concatenate([b, a])
    hit = TriangleMesh(both.vertices, both.faces).intersect((0, 0.1, 0.1), (1, 0, 0))
    assert np.allclose(hit.point, [2.5, 0.1, 0.1])


def test_mesh_refuses_bad_input():
    with pytest.raises(GeometryError):
        TriangleMesh(np.zeros((3, 3)), np.zeros((0, 3)))
    with pytest.raises(GeometryError):
        TriangleMesh(np.zeros((3, 3)), [[0, 1, 5]])
    with pytest.raises(GeometryError):
        box_mesh().intersect((0, 0, 0), (0, 0, 0))


@pytest.mark.parametrize("engine", ["embree", "numpy"])
def test_first_hit_distances_in_one_batch_match_intersect(engine, monkeypatch):
    if engine == "embree" and not rays.HAVE_EMBREE:
        pytest.skip("embreex is not installed")
    monkeypatch.setattr(rays, "HAVE_EMBREE", engine == "embree")
    mesh = box_mesh(center=(5.0, 0.0, 1.0), extents=(2.0, 2.0, 2.0))
    origins = [(0.0, 0.3, 1.2), (0.0, -1.0, 0.0), (0.0, 5.0, 0.0), (5.0, 0.0, 1.0)]
    directions = [(2.0, 0.0, 0.0), (4.0, 1.5, 1.5), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0)]
    got = mesh.first_hit_distances(origins, directions)
    assert got.shape == (4,)
    assert got[0] == pytest.approx(4.0, abs=1e-12)  # direction normalised
    assert got[1] == pytest.approx(math.dist((0, -1, 0), (4, 0.5, 1.5)), abs=1e-12)
    assert got[2] == math.inf  # passes beside
    assert got[3] == pytest.approx(1.0, abs=1e-12)  # from inside: the lid
    for o, d, g in zip(origins, directions, got, strict=True):
        hit = mesh.intersect(o, d)
        # The batch and the single ray take different numpy (SIMD) paths: equal up to rounding.
        assert (hit is None and g == math.inf) or hit.distance == pytest.approx(g, abs=1e-12)
    assert mesh.first_hit_distances(np.zeros((0, 3)), np.zeros((0, 3))).shape == (0,)
    with pytest.raises(GeometryError):
        mesh.first_hit_distances([(0, 0, 0)], [(0, 0, 0)])
    with pytest.raises(GeometryError):
        mesh.first_hit_distances([(0, 0, 0)], [(1, 0, 0), (1, 0, 0)])


@pytest.mark.parametrize("engine", ["embree", "numpy"])
def test_occluded_from_hides_points_behind_a_box_but_not_on_their_surface(engine, monkeypatch):
    if engine == "embree" and not rays.HAVE_EMBREE:
        pytest.skip("embreex is not installed")
    monkeypatch.setattr(rays, "HAVE_EMBREE", engine == "embree")
    box = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    box.apply_translation((0.0, 0.0, 1.0))
    ground = trimesh.Trimesh(
        [[-9, -9, 0], [9, -9, 0], [9, 9, 0], [-9, 9, 0]], [[0, 1, 2], [0, 2, 3]]
    )
    both = trimesh.util.concatenate([ground, box])
    mesh = TriangleMesh(both.vertices, both.faces)
    eye = np.array([8.0, 0.0, 1.5])
    points = np.array(
        [
            [1.0, 0.2, 1.4],  # on the face towards the eye
            [-1.0, 0.2, 1.4],  # on the far face: the box is in between
            [1.3, 0.5, 0.0],  # on the ground before the box, seen at a grazing-ish angle
            [-1.5, 0.0, 0.0],  # on the ground behind the box
            [1.0 - 0.005, 0.2, 1.4],  # 5 mm inside the near face: within the tolerance
            [1.0 - 0.05, 0.2, 1.4],  # 5 cm inside: hidden
            eye,  # the eye itself
        ]
    )
    hidden = rays.occluded_from(eye, points, mesh)
    assert hidden.tolist() == [False, True, False, True, False, True, False]
    # The tolerance grows with the distance: 0.1 % of it beyond 10 m.
    far = np.array([[1.0 - 0.05, 0.2, 1.4]])
    assert rays.occluded_from(eye + [92.0, 0, 0], far, mesh).tolist() == [False]
    assert rays.occluded_from(eye + [92.0, 0, 0], far, mesh, rel_tol=1e-4).tolist() == [True]


# ---- cylinders ---------------------------------------------------------------------------


def test_cylinder_from_inside_and_outside_exact():
    # Axis along x through (0, 0, 2), radius 3: from the axis straight up hits (x, 0, 5).
    hit = intersect_cylinder((1.5, 0, 2), (0, 0, 1), (0, 0, 2), (1, 0, 0), 3.0)
    assert np.allclose(hit.point, [1.5, 0, 5], atol=1e-12)
    assert hit.distance == pytest.approx(3.0, abs=1e-12)
    assert np.allclose(hit.normal, [0, 0, -1])  # faces the camera inside
    assert hit.detail["chainage"] == pytest.approx(1.5)
    # From outside along -y: the near wall at y = +3.
    hit = intersect_cylinder((4, 10, 2), (0, -1, 0), (0, 0, 2), (1, 0, 0), 3.0)
    assert np.allclose(hit.point, [4, 3, 2], atol=1e-12)
    assert hit.distance == pytest.approx(7.0, abs=1e-12)
    # Oblique from inside: a point on the wall at angle 40° and chainage 7.
    a = math.radians(40)
    target = np.array([7.0, 3 * math.cos(a), 2 + 3 * math.sin(a)])
    o = np.array([0.5, -0.4, 1.1])
    hit = intersect_cylinder(o, target - o, (0, 0, 2), (1, 0, 0), 3.0)
    assert np.allclose(hit.point, target, atol=1e-12)


def test_finite_cylinder_and_misses():
    kw = {"axis_point": (0, 0, 0), "axis_direction": (1, 0, 0), "radius": 1.0}
    assert intersect_cylinder((5, 0, 0), (0, 0, 1), s_min=0.0, s_max=4.0, **kw) is None
    assert intersect_cylinder((3, 0, 0), (0, 0, 1), s_min=0.0, s_max=4.0, **kw) is not None
    assert intersect_cylinder((0, 0, 0), (1, 0, 0), **kw) is None  # along the axis
    assert intersect_cylinder((0, 5, 0), (0, 1, 0), **kw) is None  # moving away
    assert intersect_cylinder((0, 5, 5), (1, 0, 0), **kw) is None  # passes by
    with pytest.raises(GeometryError):
        intersect_cylinder((0, 0, 0), (0, 0, 1), (0, 0, 0), (1, 0, 0), -1.0)


# ---- planes ------------------------------------------------------------------------------


def test_plane_and_rectangle():
    hit = intersect_plane((0, 0, 0), (0.3, 0.4, 1.0), (0, 0, 10), (0, 0, 1))
    assert np.allclose(hit.point, [3, 4, 10])
    assert hit.distance == pytest.approx(math.sqrt(9 + 16 + 100))
    axes = np.array([[1.0, 0, 0], [0, 1.0, 0]])
    ok = intersect_plane(
        (0, 0, 0), (0.3, 0.4, 1), (0, 0, 10), (0, 0, 1), axes=axes, half_extent=(3.0, 4.0)
    )
    assert ok is not None and ok.detail == pytest.approx({"u": 3.0, "v": 4.0})
    out = intersect_plane(
        (0, 0, 0), (0.31, 0.4, 1), (0, 0, 10), (0, 0, 1), axes=axes, half_extent=(3.0, 4.0)
    )
    assert out is None
    assert intersect_plane((0, 0, 0), (0, 0, -1), (0, 0, 10), (0, 0, 1)) is None  # behind
    assert intersect_plane((0, 0, 0), (1, 0, 0), (0, 0, 10), (0, 0, 1)) is None  # parallel


@pytest.mark.parametrize("engine", ["embree", "numpy"])
def test_rays_through_shared_edges_and_vertices_hit_the_near_face(engine, monkeypatch):
    if engine == "embree" and not rays.HAVE_EMBREE:
        pytest.skip("embreex is not installed")
    monkeypatch.setattr(rays, "HAVE_EMBREE", engine == "embree")
    mesh = box_mesh(extents=(2.0, 2.0, 2.0))
    rng = np.random.default_rng(0)
    for i in range(300):
        s = rng.uniform(-1, 1)
        # The front face's diagonal (two triangles share it), its corners and its rim.
        target = [
            np.array([-1.0, s, s]),
            np.array([-1.0, s, -s]),
            np.array([-1.0, 1.0, 1.0]),
            np.array([-1.0, -1.0, s]),
        ][i % 4]
        o = np.array([-10.0, rng.uniform(-3, 3), rng.uniform(-3, 3)])
        hit = mesh.intersect(o, target - o)
        assert hit is not None and np.allclose(hit.point, target, atol=1e-9), (o, target)
