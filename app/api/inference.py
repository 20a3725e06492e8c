"""Switch states inferred from photos (paper 001 §2) and each camera's inference geometry."""

from __future__ import annotations

from typing import Any

from app.api import bp
from app.api.inference_schemas import (
    AssetInferenceOut,
    InferenceConfigIn,
    InferenceConfigOut,
    InferenceOut,
)
from app.auth import current_principal, token_auth
from app.extensions import db
from services.inference import service
from services.photos import serving

VIEW = {"roles": ["viewer"]}
EDIT = {"roles": ["operator"]}


@bp.get("/cameras/<int:camera_id>/inference-config")
@bp.auth_required(token_auth, **VIEW)
@bp.output(InferenceConfigOut)
def get_inference_config(camera_id: int) -> dict[str, Any]:
    """The camera's overrides and the effective (projected or overridden) blade geometry."""
    return service.config_view(db.session, camera_id)


@bp.put("/cameras/<int:camera_id>/inference-config")
@bp.auth_required(token_auth, **EDIT)
@bp.input(InferenceConfigIn, location="json", arg_name="body")
@bp.output(InferenceConfigOut)
def put_inference_config(camera_id: int, body: InferenceConfigIn) -> dict[str, Any]:
    """Replace the camera's ROI / blade geometry / threshold overrides (pixels)."""
    config = body.model_dump(exclude_none=True)
    return service.put_config(db.session, camera_id, config, updated_by=current_principal().name)


@bp.get("/photos/<int:photo_id>/inference")
@bp.auth_required(token_auth, **VIEW)
@bp.output(InferenceOut)
def photo_inference(photo_id: int) -> dict[str, Any]:
    """The latest inference of a photo (state, angle, confidence, usable and why not)."""
    return service.inference_dict(service.latest_for_photo(db.session, photo_id))


@bp.get("/assets/<int:asset_id>/inferred-state")
@bp.auth_required(token_auth, **VIEW)
@bp.output(AssetInferenceOut)
def asset_inferred_state(asset_id: int) -> dict[str, Any]:
    """The asset's latest usable inference, with its photo."""
    row = service.latest_for_asset(db.session, asset_id)
    photo = serving.get_photo(db.session, row.photo_id)
    return {**service.inference_dict(row), "photo": serving.photo_meta(photo)}
