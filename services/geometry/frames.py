"""Conversions between the world frame (WCS) and the client frames: Unity, glTF/three.js, WCS.

Contract (DESIGN §4):

* World (WCS): right-handed, z up, metres.
* OpenCV camera: x right, y down, z forward; ``R_world_from_cam`` has the camera axes as columns.
* Unity: left-handed, y up, a camera looks along its +z. A site maps world to Unity by
  ``unity = S·w + o`` with ``S`` a signed axis permutation of determinant −1 (a reflection,
  because the world is right-handed and Unity left-handed). A camera's Unity rotation is
  ``S · R_world_from_cam · diag(1, −1, 1)``: OpenCV camera axes → Unity camera axes (y flips up).
* glTF / three.js: right-handed, y up, a camera looks along its −z. ``gltf = G·w`` with
  ``G = [[1,0,0],[0,0,1],[0,−1,0]]``; camera rotation ``G · R_world_from_cam · diag(1, −1, −1)``.
* An overlay rectangle's rotation equals its camera's rotation in every frame (paper 001
  eqs. 12–14), so with a Unity Quad scaled ``(width, height, 1)`` the photo's top-left pixel
  corner is the Quad's local ``(−½, +½)``; the same holds for a three.js ``PlaneGeometry``.
  In the WCS frame the rotation keeps OpenCV axes (y down): the top-left corner is local
  ``(−½, −½)``.

Quaternions are ``(x, y, z, w)`` with unit norm and ``w ≥ 0``; a quaternion ``q`` rotates a
vector ``v`` as ``R(q)·v`` in the coordinates of its frame. Unity's ``Quaternion * Vector3``
uses the same formula on its own (left-handed) coordinates, so the numbers carry over as is.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from services.geometry.errors import GeometryError
from services.geometry.overlay import OverlayRect

FloatArray = NDArray[np.float64]

FRAMES = ("unity", "gltf", "wcs")

# OpenCV camera axes (x right, y down, z forward) → Unity camera axes (x right, y up, z forward).
_CV_TO_UNITY_CAM = np.diag([1.0, -1.0, 1.0])
# OpenCV camera axes → glTF / three.js camera axes (x right, y up, looks along −z).
_CV_TO_GLTF_CAM = np.diag([1.0, -1.0, -1.0])
# glTF from world: (x, y, z) → (x, z, −y); a proper rotation (both frames right-handed).
GLTF_FROM_WORLD = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
GLTF_AXIS_MAPPING = "gltf = (x, z, -y)"
WCS_AXIS_MAPPING = "wcs"

_ORTHONORMAL_TOL = 1e-6
_VIEWER_QUATERNION_TOL = 1e-3


# --------------------------------------------------------------------------- axis mapping


@dataclass(frozen=True, eq=False)
class AxisMapping:
    """A site's world → Unity mapping ``unity = S·w + o``.

    ``S`` (3, 3) is a signed axis permutation with det(S) = −1; ``offset`` ``o`` (3,) is in
    metres (Unity units). Both are stored as read-only float arrays.
    """

    S: FloatArray
    offset: FloatArray

    DEFAULT: ClassVar[AxisMapping]

    def __post_init__(self) -> None:
        S = _signed_permutation(self.S)
        offset = _finite_vector(self.offset, 3, field="axis_mapping", what="offset")
        S.setflags(write=False)
        offset.setflags(write=False)
        object.__setattr__(self, "S", S)
        object.__setattr__(self, "offset", offset)

    @classmethod
    def from_spec(cls, spec: Mapping[str, Any] | None) -> AxisMapping:
        """Build from a stored spec ``{"matrix": [[...]] (3×3), "offset": [x, y, z]}``.

        ``None`` gives the default (the paper's swap of y and z, no offset); a missing
        ``offset`` means zero. Raises ``GeometryError(field="axis_mapping")`` on anything but a
        signed permutation of determinant −1 and a finite offset.
        """
        if spec is None:
            return cls.DEFAULT
        if not isinstance(spec, Mapping):
            raise GeometryError("axis mapping must be an object", field="axis_mapping")
        unknown = set(spec) - {"matrix", "offset"}
        if unknown:
            raise GeometryError(
                f"unknown axis mapping keys: {sorted(unknown)}", field="axis_mapping"
            )
        if "matrix" not in spec:
            raise GeometryError("axis mapping needs a 3×3 'matrix'", field="axis_mapping")
        offset = spec.get("offset", (0.0, 0.0, 0.0))
        return cls(S=_as_float_array(spec["matrix"], "matrix"), offset=_as_float_array(offset))

    def to_spec(self) -> dict[str, Any]:
        """The JSON-able spec that :meth:`from_spec` reads back."""
        return {
            "matrix": [[int(v) for v in row] for row in self.S],
            "offset": [float(v) for v in self.offset],
        }

    def describe(self, frame_name: str = "unity") -> str:
        """Human-readable mapping, e.g. ``"unity = (x, z, y) + (0, 0, 0)"``."""
        return f"{frame_name} = {_describe_matrix(self.S)} + ({_fmt_offset(self.offset)})"

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, AxisMapping):
            return NotImplemented
        return bool(np.array_equal(self.S, other.S) and np.array_equal(self.offset, other.offset))

    def __hash__(self) -> int:
        return hash((self.S.tobytes(), self.offset.tobytes()))


def _as_float_array(value: Any, what: str = "offset") -> FloatArray:
    try:
        return np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise GeometryError(f"axis mapping {what} must be numeric", field="axis_mapping") from exc


def _signed_permutation(value: Any) -> FloatArray:
    S = np.array(value, dtype=np.float64)
    if S.shape != (3, 3) or not np.all(np.isfinite(S)):
        raise GeometryError("axis mapping matrix must be a finite 3×3 matrix", field="axis_mapping")
    if not np.all(np.isin(S, (-1.0, 0.0, 1.0))):
        raise GeometryError(
            "axis mapping matrix entries must be -1, 0 or 1 (a signed axis permutation)",
            field="axis_mapping",
        )
    nonzero = S != 0
    if not (np.all(nonzero.sum(axis=0) == 1) and np.all(nonzero.sum(axis=1) == 1)):
        raise GeometryError(
            "axis mapping matrix must have exactly one non-zero entry per row and column",
            field="axis_mapping",
        )
    det = round(float(np.linalg.det(S)))
    if det != -1:
        # The world is right-handed and Unity left-handed: only a reflection maps one onto the
        # other without mirroring the scene.
        raise GeometryError(
            f"axis mapping must have determinant -1 (world right-handed, Unity left-handed), "
            f"got {det:+d}",
            field="axis_mapping",
        )
    return S


def _describe_matrix(S: FloatArray) -> str:
    names = ("x", "y", "z")
    parts = []
    for row in S:
        j = int(np.flatnonzero(row)[0])
        parts.append(("-" if row[j] < 0 else "") + names[j])
    return "(" + ", ".join(parts) + ")"


def _fmt_offset(offset: FloatArray) -> str:
    return ", ".join(f"{float(v) + 0.0:g}" for v in offset)  # + 0.0 turns -0 into 0


# --------------------------------------------------------------------------- validation helpers


def _finite_vector(value: ArrayLike, n: int, *, field: str, what: str) -> FloatArray:
    try:
        v = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise GeometryError(f"{what} must be numeric", field=field) from exc
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise GeometryError(f"{what} must be {n} finite numbers", field=field)
    return v


def _points(value: ArrayLike, *, field: str) -> FloatArray:
    """(3,) or (n, 3) finite array."""
    try:
        p = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise GeometryError("points must be numeric", field=field) from exc
    if p.shape[-1:] != (3,) or p.ndim > 2 or not np.all(np.isfinite(p)):
        raise GeometryError("points must have shape (3,) or (n, 3) and be finite", field=field)
    return p


def _rotation(value: ArrayLike, *, field: str) -> FloatArray:
    """A proper rotation matrix (orthonormal within 1e-6, det +1)."""
    try:
        R = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise GeometryError("rotation must be numeric", field=field) from exc
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise GeometryError("rotation must be a finite 3×3 matrix", field=field)
    if np.max(np.abs(R.T @ R - np.eye(3))) > _ORTHONORMAL_TOL:
        raise GeometryError("rotation matrix is not orthonormal", field=field)
    if np.linalg.det(R) <= 0:
        raise GeometryError("rotation matrix has determinant -1 (a reflection)", field=field)
    return R


def _frame(frame: str) -> str:
    if frame not in FRAMES:
        raise GeometryError(f"frame must be one of {', '.join(FRAMES)}; got {frame!r}", "frame")
    return frame


# The paper's swap of y and z (paper 001 §3.1), no offset.
AxisMapping.DEFAULT = AxisMapping(
    S=np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]]), offset=np.zeros(3)
)


# --------------------------------------------------------------------------- quaternions


def quaternion_xyzw_from_matrix(R: ArrayLike) -> FloatArray:
    """Unit quaternion ``(x, y, z, w)``, ``w ≥ 0``, of a proper rotation matrix (3, 3).

    Shepperd's method: the largest of the four diagonal combinations is used as the pivot, so
    there is no cancellation near 180° rotations. Raises ``GeometryError(field="rotation")``
    for a non-orthonormal matrix or a reflection.
    """
    R = _rotation(R, field="rotation")
    trace = R[0, 0] + R[1, 1] + R[2, 2]
    pivots = (trace, R[0, 0], R[1, 1], R[2, 2])
    i = int(np.argmax(pivots))
    if i == 0:
        w = 0.5 * math.sqrt(1.0 + trace)
        s = 0.25 / w
        q = ((R[2, 1] - R[1, 2]) * s, (R[0, 2] - R[2, 0]) * s, (R[1, 0] - R[0, 1]) * s, w)
    elif i == 1:
        x = 0.5 * math.sqrt(max(0.0, 1.0 + R[0, 0] - R[1, 1] - R[2, 2]))
        s = 0.25 / x
        q = (x, (R[0, 1] + R[1, 0]) * s, (R[0, 2] + R[2, 0]) * s, (R[2, 1] - R[1, 2]) * s)
    elif i == 2:
        y = 0.5 * math.sqrt(max(0.0, 1.0 - R[0, 0] + R[1, 1] - R[2, 2]))
        s = 0.25 / y
        q = ((R[0, 1] + R[1, 0]) * s, y, (R[1, 2] + R[2, 1]) * s, (R[0, 2] - R[2, 0]) * s)
    else:
        z = 0.5 * math.sqrt(max(0.0, 1.0 - R[0, 0] - R[1, 1] + R[2, 2]))
        s = 0.25 / z
        q = ((R[0, 2] + R[2, 0]) * s, (R[1, 2] + R[2, 1]) * s, z, (R[1, 0] - R[0, 1]) * s)
    quat = np.array(q, dtype=np.float64)
    quat /= np.linalg.norm(quat)
    if quat[3] < 0:
        quat = -quat
    return quat + 0.0  # no negative zeros in the API


def matrix_from_quaternion_xyzw(q: ArrayLike) -> FloatArray:
    """Rotation matrix (3, 3) of a unit quaternion ``(x, y, z, w)`` (norm within 1e-6 of 1)."""
    quat = _finite_vector(q, 4, field="rotation", what="quaternion")
    if abs(np.linalg.norm(quat) - 1.0) > _ORTHONORMAL_TOL:
        raise GeometryError("quaternion must have unit norm", field="rotation")
    x, y, z, w = quat / np.linalg.norm(quat)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


# --------------------------------------------------------------------------- Unity


def unity_from_world(points_world: ArrayLike, mapping: AxisMapping) -> FloatArray:
    """Unity positions ``S·w + o`` of world points, shape (3,) or (n, 3), metres."""
    p = _points(points_world, field="points_world")
    return p @ mapping.S.T + mapping.offset


def world_from_unity(points_unity: ArrayLike, mapping: AxisMapping) -> FloatArray:
    """World points ``Sᵀ·(u − o)`` of Unity positions (S is orthogonal), (3,) or (n, 3)."""
    p = _points(points_unity, field="points_unity")
    return (p - mapping.offset) @ mapping.S


def unity_direction_from_world(directions_world: ArrayLike, mapping: AxisMapping) -> FloatArray:
    """Unity directions ``S·d`` (no offset) of world directions, (3,) or (n, 3)."""
    d = _points(directions_world, field="directions_world")
    return d @ mapping.S.T


def unity_camera_rotation(R_world_from_cam: ArrayLike, mapping: AxisMapping) -> FloatArray:
    """Unity rotation matrix ``S · R_world_from_cam · diag(1, −1, 1)`` of an OpenCV camera.

    The result maps Unity camera axes (x right, y up, z forward) to Unity world axes; it is a
    proper rotation because det(S) = det(diag(1, −1, 1)) = −1.
    """
    R = _rotation(R_world_from_cam, field="R_world_from_cam")
    return mapping.S @ R @ _CV_TO_UNITY_CAM


def R_world_from_cam_from_unity(R_unity_camera: ArrayLike, mapping: AxisMapping) -> FloatArray:
    """Inverse of :func:`unity_camera_rotation`: ``Sᵀ · R_unity · diag(1, −1, 1)``."""
    R = _rotation(R_unity_camera, field="R_unity_camera")
    return mapping.S.T @ R @ _CV_TO_UNITY_CAM


# --------------------------------------------------------------------------- glTF / three.js


def gltf_from_world(points_world: ArrayLike) -> FloatArray:
    """glTF positions ``G·w`` = ``(x, z, −y)`` of world points, (3,) or (n, 3)."""
    p = _points(points_world, field="points_world")
    return p @ GLTF_FROM_WORLD.T


def world_from_gltf(points_gltf: ArrayLike) -> FloatArray:
    """World points ``Gᵀ·g`` of glTF positions, (3,) or (n, 3)."""
    p = _points(points_gltf, field="points_gltf")
    return p @ GLTF_FROM_WORLD


def gltf_camera_rotation(R_world_from_cam: ArrayLike) -> FloatArray:
    """glTF / three.js rotation ``G · R_world_from_cam · diag(1, −1, −1)`` (camera looks −z)."""
    R = _rotation(R_world_from_cam, field="R_world_from_cam")
    return GLTF_FROM_WORLD @ R @ _CV_TO_GLTF_CAM


def R_world_from_cam_from_gltf(R_gltf_camera: ArrayLike) -> FloatArray:
    """Inverse of :func:`gltf_camera_rotation`: ``Gᵀ · R_gltf · diag(1, −1, −1)``."""
    R = _rotation(R_gltf_camera, field="R_gltf_camera")
    return GLTF_FROM_WORLD.T @ R @ _CV_TO_GLTF_CAM


# --------------------------------------------------------------------------- any frame


def position_in_frame(frame: str, points_world: ArrayLike, mapping: AxisMapping) -> FloatArray:
    """World points, (3,) or (n, 3), expressed in ``frame`` ("unity", "gltf" or "wcs")."""
    frame = _frame(frame)
    if frame == "unity":
        return unity_from_world(points_world, mapping)
    if frame == "gltf":
        return gltf_from_world(points_world)
    return _points(points_world, field="points_world").copy()


def rotation_in_frame(frame: str, R_world_from_cam: ArrayLike, mapping: AxisMapping) -> FloatArray:
    """A camera's (or its overlay's) rotation matrix in ``frame``."""
    frame = _frame(frame)
    if frame == "unity":
        return unity_camera_rotation(R_world_from_cam, mapping)
    if frame == "gltf":
        return gltf_camera_rotation(R_world_from_cam)
    return _rotation(R_world_from_cam, field="R_world_from_cam").copy()


def axis_mapping_name(frame: str, mapping: AxisMapping) -> str:
    """The ``axis_mapping`` string a posed answer in ``frame`` carries."""
    frame = _frame(frame)
    if frame == "unity":
        return mapping.describe()
    return GLTF_AXIS_MAPPING if frame == "gltf" else WCS_AXIS_MAPPING


def _xyz(v: FloatArray) -> dict[str, float]:
    return {"x": float(v[0]) + 0.0, "y": float(v[1]) + 0.0, "z": float(v[2]) + 0.0}


def _xyzw(q: FloatArray) -> dict[str, float]:
    return {k: float(v) + 0.0 for k, v in zip(("x", "y", "z", "w"), q, strict=True)}


def _matrix(R: FloatArray) -> list[list[float]]:
    return [[float(v) + 0.0 for v in row] for row in R]


def posed_camera(
    frame: str,
    R_world_from_cam: ArrayLike,
    camera_center_world: ArrayLike,
    K: ArrayLike,
    width: int,
    height: int,
    mapping: AxisMapping,
) -> dict[str, Any]:
    """A camera ready to apply in ``frame``.

    ``R_world_from_cam`` (3, 3) OpenCV axes; ``camera_center_world`` (3,) metres; ``K`` (3, 3)
    pixels; ``width``/``height`` the image size in pixels. Returns ``frame``, ``axis_mapping``,
    ``position`` {x,y,z}, ``rotation`` {x,y,z,w}, ``rotation_matrix`` (3×3 rows),
    ``vertical_fov_deg`` = 2·atan(h / (2·fy)), ``horizontal_fov_deg`` = 2·atan(w / (2·fx)) and
    ``lens_shift`` = {x: −(cx − w/2)/w, y: (cy − h/2)/h} (Unity physical camera; zero for a
    centred principal point).
    """
    frame = _frame(frame)
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise GeometryError("K must be a finite 3×3 matrix with fx, fy > 0", field="K")
    for name, value in (("width", width), ("height", height)):
        if isinstance(value, bool) or not isinstance(value, numbers.Real) or not value > 0:
            raise GeometryError(f"image {name} must be a positive number", field=name)
    center = _finite_vector(camera_center_world, 3, field="camera_center_world", what="centre")
    R = rotation_in_frame(frame, R_world_from_cam, mapping)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    return {
        "frame": frame,
        "axis_mapping": axis_mapping_name(frame, mapping),
        "position": _xyz(position_in_frame(frame, center, mapping)),
        "rotation": _xyzw(quaternion_xyzw_from_matrix(R)),
        "rotation_matrix": _matrix(R),
        "vertical_fov_deg": math.degrees(2.0 * math.atan(height / (2.0 * fy))),
        "horizontal_fov_deg": math.degrees(2.0 * math.atan(width / (2.0 * fx))),
        "lens_shift": {"x": -(cx - width / 2.0) / width + 0.0, "y": (cy - height / 2.0) / height},
    }


def posed_overlay(frame: str, overlay: OverlayRect, mapping: AxisMapping) -> dict[str, Any]:
    """An overlay rectangle ready to apply in ``frame``.

    Returns ``frame``, ``axis_mapping``, ``position`` (its centre), ``rotation`` {x,y,z,w} and
    ``rotation_matrix`` (equal to its camera's, eqs. 12–14), ``width``/``height`` (metres),
    ``distance`` (h3, metres along the optical axis) and ``corners``: four {x,y,z} in the order
    top-left, top-right, bottom-right, bottom-left image corners.
    """
    frame = _frame(frame)
    if not isinstance(overlay, OverlayRect):
        raise GeometryError("overlay must be an OverlayRect", field="overlay")
    R = rotation_in_frame(frame, overlay.R_world_from_overlay, mapping)
    return {
        "frame": frame,
        "axis_mapping": axis_mapping_name(frame, mapping),
        "position": _xyz(position_in_frame(frame, overlay.center, mapping)),
        "rotation": _xyzw(quaternion_xyzw_from_matrix(R)),
        "rotation_matrix": _matrix(R),
        "width": float(overlay.width),
        "height": float(overlay.height),
        "distance": float(overlay.distance),
        "corners": [_xyz(c) for c in position_in_frame(frame, overlay.corners, mapping)],
    }


def world_camera_from_frame(
    frame: str, position: ArrayLike, rotation_xyzw: ArrayLike, mapping: AxisMapping
) -> tuple[FloatArray, FloatArray]:
    """A viewer camera given in ``frame`` → ``(R_world_from_cam (3, 3) OpenCV axes, centre (3,))``.

    ``rotation_xyzw`` is normalised when its norm is within 1e-3 of 1 (clients send floats
    rounded to a few digits); otherwise ``GeometryError(field="viewer.rotation")``.
    """
    frame = _frame(frame)
    p = _finite_vector(position, 3, field="viewer.position", what="viewer position")
    q = _finite_vector(rotation_xyzw, 4, field="viewer.rotation", what="viewer rotation")
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > _VIEWER_QUATERNION_TOL:
        raise GeometryError(
            f"viewer rotation must be a unit quaternion (norm {norm:.6g})", field="viewer.rotation"
        )
    R_frame = matrix_from_quaternion_xyzw(q / norm)
    if frame == "unity":
        return R_world_from_cam_from_unity(R_frame, mapping), world_from_unity(p, mapping)
    if frame == "gltf":
        return R_world_from_cam_from_gltf(R_frame), world_from_gltf(p)
    return R_frame, p
