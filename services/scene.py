"""A site's 3D scene in one answer: every asset's model keypoints and every camera with its
current registration and latest photo, posed in the frame a client asks for (DESIGN §4).

The admin UI's 3D view (three.js, ``frame=gltf``) draws from it; a VR client can use it to
place a whole site at once instead of one request per camera."""

from __future__ import annotations

from typing import Any

from sqlalchemy.orm import Session

from models import Photo
from services.catalog import axis_mapping_of, get_site
from services.errors import InvalidInput
from services.geometry.frames import FRAMES, axis_mapping_name, position_in_frame
from services.registration import present_registration


def site_scene(session: Session, site_id: int, frame: str) -> dict[str, Any]:
    """The site, its assets with model keypoints in ``frame`` and its cameras.

    Each camera carries ``registration`` (as ``GET /cameras/{id}/registration?frame=…``, or
    ``None`` before its first calibration) and ``latest_photo`` (``{id, width, height,
    content_type, captured_at, url}`` or ``None``)."""
    if frame not in FRAMES:
        raise InvalidInput(f"frame must be one of {', '.join(FRAMES)}", field="frame")
    site = get_site(session, site_id)
    mapping = axis_mapping_of(site)
    assets, cameras = [], []
    for asset in site.assets:
        points = asset.model_keypoints
        placed = (
            position_in_frame(frame, [(p.x, p.y, p.z) for p in points], mapping) if points else []
        )
        assets.append(
            {
                "id": asset.id,
                "name": asset.name,
                "kind": asset.kind,
                "scada_tag": asset.scada_tag,
                "model_keypoints": [
                    {"name": p.name, "x": float(q[0]), "y": float(q[1]), "z": float(q[2])}
                    for p, q in zip(points, placed, strict=True)
                ],
            }
        )
        for camera in asset.cameras:
            reg = camera.current_registration
            photo = session.get(Photo, camera.latest_photo_id) if camera.latest_photo_id else None
            cameras.append(
                {
                    "id": camera.id,
                    "asset_id": asset.id,
                    "name": camera.name,
                    "mode": camera.mode,
                    "width": camera.width,
                    "height": camera.height,
                    "dav_threshold_px": camera.dav_threshold_px,
                    "registration": None if reg is None else present_registration(reg, frame),
                    "latest_photo": None if photo is None else _photo(photo),
                }
            )
    return {
        "site_id": site.id,
        "name": site.name,
        "kind": site.kind,
        "frame": frame,
        "axis_mapping": axis_mapping_name(frame, mapping),
        "assets": assets,
        "cameras": cameras,
    }


def _photo(photo: Photo) -> dict[str, Any]:
    return {
        "id": photo.id,
        "width": photo.width,
        "height": photo.height,
        "content_type": photo.content_type,
        "captured_at": photo.captured_at,
        "url": f"/api/v1/photos/{photo.id}",
    }
