"""A synthetic substation reproducing paper 001's experiment set (§6, Table 1, Fig. 12).

Three centre-break disconnectors, each with three phases (lines A, B, C) 3 m apart on a steel
structure 2.5 m high, and the 12-keypoint convention of Fig. 12 per phase. Eight fixed views as
in Table 1 (thermal T1–T3 720×624, colour C1–C5 1280×1024) with the true focal scales the paper
found (Table 2). Keypoints are the projections through the true camera plus 0.5 px Gaussian
noise, keeping those inside the image. Pure numpy; the API layer loads it into the database.

World frame: right-handed, z up, metres; cameras in the OpenCV convention (DESIGN §4).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from services.geometry.camera import intrinsics_from_focal_scale, project_points
from services.geometry.errors import GeometryError

FloatArray = NDArray[np.float64]

PIXEL_NOISE_SD = 0.5  # px, the manual keypoint clicking noise we simulate

PHASES = ("A", "B", "C")
PHASE_SPACING = 3.0  # m between lines, across the bay (world y)
STRUCTURE_HEIGHT = 2.5  # m, top of the steel base

# Fig. 12 convention, per phase, in the phase's frame: x along the blades, y across the bay,
# z up from the ground (metres). Two rotating insulator columns carry the half blades, which
# meet at the centre when the disconnector is closed.
PHASE_KEYPOINTS: dict[int, tuple[float, float, float]] = {
    1: (-1.25, 0.0, 5.05),  # left terminal pad
    2: (1.25, 0.0, 5.05),  # right terminal pad
    3: (-0.95, 0.0, 4.85),  # left blade hinge
    4: (0.95, 0.0, 4.85),  # right blade hinge
    5: (-0.12, 0.0, 4.95),  # left blade tip (male contact)
    6: (0.12, 0.0, 4.95),  # right jaw contact
    7: (-0.95, 0.0, 4.65),  # left insulator top
    8: (0.95, 0.0, 4.65),  # right insulator top
    9: (-0.95, 0.0, 2.75),  # left insulator bottom (rotating base)
    10: (0.95, 0.0, 2.75),  # right insulator bottom (rotating base)
    11: (0.0, -0.35, 2.45),  # drive lever on the base beam, in front of the columns
    12: (-1.1, -0.35, 0.0),  # front-left structure foot at the ground
}

# Asset k: (name, scada tag, base centre in the world (m), yaw of its blade axis (deg)).
_ASSETS = (
    ("Disconnector 1", "SS1.Q1", (0.0, 0.0, 0.0), 0.0),
    ("Disconnector 2", "SS1.Q2", (14.0, 0.0, 0.0), 0.0),
    ("Disconnector 3", "SS1.Q3", (28.0, 0.0, 0.0), 0.0),
)


@dataclass(frozen=True)
class AssetSpec:
    """One disconnector: ``model_keypoints`` maps "A1".."C12" to world points (3,), metres."""

    name: str
    kind: str
    scada_tag: str
    model_keypoints: dict[str, FloatArray]


@dataclass(frozen=True)
class CameraSpec:
    """One fixed view with its true pose (OpenCV, x_cam = R·X + t) and noisy keypoints (px)."""

    name: str
    asset_name: str
    mode: str
    width: int
    height: int
    focal_scale_true: float
    R_cam_from_world_true: FloatArray
    t_cam_from_world_true: FloatArray
    keypoints: dict[str, FloatArray] = field(default_factory=dict)

    @property
    def K_true(self) -> FloatArray:
        """True intrinsics: fx = fy = f·h, principal point at the image centre (paper §3.2)."""
        return intrinsics_from_focal_scale(self.focal_scale_true, self.width, self.height)


@dataclass(frozen=True)
class SubstationScene:
    site: dict[str, str]
    assets: list[AssetSpec]
    cameras: list[CameraSpec]

    def asset(self, name: str) -> AssetSpec:
        return next(a for a in self.assets if a.name == name)

    def camera(self, name: str) -> CameraSpec:
        return next(c for c in self.cameras if c.name == name)


@dataclass(frozen=True)
class _View:
    """How a Table 1 experiment looks at its asset."""

    name: str
    asset: int  # 0-based index into _ASSETS
    mode: str
    focal_scale: float  # Table 2
    lines: tuple[str, ...]  # the lines the view is aimed at (Table 1 "detail")
    azimuth_deg: float  # direction from the aim point to the camera, from world −y towards +x
    distance: float  # m, horizontal, from the aim point
    height: float  # m, camera height above the ground
    aim_z: float  # m, height of the aim point
    aim_dy: float  # m, shift of the aim point across the bay (world y)
    hidden: frozenset[str]  # keypoints the operator cannot see from here (occluded)


_THERMAL = (720, 624)
_COLOR = (1280, 1024)


def _hidden(*names: str) -> frozenset[str]:
    return frozenset(names)


# Oblique views (40–65° off the bays' normal), 15–40 m away, 5–10 m high, all from the −y side
# (line A nearest). The hidden sets stand in for occlusion (declared, not ray-traced) so that
# the counts match Table 2 (n = 32; 30 for T3 and C3): the far line's insulator bases, drive
# lever and foot (9–12) hide behind the nearer lines' structures; in the B–C views the near
# line A's lower parts are masked by the neighbouring bay. C3 also cuts C2 at the frame edge.
# fmt: off
_VIEWS = (
    #     name  asset mode      f     lines         az     dist  height aim_z aim_dy hidden
    _View("T1", 0, "thermal", 1.34, PHASES,     -50.0, 15.0, 6.0, 2.75, 0.0,
          _hidden("C9", "C10", "C11", "C12")),
    _View("T2", 1, "thermal", 0.94, PHASES,      45.0, 15.0, 6.0, 2.75, 0.0,
          _hidden("C9", "C10", "C11", "C12")),
    _View("T3", 2, "thermal", 1.10, PHASES,     -55.0, 16.0, 7.0, 2.75, 0.0,
          _hidden("C9", "C10", "C11", "C12", "B11", "B12")),
    _View("C1", 0, "color",   1.30, ("A", "B"),  40.0, 15.0, 5.0, 3.0,  0.0,
          _hidden("C9", "C10", "C11", "C12")),
    _View("C2", 0, "color",   1.80, ("B", "C"), -55.0, 17.0, 5.0, 3.0,  0.0,
          _hidden("A9", "A10", "A11", "A12")),
    _View("C3", 1, "color",   2.00, ("A", "B"),  65.0, 16.0, 7.0, 2.0, -0.75,  # C2 out of frame
          _hidden("C7", "C9", "C10", "C11", "C12")),
    _View("C4", 1, "color",   1.79, ("B", "C"), -55.0, 18.0, 5.0, 3.0,  0.0,
          _hidden("A9", "A10", "A11", "A12")),
    _View("C5", 2, "color",   2.13, PHASES,      55.0, 20.0, 5.0, 3.0,  0.0,
          _hidden("C9", "C10", "C11", "C12")),
)
# fmt: on


def look_at(
    center_world: ArrayLike, target_world: ArrayLike, up: ArrayLike = (0.0, 0.0, 1.0)
) -> tuple[FloatArray, FloatArray]:
    """``(R_cam_from_world (3, 3), t_cam_from_world (3,))`` of an OpenCV camera at
    ``center_world`` looking at ``target_world`` (metres), with image "up" towards ``up``.

    Camera z = unit(target − centre), x = unit(z × up) (right), y = z × x (down in the image).
    """
    C = np.asarray(center_world, dtype=np.float64).reshape(3)
    target = np.asarray(target_world, dtype=np.float64).reshape(3)
    up_v = np.asarray(up, dtype=np.float64).reshape(3)
    z = target - C
    if not np.all(np.isfinite(z)) or np.linalg.norm(z) < 1e-9:
        raise GeometryError("look_at needs distinct, finite centre and target", field="target")
    z /= np.linalg.norm(z)
    x = np.cross(z, up_v)
    if np.linalg.norm(x) < 1e-9:
        raise GeometryError("viewing direction is parallel to 'up'", field="up")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R_cam_from_world = np.vstack([x, y, z])
    return R_cam_from_world, -R_cam_from_world @ C


def _asset_keypoints(base: tuple[float, float, float], yaw_deg: float) -> dict[str, FloatArray]:
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    R_world_from_asset = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    points = {}
    for i_phase, phase in enumerate(PHASES):
        y_phase = (i_phase - 1) * PHASE_SPACING
        for k, local in PHASE_KEYPOINTS.items():
            p_asset = np.array(local) + (0.0, y_phase, 0.0)
            points[f"{phase}{k}"] = R_world_from_asset @ p_asset + np.asarray(base)
    return points


def _view_camera(view: _View, keypoints: dict[str, FloatArray]) -> tuple[FloatArray, FloatArray]:
    aimed = np.array([p for n, p in keypoints.items() if n[0] in view.lines])
    aim = aimed.mean(axis=0)
    aim[2] = view.aim_z
    aim[1] += view.aim_dy
    az = np.radians(view.azimuth_deg)
    direction = np.array([np.sin(az), -np.cos(az), 0.0])  # horizontal, from the aim point
    center = aim + view.distance * direction
    center[2] = view.height
    return look_at(center, aim)


def build_substation(seed: int = 0) -> SubstationScene:
    """The demo scene; keypoint noise is drawn from ``numpy.random.default_rng(seed)``."""
    rng = np.random.default_rng(seed)
    assets = [
        AssetSpec(name, "disconnector", tag, _asset_keypoints(base, yaw))
        for name, tag, base, yaw in _ASSETS
    ]
    cameras = []
    for view in _VIEWS:
        asset = assets[view.asset]
        width, height = _THERMAL if view.mode == "thermal" else _COLOR
        R, t = _view_camera(view, asset.model_keypoints)
        names = list(asset.model_keypoints)
        X = np.array([asset.model_keypoints[n] for n in names])
        K = intrinsics_from_focal_scale(view.focal_scale, width, height)
        q = project_points(X, K, R, t) + rng.normal(0.0, PIXEL_NOISE_SD, size=(len(X), 2))
        depth = X @ R[2] + t[2]
        inside = (
            (depth > 0) & (q[:, 0] >= 0) & (q[:, 0] < width) & (q[:, 1] >= 0) & (q[:, 1] < height)
        )
        keypoints = {n: q[i] for i, n in enumerate(names) if inside[i] and n not in view.hidden}
        cameras.append(
            CameraSpec(
                name=view.name,
                asset_name=asset.name,
                mode=view.mode,
                width=width,
                height=height,
                focal_scale_true=view.focal_scale,
                R_cam_from_world_true=R,
                t_cam_from_world_true=t,
                keypoints=keypoints,
            )
        )
    site = {
        "name": "Demo substation",
        "kind": "substation",
        "description": (
            "Synthetic 3-bay substation after paper 001 §6: three disconnectors, three "
            "thermal and five colour views (Table 1), true focal scales of Table 2."
        ),
    }
    return SubstationScene(site=site, assets=assets, cameras=cameras)
