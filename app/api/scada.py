"""SCADA feeds: push, the SCADA-vs-inferred report, and the log of refused messages."""

from __future__ import annotations

import json
from typing import Any

from flask import Response, current_app, request

from app.api import bp, presenters
from app.api.scada_schemas import (
    Iec104LinkIn,
    Iec104LinkList,
    Iec104LinkOut,
    RejectionPage,
    RejectionQuery,
    ReportOut,
    ReportQuery,
    ScadaPushOut,
    ScadaStatesIn,
)
from app.auth import current_principal, token_auth
from app.errors import problem
from app.extensions import db
from services.scada import ingest, links, report
from services.scada.ingest import Problem, ScadaLimits

PUSH_ENDPOINT = "api.push_scada_states"


def _limits() -> ScadaLimits:
    c = current_app.config
    return ScadaLimits(
        future_skew_s=float(c["SCADA_FUTURE_SKEW_S"]),
        max_age_s=float(c["SCADA_MAX_AGE_S"]),
        batch_max=int(c["SCADA_BATCH_MAX"]),
    )


@bp.before_app_request
def _record_unreadable_pushes() -> Response | None:
    # Runs before the blueprint's JSON check (app-level hooks come first) so that a push
    # whose body is not JSON at all is recorded too, then answered like any other body.
    if request.endpoint != PUSH_ENDPOINT or request.method != "POST":
        return None
    raw = request.get_data(cache=True)
    if not raw:
        return None
    if not request.is_json:
        message = f"send application/json, not {request.mimetype or 'no content type'}"
        status = 415
    else:
        try:
            json.loads(raw)
            return None
        except ValueError as exc:
            message = f"the request body is not valid JSON: {exc}"
            status = 400
    ingest.record_problems(
        db.session,
        [Problem(None, "body", message, raw[:2000].decode("utf-8", "replace"))],
        source="push",
        principal=None,  # not authenticated yet: the hook runs before the token check
    )
    db.commit()
    return problem(status, message, errors=[{"field": "body", "message": message}])


def refusal(problems: list[Problem]) -> Response:
    """422 naming every bad field with its index; the refusals are already recorded (and
    commit with this answer, since it is returned, not raised)."""
    errors = [{"field": p.path, "message": p.message} for p in problems]
    if len(errors) == 1:
        detail = f"refused: {errors[0]['field']}: {errors[0]['message']}"
    else:
        detail = f"refused {len(errors)} readings: " + ", ".join(e["field"] for e in errors)
    status = 413 if any(p.field == "body" and "at most" in p.message for p in problems) else 422
    return problem(status, detail + "; nothing of this batch was stored", errors=errors)


@bp.post("/scada/states")
@bp.auth_required(token_auth, roles=["scada"])
@bp.input(ScadaStatesIn, location="json", arg_name="body")
@bp.output(ScadaPushOut)
@bp.doc(responses={422: "a bad item: nothing of the batch is stored, every refusal recorded"})
def push_scada_states(body: ScadaStatesIn) -> Any:
    """Push switch states: `[{tag, state | dbpos, quality?, source_time?}]`, all-or-nothing."""
    result = ingest.ingest_batch(
        db.session, body.root, source="push", principal=current_principal().name, limits=_limits()
    )
    if result.problems:
        return refusal(result.problems)
    return {"accepted": len(result.samples), "samples": result.samples}


@bp.get("/scada/report")
@bp.auth_required(token_auth, roles=["viewer"])
@bp.input(ReportQuery, location="query", arg_name="query")
@bp.output(ReportOut)
def scada_report(query: ReportQuery) -> dict[str, Any]:
    """SCADA state vs the state inferred from the latest usable photo, per tagged asset."""
    page = report.scada_report(
        db.session, site_id=query.site_id, limit=query.limit, cursor=query.cursor
    )
    return {"items": page.items, "next_cursor": page.next_cursor}


@bp.get("/scada/rejections")
@bp.auth_required(token_auth, roles=["operator"])
@bp.input(RejectionQuery, location="query", arg_name="query")
@bp.output(RejectionPage)
def scada_rejections(query: RejectionQuery) -> dict[str, Any]:
    """Refused SCADA messages, newest first: what, which field, why."""
    page = ingest.list_rejections(
        db.session, limit=query.limit, cursor=query.cursor, since=query.since
    )
    return presenters.page(page, ingest.rejection_dict)


# ---- IEC 60870-5-104 links: the gateway (`flask scada-gateway`) connects to enabled ones --

_LINK_ERRORS = {
    404: "no such site or link",
    409: "another link already connects to this host and port",
    422: "a bad field: the range of a CA or IOA, a tag no asset of the site has, a point "
    "mapped twice",
}


@bp.get("/sites/<int:site_id>/scada/iec104-links")
@bp.auth_required(token_auth, roles=["operator"])
@bp.output(Iec104LinkList)
@bp.doc(responses={404: "no such site"})
def list_iec104_links(site_id: int) -> dict[str, Any]:
    """The site's IEC 104 links (RTU host and port, double points by CA and IOA → tag)."""
    return {"items": [links.link_dict(k) for k in links.site_links(db.session, site_id)]}


@bp.post("/sites/<int:site_id>/scada/iec104-links")
@bp.auth_required(token_auth, roles=["admin"])
@bp.input(Iec104LinkIn, location="json", arg_name="body")
@bp.output(Iec104LinkOut, status_code=201)
@bp.doc(responses=_LINK_ERRORS)
def create_iec104_link(site_id: int, body: Iec104LinkIn) -> dict[str, Any]:
    """Add an IEC 104 link to a site; the gateway reads links when it starts."""
    data = body.model_dump()
    return links.link_dict(links.create_link(db.session, site_id, **data))


@bp.get("/scada/iec104-links/<int:link_id>")
@bp.auth_required(token_auth, roles=["operator"])
@bp.output(Iec104LinkOut)
@bp.doc(responses={404: "no such link"})
def get_iec104_link(link_id: int) -> dict[str, Any]:
    """One IEC 104 link."""
    return links.link_dict(links.get_link(db.session, link_id))


@bp.put("/scada/iec104-links/<int:link_id>")
@bp.auth_required(token_auth, roles=["admin"])
@bp.input(Iec104LinkIn, location="json", arg_name="body")
@bp.output(Iec104LinkOut)
@bp.doc(responses=_LINK_ERRORS)
def replace_iec104_link(link_id: int, body: Iec104LinkIn) -> dict[str, Any]:
    """Replace an IEC 104 link's host, port, points and enabled flag."""
    return links.link_dict(links.replace_link(db.session, link_id, **body.model_dump()))


@bp.delete("/scada/iec104-links/<int:link_id>")
@bp.auth_required(token_auth, roles=["admin"])
@bp.output({}, status_code=204)
@bp.doc(responses={404: "no such link"})
def delete_iec104_link(link_id: int) -> tuple[str, int]:
    """Remove an IEC 104 link."""
    links.delete_link(db.session, link_id)
    return "", 204
