"""The database-backed `limits` storage (services/ratelimit.py) on SQLite and PostgreSQL:
counting, windows that end, counters shared by engines (as by processes), increments from
many threads at once, clear and reset, the purge of ended windows; and Redis falling back to
it while Redis does not answer."""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import sqlalchemy as sa
from limits import parse, strategies
from limits.errors import ConfigurationError
from limits.storage import storage_from_string

from models import RateLimitCounter
from services.ratelimit import SQLStorage, storage_uri

COUNTERS = RateLimitCounter.__table__


class Clock:
    """Epoch seconds that move only when told to."""

    def __init__(self, now: float = 1_000_000.0) -> None:
        self.now = now

    def __call__(self) -> float:
        return self.now


@pytest.fixture(params=["sqlite", "postgresql"])
def database_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """A database holding the counters table: a WAL-mode SQLite file as the app makes it, or
    the session's migrated PostgreSQL (emptied of counters before and after)."""
    if request.param == "postgresql":
        url = str(request.getfixturevalue("pg_migrated"))
    else:
        url = f"sqlite:///{tmp_path / 'limits.sqlite3'}"
        engine = sa.create_engine(url)
        with engine.begin() as conn:
            conn.exec_driver_sql("PRAGMA journal_mode=WAL")
            COUNTERS.create(conn)
        engine.dispose()
    _delete_counters(url)
    yield url
    _delete_counters(url)


def _delete_counters(url: str) -> None:
    engine = sa.create_engine(url)
    with engine.begin() as conn:
        conn.execute(sa.delete(COUNTERS))
    engine.dispose()


def _rows(url: str) -> dict[str, tuple[int, float]]:
    engine = sa.create_engine(url)
    with engine.connect() as conn:
        rows = conn.execute(sa.select(COUNTERS.c.key, COUNTERS.c.count, COUNTERS.c.expiry))
        out = {key: (count, expiry) for key, count, expiry in rows}
    engine.dispose()
    return out


@pytest.fixture
def make_storage(database_url: str) -> Iterator[Callable[..., SQLStorage]]:
    """make_storage(**options) → a storage with an engine of its own, as another process
    would have; all are closed after the test."""
    made: list[SQLStorage] = []

    def make(**options: Any) -> SQLStorage:
        storage = storage_from_string(f"avreg+sql://{database_url}", **options)
        assert isinstance(storage, SQLStorage)
        made.append(storage)
        return storage

    yield make
    for storage in made:
        storage.close()


def test_increments_count_up_from_one_and_get_reads_them(make_storage):
    clock = Clock()
    storage = make_storage(clock=clock)
    assert [storage.incr("k", 60) for _ in range(3)] == [1, 2, 3]
    assert storage.incr("k", 60, amount=2) == 5
    assert storage.get("k") == 5
    assert storage.get_expiry("k") == pytest.approx(clock.now + 60, abs=1e-6)
    assert storage.get("unknown") == 0
    assert storage.get_expiry("unknown") == clock.now
    assert storage.check() is True


def test_an_ended_window_starts_again_at_the_increment(make_storage, database_url):
    clock = Clock(1000.0)
    storage = make_storage(clock=clock)
    assert storage.incr("k", 10) == 1
    assert storage.incr("k", 10) == 2
    clock.now = 1009.5  # the window [1000, 1010) still runs: its count and end stand
    assert storage.incr("k", 10) == 3
    assert storage.get_expiry("k") == pytest.approx(1010.0)
    clock.now = 1010.0  # ended: nothing counted, and the next increment opens a new window
    assert storage.get("k") == 0
    assert storage.get_expiry("k") == 1010.0
    assert storage.incr("k", 10) == 1
    assert storage.get_expiry("k") == pytest.approx(1020.0)
    assert _rows(database_url)["k"] == (1, pytest.approx(1020.0))


def test_the_fixed_window_strategy_refuses_the_hit_after_the_limit(make_storage):
    clock = Clock()
    limiter = strategies.FixedWindowRateLimiter(make_storage(clock=clock))
    item = parse("3 per minute")
    assert [limiter.hit(item, "127.0.0.1") for _ in range(4)] == [True, True, True, False]
    stats = limiter.get_window_stats(item, "127.0.0.1")
    assert stats.remaining == 0
    assert stats.reset_time == pytest.approx(clock.now + 60)
    assert limiter.hit(item, "10.0.0.2") is True  # another address counts apart


def test_two_engines_share_one_counter(make_storage):
    first, second = make_storage(), make_storage()
    counts = [(first if i % 2 == 0 else second).incr("shared", 60) for i in range(6)]
    assert counts == [1, 2, 3, 4, 5, 6]
    assert first.get("shared") == second.get("shared") == 6
    assert first.get_expiry("shared") == second.get_expiry("shared")
    second.clear("shared")
    assert first.get("shared") == 0


@pytest.mark.serial  # 8 threads racing for SQLite's lock: a loaded core turns waits into timeouts
def test_concurrent_increments_from_threads_are_not_lost(make_storage):
    threads_n, per_thread = 8, 25
    storages = [make_storage() for _ in range(4)]  # 4 engines, 2 threads on each pool
    start = threading.Barrier(threads_n)
    seen: list[list[int]] = [[] for _ in range(threads_n)]
    errors: list[BaseException] = []

    def work(i: int) -> None:
        try:
            start.wait(timeout=10)
            for _ in range(per_thread):
                seen[i].append(storages[i % len(storages)].incr("busy", 60))
        except BaseException as exc:  # noqa: BLE001  (reported by the main thread)
            errors.append(exc)

    workers = [threading.Thread(target=work, args=(i,)) for i in range(threads_n)]
    for thread in workers:
        thread.start()
    for thread in workers:
        thread.join(timeout=60)
    assert errors == []
    total = threads_n * per_thread
    assert storages[0].get("busy") == total
    # Every increment saw a count of its own: none was lost, none counted twice.
    assert sorted(c for counts in seen for c in counts) == list(range(1, total + 1))


def test_clear_removes_one_key_and_reset_removes_them_all(make_storage, database_url):
    storage = make_storage()
    storage.incr("a", 60)
    storage.incr("b", 60)
    storage.incr("b", 60)
    storage.clear("a")
    assert (storage.get("a"), storage.get("b")) == (0, 2)
    assert set(_rows(database_url)) == {"b"}
    assert storage.reset() == 1
    assert storage.get("b") == 0
    assert _rows(database_url) == {}


def test_ended_windows_are_purged_at_most_once_per_interval(make_storage, database_url):
    clock = Clock(1000.0)
    storage = make_storage(clock=clock, purge_interval_s=60)
    storage.incr("old", 10)  # purges (nothing yet); the next purge is due at 1060
    clock.now = 1030.0
    storage.incr("mid", 10)
    assert set(_rows(database_url)) == {"old", "mid"}  # "old" has ended but waits
    clock.now = 1061.0
    storage.incr("new", 60)
    assert set(_rows(database_url)) == {"new"}


def test_check_is_false_when_the_database_cannot_be_reached(tmp_path):
    storage = SQLStorage(f"avreg+sql://sqlite:///{tmp_path / 'missing' / 'x.sqlite3'}")
    try:
        assert storage.check() is False
    finally:
        storage.close()


def test_storage_uri_names_the_database_or_memory_for_an_in_memory_one():
    assert storage_uri("sqlite:////srv/avreg.sqlite3") == "avreg+sql://sqlite:////srv/avreg.sqlite3"
    pg = "postgresql+psycopg://avreg:pw@db:5432/avreg"
    assert storage_uri(pg) == "avreg+sql://" + pg
    assert storage_uri("sqlite://") == "memory://"
    assert storage_uri("sqlite:///:memory:") == "memory://"


def test_only_sqlite_and_postgresql_are_supported():
    with pytest.raises(ConfigurationError, match="SQLite or PostgreSQL"):
        SQLStorage("avreg+sql://mysql+pymysql://u@localhost/db")


class Monotonic(Clock):
    """Monotonic seconds that move only when told to (RedisWithFallback's retry clock)."""


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_redis_down_counts_in_the_database_and_comes_back_after_the_retry_interval(
    database_url, tmp_path, caplog
):
    """Redis on a loopback port where nothing listens yet: the counts go to the database
    with one warning; a Redis started there later takes over at the next retry."""
    import logging
    import shutil
    import subprocess
    import time

    from services.ratelimit import RedisWithFallback

    port = _free_port()
    clock = Monotonic(100.0)
    with caplog.at_level(logging.WARNING, logger="services.ratelimit"):
        storage = storage_from_string(
            f"avreg+redis://127.0.0.1:{port}/0",
            fallback_uri=f"avreg+sql://{database_url}",
            retry_interval_s=30,
            clock=clock,
        )
        assert isinstance(storage, RedisWithFallback) and storage.status() == "ok"
        limiter = strategies.FixedWindowRateLimiter(storage)
        limit = parse("2 per minute")
        assert [limiter.hit(limit, "login") for _ in range(3)] == [True, True, False]
    assert storage.status() == "degraded: redis unreachable, counting in the database"
    assert [r.getMessage().split(" (")[0] for r in caplog.records] == [
        "rate limit: Redis does not answer"
    ]  # one warning, not one per hit
    assert [count for count, _ in _rows(database_url).values()] == [3]

    server = shutil.which("redis-server")
    if server is None:
        pytest.skip("no redis-server to bring back")
    proc = subprocess.Popen(
        [server, "--port", str(port), "--bind", "127.0.0.1", "--save", "", "--appendonly", "no"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        import redis

        probe = redis.Redis(host="127.0.0.1", port=port, socket_connect_timeout=1)
        deadline = time.monotonic() + 10
        while True:  # wait for the server (not through the storage, which would notice)
            try:
                probe.ping()
                break
            except redis.ConnectionError:
                assert time.monotonic() < deadline, "redis-server did not start"
                time.sleep(0.05)
        probe.close()
        clock.now += 10  # before the retry interval: still the database
        assert limiter.hit(limit, "login") is False
        assert storage.degraded
        clock.now += 25  # past it: Redis again, whose window starts empty
        with caplog.at_level(logging.WARNING, logger="services.ratelimit"):
            assert limiter.hit(limit, "login") is True
        assert storage.status() == "ok"
        assert "Redis answers again" in caplog.records[-1].getMessage()
    finally:
        proc.terminate()
        proc.wait(timeout=10)
