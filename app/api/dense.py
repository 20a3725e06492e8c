"""Dense reconstruction of rig captures: SGBM pairs fused into a site cloud (issue 16 §1)."""

from __future__ import annotations

from typing import Any

from flask import Response

from app.api import bp
from app.api.inspection_schemas import DenseIn, DenseOut
from app.api.point_clouds import _send
from app.auth import current_principal, token_auth
from app.extensions import db
from app.extensions import jobs as queue
from services.inspection import dense


@bp.post("/rigs/<int:rig_id>/dense")
@bp.auth_required(token_auth, roles=["operator"])
@bp.input(DenseIn, location="json", arg_name="body")
@bp.output(DenseOut, status_code=202)
def start_dense(rig_id: int, body: DenseIn) -> tuple[dict[str, Any], int, dict[str, str]]:
    """Queue a dense reconstruction of the rig's captures (default: all with every photo)."""
    recon = dense.start(
        db.session,
        queue(),
        rig_id,
        capture_ids=body.capture_ids,
        params=_params(body),
        created_by=current_principal().name,
    )
    out = dense.dense_dict(db.session, recon)
    return out, 202, {"Location": f"/api/v1/dense-reconstructions/{recon.id}"}


def _params(body: DenseIn) -> dict[str, Any] | None:
    return body.params.model_dump(exclude_none=True) if body.params is not None else None


@bp.get("/dense-reconstructions/<int:dense_id>")
@bp.auth_required(token_auth, roles=["viewer"])
@bp.output(DenseOut)
def get_dense(dense_id: int) -> dict[str, Any]:
    """Status and progress (`job`), then the cloud, every pair with its counts and PNGs."""
    return dense.dense_dict(db.session, dense.get_dense(db.session, dense_id))


@bp.get("/dense-reconstructions/<int:dense_id>/pairs/<int:index>/depth.png")
@bp.auth_required(token_auth, roles=["viewer"])
@bp.doc(responses={200: {"description": "16-bit PNG, millimetres", "content": {"image/png": {}}}})
def pair_depth(dense_id: int, index: int) -> Response:
    """A pair's depth in the rectified reference view (16-bit, mm; 0: none)."""
    return _send(dense.pair_png_key(db.session, dense_id, index, "depth"), "image/png")


@bp.get("/dense-reconstructions/<int:dense_id>/pairs/<int:index>/confidence.png")
@bp.auth_required(token_auth, roles=["viewer"])
@bp.doc(
    responses={200: {"description": "8-bit PNG, 25 × confidence", "content": {"image/png": {}}}}
)
def pair_confidence(dense_id: int, index: int) -> Response:
    """A pair's confidence in the rectified reference view (8-bit: 25 × 0…10)."""
    return _send(dense.pair_png_key(db.session, dense_id, index, "confidence"), "image/png")
