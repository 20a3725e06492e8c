"""Drift correction (paper 002; DESIGN §8): one frame, trajectories, device alignments."""

from __future__ import annotations

from typing import Any

from flask import Response, current_app

from app.api import accepts_multipart, bp
from app.api.localize_schemas import (
    AlignmentIn,
    AlignmentOut,
    LocalizeIn,
    LocalizeOut,
    TrajectoryFramesOut,
    TrajectoryIn,
    TrajectoryOut,
    matching_options,
)
from app.auth import current_principal, token_auth
from app.extensions import db, storage
from app.extensions import jobs as queue
from services.localization import pipeline, trajectories

VIEW = {"roles": ["viewer"]}
EDIT = {"roles": ["operator"]}
# Defaults of settings this module reads (AVREG_<NAME> overrides, STYLE 1).
DEFAULTS = {
    "LOCALIZE_MAX_PIXELS": 16_000_000,  # per image; 760×428 frames are 0.33 Mpx
    "TRAJECTORY_MAX_BYTES": 60 * 1024 * 1024,  # under MAX_CONTENT_LENGTH (64 MiB)
    "TRAJECTORY_MAX_UNCOMPRESSED": 2 * 1024**3,  # a zip bomb stops here
    "LOCALIZE_ONNX_MODEL": None,  # path to an image-to-image generator for adapter="onnx"
    "LOCALIZE_ONNX_RANGE": "tanh",  # its value range: tanh (−1..1, CycleGAN) or unit (0..1)
}
_PNG = {200: {"description": "PNG", "content": {"image/png": {"schema": {"type": "string"}}}}}


def _setting(name: str) -> Any:
    return current_app.config.get(name, DEFAULTS[name])


def _read(upload: Any) -> bytes:
    """The part's bytes; closes it (big parts are spooled to temporary files)."""
    try:
        return upload.read(current_app.config["MAX_CONTENT_LENGTH"] + 1)
    finally:
        upload.close()


@bp.post("/localize")
@accepts_multipart
@bp.auth_required(token_auth, **VIEW)
@bp.input(LocalizeIn, location="form_and_files", arg_name="body")
@bp.output(LocalizeOut)
def localize(body: LocalizeIn) -> dict[str, Any]:
    """Correct a drifted pose by matching the photo against the model render (paper 002)."""
    return pipeline.localize_upload(
        _read(body.image), _read(body.render), _read(body.xyz),
        body.params.model_dump(exclude_none=True),
        max_pixels=_setting("LOCALIZE_MAX_PIXELS"), onnx_model=_setting("LOCALIZE_ONNX_MODEL"),
        onnx_range=_setting("LOCALIZE_ONNX_RANGE"),
    )  # fmt: skip


@bp.post("/trajectories")
@accepts_multipart
@bp.auth_required(token_auth, **EDIT)
@bp.input(TrajectoryIn, location="form_and_files", arg_name="body")
@bp.output(TrajectoryOut, status_code=202)
@bp.doc(
    responses={
        413: "the zip exceeds TRAJECTORY_MAX_BYTES or TRAJECTORY_MAX_UNCOMPRESSED, or a "
        "frame's image or render has more than LOCALIZE_MAX_PIXELS (field "
        "manifest.frames[i].image)",
        422: "checked before anything is stored: the zip, manifest.json (JSON nested at most "
        "64 deep, finite numbers), manifest.params (as /localize's options), and each frame "
        "from its headers (manifest.frames[i].render size, .K, .xyz dtype and shape)",
    }
)
def create_trajectory(body: TrajectoryIn) -> dict[str, Any]:
    """Upload a zipped sequence (manifest.json + frames); it is localised in a job."""
    traj = trajectories.create_trajectory(
        db.session, storage(), queue(), _read(body.file), name=body.name,
        params=body.params.model_dump(exclude_unset=True, exclude_none=True)
        if body.params else {},
        alignment_id=body.alignment_id,
        limits={"max_bytes": _setting("TRAJECTORY_MAX_BYTES"),
                "max_uncompressed": _setting("TRAJECTORY_MAX_UNCOMPRESSED"),
                "max_pixels": _setting("LOCALIZE_MAX_PIXELS")},
        check_params=matching_options, created_by=current_principal().name,
    )  # fmt: skip
    return trajectories.trajectory_dict(db.session, traj)


@bp.get("/trajectories/<int:trajectory_id>")
@bp.auth_required(token_auth, **VIEW)
@bp.output(TrajectoryOut)
def get_trajectory(trajectory_id: int) -> dict[str, Any]:
    """A trajectory: its job's status and, once done, the summary."""
    return trajectories.trajectory_dict(
        db.session, trajectories.get_trajectory(db.session, trajectory_id)
    )


@bp.get("/trajectories/<int:trajectory_id>/frames")
@bp.auth_required(token_auth, **VIEW)
@bp.output(TrajectoryFramesOut)
def trajectory_frames(trajectory_id: int) -> dict[str, Any]:
    """Per-frame results (as POST /localize answers, plus errors against a given truth)."""
    return {"items": trajectories.list_frames(db.session, trajectory_id)}


@bp.get("/trajectories/<int:trajectory_id>.csv")
@bp.auth_required(token_auth, **VIEW)
@bp.doc(responses={200: {"description": "CSV", "content": {"text/csv": {}}}})
def trajectory_csv(trajectory_id: int) -> Response:
    """Per-frame results as CSV."""
    data = trajectories.result_file(db.session, storage(), trajectory_id, "results.csv")
    return Response(data, mimetype="text/csv")


@bp.get("/trajectories/<int:trajectory_id>/plots/<any(rmse, cdf):plot>.png")
@bp.auth_required(token_auth, **VIEW)
@bp.doc(responses=_PNG)
def trajectory_plot(trajectory_id: int, plot: str) -> Response:
    """RMSE before/after per frame (paper 002 Fig. 10) or their CDFs (Fig. 16), PNG."""
    data = trajectories.result_file(db.session, storage(), trajectory_id, f"{plot}.png")
    return Response(data, mimetype="image/png")


@bp.post("/sites/<int:site_id>/device-alignments")
@accepts_multipart
@bp.auth_required(token_auth, **EDIT)
@bp.input(AlignmentIn, location="form_and_files", arg_name="body")
@bp.output(AlignmentOut, status_code=201)
def create_alignment(site_id: int, body: AlignmentIn) -> dict[str, Any]:
    """Device → model transform from ≥ 3 picked pairs, refined by ICP on point clouds."""
    row = trajectories.create_alignment(
        db.session, site_id, pairs=[p.model_dump() for p in body.pairs],
        device_cloud=_read(body.device_cloud) if body.device_cloud else None,
        model_cloud=_read(body.model_cloud) if body.model_cloud else None,
        with_scale=body.with_scale, name=body.name, created_by=current_principal().name,
    )  # fmt: skip
    return trajectories.alignment_dict(row)


@bp.get("/device-alignments/<int:alignment_id>")
@bp.auth_required(token_auth, **VIEW)
@bp.output(AlignmentOut)
def get_alignment(alignment_id: int) -> dict[str, Any]:
    """A stored device → model transform."""
    return trajectories.alignment_dict(trajectories.get_alignment(db.session, alignment_id))
