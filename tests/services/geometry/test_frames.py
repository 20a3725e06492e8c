"""Frame conversions (DESIGN §4): round trips, refused mappings, and simulated Unity / three.js
clients that must see exactly what the OpenCV camera sees."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.geometry.camera import camera_center, intrinsics_from_focal_scale, project_points
from services.geometry.errors import GeometryError
from services.geometry.frames import (
    GLTF_FROM_WORLD,
    AxisMapping,
    R_world_from_cam_from_gltf,
    R_world_from_cam_from_unity,
    gltf_camera_rotation,
    gltf_from_world,
    matrix_from_quaternion_xyzw,
    posed_camera,
    posed_overlay,
    quaternion_xyzw_from_matrix,
    unity_camera_rotation,
    unity_direction_from_world,
    unity_from_world,
    world_camera_from_frame,
    world_from_gltf,
    world_from_unity,
)
from services.geometry.overlay import overlay_rectangle

# A site whose glTF importer flips axes differently: unity = (−y, z, x) + o (det −1).
OTHER_MAPPING = AxisMapping.from_spec(
    {"matrix": [[0, -1, 0], [0, 0, 1], [1, 0, 0]], "offset": [12.5, -3.0, 7.25]}
)
MAPPINGS = [AxisMapping.DEFAULT, OTHER_MAPPING]


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q @ np.diag(np.sign(np.diag(r)))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def look_at(center: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV cam_from_world (R, t) looking from ``center`` at ``target``, z up in the world."""
    z = (target - center) / np.linalg.norm(target - center)
    x = np.cross(z, (0.0, 0.0, 1.0))
    x /= np.linalg.norm(x)
    R = np.vstack([x, np.cross(z, x), z])
    return R, -R @ center


@pytest.fixture
def scene() -> dict:
    """A seeded camera looking at a cloud of points in front of it (all in view)."""
    rng = np.random.default_rng(7)
    width, height = 1280, 1024
    K = intrinsics_from_focal_scale(1.8, width, height)
    center = np.array([-14.0, -17.0, 7.5])
    R, t = look_at(center, np.array([0.5, 0.3, 3.0]))
    points = rng.uniform((-3.0, -4.0, 0.0), (3.0, 4.0, 5.5), size=(40, 3))
    return {"K": K, "R": R, "t": t, "width": width, "height": height, "points": points}


# --------------------------------------------------------------------------- mappings


def test_default_mapping_is_the_papers_swap():
    m = AxisMapping.DEFAULT
    np.testing.assert_array_equal(m.S, [[1, 0, 0], [0, 0, 1], [0, 1, 0]])
    np.testing.assert_array_equal(m.offset, [0, 0, 0])
    assert round(np.linalg.det(m.S)) == -1
    assert m.describe() == "unity = (x, z, y) + (0, 0, 0)"
    assert AxisMapping.from_spec(None) is m


def test_describe_shows_signs_and_offset():
    assert OTHER_MAPPING.describe() == "unity = (-y, z, x) + (12.5, -3, 7.25)"


def test_spec_round_trip():
    for m in MAPPINGS:
        again = AxisMapping.from_spec(m.to_spec())
        assert again == m
        assert hash(again) == hash(m)
    assert OTHER_MAPPING.to_spec() == {
        "matrix": [[0, -1, 0], [0, 0, 1], [1, 0, 0]],
        "offset": [12.5, -3.0, 7.25],
    }
    assert AxisMapping.from_spec({"matrix": [[1, 0, 0], [0, 0, 1], [0, 1, 0]]}) == (
        AxisMapping.DEFAULT
    )


@pytest.mark.parametrize(
    "matrix",
    [
        [[-1, 0, 0], [0, 0, 1], [0, 1, 0]],  # det +1: would mirror the scene
        [[1, 0, 0], [0, 1, 0], [0, 0, 1]],  # identity, det +1
        [[1, 0, 0], [0, 0, 1], [0, 0, 1]],  # not a permutation (singular)
        [[1, 0, 0], [0, 0.5, 0.5], [0, 0.5, -0.5]],  # entries outside {-1, 0, 1}
        [[2, 0, 0], [0, 0, 1], [0, 1, 0]],  # a scale
        [[1, 1, 0], [0, 0, 1], [0, 1, 0]],  # two non-zeros in a row
        [[1, 0], [0, 1]],  # wrong shape
        [[1, 0, 0], [0, 0, float("nan")], [0, 1, 0]],
        "xyz",
    ],
)
def test_refused_mappings(matrix):
    with pytest.raises(GeometryError) as err:
        AxisMapping.from_spec({"matrix": matrix, "offset": [0, 0, 0]})
    assert err.value.field == "axis_mapping"


@pytest.mark.parametrize(
    "spec",
    [
        {"matrix": [[1, 0, 0], [0, 0, 1], [0, 1, 0]], "offset": [0, 0]},
        {"matrix": [[1, 0, 0], [0, 0, 1], [0, 1, 0]], "offset": [0, 0, float("inf")]},
        {"offset": [0, 0, 0]},
        {"matrix": [[1, 0, 0], [0, 0, 1], [0, 1, 0]], "scale": 2},
        [[1, 0, 0], [0, 0, 1], [0, 1, 0]],
    ],
)
def test_refused_specs(spec):
    with pytest.raises(GeometryError) as err:
        AxisMapping.from_spec(spec)
    assert err.value.field == "axis_mapping"


def test_mapping_is_immutable():
    with pytest.raises(ValueError):
        AxisMapping.DEFAULT.S[0, 0] = -1.0


# --------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("mapping", MAPPINGS)
def test_unity_point_and_direction_round_trip(mapping, scene):
    X = scene["points"]
    U = unity_from_world(X, mapping)
    np.testing.assert_allclose(U, X @ mapping.S.T + mapping.offset, atol=1e-12)
    np.testing.assert_allclose(world_from_unity(U, mapping), X, atol=1e-12)
    np.testing.assert_allclose(world_from_unity(unity_from_world(X[0], mapping), mapping), X[0])
    # Directions ignore the offset: the difference of two mapped points.
    d = X[1] - X[0]
    np.testing.assert_allclose(unity_direction_from_world(d, mapping), U[1] - U[0], atol=1e-12)


def test_default_unity_mapping_swaps_y_and_z():
    np.testing.assert_allclose(unity_from_world([1.0, 2.0, 3.0], AxisMapping.DEFAULT), [1, 3, 2])


def test_gltf_point_round_trip(scene):
    X = scene["points"]
    G = gltf_from_world(X)
    np.testing.assert_allclose(G[:, 0], X[:, 0])
    np.testing.assert_allclose(G[:, 1], X[:, 2])  # world up is glTF +y
    np.testing.assert_allclose(G[:, 2], -X[:, 1])
    np.testing.assert_allclose(world_from_gltf(G), X, atol=1e-12)
    assert np.linalg.det(GLTF_FROM_WORLD) == pytest.approx(1.0)


@pytest.mark.parametrize("mapping", MAPPINGS)
def test_camera_rotation_round_trips(mapping):
    rng = np.random.default_rng(3)
    for _ in range(20):
        R = random_rotation(rng)
        R_unity = unity_camera_rotation(R, mapping)
        assert np.linalg.det(R_unity) == pytest.approx(1.0)
        np.testing.assert_allclose(R_unity.T @ R_unity, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(R_world_from_cam_from_unity(R_unity, mapping), R, atol=1e-12)
        R_gltf = gltf_camera_rotation(R)
        assert np.linalg.det(R_gltf) == pytest.approx(1.0)
        np.testing.assert_allclose(R_world_from_cam_from_gltf(R_gltf), R, atol=1e-12)


def test_unity_camera_axes_are_opencv_axes_with_y_flipped():
    R = random_rotation(np.random.default_rng(11))
    R_unity = unity_camera_rotation(R, AxisMapping.DEFAULT)
    S = AxisMapping.DEFAULT.S
    np.testing.assert_allclose(R_unity[:, 0], S @ R[:, 0])  # right stays right
    np.testing.assert_allclose(R_unity[:, 1], -S @ R[:, 1])  # Unity up = −(OpenCV down)
    np.testing.assert_allclose(R_unity[:, 2], S @ R[:, 2])  # forward stays forward


def test_camera_rotation_refuses_a_reflection():
    with pytest.raises(GeometryError):
        unity_camera_rotation(np.diag([1.0, 1.0, -1.0]), AxisMapping.DEFAULT)
    with pytest.raises(GeometryError):
        gltf_camera_rotation(np.ones((3, 3)))


# --------------------------------------------------------------------------- quaternions


def test_quaternion_known_values():
    np.testing.assert_allclose(quaternion_xyzw_from_matrix(np.eye(3)), [0, 0, 0, 1])
    Rz90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    s = math.sqrt(0.5)
    np.testing.assert_allclose(quaternion_xyzw_from_matrix(Rz90), [0, 0, s, s], atol=1e-15)
    # 180° turns have w = 0: the trace pivot would divide by ~0; Shepperd's does not.
    np.testing.assert_allclose(
        quaternion_xyzw_from_matrix(np.diag([1.0, -1.0, -1.0])), [1, 0, 0, 0]
    )
    np.testing.assert_allclose(
        quaternion_xyzw_from_matrix(np.diag([-1.0, 1.0, -1.0])), [0, 1, 0, 0]
    )
    np.testing.assert_allclose(
        quaternion_xyzw_from_matrix(np.diag([-1.0, -1.0, 1.0])), [0, 0, 1, 0]
    )


def test_quaternion_rotates_vectors_like_the_matrix():
    rng = np.random.default_rng(5)
    R = random_rotation(rng)
    x, y, z, w = quaternion_xyzw_from_matrix(R)
    v = rng.normal(size=3)
    # Hamilton product q·v·q*, the formula Unity's Quaternion * Vector3 expands.
    qv = np.array([x, y, z])
    rotated = v + 2.0 * np.cross(qv, np.cross(qv, v) + w * v)
    np.testing.assert_allclose(rotated, R @ v, atol=1e-12)


@settings(max_examples=300, deadline=None)
@given(
    st.lists(st.floats(-1.0, 1.0, allow_nan=False), min_size=4, max_size=4).filter(
        lambda q: np.linalg.norm(q) > 1e-3
    )
)
def test_quaternion_round_trip_property(q):
    q = np.array(q) / np.linalg.norm(q)
    R = matrix_from_quaternion_xyzw(q)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    q2 = quaternion_xyzw_from_matrix(R)
    assert np.linalg.norm(q2) == pytest.approx(1.0, abs=1e-12)
    assert q2[3] >= 0.0
    np.testing.assert_allclose(matrix_from_quaternion_xyzw(q2), R, atol=1e-12)
    # ±q are the same rotation: the result is the one with w ≥ 0.
    expected = q if q[3] >= 0 else -q
    if abs(q[3]) > 1e-9:
        np.testing.assert_allclose(q2, expected, atol=1e-9)


def test_quaternion_matrix_round_trip_random_rotations():
    rng = np.random.default_rng(9)
    for _ in range(200):
        R = random_rotation(rng)
        np.testing.assert_allclose(
            matrix_from_quaternion_xyzw(quaternion_xyzw_from_matrix(R)), R, atol=1e-12
        )


@pytest.mark.parametrize(
    "R",
    [
        np.diag([1.0, 1.0, -1.0]),
        np.eye(3) * 1.01,
        np.zeros((3, 3)),
        np.eye(2),
        np.full((3, 3), np.nan),
    ],
)
def test_quaternion_refuses_non_rotations(R):
    with pytest.raises(GeometryError) as err:
        quaternion_xyzw_from_matrix(R)
    assert err.value.field == "rotation"


def test_matrix_from_quaternion_refuses_non_unit():
    with pytest.raises(GeometryError):
        matrix_from_quaternion_xyzw([0.0, 0.0, 0.0, 2.0])


# --------------------------------------------------------------------------- posed answers


def test_posed_camera_fields(scene):
    K, R, t = scene["K"], scene["R"], scene["t"]
    C = camera_center(R, t)
    posed = posed_camera("unity", R.T, C, K, scene["width"], scene["height"], AxisMapping.DEFAULT)
    assert posed["frame"] == "unity"
    assert posed["axis_mapping"] == "unity = (x, z, y) + (0, 0, 0)"
    assert posed["position"] == pytest.approx({"x": C[0], "y": C[2], "z": C[1]})
    assert set(posed["rotation"]) == {"x", "y", "z", "w"}
    fy = K[1, 1]
    assert posed["vertical_fov_deg"] == pytest.approx(math.degrees(2 * math.atan(1024 / (2 * fy))))
    assert posed["horizontal_fov_deg"] == pytest.approx(math.degrees(2 * math.atan(640 / fy)))
    assert posed["lens_shift"] == {"x": 0.0, "y": 0.0}
    np.testing.assert_allclose(
        posed["rotation_matrix"], unity_camera_rotation(R.T, AxisMapping.DEFAULT), atol=1e-15
    )

    wcs = posed_camera("wcs", R.T, C, K, 1280, 1024, AxisMapping.DEFAULT)
    assert wcs["axis_mapping"] == "wcs"
    assert wcs["position"] == pytest.approx({"x": C[0], "y": C[1], "z": C[2]})
    np.testing.assert_allclose(wcs["rotation_matrix"], R.T, atol=1e-15)
    gltf = posed_camera("gltf", R.T, C, K, 1280, 1024, OTHER_MAPPING)
    assert gltf["axis_mapping"] == "gltf = (x, z, -y)"
    assert gltf["position"] == pytest.approx({"x": C[0], "y": C[2], "z": -C[1]})


def test_posed_camera_lens_shift_for_off_centre_principal_point(scene):
    K = scene["K"].copy()
    K[0, 2], K[1, 2] = 600.0, 560.0
    C = camera_center(scene["R"], scene["t"])
    posed = posed_camera("unity", scene["R"].T, C, K, 1280, 1024, AxisMapping.DEFAULT)
    assert posed["lens_shift"]["x"] == pytest.approx(-(600 - 640) / 1280)
    assert posed["lens_shift"]["y"] == pytest.approx((560 - 512) / 1024)


@pytest.mark.parametrize("frame", ["Unity", "opencv", "", None])
def test_unknown_frame_is_refused(frame, scene):
    C = camera_center(scene["R"], scene["t"])
    with pytest.raises(GeometryError) as err:
        posed_camera(frame, scene["R"].T, C, scene["K"], 1280, 1024, AxisMapping.DEFAULT)
    assert err.value.field == "frame"


def _unity_screen_to_image(
    points_unity: np.ndarray,
    position: dict,
    rotation: dict,
    vertical_fov_deg: float,
    width: int,
    height: int,
    lens_shift: dict | None = None,
) -> np.ndarray:
    """What a Unity client computes: Camera.WorldToScreenPoint (screen y up), then y flipped.

    The camera's transform maps local (x right, y up, z forward, left-handed) to the world by
    its rotation; worldToCameraMatrix is the inverse. The perspective uses only the vertical
    FoV and the aspect ratio; a physical camera's lens shift moves the frustum by
    ``shift × sensor size`` towards +x / +y, so the scene moves the other way on screen
    (projection matrix m02 = 2·shift.x, m12 = 2·shift.y with clip w = −z_view).
    """
    q = np.array([rotation["x"], rotation["y"], rotation["z"], rotation["w"]])
    R_unity_from_local = matrix_from_quaternion_xyzw(q)
    p = np.array([position["x"], position["y"], position["z"]])
    local = (points_unity - p) @ R_unity_from_local  # worldToCamera (rotation part)
    tan_half = math.tan(math.radians(vertical_fov_deg) / 2.0)
    aspect = width / height
    ndc_x = local[:, 0] / (local[:, 2] * tan_half * aspect)
    ndc_y = local[:, 1] / (local[:, 2] * tan_half)
    if lens_shift is not None:
        ndc_x = ndc_x - 2.0 * lens_shift["x"]
        ndc_y = ndc_y - 2.0 * lens_shift["y"]
    screen_x = (ndc_x + 1.0) / 2.0 * width
    screen_y = (ndc_y + 1.0) / 2.0 * height  # Unity screen: origin bottom-left, y up
    assert np.all(local[:, 2] > 0)  # in front of the Unity camera (+z forward)
    return np.column_stack([screen_x, height - screen_y])


def _threejs_to_image(
    points_gltf: np.ndarray, position: dict, rotation: dict, vertical_fov_deg: float, w, h
) -> np.ndarray:
    """What three.js computes: PerspectiveCamera(fov, aspect) looking along its −z, y up."""
    q = np.array([rotation["x"], rotation["y"], rotation["z"], rotation["w"]])
    R_gltf_from_local = matrix_from_quaternion_xyzw(q)
    p = np.array([position["x"], position["y"], position["z"]])
    local = (points_gltf - p) @ R_gltf_from_local  # camera.matrixWorldInverse
    tan_half = math.tan(math.radians(vertical_fov_deg) / 2.0)
    ndc_x = local[:, 0] / (-local[:, 2] * tan_half * (w / h))
    ndc_y = local[:, 1] / (-local[:, 2] * tan_half)
    assert np.all(local[:, 2] < 0)
    return np.column_stack([(ndc_x + 1.0) / 2.0 * w, (1.0 - ndc_y) / 2.0 * h])


@pytest.mark.parametrize("mapping", MAPPINGS)
def test_unity_client_sees_what_opencv_sees(mapping, scene):
    """THE KEY CHECK: apply the posed camera in a simulated Unity, project the model there."""
    K, R, t, X = scene["K"], scene["R"], scene["t"], scene["points"]
    w, h = scene["width"], scene["height"]
    expected = project_points(X, K, R, t)
    assert np.all((expected > 0) & (expected < (w, h)))
    posed = posed_camera("unity", R.T, camera_center(R, t), K, w, h, mapping)
    got = _unity_screen_to_image(
        unity_from_world(X, mapping),
        posed["position"],
        posed["rotation"],
        posed["vertical_fov_deg"],
        w,
        h,
    )
    np.testing.assert_allclose(got, expected, atol=1e-6)


def test_unity_client_with_lens_shift_sees_an_off_centre_camera(scene):
    K, R, t, X = scene["K"].copy(), scene["R"], scene["t"], scene["points"]
    K[0, 2], K[1, 2] = 610.0, 540.0
    expected = project_points(X, K, R, t)
    posed = posed_camera("unity", R.T, camera_center(R, t), K, 1280, 1024, OTHER_MAPPING)
    got = _unity_screen_to_image(
        unity_from_world(X, OTHER_MAPPING),
        posed["position"],
        posed["rotation"],
        posed["vertical_fov_deg"],
        1280,
        1024,
        posed["lens_shift"],
    )
    np.testing.assert_allclose(got, expected, atol=1e-6)


def test_threejs_client_sees_what_opencv_sees(scene):
    K, R, t, X = scene["K"], scene["R"], scene["t"], scene["points"]
    w, h = scene["width"], scene["height"]
    posed = posed_camera("gltf", R.T, camera_center(R, t), K, w, h, AxisMapping.DEFAULT)
    got = _threejs_to_image(
        gltf_from_world(X), posed["position"], posed["rotation"], posed["vertical_fov_deg"], w, h
    )
    np.testing.assert_allclose(got, project_points(X, K, R, t), atol=1e-6)


@pytest.mark.parametrize("mapping", MAPPINGS)
def test_unity_quad_corners_land_on_the_photo_corners(mapping, scene):
    """A Quad scaled (width, height, 1) with the overlay's pose: local (−½, +½) is top-left."""
    K, R, t = scene["K"], scene["R"], scene["t"]
    w, h = scene["width"], scene["height"]
    overlay = overlay_rectangle(K, R, t, w, h, overlay_width=6.0)
    posed = posed_overlay("unity", overlay, mapping)
    cam = posed_camera("unity", R.T, camera_center(R, t), K, w, h, mapping)
    assert posed["rotation"] == pytest.approx(cam["rotation"])
    assert posed["axis_mapping"] == mapping.describe()
    R_quad = matrix_from_quaternion_xyzw([posed["rotation"][k] for k in "xyzw"])
    p = np.array([posed["position"][k] for k in "xyz"])
    local = np.array([[-0.5, 0.5, 0.0], [0.5, 0.5, 0.0], [0.5, -0.5, 0.0], [-0.5, -0.5, 0.0]])
    corners_unity = (local * (posed["width"], posed["height"], 1.0)) @ R_quad.T + p
    np.testing.assert_allclose(
        corners_unity, [[c[k] for k in "xyz"] for c in posed["corners"]], atol=1e-9
    )
    got = _unity_screen_to_image(
        corners_unity, cam["position"], cam["rotation"], cam["vertical_fov_deg"], w, h
    )
    np.testing.assert_allclose(got, [[0, 0], [w, 0], [w, h], [0, h]], atol=1e-6)
    assert posed["width"] / posed["height"] == pytest.approx(w / h)
    assert posed["distance"] == pytest.approx(overlay.distance)


def test_threejs_plane_corners_land_on_the_photo_corners(scene):
    K, R, t = scene["K"], scene["R"], scene["t"]
    w, h = scene["width"], scene["height"]
    overlay = overlay_rectangle(K, R, t, w, h, depth=18.0)
    posed = posed_overlay("gltf", overlay, AxisMapping.DEFAULT)
    cam = posed_camera("gltf", R.T, camera_center(R, t), K, w, h, AxisMapping.DEFAULT)
    R_plane = matrix_from_quaternion_xyzw([posed["rotation"][k] for k in "xyzw"])
    p = np.array([posed["position"][k] for k in "xyz"])
    local = np.array([[-0.5, 0.5, 0.0], [0.5, 0.5, 0.0], [0.5, -0.5, 0.0], [-0.5, -0.5, 0.0]])
    corners = (local * (posed["width"], posed["height"], 1.0)) @ R_plane.T + p
    got = _threejs_to_image(
        corners, cam["position"], cam["rotation"], cam["vertical_fov_deg"], w, h
    )
    np.testing.assert_allclose(got, [[0, 0], [w, 0], [w, h], [0, h]], atol=1e-6)
    # The plane's front (+z) faces the camera.
    assert R_plane[:, 2] @ (np.array([cam["position"][k] for k in "xyz"]) - p) > 0


def test_posed_overlay_wcs_keeps_world_values(scene):
    K, R, t = scene["K"], scene["R"], scene["t"]
    overlay = overlay_rectangle(K, R, t, 1280, 1024, overlay_width=4.0)
    posed = posed_overlay("wcs", overlay, AxisMapping.DEFAULT)
    assert posed["axis_mapping"] == "wcs"
    assert posed["position"] == pytest.approx(dict(zip("xyz", overlay.center, strict=True)))
    np.testing.assert_allclose(posed["rotation_matrix"], R.T, atol=1e-15)
    np.testing.assert_allclose(
        [[c[k] for k in "xyz"] for c in posed["corners"]], overlay.corners, atol=1e-12
    )
    with pytest.raises(GeometryError) as err:
        posed_overlay("three", overlay, AxisMapping.DEFAULT)
    assert err.value.field == "frame"


# --------------------------------------------------------------------------- viewer input


@pytest.mark.parametrize("frame", ["unity", "gltf", "wcs"])
@pytest.mark.parametrize("mapping", MAPPINGS)
def test_world_camera_from_frame_inverts_posed_camera(frame, mapping, scene):
    K, R, t = scene["K"], scene["R"], scene["t"]
    C = camera_center(R, t)
    posed = posed_camera(frame, R.T, C, K, 1280, 1024, mapping)
    R_back, C_back = world_camera_from_frame(
        frame,
        [posed["position"][k] for k in "xyz"],
        [posed["rotation"][k] for k in "xyzw"],
        mapping,
    )
    np.testing.assert_allclose(R_back, R.T, atol=1e-12)
    np.testing.assert_allclose(C_back, C, atol=1e-12)


def test_world_camera_from_frame_normalises_nearly_unit_quaternions():
    q = np.array([0.1, -0.2, 0.3, 0.9])
    q = q / np.linalg.norm(q) * 1.0008
    R, _ = world_camera_from_frame("wcs", [0, 0, 0], q, AxisMapping.DEFAULT)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)


@pytest.mark.parametrize(
    ("position", "rotation", "field"),
    [
        ([0, 0, 0], [0, 0, 0, 1.01], "viewer.rotation"),
        ([0, 0, 0], [0, 0, 0, 0], "viewer.rotation"),
        ([0, 0, 0], [0, 0, 1], "viewer.rotation"),
        ([0, 0, 0], [0, 0, float("nan"), 1], "viewer.rotation"),
        ([0, 0], [0, 0, 0, 1], "viewer.position"),
        ([0, 0, float("inf")], [0, 0, 0, 1], "viewer.position"),
    ],
)
def test_world_camera_from_frame_refuses_bad_viewers(position, rotation, field):
    with pytest.raises(GeometryError) as err:
        world_camera_from_frame("unity", position, rotation, AxisMapping.DEFAULT)
    assert err.value.field == field
