"""Set-up pages (issue 5 §2): the overview, sites, assets with their model keypoints
(editable as a table, importable as CSV) and cameras. Form input is validated by the same
pydantic schemas as the JSON API, so a page and an API client get the same answer."""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

from flask import current_app, redirect, render_template, request, url_for
from flask_login import current_user, login_required
from pydantic import BaseModel, ValidationError
from sqlalchemy import func, select
from werkzeug.wrappers import Response

from app.admin import bp
from app.admin.auth import role_required
from app.api.schemas import AssetIn, CameraIn, SiteIn
from app.extensions import db
from models import Asset, Camera, Registration, Site
from models.base import utcnow
from services import catalog
from services.alarms.operations import unacknowledged_count
from services.errors import DomainError

T = TypeVar("T")


@dataclass(frozen=True)
class NavItem:
    key: str
    label: str
    endpoint: str


# Pages beyond the set-up ones add themselves here (in import order).
NAV: list[NavItem] = []


@bp.app_context_processor
def _layout() -> dict[str, Any]:
    endpoints = set(current_app.view_functions)
    if not request.path.startswith("/admin") or not current_user.is_authenticated:
        return {"admin_nav": [], "admin_endpoints": endpoints, "unacked_alarms": 0}
    unacked = unacknowledged_count(db.session, now=utcnow())
    return {
        "admin_nav": [item for item in NAV if item.endpoint in endpoints],
        "admin_endpoints": endpoints,
        "unacked_alarms": unacked,
    }


FormErrors = dict[str, list[str]]


def _form_dict(fields: tuple[str, ...]) -> dict[str, Any]:
    """The named form fields; empty text means 'not given' (the schema's default)."""
    out: dict[str, Any] = {}
    for name in fields:
        value = request.form.get(name, "").strip()
        if value != "":
            out[name] = value
    return out


def _validate(schema: type[BaseModel], data: dict[str, Any]) -> tuple[Any, FormErrors]:
    try:
        return schema.model_validate(data), {}
    except ValidationError as exc:
        errors: FormErrors = {}
        for err in exc.errors():
            field = ".".join(str(p) for p in err["loc"]) or "form"
            errors.setdefault(field, []).append(err["msg"])
        return None, errors


def _domain_errors(exc: DomainError) -> FormErrors:
    return {exc.field or "form": [exc.detail]}


def _attempt(
    create: Callable[[], T], target: Callable[[T], str]
) -> tuple[Response | None, FormErrors]:
    """One service call from a form: a redirect to `target(row)` when it succeeds, else its
    refusal as form errors (the caller rolls back and re-renders the form with them)."""
    try:
        row = create()
    except DomainError as exc:
        return None, _domain_errors(exc)
    return _hx_redirect(target(row)), {}


def _hx_redirect(target: str) -> Response:
    """A redirect that htmx follows as a page navigation (and a browser as a 303)."""
    if request.headers.get("HX-Request"):
        response = Response(status=204)
        response.headers["HX-Redirect"] = target
        return response
    return redirect(target, code=303)


# -- overview ------------------------------------------------------------------------------


@bp.get("/")
@login_required
def dashboard() -> str:
    sites = list(db.session.scalars(select(Site).order_by(Site.name)))
    cameras = list(db.session.scalars(select(Camera).order_by(Camera.id)))
    registered = sum(1 for c in cameras if c.current_registration_id is not None)
    from app.admin.alarms import _scene_url_pattern

    return render_template(
        "admin/dashboard.html",
        nav="home",
        sites=sites,
        cameras=cameras,
        registered=registered,
        now=utcnow(),
        scene_url=_scene_url_pattern(),
    )


# -- sites ---------------------------------------------------------------------------------


def _render_sites(
    errors: FormErrors | None = None, values: dict[str, Any] | None = None, status: int = 200
) -> tuple[str, int]:
    sites = list(db.session.scalars(select(Site).order_by(Site.name)))
    counts = dict(
        db.session.execute(
            select(Asset.site_id, func.count(Asset.id)).group_by(Asset.site_id)
        ).all()
    )
    html = render_template(
        "admin/sites.html",
        nav="sites",
        sites=sites,
        counts=counts,
        errors=errors or {},
        values=values or {},
    )
    return html, status


@bp.get("/sites")
@login_required
def sites() -> tuple[str, int]:
    return _render_sites()


@bp.post("/sites")
@role_required("operator")
def create_site() -> Response | tuple[str, int]:
    data = _form_dict(("name", "kind", "description", "timezone"))
    body, errors = _validate(SiteIn, data)
    if body is not None:
        done, errors = _attempt(
            lambda: catalog.create_site(
                db.session,
                name=body.name,
                kind=body.kind,
                description=body.description,
                timezone=body.timezone,
            ),
            lambda site: url_for("admin.site", site_id=site.id),
        )
        if done is not None:
            return done
    db.rollback()
    return _render_sites(errors, data, 422)


@bp.get("/sites/<int:site_id>")
@login_required
def site(site_id: int) -> tuple[str, int]:
    return _render_site(catalog.get_site(db.session, site_id))


def _render_site(
    site: Site,
    errors: FormErrors | None = None,
    values: dict[str, Any] | None = None,
    status: int = 200,
) -> tuple[str, int]:
    assets = list(
        db.session.scalars(select(Asset).where(Asset.site_id == site.id).order_by(Asset.name))
    )
    from services.scada.links import site_links

    html = render_template(
        "admin/site.html",
        nav="sites",
        site=site,
        assets=assets,
        iec104_links=site_links(db.session, site.id),
        errors=errors or {},
        values=values or {},
    )
    return html, status


@bp.post("/sites/<int:site_id>/assets")
@role_required("operator")
def create_asset(site_id: int) -> Response | tuple[str, int]:
    site = catalog.get_site(db.session, site_id)
    data = _form_dict(("name", "kind", "scada_tag"))
    body, errors = _validate(AssetIn, data)
    if body is not None:
        done, errors = _attempt(
            lambda: catalog.create_asset(
                db.session, site.id, name=body.name, kind=body.kind, scada_tag=body.scada_tag
            ),
            lambda asset: url_for("admin.asset", asset_id=asset.id),
        )
        if done is not None:
            return done
    db.rollback()
    return _render_site(catalog.get_site(db.session, site_id), errors, data, 422)


# -- assets and their model keypoints -------------------------------------------------------


def _render_asset(
    asset: Asset,
    *,
    errors: FormErrors | None = None,
    rows: list[dict[str, Any]] | None = None,
    camera_values: dict[str, Any] | None = None,
    status: int = 200,
) -> tuple[str, int]:
    if rows is None:
        rows = [
            {"name": p.name, "x": p.x, "y": p.y, "z": p.z}
            for p in catalog.model_keypoints(db.session, asset.id)
        ]
    cameras = list(
        db.session.scalars(select(Camera).where(Camera.asset_id == asset.id).order_by(Camera.name))
    )
    html = render_template(
        "admin/asset.html",
        nav="sites",
        asset=asset,
        site=asset.site,
        rows=rows,
        cameras=cameras,
        errors=errors or {},
        camera_values=camera_values or {},
    )
    return html, status


@bp.get("/assets/<int:asset_id>")
@login_required
def asset(asset_id: int) -> tuple[str, int]:
    return _render_asset(catalog.get_asset(db.session, asset_id))


def _parse_points(
    rows: list[dict[str, str]], where: str
) -> tuple[list[tuple[str, float, float, float]], FormErrors]:
    """Rows of {name, x, y, z} text → points; errors name the row (1-based) and column."""
    points: list[tuple[str, float, float, float]] = []
    errors: FormErrors = {}
    for i, row in enumerate(rows, start=1):
        name = (row.get("name") or "").strip()
        if not name and not any((row.get(k) or "").strip() for k in "xyz"):
            continue  # an empty row of the table
        if not name or len(name) > 64:
            errors.setdefault(f"{where}{i}.name", []).append("a name of 1–64 characters")
        coords: list[float] = []
        for key in "xyz":
            text = (row.get(key) or "").strip()
            try:
                value = float(text)
                if not math.isfinite(value):
                    raise ValueError
                coords.append(value)
            except ValueError:
                errors.setdefault(f"{where}{i}.{key}", []).append(
                    f"{key} must be a finite number of metres, not {text!r}"
                )
        if len(coords) == 3 and name:
            points.append((name, coords[0], coords[1], coords[2]))
    return points, errors


@bp.post("/assets/<int:asset_id>/model-keypoints")
@role_required("operator")
def save_model_keypoints(asset_id: int) -> Response | tuple[str, int]:
    asset = catalog.get_asset(db.session, asset_id)
    names = request.form.getlist("name")
    xs, ys, zs = (request.form.getlist(k) for k in ("x", "y", "z"))
    if not len(names) == len(xs) == len(ys) == len(zs):
        return _render_asset(
            asset, errors={"form": ["the table's columns differ in length"]}, status=422
        )
    rows = [
        {"name": n, "x": x, "y": y, "z": z} for n, x, y, z in zip(names, xs, ys, zs, strict=True)
    ]
    points, errors = _parse_points(rows, "row ")
    if not errors:
        done, errors = _replace_points(asset.id, points)
        if done is not None:
            return done
    db.rollback()
    asset = catalog.get_asset(db.session, asset_id)
    return _render_asset(asset, errors=errors, rows=rows, status=422)


def _replace_points(
    asset_id: int, points: list[tuple[str, float, float, float]]
) -> tuple[Response | None, FormErrors]:
    return _attempt(
        lambda: catalog.replace_model_keypoints(db.session, asset_id, points),
        lambda _: url_for("admin.asset", asset_id=asset_id, saved=len(points)),
    )


CSV_MAX_BYTES = 2 * 1024 * 1024


@bp.post("/assets/<int:asset_id>/model-keypoints/import")
@role_required("operator")
def import_model_keypoints(asset_id: int) -> Response | tuple[str, int]:
    """CSV `name,x,y,z` (a header row is optional; `;` or tab also work), replacing the set."""
    asset = catalog.get_asset(db.session, asset_id)
    upload = request.files.get("file")
    if upload is None or not upload.filename:
        return _render_asset(asset, errors={"file": ["choose a CSV file"]}, status=422)
    raw = upload.read(CSV_MAX_BYTES + 1)
    if len(raw) > CSV_MAX_BYTES:
        return _render_asset(asset, errors={"file": ["the CSV is larger than 2 MB"]}, status=422)
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        return _render_asset(asset, errors={"file": ["the CSV must be UTF-8 text"]}, status=422)
    try:
        dialect = csv.Sniffer().sniff(text[:4096], delimiters=",;\t")
    except csv.Error:
        dialect = csv.excel  # type: ignore[assignment]
    table = [r for r in csv.reader(io.StringIO(text), dialect) if any(c.strip() for c in r)]
    if table and [c.strip().lower() for c in table[0][:4]] == ["name", "x", "y", "z"]:
        table = table[1:]
    errors: FormErrors = {}
    rows: list[dict[str, Any]] = []
    for i, record in enumerate(table, start=1):
        if len(record) != 4:
            errors.setdefault(f"line {i}", []).append(
                f"expected 4 columns name,x,y,z, found {len(record)}"
            )
            continue
        rows.append(dict(zip(("name", "x", "y", "z"), record, strict=True)))
    if not table:
        errors["file"] = ["the CSV has no rows"]
    points, parse_errors = _parse_points(rows, "line ")
    errors.update(parse_errors)
    if not errors:
        done, errors = _replace_points(asset.id, points)
        if done is not None:
            return done
    db.rollback()
    asset = catalog.get_asset(db.session, asset_id)
    return _render_asset(asset, errors=errors, rows=rows or None, status=422)


# -- cameras -------------------------------------------------------------------------------


@bp.post("/assets/<int:asset_id>/cameras")
@role_required("operator")
def create_camera(asset_id: int) -> Response | tuple[str, int]:
    asset = catalog.get_asset(db.session, asset_id)
    data = _form_dict(("name", "mode", "width", "height", "device", "preset", "dav_threshold_px"))
    body, errors = _validate(CameraIn, data)
    if body is not None:
        done, errors = _attempt(
            lambda: catalog.create_camera(
                db.session,
                asset.id,
                name=body.name,
                mode=body.mode,
                width=body.width,
                height=body.height,
                device=body.device,
                preset=body.preset,
                dav_threshold_px=body.dav_threshold_px,
            ),
            lambda camera: url_for("admin.camera", camera_id=camera.id),  # to place keypoints
        )
        if done is not None:
            return done
    db.rollback()
    asset = catalog.get_asset(db.session, asset_id)
    return _render_asset(asset, errors=errors, camera_values=data, status=422)


@bp.get("/alarm-count")
@login_required
def alarm_count() -> dict[str, int]:
    """The banner's number, re-read by the pages when an alarm event arrives."""
    return {"unacknowledged": unacknowledged_count(db.session, now=utcnow())}


@bp.get("/cameras")
@login_required
def cameras() -> str:
    rows = db.session.execute(
        select(Camera, Asset, Site, Registration)
        .join(Asset, Camera.asset_id == Asset.id)
        .join(Site, Asset.site_id == Site.id)
        .outerjoin(Registration, Camera.current_registration_id == Registration.id)
        .order_by(Site.name, Asset.name, Camera.name)
    ).all()
    return render_template("admin/cameras.html", nav="cameras", rows=rows)
