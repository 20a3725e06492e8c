"""The event log: publish announces only committed events, reads are ordered and filtered,
notifiers wake waiters, including for rows another engine (another process) committed."""

from __future__ import annotations

import os
import socket
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
import sqlalchemy as sa
from sqlalchemy.orm import Session

from models import Base, Event
from services import events

REDIS_URL = os.environ.get("AVREG_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")


@pytest.fixture
def engine(tmp_path: Path) -> Iterator[sa.Engine]:
    eng = sa.create_engine(f"sqlite:///{tmp_path / 'events.sqlite3'}")
    Base.metadata.create_all(eng)  # tests only; the product migrates
    yield eng
    eng.dispose()


@pytest.fixture
def notifiers() -> Iterator[list[events.Notifier]]:
    """Notifiers made by a test, stopped after it so no thread outlives it."""
    made: list[events.Notifier] = []
    yield made
    for notifier in made:
        notifier.stop()
        assert not notifier.threads()


def _inprocess(engine: sa.Engine, notifiers: list[events.Notifier]) -> events.Notifier:
    notifier = events.InProcessNotifier()
    events.attach(engine, notifier)
    notifiers.append(notifier)
    return notifier


def _waiter(
    notifier: events.Notifier, after_id: int, timeout_s: float
) -> tuple[list, threading.Thread]:
    out: list = []

    def run() -> None:
        started = time.monotonic()
        out.append(notifier.wait_for(after_id, timeout_s))
        out.append(time.monotonic() - started)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return out, thread


def test_publish_then_rollback_announces_nothing(engine, notifiers):
    notifier = _inprocess(engine, notifiers)
    with Session(engine) as session:
        event = events.publish(session, "photo.created", {"photo_id": 1})
        assert event.id == 1
        session.rollback()
    assert notifier.latest == 0
    assert notifier.wait_for(0, 0.1) == 0
    with Session(engine) as session:
        assert events.latest_event_id(session) == 0


def test_waiter_wakes_after_commit_not_before(engine, notifiers):
    notifier = _inprocess(engine, notifiers)
    out, thread = _waiter(notifier, 0, 5.0)
    with Session(engine) as session:
        event_id = events.publish(session, "photo.created", {"photo_id": 7}).id
        time.sleep(0.2)
        assert not out, "announced before the commit"
        session.commit()
    thread.join(2)
    assert out[0] == event_id == 1
    assert out[1] < 1.0


def test_rolled_back_savepoint_is_not_announced(engine, notifiers):
    notifier = _inprocess(engine, notifiers)
    with Session(engine) as session:
        kept = events.publish(session, "photo.created", {"n": 1}).id
        nested = session.begin_nested()
        events.publish(session, "photo.created", {"n": 2})
        nested.rollback()
        session.commit()
    assert notifier.latest == kept == 1


def test_a_released_savepoint_announces_nothing_before_the_commit(engine, notifiers):
    # SQLAlchemy fires after_commit for a savepoint's release too; announcing then woke
    # subscribers before the rows were visible, and they skipped past them for good.
    notifier = _inprocess(engine, notifiers)
    with Session(engine) as session:
        first = events.publish(session, "scada.state", {"n": 1}).id
        with session.begin_nested():
            events.publish(session, "alarm.raised", {"n": 2})
        assert notifier.latest == 0  # nothing committed yet
        with session.begin_nested():
            pass
        assert notifier.latest == 0
        session.commit()
    assert notifier.latest == first + 1 == 2


def test_session_closed_without_commit_announces_nothing_later(engine, notifiers):
    notifier = _inprocess(engine, notifiers)
    session = Session(engine)
    events.publish(session, "photo.created", {"n": 1})
    session.close()
    # The same session object, reused: only the new transaction's event is announced.
    events.publish(session, "photo.created", {"n": 2})
    session.commit()
    session.close()
    with Session(engine) as check:
        ids = [e.id for e in events.events_after(check, 0, 10)]
    assert notifier.latest == ids[-1] and len(ids) == 1


def test_events_after_is_ordered_limited_and_filtered(engine):
    with Session(engine) as session:
        for i, kind in enumerate(
            ["photo.created", "alarm.raised", "registration.updated", "alarm.cleared", "alarmx.y"]
        ):
            events.publish(session, kind, {"i": i})
        session.commit()
        everything = events.events_after(session, 0, 100)
        assert [e.id for e in everything] == [1, 2, 3, 4, 5]
        assert [e.id for e in events.events_after(session, 2, 2)] == [3, 4]
        assert [e.type for e in events.events_after(session, 0, 100, {"photo.created"})] == [
            "photo.created"
        ]
        alarms = events.events_after(session, 0, 100, {"alarm.*"})
        assert [e.type for e in alarms] == ["alarm.raised", "alarm.cleared"]
        both = events.events_after(session, 1, 100, {"alarm.*", "registration.updated"})
        assert [e.id for e in both] == [2, 3, 4]
        assert events.latest_event_id(session) == 5
        assert everything[0].data == {"i": 0} and everything[0].created_at.tzinfo is not None


def test_publish_refuses_bad_type(engine):
    with Session(engine) as session, pytest.raises(ValueError):
        events.publish(session, "", {})


def test_table_follower_sees_another_engines_commit_within_a_second(engine, tmp_path, notifiers):
    follower = events.TableFollower(engine, interval_s=0.1)
    notifiers.append(follower)
    assert not follower.threads(), "threads start on first use, not at construction"
    assert follower.wait_for(0, 0.3) == 0
    assert len(follower.threads()) == 1 and follower.threads()[0].daemon
    # A second engine stands for another process: nothing is attached to it.
    other = sa.create_engine(f"sqlite:///{tmp_path / 'events.sqlite3'}")
    try:
        out, thread = _waiter(follower, 0, 5.0)
        with Session(other) as session:
            event_id = events.publish(session, "photo.created", {"from": "elsewhere"}).id
            session.commit()
        thread.join(3)
        assert out[0] == event_id
        assert out[1] < 1.0, f"seen after {out[1]:.2f} s"
    finally:
        other.dispose()


def test_follower_thread_ends_when_idle_and_restarts(engine, notifiers):
    follower = events.TableFollower(engine, interval_s=0.05, idle_s=0.2)
    notifiers.append(follower)
    follower.wait_for(0, 0.05)
    assert follower.threads()
    deadline = time.monotonic() + 3
    while follower.threads() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not follower.threads()
    with Session(engine) as session:
        events.publish(session, "photo.created", {})
        session.commit()
    assert follower.wait_for(0, 2.0) == 1  # a new thread found it


def test_follow_replays_then_follows_exactly_once(engine, notifiers):
    notifier = _inprocess(engine, notifiers)
    with Session(engine) as session:
        for i in range(7):
            events.publish(session, "photo.created", {"i": i})
        session.commit()

    def later() -> None:
        time.sleep(0.3)
        with Session(engine) as session:
            events.publish(session, "alarm.raised", {"i": 7})
            events.publish(session, "photo.created", {"i": 8})
            session.commit()

    threading.Thread(target=later, daemon=True).start()
    got: list[int] = []
    ticks = 0
    for batch in events.follow(
        engine, notifier, 2, batch=3, tick_s=0.2, deadline=time.monotonic() + 1.0
    ):
        assert len(batch) <= 3
        got.extend(e["id"] for e in batch)
        ticks += not batch
    assert got == [3, 4, 5, 6, 7, 8, 9]
    assert ticks >= 1  # silence after the last event gives a keep-alive


def test_follow_with_a_filter_does_not_spin_on_other_events(engine, notifiers, monkeypatch):
    notifier = _inprocess(engine, notifiers)
    with Session(engine) as session:
        for _ in range(5):
            events.publish(session, "registration.updated", {})
        session.commit()
    reads = []
    real_read = events._read
    monkeypatch.setattr(events, "_read", lambda *a: reads.append(a) or real_read(*a))
    batches = list(
        events.follow(
            engine,
            notifier,
            0,
            types={"photo.created"},
            tick_s=10,
            deadline=time.monotonic() + 0.5,
        )
    )
    assert batches == [] and len(reads) <= 3


def test_wait_for_events_returns_at_once_waits_or_times_out(engine, notifiers):
    notifier = _inprocess(engine, notifiers)
    with Session(engine) as session:
        events.publish(session, "photo.created", {})
        events.publish(session, "registration.updated", {})
        session.commit()
    items, last = events.wait_for_events(engine, notifier, 0, limit=1, types=None, wait_s=5)
    assert [e["id"] for e in items] == [1] and last == 1
    # Filtered out: nothing to return, but the cursor moves past what was scanned.
    started = time.monotonic()
    items, last = events.wait_for_events(
        engine, notifier, 0, limit=10, types={"alarm.*"}, wait_s=0.3
    )
    assert items == [] and last == 2 and 0.25 < time.monotonic() - started < 2


@pytest.mark.postgres
def test_postgres_publishers_commit_in_id_order(fresh_pg_database):
    """The advisory lock: a second publisher waits for the first one's commit, so a reader
    never sees id N and later a smaller id appear."""
    eng = sa.create_engine(fresh_pg_database)  # psycopg 3 URL from conftest
    try:
        Event.__table__.create(eng)
        first = Session(eng)
        a = events.publish(first, "photo.created", {"n": "a"}).id
        done = threading.Event()
        second_id: list[int] = []

        def second() -> None:
            with Session(eng) as session:
                second_id.append(events.publish(session, "photo.created", {"n": "b"}).id)
                session.commit()
            done.set()

        thread = threading.Thread(target=second, daemon=True)
        thread.start()
        assert not done.wait(0.4), "the second publisher did not wait for the first"
        first.commit()
        first.close()
        assert done.wait(5)
        thread.join(2)
        assert second_id[0] > a
    finally:
        eng.dispose()


def _redis_or_skip() -> None:
    import redis

    try:
        redis.Redis.from_url(REDIS_URL, socket_connect_timeout=1).ping()
    except redis.RedisError as exc:
        if os.environ.get("CI") == "true":
            pytest.fail(f"Redis at {REDIS_URL} does not answer ({exc}); CI has one")
        pytest.skip(f"Redis at {REDIS_URL} does not answer ({type(exc).__name__})")


def test_redis_notifier_wakes_other_processes_at_once_and_reconnects(engine, notifiers):
    _redis_or_skip()
    import redis

    channel = f"avreg:test:{uuid.uuid4().hex[:8]}"
    # Two notifiers on one database, standing for two processes; slow table polls, so only
    # Redis can be fast.
    publisher = events.RedisNotifier(engine, REDIS_URL, channel=channel, fallback_interval_s=5)
    other_engine = sa.create_engine(engine.url)
    listener = events.RedisNotifier(other_engine, REDIS_URL, channel=channel, fallback_interval_s=5)
    notifiers.extend([publisher, listener])
    events.attach(engine, publisher)
    try:
        listener.wait_for(0, 0.01)
        assert listener.connected.wait(3)

        def publish_and_time(n: int) -> float:
            out, thread = _waiter(listener, listener.latest, 5.0)
            time.sleep(0.05)
            with Session(engine) as session:
                events.publish(session, "photo.created", {"n": n})
                session.commit()
            thread.join(6)
            return out[1]

        assert publish_and_time(1) < 0.5
        # Drop the listener's subscription from the server side: it reconnects.
        admin = redis.Redis.from_url(REDIS_URL)
        mine = [c for c in admin.client_list(_type="pubsub") if c["name"] == listener.client_name]
        assert mine, "the listener's subscription is not on the server"
        for client in mine:
            admin.client_kill_filter(_id=client["id"])
        admin.close()
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            time.sleep(0.1)
            if listener.connected.is_set() and _subscribers(channel) >= 1:
                break
        assert publish_and_time(2) < 0.5
    finally:
        other_engine.dispose()


def _subscribers(channel: str) -> int:
    import redis

    admin = redis.Redis.from_url(REDIS_URL)
    try:
        return int(dict(admin.pubsub_numsub(channel)).get(channel.encode(), 0))
    finally:
        admin.close()


def test_redis_notifier_without_redis_falls_back_to_the_table(engine, notifiers):
    with socket.socket() as sock:  # a port nobody listens on
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    url = f"redis://127.0.0.1:{port}/0"
    publisher = events.RedisNotifier(engine, url, interval_s=0.1)
    other_engine = sa.create_engine(engine.url)
    listener = events.RedisNotifier(other_engine, url, interval_s=0.1)
    notifiers.extend([publisher, listener])
    events.attach(engine, publisher)
    try:
        listener.wait_for(0, 0.2)
        out, thread = _waiter(listener, 0, 5.0)
        with Session(engine) as session:
            events.publish(session, "photo.created", {})
            session.commit()  # the PUBLISH fails; the commit stands
        thread.join(6)
        assert out[0] == 1 and out[1] < 1.0
        assert not listener.connected.is_set()
    finally:
        listener.stop()
        other_engine.dispose()
