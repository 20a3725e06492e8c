"""Background jobs behind one small interface (DESIGN §12, STYLE 9).

A service submits a job inside its unit of work: `submit(session, kind, payload)` adds a
`Job` row and, once the transaction commits, puts the job's id on huey's queue. A worker
(`flask --app wsgi worker`) claims the job with a lease, runs the registered handler for
the kind and records the outcome on the row. Queues: SqliteHuey in `instance/jobs.sqlite3`
by default, RedisHuey with `JOBS_URL=redis://…`, and `JOBS_URL=immediate` runs each job
in-process right after the commit (tests, one-off scripts).

Jobs are never lost. huey's message is only a wake-up call; the row is the truth. A claim
is one conditional UPDATE (queued, or running under an expired lease, with attempts left),
so two workers never both run a job. While it runs, a heartbeat thread extends the lease
every `heartbeat_s` in a short transaction of its own. A worker that dies stops beating;
the reaper (a periodic task under a database lease, services/leases.py) finds the expired
lease and queues the job again, up to `max_attempts` runs, then marks it failed "worker lost
N times". The outcome is written fenced by the lease, so a worker that lost its job never
overwrites its successor's; a handler's writes commit with the outcome, so a retried run
finds nothing half-written. On SIGTERM a worker hands its running jobs back (queued again,
the attempt not counted).
"""

from __future__ import annotations

import datetime as dt
import logging
import math
import os
import socket
import threading
import time
import traceback
import uuid
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from huey import Huey, MemoryHuey, RedisHuey, SqliteHuey
from sqlalchemy import and_, func, or_, select, update
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from models import Job
from models.base import utcnow
from services import metrics, uow
from services.errors import DomainError, NotFound

log = logging.getLogger(__name__)


def _no_report(fraction: float, stage: str | None = None) -> None:
    """Progress reports outside a job run go nowhere."""


@dataclass(frozen=True)
class JobContext:
    """What a handler may need besides its session: the photo storage, the settings and,
    while a job runs, `report(fraction, stage)` to publish its progress (committed at once
    in a transaction of its own; raises LeaseLost if the job is no longer this worker's)."""

    storage: Any
    config: dict[str, Any]
    report: Callable[[float, str | None], None] = _no_report
    queue: Any = None  # the JobQueue running the job: a handler may submit follow-up jobs


@dataclass(frozen=True)
class JobSettings:
    """Leases and retries (README, "Jobs and workers"). A worker that misses heartbeats
    for `lease_s` is presumed dead; its job runs again, at most `max_attempts` runs in all."""

    lease_s: float = 30.0
    heartbeat_s: float = 5.0
    max_attempts: int = 3
    reap_s: float = 10.0
    progress_interval_s: float = 0.5
    # A job queued this long and never claimed may have lost its huey message (the web
    # process died between its commit and the enqueue, the queue was wiped): put it on the
    # queue again. A duplicate message costs one claim that finds nothing to do.
    redeliver_after_s: float = 600.0

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> JobSettings:
        s = cls(
            lease_s=float(config.get("JOB_LEASE_S", cls.lease_s)),
            heartbeat_s=float(config.get("JOB_HEARTBEAT_S", cls.heartbeat_s)),
            max_attempts=int(config.get("JOB_MAX_ATTEMPTS", cls.max_attempts)),
            reap_s=float(config.get("JOB_REAP_S", cls.reap_s)),
            progress_interval_s=float(
                config.get("JOB_PROGRESS_INTERVAL_S", cls.progress_interval_s)
            ),
            redeliver_after_s=float(config.get("JOB_REDELIVER_AFTER_S", cls.redeliver_after_s)),
        )
        if not 0 < s.heartbeat_s < s.lease_s:
            raise DomainError("JOB_HEARTBEAT_S must be > 0 and below JOB_LEASE_S")
        if s.max_attempts < 1 or s.reap_s <= 0 or s.redeliver_after_s <= 0:
            raise DomainError(
                "JOB_MAX_ATTEMPTS must be >= 1, JOB_REAP_S and JOB_REDELIVER_AFTER_S > 0"
            )
        return s


Handler = Callable[[Session, Job, dict[str, Any], JobContext], dict[str, Any]]


@dataclass(frozen=True)
class Stages:
    """A long job in three steps, so that no transaction is open during its compute:
    `prepare(session, payload, ctx)` only reads and answers the inputs; the runner then
    ends the transaction and calls `compute(inputs, ctx)` with no session (it reports
    progress with `ctx.report`); `store(session, outputs, ctx)` writes the results, which
    the runner commits with the job's outcome in one short transaction. `store` must be
    idempotent: a retried job runs it again after a run that never committed."""

    prepare: Callable[[Session, dict[str, Any], JobContext], Any]
    compute: Callable[[Any, JobContext], Any]
    store: Callable[[Session, Any, JobContext], dict[str, Any]]

    def run_now(self, session: Session, storage: Any, payload: dict[str, Any]) -> dict[str, Any]:
        """The three stages in the caller's session and process, with no job row and no
        progress (scripts: the demo loaders); flushes, the caller commits."""
        ctx = JobContext(storage=storage, config={})
        return self.store(session, self.compute(self.prepare(session, payload, ctx), ctx), ctx)


_HANDLERS: dict[str, Handler | Stages] = {}


def handler(kind: str) -> Callable[[Handler], Handler]:
    """Register the function that runs jobs of `kind`: (session, job, payload, context) →
    result (a JSON-able dict). Handlers flush; the runner commits their writes with the
    job's outcome. For short work only: the handler's transaction is open while it runs
    (use `staged` for anything long)."""

    def register(fn: Handler) -> Handler:
        _HANDLERS[kind] = fn
        return fn

    return register


def staged(kind: str, stages: Stages) -> Stages:
    """Register a long job of `kind` as its three stages (see Stages)."""
    _HANDLERS[kind] = stages
    return stages


class JobQueue:
    """One huey instance, the session factory its worker uses and the jobs this process is
    running (to hand back on shutdown)."""

    def __init__(
        self,
        url: str,
        session_factory: sessionmaker[Session],
        context: JobContext,
        settings: JobSettings | None = None,
        *,
        name: str = "avreg",
    ) -> None:
        self.url = url
        self.session_factory = session_factory
        self.context = context if context.queue is not None else replace(context, queue=self)
        self.settings = settings or JobSettings()
        self.huey = make_huey(url, name)
        self.immediate = bool(self.huey.immediate)
        self.running: dict[int, str] = {}  # job id → lease owner, of this process
        self.stopping = False
        self._task = self.huey.task(name="avreg.run_job")(self._run)

    def enqueue(self, job_id: int) -> None:
        self._task(job_id)

    def _run(self, job_id: int) -> None:
        if self.stopping:  # taken off huey while this worker stops: leave it for the next
            self.enqueue(job_id)
            return
        run_job(
            self.session_factory,
            job_id,
            self.context,
            settings=self.settings,
            running=self.running,
        )

    def hand_back(self) -> list[int]:
        """Shutdown: this process's running jobs back to the queue (DB and huey)."""
        self.stopping = True
        handed = hand_back(self.session_factory, self.running)
        for job_id in handed:
            self.enqueue(job_id)
        return handed

    def reap(self, session: Session, now: dt.datetime) -> dict[str, int]:
        return reap(session, now, self)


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
    job = Job(
        kind=kind,
        status="queued",
        payload=payload,
        created_by=created_by,
        attempts=0,
        max_attempts=queue.settings.max_attempts,
    )
    session.add(job)
    session.flush()
    job_id = job.id
    uow.after_commit(session, lambda: queue.enqueue(job_id))
    return job


# ----------------------------------------------------------------------------- leases


class LeaseLost(RuntimeError):
    """This worker no longer holds the job's lease (it expired and the job was re-queued or
    taken by another worker, or it was handed back): stop without writing its outcome."""


def _owned(job_id: int, owner: str) -> Any:
    return (Job.id == job_id, Job.lease_owner == owner, Job.status == "running")


def claim(
    session_factory: sessionmaker[Session],
    job_id: int,
    owner: str,
    settings: JobSettings,
    now: dt.datetime,
) -> bool:
    """Take the job for `owner` in one conditional UPDATE, committed at once: it must be
    queued, or running under an expired (or no) lease, with attempts left. Two workers can
    never both win: SQLite serialises the writes, PostgreSQL re-checks the WHERE clause on
    the locked row."""
    with session_factory() as session:
        won = session.execute(
            update(Job)
            .where(
                Job.id == job_id,
                Job.attempts < Job.max_attempts,
                or_(
                    Job.status == "queued",
                    and_(
                        Job.status == "running",
                        or_(Job.lease_expires_at.is_(None), Job.lease_expires_at < now),
                    ),
                ),
            )
            .values(
                status="running",
                lease_owner=owner,
                lease_expires_at=now + dt.timedelta(seconds=settings.lease_s),
                heartbeat_at=now,
                attempts=Job.attempts + 1,
                started_at=now,
            )
            .execution_options(synchronize_session=False)
        )
        session.commit()
        return bool(won.rowcount == 1)  # type: ignore[attr-defined]


def _extend(
    session_factory: sessionmaker[Session],
    job_id: int,
    owner: str,
    settings: JobSettings,
    now: dt.datetime,
    **values: Any,
) -> bool:
    """Extend the lease (with any progress values) in its own short transaction; False if
    the lease is no longer ours."""
    with session_factory() as session:
        done = session.execute(
            update(Job)
            .where(*_owned(job_id, owner))
            .values(
                heartbeat_at=now,
                lease_expires_at=now + dt.timedelta(seconds=settings.lease_s),
                **values,
            )
            .execution_options(synchronize_session=False)
        )
        session.commit()
        return bool(done.rowcount == 1)  # type: ignore[attr-defined]


class _LeaseHolder:
    """What the heartbeat and the progress reports share: the job's lease and the clock."""

    def __init__(
        self,
        session_factory: sessionmaker[Session],
        job_id: int,
        owner: str,
        settings: JobSettings,
        clock: Callable[[], dt.datetime],
    ) -> None:
        self.args = (session_factory, job_id, owner, settings)
        self.clock = clock


class _Heartbeat(_LeaseHolder):
    """Extends a running job's lease every `heartbeat_s` from a daemon thread."""

    def __init__(self, *args: Any) -> None:
        super().__init__(*args)
        self.lost = False
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=self._run, name=f"heartbeat:{self.args[1]}", daemon=True
        )

    def __enter__(self) -> _Heartbeat:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5.0)

    def _run(self) -> None:
        settings = self.args[3]
        while not self._stop.wait(settings.heartbeat_s):
            try:
                if not _extend(*self.args, self.clock()):
                    self.lost = True
                    return
            except SQLAlchemyError as exc:  # busy or unreachable: the next beat retries
                log.warning("heartbeat of job %s failed: %s", self.args[1], exc)


class _Progress(_LeaseHolder):
    """`report(fraction, stage)`: progress committed in its own short transaction (through a
    session of its own, never the handler's), which also extends the lease. Calls closer
    than `progress_interval_s` with an unchanged stage are coalesced."""

    def __init__(self, *args: Any) -> None:
        super().__init__(*args)
        self._last_at = -1e18
        self._last_stage: str | None = None

    def __call__(self, fraction: float, stage: str | None = None) -> None:
        if not math.isfinite(fraction):
            raise ValueError(f"progress must be finite, not {fraction!r}")
        fraction = min(1.0, max(0.0, float(fraction)))
        settings = self.args[3]
        now_m = time.monotonic()
        if (
            stage == self._last_stage
            and now_m - self._last_at < settings.progress_interval_s
            and fraction < 1.0
        ):
            return
        values: dict[str, Any] = {"progress": fraction}
        if stage is not None:
            values["stage"] = stage[:60]
        try:
            ours = _extend(*self.args, self.clock(), **values)
        except SQLAlchemyError as exc:  # progress is advisory; the result is what counts
            log.warning("progress of job %s not recorded: %s", self.args[1], exc)
            return
        if not ours:
            raise LeaseLost(f"job {self.args[1]} is no longer leased to {self.args[2]}")
        self._last_at, self._last_stage = now_m, stage


def _finish(session: Session, job_id: int, owner: str, now: dt.datetime, **values: Any) -> bool:
    """Record the outcome and drop the lease, fenced by it: False (nothing written) if the
    lease is no longer ours, so a worker that lost its job never overwrites its successor."""
    done = session.execute(
        update(Job)
        .where(*_owned(job_id, owner))
        .values(finished_at=now, lease_owner=None, lease_expires_at=None, **values)
        .execution_options(synchronize_session=False)
    )
    return bool(done.rowcount == 1)  # type: ignore[attr-defined]


def _error_text(exc: BaseException) -> str:
    return exc.detail if isinstance(exc, DomainError) else f"{type(exc).__name__}: {exc}"


# ----------------------------------------------------------------------------- the runner


def run_job(
    session_factory: sessionmaker[Session],
    job_id: int,
    context: JobContext,
    *,
    settings: JobSettings | None = None,
    owner: str | None = None,
    clock: Callable[[], dt.datetime] = utcnow,
    running: dict[int, str] | None = None,
) -> str:
    """Claim the job and run it; answers its outcome: done, failed, lost (the lease went to
    someone else meanwhile) or skipped (not claimable: already run, running elsewhere,
    vanished). No transaction stays open across the work: the claim, each heartbeat and
    progress report, and the outcome are short transactions of their own; a staged handler
    reads (prepare), computes with no session, and writes once (store)."""
    settings = settings or JobSettings()
    owner = owner or f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"
    if not claim(session_factory, job_id, owner, settings, clock()):
        return "skipped"
    if running is not None:
        running[job_id] = owner
    started = time.perf_counter()
    kind, wait_s = _kind_and_wait(session_factory, job_id)
    outcome = "failed"
    try:
        with _Heartbeat(session_factory, job_id, owner, settings, clock) as beat:
            ctx = replace(
                context, report=_Progress(session_factory, job_id, owner, settings, clock)
            )
            outcome = _run_claimed(session_factory, job_id, owner, ctx, clock, beat)
            return outcome
    finally:
        if running is not None:
            running.pop(job_id, None)
        metrics.observe_job(kind, outcome, wait_s, time.perf_counter() - started)


def _kind_and_wait(session_factory: sessionmaker[Session], job_id: int) -> tuple[str, float | None]:
    """For the job metrics: the kind, and how long the job waited in the queue."""
    with session_factory() as session:
        job = session.get(Job, job_id)
        if job is None or job.started_at is None or job.created_at is None:
            return (job.kind if job else "?"), None
        created = job.created_at
        if created.tzinfo is None:
            created = created.replace(tzinfo=dt.UTC)
        started = job.started_at
        if started.tzinfo is None:
            started = started.replace(tzinfo=dt.UTC)
        return job.kind, (started - created).total_seconds()


def _run_claimed(
    session_factory: sessionmaker[Session],
    job_id: int,
    owner: str,
    ctx: JobContext,
    clock: Callable[[], dt.datetime],
    beat: _Heartbeat,
) -> str:
    kind = "?"
    try:
        with session_factory() as session:
            job = session.get(Job, job_id)
            if job is None:
                return "skipped"
            kind, payload = job.kind, dict(job.payload)
            fn = _HANDLERS.get(kind)
            if fn is None:
                raise DomainError(f"no handler for job kind {kind!r}")
            if isinstance(fn, Stages):
                inputs = fn.prepare(session, payload, ctx)
                if session.new or session.dirty or session.deleted:
                    raise RuntimeError(f"the prepare stage of {kind!r} wrote to the session")
                session.rollback()  # ends the read transaction before the compute
                session.close()
                outputs = fn.compute(inputs, ctx)
                if beat.lost:
                    raise LeaseLost(f"job {job_id} lost its lease while computing")
                result = fn.store(session, outputs, ctx)
            else:
                result = fn(session, job, payload, ctx)
            if beat.lost or not _finish(
                session, job_id, owner, clock(), result=result, status="done", progress=1.0
            ):
                session.rollback()
                log.warning("job %s (%s) lost its lease; its outcome is not recorded", job_id, kind)
                return "lost"
            session.commit()
            return "done"
    except LeaseLost as exc:
        log.warning("job %s (%s): %s", job_id, kind, exc)
        return "lost"
    except Exception as exc:  # noqa: BLE001  (the job's failure is its result)
        error = _error_text(exc)
        log.warning("job %s (%s) failed: %s\n%s", job_id, kind, error, traceback.format_exc())
        with session_factory() as session:
            if not _finish(session, job_id, owner, clock(), status="failed", error=error):
                session.rollback()
                return "lost"
            session.commit()
        return "failed"


def hand_back(session_factory: sessionmaker[Session], running: dict[int, str]) -> list[int]:
    """On shutdown: put this worker's running jobs back to `queued` (lease dropped, the
    attempt not counted) and answer their ids, to be queued again. A job that finishes
    meanwhile keeps its outcome (the update is fenced by the lease)."""
    handed: list[int] = []
    with session_factory() as session:
        for job_id, owner in list(running.items()):
            done = session.execute(
                update(Job)
                .where(*_owned(job_id, owner))
                .values(
                    status="queued",
                    lease_owner=None,
                    lease_expires_at=None,
                    attempts=Job.attempts - 1,
                    stage="handed back",
                )
                .execution_options(synchronize_session=False)
            )
            if done.rowcount == 1:  # type: ignore[attr-defined]
                handed.append(job_id)
        session.commit()
    return handed


def reap(session: Session, now: dt.datetime, queue: JobQueue | None = None) -> dict[str, int]:
    """Find running jobs whose lease expired (their worker died): queue each again while it
    has attempts left (onto huey once the transaction commits), else mark it failed with
    the reason. Queued jobs never claimed for `redeliver_after_s` are put on huey again.
    Flushes; the periodic task's boundary commits."""
    rows = session.execute(
        select(Job.id, Job.attempts, Job.max_attempts, Job.heartbeat_at).where(
            Job.status == "running",
            or_(Job.lease_expires_at.is_(None), Job.lease_expires_at < now),
        )
    ).all()
    requeued = failed = 0
    for job_id, attempts, max_attempts, heartbeat_at in rows:
        expired = (
            Job.id == job_id,
            Job.status == "running",
            or_(Job.lease_expires_at.is_(None), Job.lease_expires_at < now),
        )
        if attempts < max_attempts:
            values: dict[str, Any] = {"status": "queued", "stage": "retrying: worker lost"}
        else:
            last = heartbeat_at.isoformat() if heartbeat_at else "never"
            values = {
                "status": "failed",
                "finished_at": now,
                "error": f"worker lost {attempts} times (lease expired; last heartbeat {last})",
            }
        done = session.execute(
            update(Job)
            .where(*expired)
            .values(lease_owner=None, lease_expires_at=None, **values)
            .execution_options(synchronize_session=False)
        )
        if done.rowcount != 1:  # type: ignore[attr-defined]
            continue  # renewed or claimed meanwhile
        if values["status"] == "queued":
            requeued += 1
            log.warning("job %s lost its worker (attempt %s of %s): queued again",
                        job_id, attempts, max_attempts)  # fmt: skip
            if queue is not None:
                uow.after_commit(session, lambda job_id=job_id: queue.enqueue(job_id))
        else:
            failed += 1
            log.warning("job %s failed: worker lost %s times", job_id, attempts)
    settings = queue.settings if queue is not None else JobSettings()
    stale = now - dt.timedelta(seconds=settings.redeliver_after_s)
    last_sent = func.coalesce(Job.heartbeat_at, Job.created_at)
    redelivered = 0
    for job_id in session.scalars(
        select(Job.id).where(Job.status == "queued", last_sent < stale).order_by(Job.id).limit(500)
    ).all():
        done = session.execute(
            update(Job)
            .where(Job.id == job_id, Job.status == "queued", last_sent < stale)
            .values(heartbeat_at=now)  # for a queued job: when it was last put on the queue
            .execution_options(synchronize_session=False)
        )
        if done.rowcount == 1:  # type: ignore[attr-defined]
            redelivered += 1
            if queue is not None:
                uow.after_commit(session, lambda job_id=job_id: queue.enqueue(job_id))
    if redelivered:
        log.warning("%s job(s) queued for over %.0f s put on the queue again",
                    redelivered, settings.redeliver_after_s)  # fmt: skip
    return {"requeued": requeued, "failed": failed, "redelivered": redelivered}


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
        "stage": job.stage,
        "attempts": job.attempts,
        "max_attempts": job.max_attempts,
        "heartbeat_at": job.heartbeat_at,
        "result": job.result,
        "error": job.error,
        "created_at": job.created_at,
        "started_at": job.started_at,
        "finished_at": job.finished_at,
        "url": f"/api/v1/jobs/{job.id}",
    }


# ----------------------------------------------------------------------------- the jobs page

JOB_STATUSES = ("queued", "running", "done", "failed")


def list_jobs(
    session: Session,
    *,
    limit: int,
    cursor: str | None,
    kind: str | None = None,
    status: str | None = None,
) -> Any:
    """Jobs, newest first (keyset pages), optionally of one kind and/or status."""
    from services.pagination import paginate

    stmt = select(Job)
    if kind:
        stmt = stmt.where(Job.kind == kind)
    if status:
        stmt = stmt.where(Job.status == status)
    return paginate(session, stmt, Job.id, limit=limit, cursor=cursor, descending=True)


def retry_job(session: Session, queue: JobQueue, job_id: int, *, by: str | None = None) -> Job:
    """Queue a failed job again with a fresh set of attempts (its payload unchanged); it is
    put on the queue once the transaction commits. Only a failed job can be retried: a queued
    or running one is still on its way, a done one has its result (409)."""
    from services.errors import Conflict

    job = get_job(session, job_id)
    if job.status != "failed":
        raise Conflict(f"job {job.id} is {job.status}; only a failed job can be retried")
    if job.kind not in _HANDLERS:
        raise Conflict(f"no handler for job kind {job.kind!r} in this version")
    done = session.execute(
        update(Job)
        .where(Job.id == job.id, Job.status == "failed")
        .values(
            status="queued",
            error=None,
            progress=0.0,
            stage=f"retry requested by {by}" if by else "retry requested",
            attempts=0,
            max_attempts=queue.settings.max_attempts,
            started_at=None,
            finished_at=None,
            lease_owner=None,
            lease_expires_at=None,
            heartbeat_at=None,
        )
        .execution_options(synchronize_session=False)
    )
    if done.rowcount != 1:  # type: ignore[attr-defined]
        raise Conflict(f"job {job.id} changed meanwhile; look again")
    session.refresh(job)
    job_id = job.id
    uow.after_commit(session, lambda: queue.enqueue(job_id))
    log.info("job %s (%s) queued again by %s", job_id, job.kind, by)
    return job
