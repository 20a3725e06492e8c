"""The 3D view of a site (issue 5 §4): model keypoints (and the site's glTF model), every
registered camera as a frustum, its photo as the overlay rectangle, and "view from this
camera". The page is a shell; static/admin/scene.js (and its modules in static/admin/scene/)
draws it from the JSON API
(`GET /api/v1/sites/{id}/scene?frame=gltf`, `POST /cameras/{id}/registration/quality`).

`?camera=<id>` opens the view from that camera directly (the alarm console's teleport links
here)."""

from __future__ import annotations

from flask import render_template, request
from flask_login import login_required

from app.admin import bp
from app.extensions import db
from models import Camera
from services import catalog
from services.errors import NotFound


@bp.get("/sites/<int:site_id>/scene")
@login_required
def scene(site_id: int) -> str:
    site = catalog.get_site(db.session, site_id)
    camera_id = None
    if "camera" in request.args:
        camera_id = request.args.get("camera", type=int)
        camera = catalog.get_row(db.session, Camera, camera_id) if camera_id else None
        if camera is None or camera.asset.site_id != site.id:
            raise NotFound(f"camera {request.args['camera']!r} is not a camera of {site.name!r}")
    return render_template("admin/scene.html", nav="sites", site=site, camera_id=camera_id)
