"""Pages for what had none (issue 15 §2): tunnel inspection per site (its point clouds with
live job progress; one cloud's fit, unrolled deviation map, defects, 3D view and the
control-point report), drift correction (trajectory uploads, progress, RMSE plots and a frame
stepper with edge overlays before and after the correction) and the job list.

Each page is a shell and one module in static/admin/ (tunnel.js, cloud.js, drift.js,
jobs.js) does the work through the JSON API — `/api/v1/sites/{id}/point-clouds`,
`/point-clouds/{id}` (+ `/preview`, `/surface-point`), `/sites/{id}/annotations`,
`/sites/{id}/control-points/report`, `/trajectories…`, `/jobs…` — so a page and an API client
get the same answers and the same refusals."""

from __future__ import annotations

from flask import render_template
from flask_login import login_required

from app.admin import bp
from app.admin.setup import NAV, NavItem
from app.extensions import db
from services import catalog
from services.inspection import point_clouds
from services.localization import trajectories

NAV.extend(
    [
        NavItem("drift", "Drift correction", "admin.drift"),
        NavItem("jobs", "Jobs", "admin.jobs"),
    ]
)


@bp.get("/sites/<int:site_id>/tunnel")
@login_required
def tunnel(site_id: int) -> str:
    site = catalog.get_site(db.session, site_id)
    return render_template("admin/tunnel.html", nav="sites", site=site)


@bp.get("/point-clouds/<int:point_cloud_id>")
@login_required
def point_cloud(point_cloud_id: int) -> str:
    pc = point_clouds.get_point_cloud(db.session, point_cloud_id)
    return render_template("admin/cloud.html", nav="sites", cloud=pc, site=pc.site)


@bp.get("/drift")
@login_required
def drift() -> str:
    return render_template("admin/drift.html", nav="drift")


@bp.get("/drift/<int:trajectory_id>")
@login_required
def trajectory(trajectory_id: int) -> str:
    traj = trajectories.get_trajectory(db.session, trajectory_id)
    return render_template("admin/trajectory.html", nav="drift", trajectory=traj)


@bp.get("/jobs")
@login_required
def jobs() -> str:
    return render_template("admin/jobs.html", nav="jobs")
