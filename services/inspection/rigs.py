"""Camera rigs (paper 000): cameras with constant relative poses `cam_from_rig` (assumption
3: rigid mechanical assembly), registered jointly per capture.

A capture's keypoints, seen in any of its cameras, give one rig pose by minimising the
reprojection error over every camera at once (paper 000 eq. 1,
Σᵢⱼ ‖xⱼⁱ − π(Kⁱ·(cam_from_rigⁱ ∘ rig_from_world)·Xⱼ)‖²): a generalized absolute pose,
LO-RANSAC then Levenberg–Marquardt (pycolmap). A VIO pose (the paper's RealSense T265) may seed
the refinement. For comparison every camera with enough keypoints is also registered alone by
PnP (services/geometry/pnp.py) and the rig pose it implies is reported.

Frames: x_cam = R_cam_from_rig·x_rig + t; x_rig = R_rig_from_world·X + t (OpenCV camera axes).
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pycolmap
from sqlalchemy import select
from sqlalchemy.orm import Session

from models import Camera, Rig, RigCamera, RigCapture
from services.catalog import get_row, get_site
from services.errors import Conflict, InvalidInput, NotFound
from services.geometry.camera import camera_center, rotation_angle_deg
from services.geometry.errors import GeometryError
from services.geometry.frames import matrix_from_quaternion_xyzw, quaternion_xyzw_from_matrix
from services.geometry.pnp import solve_pnp


@dataclass(frozen=True)
class RigModel:
    K: list[np.ndarray]  # (3, 3) per camera
    sizes: list[tuple[int, int]]
    R_cam_from_rig: list[np.ndarray]
    t_cam_from_rig: list[np.ndarray]


@dataclass(frozen=True)
class Pose:
    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,)

    def inverse(self) -> Pose:
        return Pose(self.R.T, -self.R.T @ self.t)


def _rotation(spec: dict[str, Any], field: str) -> np.ndarray:
    if spec.get("rotation_matrix") is not None:
        R = np.asarray(spec["rotation_matrix"], dtype=float)
        if (
            R.shape != (3, 3)
            or not np.allclose(R @ R.T, np.eye(3), atol=1e-6)
            or np.linalg.det(R) < 0
        ):
            raise InvalidInput(
                "rotation_matrix must be a rotation (orthonormal, det +1)", field=field
            )
        return R
    q = spec["rotation"]
    vec = np.array([q["x"], q["y"], q["z"], q["w"]], dtype=float)
    if not 0.99 < np.linalg.norm(vec) < 1.01:
        raise InvalidInput("the rotation quaternion must have unit norm", field=field)
    return matrix_from_quaternion_xyzw(vec / np.linalg.norm(vec))


def pose_from_spec(spec: dict[str, Any], field: str) -> Pose:
    return Pose(_rotation(spec, field), np.asarray(spec["translation"], dtype=float))


def pose_dict(pose: Pose) -> dict[str, Any]:
    q = quaternion_xyzw_from_matrix(pose.R)
    return {
        "rotation": dict(zip("xyzw", (float(v) for v in q), strict=True)),
        "rotation_matrix": pose.R.tolist(),
        "translation": pose.t.tolist(),
    }


def _colmap(model: RigModel):
    cams = [
        pycolmap.Camera(
            model="PINHOLE",
            width=w,
            height=h,
            params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]],
        )
        for K, (w, h) in zip(model.K, model.sizes, strict=True)
    ]
    rigs = [
        pycolmap.Rigid3d(pycolmap.Rotation3d(R), t)
        for R, t in zip(model.R_cam_from_rig, model.t_cam_from_rig, strict=True)
    ]
    return cams, rigs


def reprojection_errors(
    model: RigModel, rig_from_world: Pose, uv: np.ndarray, X: np.ndarray, cam: np.ndarray
) -> np.ndarray:
    """Pixel error of every observation under a rig pose (inf behind the camera)."""
    err = np.empty(len(uv))
    xr = X @ rig_from_world.R.T + rig_from_world.t
    for i, K in enumerate(model.K):
        m = cam == i
        if not m.any():
            continue
        xc = xr[m] @ model.R_cam_from_rig[i].T + model.t_cam_from_rig[i]
        z = xc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            p = (xc @ K.T)[:, :2] / z[:, None]
        e = np.linalg.norm(p - uv[m], axis=1)
        e[z <= 0] = np.inf
        err[m] = e
    return err


@dataclass(frozen=True)
class JointResult:
    rig_from_world: Pose
    inliers: np.ndarray
    initialised_from: str  # ransac | vio


def register_joint(
    model: RigModel,
    uv: np.ndarray,
    X: np.ndarray,
    cam: np.ndarray,
    *,
    max_error_px: float = 4.0,
    initial_rig_from_world: Pose | None = None,
) -> JointResult:
    """Generalized absolute pose of the rig (eq. 1) from observations in any camera."""
    if len(uv) < 3:
        raise InvalidInput("a rig capture needs at least 3 observations", field="observations")
    cams, rigs = _colmap(model)
    idx = [int(c) for c in cam]
    options = pycolmap.RANSACOptions()
    options.max_error = float(max_error_px)
    options.random_seed = 0
    candidates: list[JointResult] = []
    res = pycolmap.estimate_and_refine_generalized_absolute_pose(
        uv, X, idx, rigs, cams, estimation_options=options
    )
    if res is not None:
        rw = res["rig_from_world"]
        pose = Pose(np.asarray(rw.rotation.matrix()), np.asarray(rw.translation).reshape(3))
        candidates.append(JointResult(pose, np.asarray(res["inlier_mask"], bool), "ransac"))
    if initial_rig_from_world is not None:
        pose = initial_rig_from_world
        # widen the gate first (VIO drifts), then refine twice with the gate narrowing
        for gate in (20 * max_error_px, 4 * max_error_px, max_error_px):
            mask = reprojection_errors(model, pose, uv, X, cam) < gate
            if mask.sum() < 3:
                break
            out = pycolmap.refine_generalized_absolute_pose(
                pycolmap.Rigid3d(pycolmap.Rotation3d(pose.R), pose.t), uv, X, mask, idx, rigs, cams
            )
            if out is None:
                break
            rw = out["rig_from_world"]
            pose = Pose(np.asarray(rw.rotation.matrix()), np.asarray(rw.translation).reshape(3))
        mask = reprojection_errors(model, pose, uv, X, cam) < max_error_px
        candidates.append(JointResult(pose, mask, "vio"))
    if not candidates:
        raise InvalidInput("no rig pose explains these observations", field="observations")

    def score(c: JointResult) -> tuple[int, float]:
        e = reprojection_errors(model, c.rig_from_world, uv, X, cam)[c.inliers]
        return (-int(c.inliers.sum()), float(np.sqrt(np.mean(e**2))) if len(e) else math.inf)

    return min(candidates, key=score)


def cam_from_world(model: RigModel, i: int, rig_from_world: Pose) -> Pose:
    R = model.R_cam_from_rig[i] @ rig_from_world.R
    t = model.R_cam_from_rig[i] @ rig_from_world.t + model.t_cam_from_rig[i]
    return Pose(R, t)


def rig_from_camera_pose(model: RigModel, i: int, cam_from_world_pose: Pose) -> Pose:
    """The rig pose a single camera's pose implies: rig_from_world = cam_from_rig⁻¹ ∘ …"""
    Rc, tc = model.R_cam_from_rig[i], model.t_cam_from_rig[i]
    return Pose(Rc.T @ cam_from_world_pose.R, Rc.T @ (cam_from_world_pose.t - tc))


def register_single(
    model: RigModel, uv: np.ndarray, X: np.ndarray, cam: np.ndarray, *, min_points: int = 6
) -> dict[int, Pose]:
    """Camera-by-camera PnP (cameras with fewer than `min_points` keypoints are skipped)."""
    out: dict[int, Pose] = {}
    for i, K in enumerate(model.K):
        m = cam == i
        if m.sum() < min_points:
            continue
        try:
            sol = solve_pnp(X[m], uv[m], K)
        except GeometryError:
            continue
        out[i] = Pose(sol.R_cam_from_world, sol.t_cam_from_world)
    return out


def pose_difference(a: Pose, b: Pose) -> tuple[float, float]:
    """(rotation angle in degrees, distance between the poses' origins in metres)."""
    return rotation_angle_deg(a.R, b.R), float(
        np.linalg.norm(camera_center(a.R, a.t) - camera_center(b.R, b.t))
    )


# ------------------------------------------------------------------------------ persistence


def create_rig(session: Session, site_id: int, *, name: str, cameras: list[dict]) -> Rig:
    site = get_site(session, site_id)
    if session.scalar(select(Rig.id).where(Rig.site_id == site.id, Rig.name == name)):
        raise Conflict(f"site {site.id} already has a rig named {name!r}", field="name")
    names = [c["name"] for c in cameras]
    if len(set(names)) != len(names):
        raise InvalidInput("rig camera names must be unique", field="cameras")
    rig = Rig(site_id=site.id, name=name)
    for i, c in enumerate(cameras):
        pose = pose_from_spec(c["cam_from_rig"], f"cameras.{i}.cam_from_rig")
        if c.get("camera_id") is not None and get_row(session, Camera, c["camera_id"]) is None:
            raise InvalidInput(
                f"camera {c['camera_id']} does not exist", field=f"cameras.{i}.camera_id"
            )
        k = c["intrinsics"]
        rig.cameras.append(
            RigCamera(
                index=i,
                name=c["name"],
                camera_id=c.get("camera_id"),
                width=k["width"],
                height=k["height"],
                fx=k["fx"],
                fy=k["fy"],
                cx=k["cx"],
                cy=k["cy"],
                R_cam_from_rig=pose.R.tolist(),
                t_cam_from_rig=pose.t.tolist(),
            )
        )
    session.add(rig)
    session.flush()
    return rig


def get_rig(session: Session, rig_id: int) -> Rig:
    rig = get_row(session, Rig, rig_id)
    if rig is None:
        raise NotFound(f"rig {rig_id} does not exist")
    return rig


def model_of(rig: Rig) -> RigModel:
    cams = rig.cameras
    return RigModel(
        K=[np.array([[c.fx, 0, c.cx], [0, c.fy, c.cy], [0, 0, 1.0]]) for c in cams],
        sizes=[(c.width, c.height) for c in cams],
        R_cam_from_rig=[np.asarray(c.R_cam_from_rig, dtype=float) for c in cams],
        t_cam_from_rig=[np.asarray(c.t_cam_from_rig, dtype=float) for c in cams],
    )


def rig_dict(rig: Rig) -> dict[str, Any]:
    return {
        "id": rig.id,
        "site_id": rig.site_id,
        "name": rig.name,
        "cameras": [
            {
                "index": c.index,
                "name": c.name,
                "camera_id": c.camera_id,
                "intrinsics": {
                    "fx": c.fx,
                    "fy": c.fy,
                    "cx": c.cx,
                    "cy": c.cy,
                    "width": c.width,
                    "height": c.height,
                },
                "cam_from_rig": pose_dict(
                    Pose(np.asarray(c.R_cam_from_rig), np.asarray(c.t_cam_from_rig))
                ),
            }
            for c in rig.cameras
        ],
        "created_at": rig.created_at,
    }


def _camera_answer(model: RigModel, name: str, i: int, pose: Pose, errors: np.ndarray) -> dict:
    return {
        "index": i,
        "name": name,
        "cam_from_world": pose_dict(pose),
        "world_from_cam": pose_dict(pose.inverse()),
        "camera_center": camera_center(pose.R, pose.t).tolist(),
        "n_observations": int(len(errors)),
        "rms_px": float(np.sqrt(np.mean(errors**2))) if len(errors) else None,
    }


def register_capture(
    session: Session,
    rig_id: int,
    observations: list[dict],
    *,
    initial_world_from_rig: dict | None = None,
    max_error_px: float = 4.0,
    captured_at: dt.datetime | None = None,
    created_by: str | None = None,
) -> RigCapture:
    """Register one capture jointly and camera by camera; keep the answer."""
    rig = get_rig(session, rig_id)
    model = model_of(rig)
    by_name = {c.name: c.index for c in rig.cameras}
    unknown = sorted({o["camera"] for o in observations} - set(by_name))
    if unknown:
        raise InvalidInput(f"rig {rig.id} has no camera named {unknown[0]!r}", field="observations")
    uv = np.array([[o["x"], o["y"]] for o in observations], dtype=float)
    X = np.array([[o["X"], o["Y"], o["Z"]] for o in observations], dtype=float)
    cam = np.array([by_name[o["camera"]] for o in observations], dtype=np.int64)
    initial = None
    if initial_world_from_rig is not None:
        initial = pose_from_spec(initial_world_from_rig, "initial_world_from_rig").inverse()
    joint = register_joint(
        model, uv, X, cam, max_error_px=max_error_px, initial_rig_from_world=initial
    )
    err = reprojection_errors(model, joint.rig_from_world, uv, X, cam)
    cameras = []
    for c in rig.cameras:
        m = (cam == c.index) & joint.inliers
        cameras.append(
            _camera_answer(
                model, c.name, c.index, cam_from_world(model, c.index, joint.rig_from_world), err[m]
            )
        )
    single = []
    for i, pose in register_single(model, uv, X, cam).items():
        m = cam == i
        e = reprojection_errors(model, rig_from_camera_pose(model, i, pose), uv[m], X[m], cam[m])
        implied = rig_from_camera_pose(model, i, pose)
        d_rot, d_pos = pose_difference(implied, joint.rig_from_world)
        single.append(
            {
                **_camera_answer(model, rig.cameras[i].name, i, pose, e[np.isfinite(e)]),
                "implied_world_from_rig": pose_dict(implied.inverse()),
                "vs_joint_rotation_deg": d_rot,
                "vs_joint_position_m": d_pos,
            }
        )
    inl = joint.inliers
    result = {
        "method": "generalized absolute pose (LO-RANSAC + LM, pycolmap), paper 000 eq. 1",
        "initialised_from": joint.initialised_from,
        "rig": {
            "rig_from_world": pose_dict(joint.rig_from_world),
            "world_from_rig": pose_dict(joint.rig_from_world.inverse()),
            "position": camera_center(joint.rig_from_world.R, joint.rig_from_world.t).tolist(),
        },
        "cameras": cameras,
        "n_observations": int(len(uv)),
        "n_inliers": int(inl.sum()),
        "rms_px": float(np.sqrt(np.mean(err[inl] ** 2))) if inl.any() else float("nan"),
        "single_camera": single,
        "frame": "wcs",
    }
    capture = RigCapture(
        rig_id=rig.id,
        captured_at=captured_at,
        R_rig_from_world=joint.rig_from_world.R.tolist(),
        t_rig_from_world=joint.rig_from_world.t.tolist(),
        result=result,
        created_by=created_by,
    )
    session.add(capture)
    session.flush()
    return capture


def capture_dict(capture: RigCapture) -> dict[str, Any]:
    from services.inspection.capture_photos import photo_dict

    return {
        "id": capture.id,
        "rig_id": capture.rig_id,
        **capture.result,
        "photos": [photo_dict(p) for p in capture.photos],
        "captured_at": capture.captured_at,
        "created_at": capture.created_at,
    }
