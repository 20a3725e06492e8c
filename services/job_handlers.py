"""Importing this module registers every job handler (the worker and the web app import it
so both know every kind)."""

from __future__ import annotations

import os
import socket
from typing import Any

from sqlalchemy.orm import Session

import services.inspection.point_clouds  # noqa: F401  (registers point_cloud.process)
from models import Job
from services import jobs
from services.inference import service as _inference  # noqa: F401  (registers infer_state)
from services.localization import trajectories as _trajectories  # noqa: F401  (localize.trajectory)


@jobs.handler("selftest")
def selftest(
    session: Session, job: Job, payload: dict[str, Any], ctx: jobs.JobContext
) -> dict[str, Any]:
    """Proves a worker is alive: answers with who ran it."""
    if payload.get("fail"):
        raise RuntimeError("selftest asked to fail")
    return {"echo": payload.get("echo"), "pid": os.getpid(), "host": socket.gethostname()}
