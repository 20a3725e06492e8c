"""The pure parts of the tours service: surfaces and chainages from a cylinder fit (straight
and piecewise), the captures' path without one, and the panorama sphere in Unity for axis
mappings other than the default (checked against Unity's Skybox/Panoramic shader)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from services.geometry import panorama as P
from services.geometry.frames import AxisMapping, matrix_from_quaternion_xyzw
from services.inspection import tours

SEGMENTS = [
    {"axis_point": [0, 0, 0], "axis_direction": [1, 0, 0], "radius": 3.0,
     "chainage_start_m": 0.0, "chainage_end_m": 10.0},
    {"axis_point": [10, 0, 0], "axis_direction": [math.cos(0.1), math.sin(0.1), 0],
     "radius": 3.0, "chainage_start_m": 10.0, "chainage_end_m": 20.0},
]  # fmt: skip


def _fit(mode: str, segments: list) -> SimpleNamespace:
    return SimpleNamespace(id=7, mode=mode, axis_point=[0, 0, 0], axis_direction=[2, 0, 0],
                           radius=3.0, summary={"segments": segments})  # fmt: skip


def test_straight_fit_chainage_is_along_the_axis():
    fit = _fit("straight", [])
    assert tours._chainage(fit, np.array([4.0, 1.0, -0.5])) == pytest.approx(4.0)
    surface, detail = tours._surface_of_fit(fit, 10.0)
    assert surface.kind == "cylinder" and detail["cylinder_fit_id"] == 7
    assert tours._chainage(None, np.zeros(3)) is None


def test_piecewise_fit_chainage_counts_from_each_segments_start():
    fit = _fit("piecewise", SEGMENTS)
    on_second = np.array([10.0, 0.0, 0.0]) + 5.0 * np.array([math.cos(0.1), math.sin(0.1), 0])
    assert tours._chainage(fit, on_second) == pytest.approx(15.0)
    assert tours._chainage(fit, np.array([3.0, 0.2, 0.0])) == pytest.approx(3.0)
    surface, _ = tours._surface_of_fit(fit, 10.0)
    assert len(surface.pieces) == 2
    # from the second segment, a ray sideways meets its wall 3 m away
    d = np.array([[-math.sin(0.1), math.cos(0.1), 0.0]])
    assert P.cast_distances(on_second, d, surface)[0] == pytest.approx(3.0, abs=1e-9)


def test_without_a_fit_the_path_gives_the_chainage_in_the_listed_direction():
    centres = np.array([[5.0, 5.0, 0.0], [5.6, 5.8, 0.0], [6.2, 6.6, 0.0]])
    assert tours._path_chainages(centres) == pytest.approx([0.0, 1.0, 2.0])
    assert tours._path_chainages(centres[::-1]) == pytest.approx([0.0, 1.0, 2.0])
    assert tours._path_chainages(centres[:1]) == pytest.approx([0.0])
    surface, detail = tours._surface_of_fit(None, 6.0)
    assert surface.kind == "sphere" and detail == {"sphere_radius_m": 6.0}


def _unity_skybox_pixel(d_unity: np.ndarray, rotation_deg: float, w: int, h: int):
    """Unity's Skybox/Panoramic: the view direction turned by RotateAroundYInDegrees(_Rotation)
    ((x, z) → (cos a·x − sin a·z, sin a·x + cos a·z)), then u = ½ − atan2(z, x)/2π,
    v = acos(y)/π from the top."""
    a = math.radians(rotation_deg)
    x, y, z = d_unity
    x, z = math.cos(a) * x - math.sin(a) * z, math.sin(a) * x + math.cos(a) * z
    u = (0.5 - math.atan2(z, x) / (2 * math.pi)) % 1.0
    return u * w, math.acos(max(-1.0, min(1.0, y))) / math.pi * h


@pytest.mark.parametrize(
    "matrix",
    [
        [[1, 0, 0], [0, 0, 1], [0, 1, 0]],  # the default (x, z, y)
        [[-1, 0, 0], [0, 0, 1], [0, -1, 0]],  # an importer that flips x (and so z)
        [[0, -1, 0], [0, 0, 1], [1, 0, 0]],  # a quarter turn
    ],
)
def test_the_unity_sphere_and_skybox_rotation_show_the_panorama_right(matrix):
    mapping = AxisMapping(S=np.array(matrix, dtype=float), offset=np.zeros(3))
    M = tours.sphere_rotation("unity", mapping)
    assert np.allclose(M @ M.T, np.eye(3)) and np.linalg.det(M) == pytest.approx(1.0)
    q = tours._xyzw(M)
    assert np.allclose(matrix_from_quaternion_xyzw([q["x"], q["y"], q["z"], q["w"]]), M)
    rot = tours._skybox_rotation_deg(M)
    assert rot is not None
    rng = np.random.default_rng(1)
    W, H = 800, 400
    for _ in range(25):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        u, v = P.pixels_from_directions(d[None, :], W, H)
        su, sv = _unity_skybox_pixel(mapping.S @ d, rot, W, H)
        assert (su - u[0] + W / 2) % W - W / 2 == pytest.approx(0.0, abs=1e-6)
        assert sv == pytest.approx(v[0], abs=1e-6)
        # the inverted sphere: its local direction (the default Unity frame) is Mᵀ·(S·d)
        local = M.T @ (mapping.S @ d)
        assert np.allclose(local, AxisMapping.DEFAULT.S @ d, atol=1e-12)


def test_a_mapping_that_turns_the_zenith_has_no_skybox_rotation():
    M = np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])  # upside down: not about y
    assert tours._skybox_rotation_deg(M) is None
