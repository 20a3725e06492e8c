"""The camera page (issue 5 §3): the latest photo (or any earlier one, by a time slider) with
the camera's keypoints on it, placed and dragged by clicking; the calibration run from the page
with its result drawn on the photo (residual vectors, rejected keypoints), the d_pnp(f) curve
of paper 001 Fig. 14 and the registration history.

The page is a shell: static/admin/camera.js (and its modules in static/admin/camera/) does the
work through the JSON API
(`/api/v1/cameras/{id}/keypoints`, `/calibrate`, `/focal-scan`, `/registrations`, `/photos`),
so a page and an API client get the same answers and the same refusals."""

from __future__ import annotations

from flask import render_template
from flask_login import login_required

from app.admin import bp
from app.extensions import db
from services import catalog


@bp.get("/cameras/<int:camera_id>")
@login_required
def camera(camera_id: int) -> str:
    cam = catalog.get_camera(db.session, camera_id)
    asset = cam.asset
    return render_template(
        "admin/camera.html",
        nav="cameras",
        camera=cam,
        asset=asset,
        site=asset.site,
        n_model_keypoints=len(asset.model_keypoints),
    )
