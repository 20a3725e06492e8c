"""Background jobs: their status and results."""

from __future__ import annotations

from typing import Any

from flask import current_app

import services.job_handlers  # the web app knows every kind
from app.api import bp
from app.api.schemas import JobOut, SelftestIn
from app.auth import current_principal, token_auth
from app.extensions import db
from app.extensions import jobs as queue
from services import jobs


@bp.post("/jobs/selftest")
@bp.auth_required(token_auth, roles=["admin"])
@bp.input(SelftestIn, location="json", arg_name="body")
@bp.output(JobOut, status_code=202)
def selftest(body: SelftestIn) -> dict[str, Any]:
    """Queue a job that only proves a worker runs (`flask --app wsgi worker`)."""
    job = services.job_handlers.submit_selftest(
        db.session,
        queue(),
        body.model_dump(),
        max_sleep_s=float(current_app.config["JOB_SELFTEST_MAX_SLEEP_S"]),
        created_by=current_principal().name,
    )
    return jobs.job_dict(job)


@bp.get("/jobs/<int:job_id>")
@bp.auth_required(token_auth, roles=["viewer"])
@bp.output(JobOut)
def get_job(job_id: int) -> dict[str, Any]:
    """A job's status (queued, running, done, failed), progress and result."""
    return jobs.job_dict(jobs.get_job(db.session, job_id))
