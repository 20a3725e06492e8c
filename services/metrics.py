"""Prometheus metrics (issue 13 item 5): what processes count, and what the database knows.

Two kinds of numbers, kept apart on purpose:

- **Events counted by a process** — request latencies, photo ingests and rejections, job
  durations, event fan-out lag — are prometheus-client counters and histograms. With
  `PROMETHEUS_MULTIPROC_DIR` set in the environment *before prometheus_client is first
  imported* (gunicorn.conf.py sets it for the web workers, `flask worker` for the job
  worker), every process writes them to memory-mapped files in that folder and a scrape of
  any web worker sums every process's files. Without it they live in this process alone
  (tests, one-off scripts). That is why prometheus_client is imported lazily here: the
  value class is chosen at its import.
- **Facts of the database** — alarms by state, queue depth, SCADA last-update age per
  source, registration quality per camera — are computed at scrape time by
  `DatabaseCollector`, never pushed: they are the same whichever process is asked, and
  they need no cleanup when a process dies.
"""

from __future__ import annotations

import datetime as dt
import os
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

from sqlalchemy import case, func, select
from sqlalchemy.orm import Session, sessionmaker

from models import Alarm, Asset, Camera, Job, Registration, ScadaPoint, Site

MULTIPROC_ENV = "PROMETHEUS_MULTIPROC_DIR"

# Request latencies: VR clients poll in milliseconds; calibrations and uploads take seconds.
LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
# Jobs run from milliseconds (selftest) to minutes (point clouds, trajectories).
JOB_BUCKETS = (0.01, 0.05, 0.1, 0.5, 1.0, 5.0, 15.0, 60.0, 300.0, 900.0, 3600.0)
# Event fan-out: commit → the SSE line written to a subscriber.
LAG_BUCKETS = (0.001, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


@dataclass(frozen=True)
class Instruments:
    registry: Any  # this process's CollectorRegistry (single-process mode)
    requests: Any
    request_seconds: Any
    photo_ingests: Any
    photo_rejections: Any
    job_seconds: Any
    job_wait_seconds: Any
    event_lag_seconds: Any
    photo_worker_handoffs: Any


_lock = threading.Lock()
_instruments: Instruments | None = None


def multiprocess_dir() -> str | None:
    return os.environ.get(MULTIPROC_ENV) or None


def instruments() -> Instruments:
    """This process's counters and histograms, created on first use."""
    global _instruments
    if _instruments is not None:
        return _instruments
    with _lock:
        if _instruments is None:
            from prometheus_client import CollectorRegistry, Counter, Histogram

            reg = CollectorRegistry(auto_describe=True)
            _instruments = Instruments(
                registry=reg,
                requests=Counter(
                    "avreg_http_requests",
                    "HTTP requests answered, by route template, method and status.",
                    ["route", "method", "status"],
                    registry=reg,
                ),
                request_seconds=Histogram(
                    "avreg_http_request_duration_seconds",
                    "Time from the request reaching the app to its response, by route.",
                    ["route", "method"],
                    buckets=LATENCY_BUCKETS,
                    registry=reg,
                ),
                photo_ingests=Counter(
                    "avreg_photo_ingests",
                    "Photo uploads accepted: outcome stored (new) or duplicate (same bytes).",
                    ["outcome"],
                    registry=reg,
                ),
                photo_rejections=Counter(
                    "avreg_photo_rejections",
                    "Photo uploads refused, by HTTP status (413 too big, 422 bad image…).",
                    ["status"],
                    registry=reg,
                ),
                job_seconds=Histogram(
                    "avreg_job_duration_seconds",
                    "Job run time in a worker, by kind and final status.",
                    ["kind", "status"],
                    buckets=JOB_BUCKETS,
                    registry=reg,
                ),
                job_wait_seconds=Histogram(
                    "avreg_job_wait_seconds",
                    "Time a job waited in the queue before a worker started it, by kind.",
                    ["kind"],
                    buckets=JOB_BUCKETS,
                    registry=reg,
                ),
                event_lag_seconds=Histogram(
                    "avreg_event_fanout_lag_seconds",
                    "Event fan-out lag: its commit to its SSE message written to a client.",
                    buckets=LAG_BUCKETS,
                    registry=reg,
                ),
                photo_worker_handoffs=Counter(
                    "avreg_photo_worker_handoffs",
                    "Requests PhotoWorker's event loop did not answer from memory at once: "
                    "pooled (to the thread pool and the full app), waited (behind another "
                    "request with the same token and path that the pool was answering).",
                    ["outcome"],
                    registry=reg,
                ),
            )
    return _instruments


def observe_request(route: str, method: str, status: int, seconds: float) -> None:
    m = instruments()
    m.requests.labels(route, method, str(status)).inc()
    m.request_seconds.labels(route, method).observe(seconds)


def observe_photo_upload(status: int) -> None:
    m = instruments()
    if status == 201:
        m.photo_ingests.labels("stored").inc()
    elif status == 200:
        m.photo_ingests.labels("duplicate").inc()
    elif status >= 400:
        m.photo_rejections.labels(str(status)).inc()


def observe_job(kind: str, status: str, wait_s: float | None, run_s: float) -> None:
    m = instruments()
    if wait_s is not None:
        m.job_wait_seconds.labels(kind).observe(max(wait_s, 0.0))
    m.job_seconds.labels(kind, status).observe(max(run_s, 0.0))


def observe_event_lag(created_at: dt.datetime | None, now: dt.datetime | None = None) -> None:
    if created_at is None:
        return
    if created_at.tzinfo is None:
        created_at = created_at.replace(tzinfo=dt.UTC)
    now = now or dt.datetime.now(dt.UTC)
    instruments().event_lag_seconds.observe(max((now - created_at).total_seconds(), 0.0))


class DatabaseCollector:
    """Gauges computed at scrape time from the database (one short read-only session).

    `clock` returns the current UTC time (injected in tests: ages depend on it);
    `queue_pending` returns the job queue's backlog as the queue itself counts it, or None."""

    def __init__(
        self,
        session_factory: sessionmaker[Session],
        *,
        clock: Callable[[], dt.datetime] | None = None,
        queue_pending: Callable[[], int | None] | None = None,
    ) -> None:
        self.session_factory = session_factory
        self.clock = clock or (lambda: dt.datetime.now(dt.UTC))
        self.queue_pending = queue_pending

    def describe(self) -> list[Any]:
        return []  # no auto-describe: collect() reads the database

    def collect(self) -> Iterator[Any]:
        from prometheus_client.core import GaugeMetricFamily

        now = self.clock()
        with self.session_factory() as session:
            yield from self._jobs(session, GaugeMetricFamily)
            yield self._alarms(session, now, GaugeMetricFamily)
            yield self._scada(session, now, GaugeMetricFamily)
            yield from self._registrations(session, GaugeMetricFamily)
        if self.queue_pending is not None:
            pending = self.queue_pending()
            if pending is not None:
                g = GaugeMetricFamily(
                    "avreg_job_queue_pending",
                    "Messages waiting in the job queue (huey's own count).",
                )
                g.add_metric([], float(pending))
                yield g

    def _jobs(self, session: Session, family: Any) -> Iterator[Any]:
        g = family(
            "avreg_jobs",
            "Jobs by status (queued and running are the queue depth).",
            labels=["status"],
        )
        counts = dict.fromkeys(("queued", "running", "done", "failed"), 0)
        for status, n in session.execute(select(Job.status, func.count()).group_by(Job.status)):
            counts[status] = int(n)
        for status, n in sorted(counts.items()):
            g.add_metric([status], float(n))
        yield g
        oldest = session.scalar(select(func.min(Job.created_at)).where(Job.status == "queued"))
        age = family(
            "avreg_job_oldest_queued_age_seconds",
            "Age of the oldest job still queued (0 when none).",
        )
        age.add_metric([], _age(self.clock(), oldest) if oldest is not None else 0.0)
        yield age

    def _alarms(self, session: Session, now: dt.datetime, family: Any) -> Any:
        g = family(
            "avreg_alarms",
            "Alarms by ISA-18.2 state (active or cleared × acknowledged or not), shelved "
            "and suppressed; cleared acknowledged alarms are history and not counted.",
            labels=["state", "shelved", "suppressed"],
        )
        shelved = case((Alarm.shelved_until > now, True), else_=False)
        rows = session.execute(
            select(Alarm.active, Alarm.acknowledged, shelved, Alarm.suppressed, func.count())
            .where((Alarm.active.is_(True)) | (Alarm.acknowledged.is_(False)))
            .group_by(Alarm.active, Alarm.acknowledged, shelved, Alarm.suppressed)
        )
        counts: dict[tuple[str, str, str], int] = {}
        for state in ("active_unacked", "active_acked", "cleared_unacked"):
            counts[(state, "false", "false")] = 0
        for active, acked, is_shelved, suppressed, n in rows:
            state = ("active_" if active else "cleared_") + ("acked" if acked else "unacked")
            key = (state, _bool(is_shelved), _bool(suppressed))
            counts[key] = counts.get(key, 0) + int(n)
        for labels, n in sorted(counts.items()):
            g.add_metric(list(labels), float(n))
        return g

    def _scada(self, session: Session, now: dt.datetime, family: Any) -> Any:
        g = family(
            "avreg_scada_last_update_age_seconds",
            "Seconds since the newest SCADA reading received from each source "
            "(push, poll, opcua…).",
            labels=["source"],
        )
        rows = session.execute(
            select(ScadaPoint.source, func.max(ScadaPoint.received_at))
            .where(ScadaPoint.source.is_not(None), ScadaPoint.received_at.is_not(None))
            .group_by(ScadaPoint.source)
        )
        for source, newest in rows:
            g.add_metric([str(source)], _age(now, newest))
        return g

    def _registrations(self, session: Session, family: Any) -> Iterator[Any]:
        labels = ["camera_id", "camera", "site"]
        d_pnp = family(
            "avreg_registration_d_pnp_pixels",
            "d_pnp (paper 001 eq. 15) of each camera's current registration, pixels.",
            labels=labels,
        )
        ex = family(
            "avreg_registration_ex_percent",
            "ex_pct (paper 001 eq. 17) of each camera's current registration.",
            labels=labels,
        )
        ey = family(
            "avreg_registration_ey_percent",
            "ey_pct (paper 001 eq. 18) of each camera's current registration.",
            labels=labels,
        )
        rejected = family(
            "avreg_registration_rejected_keypoints",
            "Keypoints the current registration rejected as outliers.",
            labels=labels,
        )
        rows = session.execute(
            select(
                Camera.id,
                Camera.name,
                Site.name,
                Registration.d_pnp,
                Registration.ex_pct,
                Registration.ey_pct,
                Registration.rejected_keypoints,
            )
            .join(Registration, Registration.id == Camera.current_registration_id)
            .join(Asset, Asset.id == Camera.asset_id)
            .join(Site, Site.id == Asset.site_id)
            .order_by(Camera.id)
        )
        for camera_id, camera, site, d, x, y, rej in rows:
            values = [str(camera_id), camera, site]
            d_pnp.add_metric(values, float(d))
            ex.add_metric(values, float(x))
            ey.add_metric(values, float(y))
            rejected.add_metric(values, float(len(rej or [])))
        yield from (d_pnp, ex, ey, rejected)


def _bool(value: Any) -> str:
    return "true" if value else "false"


def _age(now: dt.datetime, then: dt.datetime) -> float:
    if then.tzinfo is None:
        then = then.replace(tzinfo=dt.UTC)
    return max((now - then).total_seconds(), 0.0)


class _ProcessMetrics:
    """This process's instruments, forwarded into a scrape's registry."""

    def collect(self) -> Iterator[Any]:
        yield from instruments().registry.collect()


def exposition(collector: DatabaseCollector) -> tuple[bytes, str]:
    """The text exposition of a scrape: every process's counters and histograms (summed
    from the multiprocess folder when there is one) and the database's gauges."""
    from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, generate_latest

    registry = CollectorRegistry(auto_describe=False)
    folder = multiprocess_dir()
    if folder:
        from prometheus_client import multiprocess

        os.makedirs(folder, exist_ok=True)
        instruments()  # this process's files exist even before its first observation
        multiprocess.MultiProcessCollector(registry, path=folder)
    else:
        registry.register(_ProcessMetrics())  # type: ignore[arg-type]
    registry.register(collector)  # type: ignore[arg-type]
    return generate_latest(registry), CONTENT_TYPE_LATEST


def clean_multiprocess_dir(folder: str, alive: Callable[[int], bool]) -> list[str]:
    """Remove the files of processes that no longer run (called at gunicorn start), so a
    restart starts counting afresh; the files of a running job worker stay. Returns the
    names removed."""
    removed: list[str] = []
    if not os.path.isdir(folder):
        return removed
    for name in sorted(os.listdir(folder)):
        if not name.endswith(".db"):
            continue
        pid_text = name[:-3].rsplit("_", 1)[-1]
        if pid_text.isdigit() and alive(int(pid_text)):
            continue
        os.remove(os.path.join(folder, name))
        removed.append(name)
    return removed


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
