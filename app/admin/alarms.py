"""The control room's pages (issue 5 §5): the alarm console (live over the event stream, a
horn until acknowledged, acknowledge / confirm / shelve with a comment, the journal,
teleport to the 3D view), the SCADA-vs-inferred report and the event log.

The pages are shells: what they show and do goes through the JSON API from the browser
(static/admin/alarms.js), so the console and a VR or SCADA client see the same answers. The
routes only hand the page what it needs to label things (sites, assets, filter choices)."""

from __future__ import annotations

from typing import Any

from flask import current_app, render_template, request, url_for
from flask_login import current_user, login_required
from sqlalchemy import select

from app.admin import bp
from app.admin.setup import NAV, NavItem
from app.extensions import db
from models import ALARM_CONDITIONS, Asset, Camera, Site
from services.alarms.operations import STATE_FILTERS
from services.alarms.settings import settings_for

NAV.extend(
    [
        NavItem("alarms", "Alarms", "admin.alarms"),
        NavItem("scada", "SCADA", "admin.scada_report"),
        NavItem("events", "Events", "admin.events"),
    ]
)

PRIORITIES = ("critical", "high", "medium", "low")
DEFAULT_STATE = "open"  # what a console shows first: everything not back to normal


def _labels() -> dict[str, Any]:
    """Names for the ids the API answers with: sites and assets (the page fetches any asset
    created after it loaded)."""
    sites = list(db.session.scalars(select(Site).order_by(Site.name)))
    assets = db.session.execute(select(Asset.id, Asset.name, Asset.site_id)).all()
    cameras = db.session.execute(select(Camera.id, Camera.name, Camera.asset_id)).all()
    return {
        "sites": sites,
        "labels": {
            "sites": {str(s.id): s.name for s in sites},
            "assets": {str(a.id): {"name": a.name, "site_id": a.site_id} for a in assets},
            "cameras": {str(c.id): {"name": c.name, "asset_id": c.asset_id} for c in cameras},
        },
    }


def _scene_url_pattern() -> str:
    """The 3D view of a site, with `{site}` to fill in (the page adds `?camera=`)."""
    if "admin.scene" in current_app.view_functions:
        return url_for("admin.scene", site_id=987654321).replace("987654321", "{site}")
    return "/admin/sites/{site}/scene"


def _asset_url_pattern() -> str:
    return url_for("admin.asset", asset_id=987654321).replace("987654321", "{asset}")


@bp.get("/alarms")
@login_required
def alarms() -> str:
    """The alarm console; filters arrive as query parameters (the page keeps them there)."""
    args = request.args
    state = args.get("state", DEFAULT_STATE)
    filters = {
        "state": state if state in STATE_FILTERS or state == "all" else DEFAULT_STATE,
        "priority": [p for p in args.get("priority", "").split(",") if p in PRIORITIES],
        "site_id": args.get("site_id", "") if args.get("site_id", "").isdigit() else "",
        "since": args.get("since", ""),
        "until": args.get("until", ""),
    }
    return render_template(
        "admin/alarms.html",
        nav="alarms",
        filters=filters,
        state_filters=STATE_FILTERS,
        priorities=PRIORITIES,
        conditions=ALARM_CONDITIONS,
        can_operate=current_user.can("operator"),
        shelve_max_min=settings_for(db.session).shelve_max_min,
        scene_url=_scene_url_pattern(),
        asset_url=_asset_url_pattern(),
        **_labels(),
    )


@bp.get("/scada")
@login_required
def scada_report() -> str:
    """SCADA state against the state inferred from the photos, per tagged asset."""
    site_id = request.args.get("site_id", "")
    return render_template(
        "admin/scada_report.html",
        nav="scada",
        site_id=site_id if site_id.isdigit() else "",
        asset_url=_asset_url_pattern(),
        **_labels(),
    )


@bp.get("/events")
@login_required
def events() -> str:
    """The durable event log behind the stream, newest first."""
    return render_template(
        "admin/events.html",
        nav="events",
        types=request.args.get("types", ""),
        **_labels(),
    )
