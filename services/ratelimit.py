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

With Redis (`REDIS_URL`), the counters live there behind `RedisWithFallback`
(`avreg+redis://…`): when Redis does not answer, sign-in must not fail with it (issue 12
§11), so the counting moves to the database storage above with a logged warning, Redis is
tried again every `retry_interval_s`, and `status()` tells `/health` which part is degraded.
Counts made in Redis before the outage are not carried over (a window may briefly allow up
to twice its limit, once in each storage), which is the price of answering at all.
"""

from __future__ import annotations

import logging
import threading
import time
import weakref
from collections.abc import Callable
from typing import Any

from limits.errors import ConfigurationError
from limits.storage import Storage, storage_from_string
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


FALLBACK_SCHEMES = ("avreg+redis", "avreg+rediss")


def redis_storage_uri(redis_url: str) -> str:
    """The `RATELIMIT_STORAGE_URI` that counts in Redis with the database as fallback."""
    return "avreg+" + redis_url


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


class RedisWithFallback(Storage):
    """`avreg+redis://host:port/db` (or `avreg+rediss://`): Redis's counters while Redis
    answers; while it does not, the `fallback_uri` storage's (`avreg+sql://…`, or
    `memory://` for an in-memory database).

    Options: `fallback_uri` (required); `retry_interval_s`, how long to count in the fallback
    before trying Redis again; `timeout_s`, Redis's connect and read timeout, so a host that
    drops packets costs a sign-in seconds, not minutes. `clock` (monotonic seconds) is for
    tests."""

    STORAGE_SCHEME = list(FALLBACK_SCHEMES)

    def __init__(
        self,
        uri: str,
        wrap_exceptions: bool = False,
        *,
        fallback_uri: str = "",
        retry_interval_s: float = 30.0,
        timeout_s: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
        **options: Any,
    ) -> None:
        super().__init__(uri, wrap_exceptions=wrap_exceptions)
        if not fallback_uri:
            raise ConfigurationError(f"{uri.split(':')[0]} storage needs a fallback_uri option")
        self.redis_url = uri[len("avreg+") :]
        self._primary = storage_from_string(
            self.redis_url, socket_connect_timeout=timeout_s, socket_timeout=timeout_s
        )
        fallback_options = {k: v for k, v in options.items() if k in ("busy_timeout_s",)}
        self._fallback = storage_from_string(fallback_uri, **fallback_options)
        self._in_database = fallback_uri.startswith(_PREFIX)
        self._retry_interval_s = float(retry_interval_s)
        self._clock = clock
        self._lock = threading.Lock()
        self._down_since: float | None = None
        self._retry_at = 0.0

    @property
    def base_exceptions(self) -> type[Exception] | tuple[type[Exception], ...]:
        # Redis's errors never leave this storage; the fallback's do.
        return self._fallback.base_exceptions

    @property
    def degraded(self) -> bool:
        return self._down_since is not None

    def status(self) -> str:
        """ "ok", or which part is degraded (for /health)."""
        if not self.degraded:
            return "ok"
        where = "in the database" if self._in_database else "in this process's memory"
        return f"degraded: redis unreachable, counting {where}"

    def _call(self, method: str, *args: Any) -> Any:
        if self._down_since is None or self._clock() >= self._retry_at:
            try:
                result = getattr(self._primary, method)(*args)
            except self._primary.base_exceptions as exc:
                self._went_down(exc)
            else:
                self._came_back()
                return result
        return getattr(self._fallback, method)(*args)

    def _went_down(self, exc: Exception) -> None:
        with self._lock:
            now = self._clock()
            self._retry_at = now + self._retry_interval_s
            if self._down_since is None:
                self._down_since = now
                log.warning(
                    "rate limit: Redis does not answer (%s: %s); counting sign-ins %s until it "
                    "does (retrying every %.0f s)",
                    type(exc).__name__,
                    exc,
                    "in the database" if self._in_database else "in this process's memory",
                    self._retry_interval_s,
                )

    def _came_back(self) -> None:
        if self._down_since is None:
            return
        with self._lock:
            if self._down_since is not None:
                log.warning(
                    "rate limit: Redis answers again after %.0f s; counting there",
                    self._clock() - self._down_since,
                )
                self._down_since = None

    def incr(self, key: str, expiry: int, amount: int = 1) -> int:
        return int(self._call("incr", key, expiry, amount))

    def get(self, key: str) -> int:
        return int(self._call("get", key))

    def get_expiry(self, key: str) -> float:
        return float(self._call("get_expiry", key))

    def check(self) -> bool:
        """True while either storage answers: sign-in is limited either way."""
        return bool(self._primary.check()) or bool(self._fallback.check())

    def reset(self) -> int | None:
        return self._call("reset")  # type: ignore[no-any-return]

    def clear(self, key: str) -> None:
        self._call("clear", key)
