"""Register a camera onto its asset's model from named keypoints (paper 001 §3–4, DESIGN §5)
and present registrations in the frame a client asks for (DESIGN §4)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from models import Camera, Registration
from services.catalog import axis_mapping_of, get_camera, get_row
from services.errors import InvalidInput, NotFound
from services.events import publish
from services.geometry.calibrated import DISTORTION_NAMES, distortion_vector, undistort_pixels
from services.geometry.errors import GeometryError
from services.geometry.focal import CalibrationResult, calibrate
from services.geometry.frames import posed_camera, posed_overlay, world_camera_from_frame
from services.geometry.overlay import OverlayRect, overlay_points, overlay_rectangle
from services.geometry.quality import viewer_quality
from services.geometry.scan import check_scan_range
from services.geometry.scan import focal_scan as scan_focal_scales
from services.pagination import Page, paginate

FRAMES = ("unity", "gltf", "wcs")


@dataclass(frozen=True)
class CalibrationRequest:
    method: str = "auto"
    f_min: float = 0.4
    f_max: float = 4.0
    max_iterations: int = 50
    epsilon: float = 1e-5
    overlay_width: float | None = None
    principal_point: str = "auto"
    estimate_k1: bool = False


@dataclass(frozen=True)
class Correspondences:
    names: list[str]
    points_world: np.ndarray  # (n, 3) metres
    points_image: np.ndarray  # (n, 2) pixels
    unmatched: list[str]  # camera keypoints with no model keypoint of that name


def correspondences(camera: Camera) -> Correspondences:
    """Match the camera's keypoints to the asset's model keypoints by name."""
    model = {kp.name: (kp.x, kp.y, kp.z) for kp in camera.asset.model_keypoints}
    names, world, image, unmatched = [], [], [], []
    for kp in camera.keypoints:
        if kp.name in model:
            names.append(kp.name)
            world.append(model[kp.name])
            image.append((kp.x, kp.y))
        else:
            unmatched.append(kp.name)
    return Correspondences(
        names,
        np.asarray(world, dtype=np.float64).reshape(-1, 3),
        np.asarray(image, dtype=np.float64).reshape(-1, 2),
        unmatched,
    )


def _known_K(camera: Camera) -> np.ndarray | None:
    if not camera.intrinsics:
        return None
    i = camera.intrinsics
    return np.array([[i["fx"], 0.0, i["cx"]], [0.0, i["fy"], i["cy"]], [0.0, 0.0, 1.0]])


def _known_distortion(camera: Camera) -> dict[str, float] | None:
    """The camera's lens distortion {k1, k2, p1, p2, k3} when any coefficient is non-zero."""
    if not camera.intrinsics:
        return None
    d = {k: float(camera.intrinsics[k]) for k in DISTORTION_NAMES if k in camera.intrinsics}
    return d if any(d.values()) else None


def calibrate_camera(
    session: Session, camera_id: int, request: CalibrationRequest, *, created_by: str | None
) -> Registration:
    """Run a calibration, keep it in the history and make it the camera's current one."""
    camera = get_camera(session, camera_id)
    if request.f_min <= 0 or not request.f_min < request.f_max:
        raise InvalidInput("f_min must be positive and smaller than f_max", field="f_min")
    match = _matched(camera)
    K = _known_K(camera)
    distortion = _known_distortion(camera) if K is not None else None
    result: CalibrationResult = calibrate(
        match.points_world,
        match.points_image,
        camera.width,
        camera.height,
        method=request.method,
        f_min=request.f_min,
        f_max=request.f_max,
        max_iterations=request.max_iterations,
        epsilon=request.epsilon,
        K=K,
        distortion=distortion,
        principal_point=request.principal_point,
        estimate_k1=request.estimate_k1,
    )
    if result.distortion:  # k1 estimated with f and the principal point
        distortion = result.distortion
    fit = result.intrinsics_fit
    overlay = _overlay_for(result, match, camera, request.overlay_width)
    R, t = result.R_cam_from_world, result.t_cam_from_world
    names = match.names
    residuals = [
        {
            "name": names[i],
            "x": float(match.points_image[i, 0]),
            "y": float(match.points_image[i, 1]),
            "dx": float(result.residuals[i, 0]),
            "dy": float(result.residuals[i, 1]),
            "rejected": not bool(result.inliers[i]),
        }
        for i in range(len(names))
    ]
    Kr = result.K
    registration = Registration(
        camera_id=camera.id,
        method=result.method,
        params={
            "method": request.method,
            "f_min": request.f_min,
            "f_max": request.f_max,
            "max_iterations": request.max_iterations,
            "epsilon": request.epsilon,
            "overlay_width": request.overlay_width,
            "iterations": result.iterations,
            "unmatched_keypoints": match.unmatched,
            "principal_point": request.principal_point,
            "estimate_k1": request.estimate_k1,
            "intrinsics_estimation": None
            if fit is None
            else {
                "principal_point_estimated": fit.estimated,
                "reason": fit.reason,
                "sigma": fit.sigma,
            },
        },
        focal_length_scale=float(result.focal_length_scale),
        intrinsics={
            "fx": float(Kr[0, 0]),
            "fy": float(Kr[1, 1]),
            "cx": float(Kr[0, 2]),
            "cy": float(Kr[1, 2]),
            "width": camera.width,
            "height": camera.height,
            # The lens the residuals were measured through; K above is the pinhole camera
            # that lines up with the undistorted photo (GET /photos/<id>?undistorted=true).
            **(distortion or {}),
        },
        R_cam_from_world=np.asarray(R, dtype=float).tolist(),
        t_cam_from_world=np.asarray(t, dtype=float).ravel().tolist(),
        d_pnp=float(result.d_pnp),
        ex_pct=float(result.ex_pct),
        ey_pct=float(result.ey_pct),
        n_keypoints=len(names),
        residuals=residuals,
        rejected_keypoints=[names[i] for i in range(len(names)) if not result.inliers[i]],
        overlay={
            "center": overlay.center.tolist(),
            "width": float(overlay.width),
            "height": float(overlay.height),
            "distance": float(overlay.distance),
        },
        # JSON (PostgreSQL's JSONB above all) holds no NaN: keep finite evaluations only.
        search_trace=[
            [float(f), float(d)] for f, d in result.search_trace if np.isfinite([f, d]).all()
        ],
        elapsed_ms=float(result.elapsed_ms),
        created_by=created_by,
    )
    session.add(registration)
    session.flush()
    camera.current_registration_id = registration.id
    session.flush()
    publish(
        session,
        "registration.updated",
        {
            "camera_id": camera.id,
            "registration_id": registration.id,
            "method": registration.method,
            "d_pnp": registration.d_pnp,
            "focal_length_scale": registration.focal_length_scale,
        },
    )
    return registration


def _matched(camera: Camera) -> Correspondences:
    """The camera's keypoints matched by name; InvalidInput (field "keypoints") below 4."""
    match = correspondences(camera)
    if len(match.names) < 4:
        hint = f"; unmatched names: {', '.join(match.unmatched[:10])}" if match.unmatched else ""
        raise InvalidInput(
            f"at least 4 keypoints must match model keypoints by name, {len(match.names)} do"
            + hint,
            field="keypoints",
        )
    return match


def focal_scan(
    session: Session,
    camera_id: int,
    *,
    f_min: float,
    f_max: float,
    n: int,
    registration_id: int | None = None,
) -> dict[str, Any]:
    """d_pnp at n focal scales over [f_min, f_max] from the camera's saved keypoints (paper
    001 Fig. 14): the objective Algorithm 1 searches. Known intrinsics are not used: the curve
    is the paper's ideal camera (principal point at the centre) at each f.

    With `registration_id`, over the keypoints that registration kept (its rejected outliers
    left out), so the curve's minimum is comparable with the registration's own d_pnp."""
    try:
        check_scan_range(f_min, f_max, n)
    except GeometryError as exc:  # the fields are query parameters here
        raise InvalidInput(exc.message, field=f"query.{exc.field}") from exc
    camera = get_camera(session, camera_id)
    match = _matched(camera)
    excluded: list[str] = []
    if registration_id is not None:
        reg = get_row(session, Registration, registration_id)
        if reg is None or reg.camera_id != camera.id:
            raise InvalidInput(
                f"registration {registration_id} is not one of camera {camera.id}'s",
                field="query.registration_id",
            )
        rejected = set(reg.rejected_keypoints or [])
        keep = [i for i, name in enumerate(match.names) if name not in rejected]
        excluded = [name for name in match.names if name in rejected]
        if len(keep) < 4:
            raise InvalidInput(
                f"registration {registration_id} kept {len(keep)} of the saved keypoints; "
                "at least 4 are needed",
                field="keypoints",
            )
        match = Correspondences(
            names=[match.names[i] for i in keep],
            points_world=match.points_world[keep],
            points_image=match.points_image[keep],
            unmatched=match.unmatched,
        )
    scan = scan_focal_scales(
        match.points_world,
        match.points_image,
        camera.width,
        camera.height,
        f_min=f_min,
        f_max=f_max,
        n=n,
    )
    finite = np.isfinite(scan.d_pnp)
    points = [
        {"focal_length_scale": float(f), "d_pnp": float(d) if ok else None}
        for f, d, ok in zip(scan.focal_scales, scan.d_pnp, finite, strict=True)
    ]
    best = scan.best_index if finite.all() else int(np.nanargmin(scan.d_pnp))
    return {
        "camera_id": camera.id,
        "f_min": scan.f_min,
        "f_max": scan.f_max,
        "n": len(points),
        "n_keypoints": len(match.names),
        "registration_id": registration_id,
        "excluded_keypoints": excluded,
        "height": camera.height,
        "points": points,
        "best": points[best],
    }


def _overlay_for(
    result: CalibrationResult, match: Correspondences, camera: Camera, width: float | None
) -> OverlayRect:
    R, t = result.R_cam_from_world, result.t_cam_from_world
    if width is not None:
        return overlay_rectangle(result.K, R, t, camera.width, camera.height, overlay_width=width)
    # Default: the rectangle at the median depth of the inlier keypoints (DESIGN §5.5).
    kept = match.points_world[result.inliers] if result.inliers.any() else match.points_world
    depth = float(np.median((kept @ R.T + t)[:, 2]))
    return overlay_rectangle(result.K, R, t, camera.width, camera.height, depth=depth)


def current_registration(session: Session, camera_id: int) -> Registration:
    camera = get_camera(session, camera_id)
    if camera.current_registration is None:
        raise NotFound(
            f"camera {camera_id} has no registration yet: POST /cameras/{camera_id}/calibrate"
        )
    return camera.current_registration


def list_registrations(
    session: Session, camera_id: int, *, limit: int, cursor: str | None
) -> Page[Registration]:
    get_camera(session, camera_id)
    stmt = select(Registration).where(Registration.camera_id == camera_id)
    return paginate(session, stmt, Registration.id, limit=limit, cursor=cursor, descending=True)


def _arrays(reg: Registration) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    i = reg.intrinsics
    K = np.array([[i["fx"], 0.0, i["cx"]], [0.0, i["fy"], i["cy"]], [0.0, 0.0, 1.0]])
    R = np.asarray(reg.R_cam_from_world, dtype=float).reshape(3, 3)
    t = np.asarray(reg.t_cam_from_world, dtype=float).reshape(3)
    return K, R, t


def _overlay_rect(reg: Registration) -> OverlayRect:
    K, R, t = _arrays(reg)
    w, h = reg.intrinsics["width"], reg.intrinsics["height"]
    return overlay_rectangle(K, R, t, w, h, overlay_width=reg.overlay["width"])


def present_registration(reg: Registration, frame: str) -> dict[str, Any]:
    """The registration as a client in `frame` applies it (DESIGN §6 response shape)."""
    if frame not in FRAMES:
        raise InvalidInput(f"frame must be one of {', '.join(FRAMES)}", field="frame")
    camera = reg.camera
    mapping = axis_mapping_of(camera.asset.site)
    K, R, t = _arrays(reg)
    centre = -R.T @ t
    w, h = reg.intrinsics["width"], reg.intrinsics["height"]
    cam = posed_camera(frame, R.T, centre, K, w, h, mapping)
    overlay = posed_overlay(frame, _overlay_rect(reg), mapping)
    return {
        "id": reg.id,
        "camera_id": reg.camera_id,
        "method": reg.method,
        "created_at": reg.created_at,
        "created_by": reg.created_by,
        "current": camera.current_registration_id == reg.id,
        "elapsed_ms": reg.elapsed_ms,
        "focal_length_scale": reg.focal_length_scale,
        "intrinsics": reg.intrinsics,
        "d_pnp": reg.d_pnp,
        "ex_pct": reg.ex_pct,
        "ey_pct": reg.ey_pct,
        "n_keypoints": reg.n_keypoints,
        "n_inliers": reg.n_keypoints - len(reg.rejected_keypoints),
        "residuals": reg.residuals,
        "rejected_keypoints": reg.rejected_keypoints,
        "unmatched_keypoints": reg.params.get("unmatched_keypoints", []),
        "params": reg.params,
        "search_trace": reg.search_trace,
        "intrinsics_estimation": reg.params.get("intrinsics_estimation"),
        "frame": frame,
        "axis_mapping": cam["axis_mapping"],
        "camera": cam,
        "overlay": overlay,
        "wcs": {
            "R_cam_from_world": reg.R_cam_from_world,
            "t_cam_from_world": reg.t_cam_from_world,
            "camera_center": centre.tolist(),
        },
    }


@dataclass(frozen=True)
class Viewer:
    position: tuple[float, float, float]
    rotation: tuple[float, float, float, float]  # x, y, z, w
    vertical_fov_deg: float
    viewport_width: int
    viewport_height: int


def registration_quality(
    session: Session, camera_id: int, frame: str, viewer: Viewer
) -> dict[str, Any]:
    """d_av, dx_pct, dy_pct (paper 001 eqs. 19–21) for a viewer camera given in `frame`."""
    if frame not in FRAMES:
        raise InvalidInput(f"frame must be one of {', '.join(FRAMES)}", field="frame")
    reg = current_registration(session, camera_id)
    camera = reg.camera
    mapping = axis_mapping_of(camera.asset.site)
    K, R, t = _arrays(reg)
    rejected = set(reg.rejected_keypoints)
    model = {kp.name: (kp.x, kp.y, kp.z) for kp in camera.asset.model_keypoints}
    rows = [r for r in reg.residuals if r["name"] not in rejected and r["name"] in model]
    if not rows:
        raise InvalidInput("the registration has no keypoints left to compare", field="camera")
    names = [r["name"] for r in rows]
    model_world = np.array([model[n] for n in names], dtype=float)
    image = np.array([(r["x"], r["y"]) for r in rows], dtype=float)
    # The overlay shows the undistorted photo (pinhole K): keypoints move with it.
    image = undistort_pixels(image, K, distortion_vector(reg.intrinsics))
    overlay_world = overlay_points(K, R, t, _overlay_rect(reg), image)
    R_world_from_viewer, centre = world_camera_from_frame(
        frame, np.asarray(viewer.position, float), np.asarray(viewer.rotation, float), mapping
    )
    out = viewer_quality(
        model_world,
        overlay_world,
        R_world_from_viewer,
        centre,
        viewer.vertical_fov_deg,
        viewer.viewport_width,
        viewer.viewport_height,
        names=names,
    )
    out.update(
        {
            "camera_id": camera.id,
            "registration_id": reg.id,
            "frame": frame,
            "dav_threshold_px": camera.dav_threshold_px,
            "overlay_visible": bool(out["d_av"] <= camera.dav_threshold_px),
        }
    )
    return out
