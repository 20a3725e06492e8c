"""State inference against the database: per-camera geometry and overrides, the `infer_state`
job run on every new photo, and the latest inferences of photos and assets."""

from __future__ import annotations

import datetime as dt
import time
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from models import Camera, InferredState, Job, Photo
from models.inference import InferenceConfig
from services import jobs
from services.catalog import get_asset, get_camera
from services.errors import InvalidInput, NotFound
from services.inference import deflection
from services.inference.geometry import ImageGeometry, apply_override, geometry_from_registration

JOB_KIND = "infer_state"


# ---- configuration ------------------------------------------------------------------------


def _config_row(session: Session, camera_id: int) -> InferenceConfig | None:
    return session.scalar(select(InferenceConfig).where(InferenceConfig.camera_id == camera_id))


def _check_point(camera: Camera, name: str, p: dict[str, float] | None) -> None:
    if p is None:
        return
    if not (0 <= p["x"] <= camera.width and 0 <= p["y"] <= camera.height):
        raise InvalidInput(
            f"{name} ({p['x']}, {p['y']}) lies outside the {camera.width}×{camera.height} image",
            field=name,
        )


def put_config(
    session: Session, camera_id: int, config: dict[str, Any], *, updated_by: str | None = None
) -> dict[str, Any]:
    """Replace the camera's overrides (validated against its image size)."""
    camera = get_camera(session, camera_id)
    roi = config.get("roi")
    if roi is not None:
        if roi["width"] <= 0 or roi["height"] <= 0:
            raise InvalidInput("roi width and height must be positive", field="roi")
        if (
            roi["x"] < 0
            or roi["y"] < 0
            or roi["x"] + roi["width"] > camera.width
            or roi["y"] + roi["height"] > camera.height
        ):
            raise InvalidInput(
                f"roi {roi} does not fit in the {camera.width}×{camera.height} image", field="roi"
            )
    for name in ("hinge", "tip_closed", "tip_open"):
        _check_point(camera, name, config.get(name))
    given = [k for k in ("hinge", "tip_closed", "tip_open") if config.get(k) is not None]
    if given and len(given) != 3:
        missing = sorted({"hinge", "tip_closed", "tip_open"} - set(given))
        raise InvalidInput("hinge, tip_closed and tip_open go together", field=missing[0])
    clean = {k: v for k, v in config.items() if v is not None}
    row = _config_row(session, camera.id)
    if row is None:
        row = InferenceConfig(camera_id=camera.id, config=clean, updated_by=updated_by)
        session.add(row)
    else:
        row.config, row.updated_by = clean, updated_by
    session.flush()
    return config_view(session, camera.id)


def effective_geometry(
    session: Session, camera: Camera
) -> tuple[ImageGeometry | None, dict[str, Any]]:
    """The projected geometry with the operator's overrides applied, and the overrides."""
    row = _config_row(session, camera.id)
    override = dict(row.config) if row else {}
    reg = camera.current_registration
    if reg is not None:
        points = {k.name: (k.x, k.y, k.z) for k in camera.asset.model_keypoints}
        geometry = geometry_from_registration(
            points,
            reg.intrinsics,
            reg.R_cam_from_world,
            reg.t_cam_from_world,
            camera.width,
            camera.height,
        )
    elif override.get("hinge"):
        geometry = ImageGeometry(
            camera.width, camera.height, {"x": 0, "y": 0, "width": 0, "height": 0}, [], "override"
        )
    else:
        return None, override
    return apply_override(geometry, override), override


def config_view(session: Session, camera_id: int) -> dict[str, Any]:
    camera = get_camera(session, camera_id)
    geometry, override = effective_geometry(session, camera)
    th = deflection.Thresholds.from_dict(override.get("thresholds"))
    return {
        "camera_id": camera.id,
        "override": override,
        "registration_id": camera.current_registration_id,
        "effective": None if geometry is None else geometry.as_dict(),
        "thresholds": vars(th),
    }


# ---- the job ------------------------------------------------------------------------------


def on_photo_created(session: Session, queue: jobs.JobQueue, photo: Photo) -> Job:
    """Queue the inference of a new photo (runs once the upload's transaction commits)."""
    return jobs.submit(session, queue, JOB_KIND, {"photo_id": photo.id})


def infer_photo(
    session: Session, storage: Any, photo_id: int, *, now: dt.datetime | None = None
) -> InferredState:
    """Run the method on one stored photo, store the result and announce it; the asset's
    alarms are evaluated at `now` (the wall clock unless a test injects one)."""
    from services.events import publish

    photo = session.get(Photo, photo_id) if 0 < photo_id <= 2**31 - 1 else None
    if photo is None:
        raise NotFound(f"photo {photo_id} does not exist")
    camera = get_camera(session, photo.camera_id)
    started = time.perf_counter()
    geometry, override = effective_geometry(session, camera)
    if geometry is None:
        result = deflection.Inference(False, "no_registration")
    else:
        try:
            image = deflection.decode(storage.get(photo.storage_key))
        except ValueError:
            result = deflection.Inference(False, "undecodable")
        else:
            th = deflection.Thresholds.from_dict(override.get("thresholds"))
            result = deflection.infer(image, camera.mode, geometry, th)
    details = dict(result.details)
    details["elapsed_ms"] = round((time.perf_counter() - started) * 1000.0, 1)
    row = InferredState(
        photo_id=photo.id,
        camera_id=camera.id,
        asset_id=camera.asset_id,
        captured_at=photo.captured_at,
        state=result.state,
        angle_deg=result.angle_deg,
        confidence=result.confidence,
        usable=result.usable,
        reason=result.reason,
        method=deflection.METHOD,
        details=details,
    )
    session.add(row)
    session.flush()
    publish(session, "state.inferred", event_data(row))
    # The image side of the SCADA comparison changed: evaluate the asset's alarm conditions
    # in the same unit of work (an unusable photo never drives an alarm on its own).
    from services.alarms import on_inferred_state

    on_inferred_state(session, row, now)
    return row


def event_data(row: InferredState) -> dict[str, Any]:
    return {
        "asset_id": row.asset_id,
        "camera_id": row.camera_id,
        "photo_id": row.photo_id,
        "state": row.state,
        "angle_deg": row.angle_deg,
        "confidence": row.confidence,
        "usable": row.usable,
        "reason": row.reason,
    }


@jobs.handler(JOB_KIND)
def infer_state_job(
    session: Session, job: Job, payload: dict[str, Any], ctx: jobs.JobContext
) -> dict[str, Any]:
    row = infer_photo(session, ctx.storage, int(payload["photo_id"]))
    return {"inferred_state_id": row.id, **event_data(row)}


# ---- reading ------------------------------------------------------------------------------


def inference_dict(row: InferredState) -> dict[str, Any]:
    return {
        "id": row.id,
        **event_data(row),
        "captured_at": row.captured_at,
        "method": row.method,
        "details": row.details,
        "created_at": row.created_at,
        "photo_url": f"/api/v1/photos/{row.photo_id}",
    }


def latest_for_photo(session: Session, photo_id: int) -> InferredState:
    photo = session.get(Photo, photo_id) if 0 < photo_id <= 2**31 - 1 else None
    if photo is None:
        raise NotFound(f"photo {photo_id} does not exist")
    row = session.scalar(
        select(InferredState)
        .where(InferredState.photo_id == photo_id)
        .order_by(InferredState.id.desc())
        .limit(1)
    )
    if row is None:
        raise NotFound(f"photo {photo_id} has no inference yet")
    return row


def latest_for_asset(session: Session, asset_id: int) -> InferredState:
    """The asset's latest usable inference (by capture time)."""
    asset = get_asset(session, asset_id)
    row = session.scalar(
        select(InferredState)
        .where(InferredState.asset_id == asset.id, InferredState.usable.is_(True))
        .order_by(InferredState.captured_at.desc(), InferredState.id.desc())
        .limit(1)
    )
    if row is None:
        raise NotFound(f"asset {asset_id} has no usable inference yet")
    return row
