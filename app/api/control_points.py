"""Ground-control-point accuracy reports (paper 000 Table 11)."""

from __future__ import annotations

from typing import Any

from flask import Response, request

from app.api import bp
from app.api.inspection_schemas import ControlPointReportIn, ControlPointReportOut, ReportQuery
from app.auth import token_auth
from app.extensions import db
from services.inspection import control_points


@bp.post("/sites/<int:site_id>/control-points/report")
@bp.auth_required(token_auth, roles=["viewer"])
@bp.input(ControlPointReportIn, location="json", arg_name="body")
@bp.input(ReportQuery, location="query", arg_name="query")
@bp.output(ControlPointReportOut)
@bp.doc(
    responses={
        200: {
            "description": "JSON, or CSV with ?format=csv / Accept: text/csv",
            "content": {
                "application/json": {
                    "schema": {"$ref": "#/components/schemas/ControlPointReportOut"}
                },
                "text/csv": {"schema": {"type": "string"}},
            },
        },
        422: {
            "description": "a point whose error (model − reference) exceeds float64 (points.<i>)"
        },
    }
)
def control_point_report(
    site_id: int, body: ControlPointReportIn, query: ReportQuery
) -> dict[str, Any] | Response:
    """Per control point X, Y, Z and total error (model − reference) and their RMS."""
    table = control_points.site_report(db.session, site_id, body.model_dump()["points"])
    wants_csv = query.format == "csv" or (
        query.format is None
        and request.accept_mimetypes.best_match(["application/json", "text/csv"]) == "text/csv"
    )
    if wants_csv:
        return Response(control_points.report_csv(table), mimetype="text/csv")
    return table
