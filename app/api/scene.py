"""A site's whole 3D scene in one request (the admin 3D view; VR clients placing a site)."""

from __future__ import annotations

import datetime as dt
from typing import Any

from app.api import bp
from app.api.schemas import Frame, FrameQuery, ModelKeypointOut, Out, RegistrationOut
from app.auth import token_auth
from app.extensions import db
from services.scene import site_scene

VIEW = {"roles": ["viewer"]}


class SceneAssetOut(Out):
    id: int
    name: str
    kind: str
    scada_tag: str | None
    model_keypoints: list[ModelKeypointOut]


class ScenePhotoOut(Out):
    id: int
    width: int
    height: int
    content_type: str
    captured_at: dt.datetime
    url: str


class SceneCameraOut(Out):
    id: int
    asset_id: int
    name: str
    mode: str
    width: int
    height: int
    dav_threshold_px: float
    registration: RegistrationOut | None
    latest_photo: ScenePhotoOut | None


class SceneOut(Out):
    site_id: int
    name: str
    kind: str
    frame: Frame
    axis_mapping: str
    assets: list[SceneAssetOut]
    cameras: list[SceneCameraOut]


@bp.get("/sites/<int:site_id>/scene")
@bp.auth_required(token_auth, **VIEW)
@bp.input(FrameQuery, location="query", arg_name="query")
@bp.output(SceneOut)
def get_site_scene(site_id: int, query: FrameQuery) -> dict[str, Any]:
    """The site's model keypoints and cameras (current registration, latest photo) in `frame`."""
    return site_scene(db.session, site_id, query.frame)
