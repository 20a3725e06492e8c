"""The durable event log behind SSE and long-poll (DESIGN §6, §12).

`publish` adds an `Event` row and flushes; the request or job boundary commits. Only after
that COMMIT does the process's notifier hear of it (a rolled-back transaction announces
nothing). Subscribers always read the rows themselves, in id order: a notifier only wakes
them early, so a lost wake-up costs latency, never an event.

Ids must become visible in id order, or a reader that has seen id N could later miss a
smaller id committed after it. SQLite serialises writers, so that holds there by itself; on
PostgreSQL `publish` takes a transaction-scoped advisory lock before its insert, which
serialises event-publishing transactions from their first `publish` to their commit. Insert
events through `publish` only.

Notifiers (chosen by config, one per process and engine, threads started on first use so a
forked gunicorn worker starts its own):
- `InProcessNotifier`: a condition variable; sees only this process's commits.
- `TableFollower` (default without REDIS_URL): polls `max(id)` every ~150 ms, so commits of
  any process (other workers, job workers, the CLI) reach subscribers within a second.
- `RedisNotifier` (REDIS_URL): PUBLISH after commit, one subscriber thread per process; it
  keeps a slow table poll as a safety net and polls fast while Redis is away.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import logging
import os
import threading
import time
from collections.abc import Iterable, Iterator
from typing import Any
from weakref import WeakKeyDictionary

from sqlalchemy import Engine, func, or_, select, text
from sqlalchemy import event as sa_event
from sqlalchemy import inspect as sa_inspect
from sqlalchemy.orm import Session, SessionTransaction

from models import Event

log = logging.getLogger(__name__)

EVENT_TYPE_MAX = 60
# pg_advisory_xact_lock key shared by every publisher ("avreg-ev" as a 64-bit integer).
_PG_LOCK_KEY = int.from_bytes(b"avreg-ev", "big") & 0x7FFF_FFFF_FFFF_FFFF
_PENDING = "avreg.events.pending"
_HOOKED = "avreg.events.hooked"

# ---- the log --------------------------------------------------------------------------------


def publish(session: Session, type: str, data: dict[str, Any]) -> Event:
    """Append an event; it is announced to subscribers once the transaction commits."""
    if not type or len(type) > EVENT_TYPE_MAX:
        raise ValueError(f"event type must have 1..{EVENT_TYPE_MAX} characters")
    bind = session.get_bind(Event)
    if bind.dialect.name == "postgresql":
        # Held until commit/rollback: ids commit in id order (see the module docstring).
        session.execute(text("SELECT pg_advisory_xact_lock(:key)"), {"key": _PG_LOCK_KEY})
    event = Event(type=type, data=dict(data))
    session.add(event)
    session.flush()
    _hook(session)
    pending: list[tuple[Event, dict[str, Any], Notifier | None]] = session.info.setdefault(
        _PENDING, []
    )
    pending.append((event, event_dict(event), notifier_for(bind)))
    return event


def events_after(
    session: Session, after_id: int, limit: int, types: set[str] | None = None
) -> list[Event]:
    """Events with id > after_id in id order; `types` holds exact names or `prefix.*`."""
    stmt = select(Event).where(Event.id > after_id).order_by(Event.id).limit(limit)
    if types:
        exact = sorted(t for t in types if not t.endswith(".*"))
        prefixes = sorted(t[:-1] for t in types if t.endswith(".*"))  # keep the dot
        stmt = stmt.where(
            or_(
                Event.type.in_(exact),
                *(Event.type.startswith(p, autoescape=True) for p in prefixes),
            )
        )
    return list(session.scalars(stmt))


def latest_event_id(session: Session) -> int:
    return int(session.scalar(select(func.max(Event.id))) or 0)


def event_dict(event: Event) -> dict[str, Any]:
    return {
        "id": event.id,
        "type": event.type,
        "data": event.data,
        "created_at": event.created_at,
    }


def event_json(event: dict[str, Any]) -> str:
    """The wire form (Redis messages): created_at as ISO 8601."""
    return json.dumps(event, default=_json_default, separators=(",", ":"), allow_nan=False)


def _json_default(value: Any) -> Any:
    if isinstance(value, dt.datetime):
        return value.isoformat()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _read(
    engine: Engine, after_id: int, limit: int, types: set[str] | None
) -> list[dict[str, Any]]:
    # A short session per read: nothing is held open while a subscriber waits.
    with Session(engine) as session:
        return [event_dict(e) for e in events_after(session, after_id, limit, types)]


def read_latest_id(engine: Engine) -> int:
    with Session(engine) as session:
        return latest_event_id(session)


def follow(
    engine: Engine,
    notifier: Notifier,
    after_id: int,
    *,
    types: set[str] | None = None,
    batch: int = 500,
    tick_s: float = 15.0,
    deadline: float | None = None,
) -> Iterator[list[dict[str, Any]]]:
    """Yield batches of committed events after `after_id`, in id order, each exactly once;
    an empty batch after `tick_s` of silence (for keep-alives); stop at `deadline`
    (time.monotonic()) if given."""
    position = after_id
    last_yield = time.monotonic()
    while True:
        seen = notifier.latest  # every id ≤ seen is committed: the read below sees it
        rows = _read(engine, position, batch, types)
        if rows:
            position = rows[-1]["id"]
            last_yield = time.monotonic()
            yield rows
            if len(rows) == batch:
                continue
        # Nothing more ≤ seen can match: skip events the type filter dropped.
        position = max(position, seen)
        now = time.monotonic()
        if deadline is not None and now >= deadline:
            return
        timeout = tick_s - (now - last_yield)
        if timeout <= 0:
            last_yield = now
            yield []
            continue
        if deadline is not None:
            timeout = min(timeout, deadline - now)
        notifier.wait_for(position, timeout)


def wait_for_events(
    engine: Engine,
    notifier: Notifier,
    after_id: int,
    *,
    limit: int,
    types: set[str] | None,
    wait_s: float,
) -> tuple[list[dict[str, Any]], int]:
    """Long-poll: events after `after_id` at once if there are any, else the first ones
    committed within `wait_s`; with the id to pass as `after` next time."""
    deadline = time.monotonic() + wait_s
    position = after_id
    while True:
        seen = notifier.latest
        rows = _read(engine, position, limit, types)
        if rows:
            last = rows[-1]["id"]
            return rows, last if len(rows) == limit else max(last, seen)
        position = max(position, seen)
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return [], position
        notifier.wait_for(position, remaining)


# ---- after-commit announcements ----------------------------------------------------------------


def _hook(session: Session) -> None:
    if session.info.get(_HOOKED):
        return
    sa_event.listen(session, "after_commit", _after_commit)
    sa_event.listen(session, "after_transaction_end", _after_transaction_end)
    session.info[_HOOKED] = True


def _after_commit(session: Session) -> None:
    if session.in_nested_transaction():
        # A savepoint was released (SQLAlchemy fires after_commit for that too): nothing is
        # committed yet, and a subscriber woken now would read before the rows are visible.
        return
    pending = session.info.pop(_PENDING, None)
    if not pending:
        return
    by_notifier: dict[int, tuple[Notifier, list[dict[str, Any]]]] = {}
    for event, snapshot, notifier in pending:
        # A savepoint rolled back since publish leaves the object transient: not committed.
        if notifier is None or not sa_inspect(event).persistent:
            continue
        by_notifier.setdefault(id(notifier), (notifier, []))[1].append(snapshot)
    for notifier, events in by_notifier.values():
        try:
            notifier.announce(events)
        except Exception:  # the commit stands; subscribers still find the rows by polling
            log.exception("could not announce %d event(s)", len(events))


def _after_transaction_end(session: Session, transaction: SessionTransaction) -> None:
    if transaction.parent is None:  # the root transaction ended without a commit
        session.info.pop(_PENDING, None)


_notifiers: WeakKeyDictionary[Engine, Notifier] = WeakKeyDictionary()


def attach(engine: Engine, notifier: Notifier) -> None:
    """Make `notifier` hear of events committed through sessions bound to `engine`."""
    _notifiers[engine] = notifier


def notifier_for(bind: Any) -> Notifier | None:
    engine = getattr(bind, "engine", bind)
    return _notifiers.get(engine)


# ---- notifiers ----------------------------------------------------------------------------------


class Notifier:
    """Wakes this process's waiters when the log grows. `latest` is the newest event id
    known to be committed; it only grows."""

    kind = "inprocess"

    def __init__(self) -> None:
        self._reset()

    def _reset(self) -> None:
        self._pid = os.getpid()
        self._cond = threading.Condition()
        self._latest = 0
        self._waiters = 0
        self._last_wait = time.monotonic()
        self._stop = threading.Event()
        self._threads: dict[str, threading.Thread] = {}

    def _after_fork(self) -> None:
        # A forked child has none of the parent's threads, and its lock may be held.
        if self._pid != os.getpid():
            self._reset()

    @property
    def latest(self) -> int:
        self._after_fork()
        return self._latest

    def announce(self, events: list[dict[str, Any]]) -> None:
        """Called after a commit in this process with the events it committed."""
        self._after_fork()
        if events:
            self._bump(max(int(e["id"]) for e in events))

    def _bump(self, event_id: int) -> None:
        with self._cond:
            if event_id > self._latest:
                self._latest = event_id
                self._cond.notify_all()

    def wait_for(self, after_id: int, timeout_s: float) -> int:
        """Block until an id > after_id is known or timeout_s passes; the newest known id."""
        self._after_fork()
        deadline = time.monotonic() + max(0.0, timeout_s)
        with self._cond:
            self._waiters += 1
            self._start_locked()
            try:
                while self._latest <= after_id:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        break
                    self._cond.wait(remaining)
                return self._latest
            finally:
                self._waiters -= 1
                self._last_wait = time.monotonic()

    # Background threads (none here): started under the lock, on first use.
    def _thread_targets(self) -> dict[str, Any]:
        return {}

    def _start_locked(self) -> None:
        if self._stop.is_set():
            self._stop = threading.Event()
        for name, target in self._thread_targets().items():
            thread = self._threads.get(name)
            if thread is None or not thread.is_alive():
                thread = threading.Thread(
                    target=self._guarded, args=(target,), name=f"avreg-events-{name}", daemon=True
                )
                self._threads[name] = thread
                thread.start()

    def _guarded(self, target: Any) -> None:
        try:
            target()
        except Exception:  # a dying thread is restarted by the next waiter
            log.exception("event notifier thread failed")

    def _idle(self, name: str, idle_s: float) -> bool:
        """True when no one has waited for idle_s: thread `name` must end, and is forgotten
        under the lock so that the next waiter starts a new one."""
        with self._cond:
            if self._waiters == 0 and time.monotonic() - self._last_wait > idle_s:
                self._threads.pop(name, None)
                return True
            return False

    def threads(self) -> list[threading.Thread]:
        return [t for t in self._threads.values() if t.is_alive()]

    def stop(self, timeout_s: float = 3.0) -> None:
        """Stop the background threads (they restart on the next wait_for)."""
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        for thread in list(self._threads.values()):
            if thread is not threading.current_thread():
                thread.join(timeout_s)
        self._threads.clear()


class InProcessNotifier(Notifier):
    """Hears only this process's commits: fine for one process (a laptop, the tests)."""

    kind = "inprocess"


class TableFollower(Notifier):
    """Polls `SELECT max(id) FROM events` with a short-lived pooled connection, so commits
    from every process are seen within `interval_s` (plus the query)."""

    kind = "table"

    def __init__(self, engine: Engine, *, interval_s: float = 0.15, idle_s: float = 60.0) -> None:
        self._engine = engine
        self._interval_s = interval_s
        self._idle_s = idle_s
        self._failing_since: float | None = None
        super().__init__()

    def _thread_targets(self) -> dict[str, Any]:
        return {"follower": self._follow}

    def _poll_interval(self) -> float:
        return self._interval_s

    def poll_once(self) -> int | None:
        try:
            with self._engine.connect() as conn:
                latest = int(conn.execute(select(func.max(Event.id))).scalar() or 0)
        except Exception as exc:  # the database may be restarting; keep trying
            now = time.monotonic()
            if self._failing_since is None or now - self._failing_since > 60:
                log.warning("event follower cannot read the events table: %s", exc)
                self._failing_since = now
            return None
        self._failing_since = None
        self._bump(latest)
        return latest

    def _follow(self) -> None:
        stop = self._stop
        while not stop.is_set():
            self.poll_once()
            if self._idle("follower", self._idle_s):
                return  # nobody listens; the next wait_for starts a new thread
            stop.wait(self._poll_interval())


class RedisNotifier(TableFollower):
    """PUBLISH on `channel` after commit; a subscriber thread per process wakes waiters at
    once. The table poll stays as a safety net (slow while Redis answers, fast when not), so
    an event whose message was lost still arrives."""

    kind = "redis"

    def __init__(
        self,
        engine: Engine,
        url: str,
        *,
        channel: str = "avreg:events",
        interval_s: float = 0.15,
        fallback_interval_s: float = 2.0,
        idle_s: float = 60.0,
        max_backoff_s: float = 5.0,
    ) -> None:
        import redis  # here, not at first publish: the import alone takes ~0.1 s

        self._redis = redis
        self._url = url
        self._channel = channel
        self._fallback_interval_s = fallback_interval_s
        self._max_backoff_s = max_backoff_s
        super().__init__(engine, interval_s=interval_s, idle_s=idle_s)

    def _reset(self) -> None:
        super()._reset()
        self._publisher: Any = None
        self._publish_down_until = 0.0
        self.connected = threading.Event()
        # Names the subscriber connection in CLIENT LIST (operators, tests).
        self.client_name = f"avreg-events-{os.getpid()}-{id(self):x}"

    def _thread_targets(self) -> dict[str, Any]:
        return {"follower": self._follow, "redis": self._subscribe}

    def _poll_interval(self) -> float:
        return self._fallback_interval_s if self.connected.is_set() else self._interval_s

    def _client(self, **kwargs: Any) -> Any:
        return self._redis.Redis.from_url(
            self._url, socket_connect_timeout=1.0, socket_keepalive=True, **kwargs
        )

    def announce(self, events: list[dict[str, Any]]) -> None:
        super().announce(events)
        if not events or time.monotonic() < self._publish_down_until:
            return
        redis = self._redis
        try:
            if self._publisher is None:
                self._publisher = self._client(socket_timeout=1.0)
            for event in events:
                self._publisher.publish(self._channel, event_json(event))
        except (redis.RedisError, OSError) as exc:
            # Other processes' table polls pick the rows up; try Redis again in a while.
            self._publish_down_until = time.monotonic() + self._max_backoff_s
            self._publisher = None
            log.warning("redis publish failed (%s); subscribers fall back to polling", exc)

    def _subscribe(self) -> None:
        redis = self._redis
        stop = self._stop
        backoff = 0.1
        while not stop.is_set():
            pubsub = None
            try:
                client = self._client(health_check_interval=15, client_name=self.client_name)
                pubsub = client.pubsub(ignore_subscribe_messages=True)
                pubsub.subscribe(self._channel)
                self.connected.set()
                backoff = 0.1
                self.poll_once()  # whatever was committed while we were away
                while not stop.is_set():
                    message = pubsub.get_message(timeout=0.5)
                    if message and message.get("type") == "message":
                        self._bump(int(json.loads(message["data"])["id"]))
                    elif message is None and self._idle("redis", self._idle_s):
                        return
            except (redis.RedisError, OSError, ValueError, KeyError) as exc:
                if self.connected.is_set():
                    log.warning("redis subscription lost (%s); reconnecting", exc)
                self.connected.clear()
                stop.wait(backoff)
                backoff = min(backoff * 2, self._max_backoff_s)
            finally:
                self.connected.clear()
                if pubsub is not None:
                    with contextlib.suppress(redis.RedisError, OSError):
                        pubsub.close()

    def stop(self, timeout_s: float = 3.0) -> None:
        super().stop(timeout_s)
        if self._publisher is not None:
            with contextlib.suppress(Exception):  # closing a dead connection may fail
                self._publisher.close()
            self._publisher = None


def make_notifier(
    engine: Engine,
    *,
    kind: str = "auto",
    redis_url: str | None = None,
    poll_interval_s: float = 0.15,
    redis_channel: str = "avreg:events",
    redis_fallback_interval_s: float = 2.0,
) -> Notifier:
    """`auto`: Redis when a URL is given, else the table follower."""
    if kind == "auto":
        kind = "redis" if redis_url else "table"
    if kind == "inprocess":
        return InProcessNotifier()
    if kind == "table":
        return TableFollower(engine, interval_s=poll_interval_s)
    if kind == "redis":
        if not redis_url:
            raise ValueError("the redis event notifier needs REDIS_URL")
        return RedisNotifier(
            engine,
            redis_url,
            channel=redis_channel,
            interval_s=poll_interval_s,
            fallback_interval_s=redis_fallback_interval_s,
        )
    raise ValueError(f"EVENTS_NOTIFIER must be auto, inprocess, table or redis, not {kind!r}")


def parse_types(value: str | Iterable[str] | None) -> set[str] | None:
    if value is None:
        return None
    items = value.split(",") if isinstance(value, str) else list(value)
    types = {t.strip() for t in items if t.strip()}
    return types or None
