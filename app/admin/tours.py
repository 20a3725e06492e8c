"""The 360° tour viewer (issue 16 §2): a shell page; static/admin/tour/viewer.js shows the
station's panorama on a three.js sphere through the JSON API (`/api/v1/tours/{id}`, its
panorama levels, `/sites/{id}/annotations`) and marks anomalies with
`POST /api/v1/tours/{id}/stations/{i}/annotations`."""

from __future__ import annotations

from flask import render_template
from flask_login import login_required

from app.admin import bp
from app.extensions import db
from services import catalog
from services.inspection import tours


@bp.get("/tours/<int:tour_id>")
@login_required
def tour(tour_id: int) -> str:
    row = tours.get_tour(db.session, tour_id)
    site = catalog.get_site(db.session, row.site_id)
    return render_template("admin/tour.html", nav="sites", tour=row, site=site)
