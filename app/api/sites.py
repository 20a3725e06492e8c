"""Sites, assets and model keypoints."""

from __future__ import annotations

from typing import Any

from app.api import bp, presenters
from app.api.schemas import (
    AssetIn,
    AssetOut,
    AssetPage,
    ModelKeypointList,
    ModelKeypointsIn,
    PageQuery,
    SiteIn,
    SiteOut,
    SitePage,
    SitePatch,
)
from app.auth import token_auth
from app.extensions import db
from services import catalog

VIEW = {"roles": ["viewer"]}
EDIT = {"roles": ["operator"]}


@bp.post("/sites")
@bp.auth_required(token_auth, **EDIT)
@bp.input(SiteIn, location="json", arg_name="body")
@bp.output(SiteOut, status_code=201)
def create_site(body: SiteIn) -> dict[str, Any]:
    """Create a site (substation, tunnel, building)."""
    data = body.model_dump()
    data["axis_mapping"] = body.axis_mapping.model_dump() if body.axis_mapping else None
    return presenters.site(catalog.create_site(db.session, **data))


@bp.get("/sites")
@bp.auth_required(token_auth, **VIEW)
@bp.input(PageQuery, location="query", arg_name="query")
@bp.output(SitePage)
def list_sites(query: PageQuery) -> dict[str, Any]:
    """List sites."""
    page = catalog.list_sites(db.session, limit=query.limit, cursor=query.cursor)
    return presenters.page(page, presenters.site)


@bp.get("/sites/<int:site_id>")
@bp.auth_required(token_auth, **VIEW)
@bp.output(SiteOut)
def get_site(site_id: int) -> dict[str, Any]:
    """One site, with its engine axis mapping."""
    return presenters.site(catalog.get_site(db.session, site_id))


@bp.patch("/sites/<int:site_id>")
@bp.auth_required(token_auth, **EDIT)
@bp.input(SitePatch, location="json", arg_name="body")
@bp.output(SiteOut)
def update_site(site_id: int, body: SitePatch) -> dict[str, Any]:
    """Change a site; `axis_mapping: null` restores the default unity = (x, z, y)."""
    changes = body.model_dump(exclude_unset=True)
    for key in ("name", "kind", "timezone"):
        if key in changes and changes[key] is None:
            changes.pop(key)
    return presenters.site(catalog.update_site(db.session, site_id, changes))


@bp.post("/sites/<int:site_id>/assets")
@bp.auth_required(token_auth, **EDIT)
@bp.input(AssetIn, location="json", arg_name="body")
@bp.output(AssetOut, status_code=201)
def create_asset(site_id: int, body: AssetIn) -> dict[str, Any]:
    """Create an asset (a disconnector, a breaker…) on a site."""
    return presenters.asset(catalog.create_asset(db.session, site_id, **body.model_dump()))


@bp.get("/sites/<int:site_id>/assets")
@bp.auth_required(token_auth, **VIEW)
@bp.input(PageQuery, location="query", arg_name="query")
@bp.output(AssetPage)
def list_assets(site_id: int, query: PageQuery) -> dict[str, Any]:
    """List a site's assets."""
    page = catalog.list_assets(db.session, site_id, limit=query.limit, cursor=query.cursor)
    return presenters.page(page, presenters.asset)


@bp.get("/assets/<int:asset_id>")
@bp.auth_required(token_auth, **VIEW)
@bp.output(AssetOut)
def get_asset(asset_id: int) -> dict[str, Any]:
    """One asset."""
    return presenters.asset(catalog.get_asset(db.session, asset_id))


@bp.put("/assets/<int:asset_id>/model-keypoints")
@bp.auth_required(token_auth, **EDIT)
@bp.input(ModelKeypointsIn, location="json", arg_name="body")
@bp.output(ModelKeypointList)
def put_model_keypoints(asset_id: int, body: ModelKeypointsIn) -> dict[str, Any]:
    """Replace the asset's model keypoints: named points in world metres, z up."""
    points = [(p.name, p.x, p.y, p.z) for p in body.root]
    return {"items": catalog.replace_model_keypoints(db.session, asset_id, points)}


@bp.get("/assets/<int:asset_id>/model-keypoints")
@bp.auth_required(token_auth, **VIEW)
@bp.output(ModelKeypointList)
def get_model_keypoints(asset_id: int) -> dict[str, Any]:
    """The asset's model keypoints."""
    return {"items": catalog.model_keypoints(db.session, asset_id)}
