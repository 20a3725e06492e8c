"""Periodic tasks under a database lease: of N workers on N machines, exactly one runs each
period of a named task (the alarm clock, the job reaper), and another takes over within a
few periods when the holder stops renewing (DESIGN §12).

A lease is a `leases` row (name, owner, expires_at). `acquire` renews it for its owner, or
takes it over once it expired, by one conditional UPDATE; the first acquirer INSERTs the
row, and a concurrent second INSERT loses on the primary key. Both are atomic on SQLite
(writers are serialised) and on PostgreSQL (the UPDATE re-checks its WHERE clause on the
locked row). `LeasedTask.run_once` acquires and runs the task in the same short transaction,
so on PostgreSQL the row lock, and on SQLite the write lock, is held until the period's work
commits: a rival that asks meanwhile waits and then finds the lease renewed.

Clocks: lease times come from each process's clock (injectable for tests); machines that
share a database must keep their clocks in step (NTP) to within a fraction of the lease.
"""

from __future__ import annotations

import datetime as dt
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from sqlalchemy import or_, select, update
from sqlalchemy.exc import IntegrityError, SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from models import Lease
from models.base import utcnow

log = logging.getLogger(__name__)

# A lease outlives this many periods unrenewed, so a holder that is merely slow one period
# keeps it, and a dead one is replaced within a few periods.
TTL_PERIODS = 3.0
_PAST = dt.datetime(1970, 1, 1, tzinfo=dt.UTC)


def acquire(session: Session, name: str, owner: str, now: dt.datetime, ttl_s: float) -> bool:
    """Renew `name` for `owner`, or take it over if it expired; True if `owner` holds it
    until now + ttl_s. Flushes within the caller's transaction (commit to publish it)."""
    expires = now + dt.timedelta(seconds=ttl_s)
    renewed = session.execute(
        update(Lease)
        .where(Lease.name == name, or_(Lease.owner == owner, Lease.expires_at < now))
        .values(owner=owner, expires_at=expires)
        .execution_options(synchronize_session=False)
    )
    if renewed.rowcount == 1:  # type: ignore[attr-defined]
        return True
    if session.scalar(select(Lease.name).where(Lease.name == name)) is not None:
        return False  # someone else holds it
    try:
        with session.begin_nested():
            session.add(Lease(name=name, owner=owner, expires_at=expires))
    except IntegrityError:
        return False  # a rival inserted it first
    return True


def release(session: Session, name: str, owner: str) -> bool:
    """Give the lease up now (on shutdown), so a rival takes over at its next period."""
    done = session.execute(
        update(Lease)
        .where(Lease.name == name, Lease.owner == owner)
        .values(expires_at=_PAST)
        .execution_options(synchronize_session=False)
    )
    return bool(done.rowcount == 1)  # type: ignore[attr-defined]


def holder(session: Session, name: str, now: dt.datetime) -> str | None:
    """Who holds `name` at `now` (None if nobody does)."""
    row = session.get(Lease, name, populate_existing=True)
    return row.owner if row is not None and row.expires_at >= now else None


class LeasedTask:
    """Run `fn(session, now)` once per `period_s` in whichever process holds the lease
    `name`. `run_once` is one period (tests drive it with an injected clock); `start` runs
    periods in a daemon thread until `stop` is set."""

    def __init__(
        self,
        name: str,
        period_s: float,
        fn: Callable[[Session, dt.datetime], Any],
        session_factory: sessionmaker[Session],
        owner: str,
        *,
        ttl_s: float | None = None,
        clock: Callable[[], dt.datetime] = utcnow,
    ) -> None:
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, not {period_s!r}")
        self.name = name
        self.period_s = float(period_s)
        self.ttl_s = float(ttl_s) if ttl_s is not None else TTL_PERIODS * self.period_s
        self.fn = fn
        self.session_factory = session_factory
        self.owner = owner
        self.clock = clock
        self.runs = 0
        self.last_result: Any = None
        self._thread: threading.Thread | None = None

    def run_once(self) -> bool:
        """One period: True if this process held the lease and the task ran and committed."""
        now = self.clock()
        with self.session_factory() as session:
            try:
                if not acquire(session, self.name, self.owner, now, self.ttl_s):
                    session.rollback()
                    return False
                result = self.fn(session, now)
                session.commit()
            except SQLAlchemyError as exc:
                # Busy database, lost connection: this period is skipped, the next retries.
                session.rollback()
                log.warning("periodic task %s skipped a period: %s", self.name, exc)
                return False
            except Exception:
                session.rollback()
                log.exception("periodic task %s failed", self.name)
                return False
        self.runs += 1
        self.last_result = result
        return True

    def release(self) -> None:
        with self.session_factory() as session:
            try:
                release(session, self.name, self.owner)
                session.commit()
            except SQLAlchemyError as exc:
                log.warning("could not release lease %s: %s", self.name, exc)

    def run_forever(self, stop: threading.Event) -> None:
        while not stop.is_set():
            started = time.monotonic()
            self.run_once()
            stop.wait(max(0.0, self.period_s - (time.monotonic() - started)))

    def start(self, stop: threading.Event) -> threading.Thread:
        self._thread = threading.Thread(
            target=self.run_forever, args=(stop,), name=f"leased:{self.name}", daemon=True
        )
        self._thread.start()
        return self._thread

    def join(self, timeout_s: float) -> None:
        if self._thread is not None:
            self._thread.join(timeout_s)
