"""Importing this module registers every job handler (the worker and the web app import it
so both know every kind)."""

from __future__ import annotations

import os
import socket
import time
from typing import Any

from sqlalchemy.orm import Session

import services.inspection.dense  # noqa: F401  (registers dense.reconstruct)
import services.inspection.point_clouds  # noqa: F401  (registers point_cloud.process)
from services import jobs
from services.errors import InvalidInput
from services.inference import service as _inference  # noqa: F401  (registers infer_state)
from services.inspection import tours as _tours  # noqa: F401  (tour.build)
from services.localization import trajectories as _trajectories  # noqa: F401  (localize.trajectory)

SELFTEST_MAX_SLEEP_S = 120.0


def _selftest_compute(payload: dict[str, Any], ctx: jobs.JobContext) -> dict[str, Any]:
    # Optionally busy for `sleep_s`, reporting progress: enough to watch leases, heartbeats,
    # a killed worker's retry and a hand-back on SIGTERM with a real worker.
    sleep_s = min(float(payload.get("sleep_s") or 0.0), SELFTEST_MAX_SLEEP_S)
    started = time.monotonic()
    while (elapsed := time.monotonic() - started) < sleep_s:
        ctx.report(elapsed / sleep_s, f"sleeping {elapsed:.0f}/{sleep_s:.0f} s")
        time.sleep(min(0.1, sleep_s - elapsed))
    if payload.get("fail"):
        raise RuntimeError("selftest asked to fail")
    return {"echo": payload.get("echo"), "pid": os.getpid(), "host": socket.gethostname()}


def _selftest_store(
    session: Session, outputs: dict[str, Any], ctx: jobs.JobContext
) -> dict[str, Any]:
    return outputs


def submit_selftest(
    session: Session,
    queue: jobs.JobQueue,
    payload: dict[str, Any],
    *,
    max_sleep_s: float,
    created_by: str | None = None,
) -> Any:
    """Queue a selftest; `sleep_s` beyond this deployment's `max_sleep_s` is refused (with
    JOBS_URL=immediate the sleep would hold the request itself)."""
    if float(payload.get("sleep_s") or 0.0) > max_sleep_s:
        raise InvalidInput(f"sleep_s: at most {max_sleep_s:g} s here", field="sleep_s")
    return jobs.submit(session, queue, "selftest", payload, created_by=created_by)


# Proves a worker is alive: answers with who ran it.
selftest = jobs.staged(
    "selftest",
    jobs.Stages(
        prepare=lambda session, payload, ctx: payload,
        compute=_selftest_compute,
        store=_selftest_store,
    ),
)
