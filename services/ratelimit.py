"""Rate-limit counters in the app's own database: a storage for the `limits` package (what
Flask-Limiter counts sign-ins with) for deployments without Redis.

Flask-Limiter's memory storage counts in each process, so gunicorn's N workers would grant N
times the limit and forget every count on restart. `SQLStorage` keeps one row per limit key
in the table `rate_limit_counters` of the database the app already has (SQLite file or
PostgreSQL), so every worker, and every host on one PostgreSQL, shares a counter.

It supports the fixed-window strategy (Flask-Limiter's default). An increment is one
`INSERT … ON CONFLICT (key) DO UPDATE … RETURNING count` statement, the same on SQLite and
PostgreSQL, in a short transaction of its own on the storage's own engine (never a request's
session): the database makes concurrent increments from any process atomic, and a row whose
window has ended restarts at the increment's amount. Expired rows are also deleted now and
then, in a transaction of their own.

Times are epoch seconds from the caller's clock, as `limits` reports expiries: workers on one
host share a clock, hosts sharing a PostgreSQL are expected to keep theirs in sync (NTP).
"""

from __future__ import annotations

import logging
import time
import weakref
from collections.abc import Callable
from typing import Any

from limits.errors import ConfigurationError
from limits.storage import Storage
from sqlalchemy import Engine, create_engine, delete, select, text
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.engine import make_url
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.sql.expression import case

from models.ratelimit import RateLimitCounter

log = logging.getLogger(__name__)

SCHEME = "avreg+sql"
_PREFIX = f"{SCHEME}://"
_COUNTERS = RateLimitCounter.__table__
_INSERTS = {"sqlite": sqlite.insert, "postgresql": postgresql.insert}


def storage_uri(database_url: str) -> str:
    """The `RATELIMIT_STORAGE_URI` that counts in the database `database_url` names.

    An in-memory SQLite database belongs to one connection of one process, so there the
    counters stay in memory as well."""
    url = make_url(database_url)
    if url.get_backend_name() == "sqlite" and (
        url.database in (None, "", ":memory:") or url.query.get("mode") == "memory"
    ):
        return "memory://"
    return _PREFIX + database_url


class SQLStorage(Storage):
    """`avreg+sql://<SQLAlchemy URL>`, e.g. `avreg+sql://sqlite:////srv/avreg.sqlite3` or
    `avreg+sql://postgresql+psycopg://avreg@db/avreg`. The table comes from the migrations.

    Options (Flask-Limiter's `RATELIMIT_STORAGE_OPTIONS`): `busy_timeout_s`, how long an
    SQLite writer waits for another's lock; `purge_interval_s`, how often this instance
    deletes expired rows. `clock` (epoch seconds) is for tests."""

    STORAGE_SCHEME = [SCHEME]

    def __init__(
        self,
        uri: str,
        wrap_exceptions: bool = False,
        *,
        busy_timeout_s: float = 5.0,
        purge_interval_s: float = 60.0,
        clock: Callable[[], float] = time.time,
        **options: Any,
    ) -> None:
        super().__init__(uri, wrap_exceptions=wrap_exceptions, **options)
        if not uri.startswith(_PREFIX):
            raise ConfigurationError(f"{SCHEME} storage URI must start with {_PREFIX}: {uri!r}")
        url = make_url(uri[len(_PREFIX) :])
        backend = url.get_backend_name()
        if backend not in _INSERTS:
            raise ConfigurationError(f"{SCHEME} storage needs SQLite or PostgreSQL, not {backend}")
        kwargs: dict[str, Any] = {}
        if backend == "sqlite":
            # Pooled connections move between a worker's threads; a writer waits its turn.
            kwargs["connect_args"] = {"check_same_thread": False, "timeout": busy_timeout_s}
        else:
            kwargs["pool_pre_ping"] = True
        self._engine: Engine = create_engine(url, **kwargs)
        self._insert = _INSERTS[backend]
        self._clock = clock
        self._purge_interval_s = float(purge_interval_s)
        self._next_purge = 0.0
        # Flask-Limiter replaces its storage on every init_app: close the pool with it.
        self._close = weakref.finalize(self, self._engine.dispose)

    @property
    def base_exceptions(self) -> type[Exception] | tuple[type[Exception], ...]:
        return SQLAlchemyError

    def close(self) -> None:
        """Close the storage's connections (also done when it is garbage-collected)."""
        self._close()

    def incr(self, key: str, expiry: float, amount: int = 1) -> int:
        """Add `amount` to `key`'s counter and return the new count; a counter whose window
        has ended (or none at all) starts a new window of `expiry` seconds at `amount`."""
        now = self._clock()
        insert = self._insert(_COUNTERS).values(key=key, count=amount, expiry=now + expiry)
        ended = _COUNTERS.c.expiry <= now
        upsert = insert.on_conflict_do_update(
            index_elements=[_COUNTERS.c.key],
            set_={
                "count": case(
                    (ended, insert.excluded.count), else_=_COUNTERS.c.count + insert.excluded.count
                ),
                "expiry": case((ended, insert.excluded.expiry), else_=_COUNTERS.c.expiry),
            },
        ).returning(_COUNTERS.c.count)
        with self._engine.begin() as conn:
            count = int(conn.execute(upsert).scalar_one())
        self._purge_expired(now)
        return count

    def get(self, key: str) -> int:
        now = self._clock()
        query = select(_COUNTERS.c.count).where(_COUNTERS.c.key == key, _COUNTERS.c.expiry > now)
        with self._engine.connect() as conn:
            return int(conn.execute(query).scalar() or 0)

    def get_expiry(self, key: str) -> float:
        """When `key`'s window ends (epoch seconds); now when it has none."""
        now = self._clock()
        query = select(_COUNTERS.c.expiry).where(_COUNTERS.c.key == key, _COUNTERS.c.expiry > now)
        with self._engine.connect() as conn:
            expiry = conn.execute(query).scalar()
        return float(expiry) if expiry is not None else now

    def check(self) -> bool:
        try:
            with self._engine.connect() as conn:
                conn.execute(text("SELECT 1"))
        except SQLAlchemyError:
            return False
        return True

    def reset(self) -> int | None:
        """Delete every counter; returns how many there were."""
        with self._engine.begin() as conn:
            return conn.execute(delete(_COUNTERS)).rowcount

    def clear(self, key: str) -> None:
        with self._engine.begin() as conn:
            conn.execute(delete(_COUNTERS).where(_COUNTERS.c.key == key))

    def _purge_expired(self, now: float) -> None:
        """At most once per `purge_interval_s`: delete rows whose window has ended. Best
        effort in its own transaction (holding no counter's lock), so a failure costs
        nothing but a few stale rows."""
        if now < self._next_purge:
            return
        self._next_purge = now + self._purge_interval_s
        try:
            with self._engine.begin() as conn:
                conn.execute(delete(_COUNTERS).where(_COUNTERS.c.expiry <= now))
        except SQLAlchemyError:
            log.warning("could not delete expired rate-limit counters", exc_info=True)
