"""Background jobs behind one small interface (DESIGN §12, STYLE 9).

A service submits a job inside its unit of work: `submit(session, kind, payload)` adds a
`Job` row and, once the transaction commits, puts the job's id on huey's queue. A worker
(`flask --app wsgi worker`) runs the registered handler for the kind in its own unit of work
and records the outcome on the row. Queues: SqliteHuey in `instance/jobs.sqlite3` by default,
RedisHuey with `JOBS_URL=redis://…`, and `JOBS_URL=immediate` runs each job in-process right
after the commit (tests, one-off scripts).
"""

from __future__ import annotations

import datetime as dt
import logging
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from huey import Huey, MemoryHuey, RedisHuey, SqliteHuey
from sqlalchemy.orm import Session, sessionmaker

from models import Job
from services import metrics, uow
from services.errors import DomainError, NotFound

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class JobContext:
    """What a handler may need besides its session: the photo storage and the settings."""

    storage: Any
    config: dict[str, Any]


Handler = Callable[[Session, Job, dict[str, Any], JobContext], dict[str, Any]]
_HANDLERS: dict[str, Handler] = {}


def handler(kind: str) -> Callable[[Handler], Handler]:
    """Register the function that runs jobs of `kind`: (session, job, payload, context) →
    result (a JSON-able dict). Handlers flush; the runner commits."""

    def register(fn: Handler) -> Handler:
        _HANDLERS[kind] = fn
        return fn

    return register


class JobQueue:
    """One huey instance and the session factory its worker uses."""

    def __init__(
        self,
        url: str,
        session_factory: sessionmaker[Session],
        context: JobContext,
        *,
        name: str = "avreg",
    ) -> None:
        self.url = url
        self.session_factory = session_factory
        self.context = context
        self.huey = make_huey(url, name)
        self.immediate = bool(self.huey.immediate)
        self._task = self.huey.task(name="avreg.run_job")(self._run)

    def enqueue(self, job_id: int) -> None:
        self._task(job_id)

    def _run(self, job_id: int) -> None:
        run_job(self.session_factory, job_id, self.context)


def make_huey(url: str, name: str = "avreg") -> Huey:
    """`name` keys the queue: deployments (or test runs) sharing one Redis keep apart."""
    if url == "immediate":
        return MemoryHuey(name, immediate=True)
    parts = urlsplit(url)
    if parts.scheme == "sqlite":
        path = Path(parts.path if parts.netloc == "" else parts.netloc + parts.path)
        path.parent.mkdir(parents=True, exist_ok=True)
        return SqliteHuey(name, filename=str(path))
    if parts.scheme in ("redis", "rediss"):
        return RedisHuey(name, url=url)
    raise DomainError(f"JOBS_URL must be sqlite:///…, redis://… or immediate, not {url!r}")


def submit(
    session: Session,
    queue: JobQueue,
    kind: str,
    payload: dict[str, Any],
    *,
    created_by: str | None = None,
) -> Job:
    """Record a job and queue it once the surrounding transaction commits."""
    if kind not in _HANDLERS:
        raise DomainError(f"no handler for job kind {kind!r}")
    job = Job(kind=kind, status="queued", payload=payload, created_by=created_by)
    session.add(job)
    session.flush()
    job_id = job.id
    uow.after_commit(session, lambda: queue.enqueue(job_id))
    return job


def run_job(session_factory: sessionmaker[Session], job_id: int, context: JobContext) -> None:
    """Run one job in its own unit of work; failures are recorded, never lost."""
    with session_factory() as session:
        job = session.get(Job, job_id)
        if job is None:
            log.warning("job %s vanished before it ran", job_id)
            return
        if job.status != "queued":
            return  # already run (a retried delivery)
        job.status, job.started_at = "running", dt.datetime.now(dt.UTC)
        started, kind = time.perf_counter(), job.kind
        wait_s = _seconds_between(job.created_at, job.started_at)
        session.commit()
        fn = _HANDLERS.get(job.kind)
        try:
            if fn is None:
                raise DomainError(f"no handler for job kind {job.kind!r}")
            result = fn(session, job, dict(job.payload), context)
            job.result, job.status, job.progress = result, "done", 1.0
        except Exception as exc:  # noqa: BLE001  (the job's failure is its result)
            session.rollback()
            job = session.get(Job, job_id)
            if job is None:
                return
            job.status = "failed"
            job.error = (
                exc.detail if isinstance(exc, DomainError) else (f"{type(exc).__name__}: {exc}")
            )
            log.warning(
                "job %s (%s) failed: %s\n%s", job_id, job.kind, job.error, traceback.format_exc()
            )
        job.finished_at = dt.datetime.now(dt.UTC)
        status = job.status
        session.commit()
    metrics.observe_job(kind, status, wait_s, time.perf_counter() - started)


def _seconds_between(earlier: dt.datetime | None, later: dt.datetime) -> float | None:
    if earlier is None:
        return None
    if earlier.tzinfo is None:
        earlier = earlier.replace(tzinfo=dt.UTC)
    return (later - earlier).total_seconds()


def get_job(session: Session, job_id: int) -> Job:
    job = session.get(Job, job_id) if 0 < job_id <= 2**31 - 1 else None
    if job is None:
        raise NotFound(f"job {job_id} does not exist")
    return job


def job_dict(job: Job) -> dict[str, Any]:
    return {
        "id": job.id,
        "kind": job.kind,
        "status": job.status,
        "progress": job.progress,
        "result": job.result,
        "error": job.error,
        "created_at": job.created_at,
        "started_at": job.started_at,
        "finished_at": job.finished_at,
        "url": f"/api/v1/jobs/{job.id}",
    }
