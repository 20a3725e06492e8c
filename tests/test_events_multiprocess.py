"""Events cross processes: a real gunicorn with two workers serves several SSE streams,
a separate process publishes, and every subscriber sees every event exactly once — within a
second by the table follower alone, and at once through Redis."""

from __future__ import annotations

import http.client
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any

import pytest

from tests.support.servers import create_token, migrate

ROOT = Path(__file__).resolve().parent.parent
BIN = ROOT / ".venv" / "bin"
REDIS_URL = os.environ.get("AVREG_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")
N_EVENTS = 5

# serial: asserts wall-clock bounds (latency, kill/restart timing); make test runs it alone
pytestmark = [
    pytest.mark.serial,
    pytest.mark.skipif(
        not sys.platform.startswith("linux"), reason="reads /proc to find each worker's streams"
    ),
]

PUBLISHER = """
import sys, time
from app import create_app
from app.extensions import db
from services.events import publish

app = create_app()
with app.app_context():
    for i in range(int(sys.argv[1])):
        with db.unit_of_work() as session:
            publish(session, "photo.created", {"i": i, "t": time.time()})
        time.sleep(0.3)
"""


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _env(tmp_path: Path, port: int, **extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "REDIS_URL" and not k.startswith("AVREG_")}
    env.update(
        {
            "AVREG_BIND": f"127.0.0.1:{port}",
            "AVREG_WORKERS": "2",
            "DATABASE_URL": f"sqlite:///{tmp_path / 'x.sqlite3'}",
            "AVREG_INSTANCE_PATH": str(tmp_path),
            "SECRET_KEY": "test",
            "AVREG_LOG_LEVEL": "WARNING",
            "AVREG_EVENTS_KEEPALIVE_S": "1",  # a closed stream is noticed within a second
            "PYTHONPATH": str(ROOT),
        }
    )
    env.update(extra)
    return env


def _run(args: list[str], env: dict[str, str]) -> str:
    done = subprocess.run(
        args, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120, check=False
    )
    assert done.returncode == 0, done.stdout + done.stderr
    return done.stdout


def _prepare_database(env: dict[str, str]) -> str:
    """Migrate, and return a fresh viewer token (in this process: tests/support/servers.py)."""
    migrate(env)
    return create_token(env, role="viewer", name="mp")


@contextmanager
def gunicorn(env: dict[str, str], log: Path) -> Iterator[subprocess.Popen[bytes]]:
    with log.open("wb") as out:
        proc = subprocess.Popen(
            [str(BIN / "gunicorn"), "-c", "gunicorn.conf.py", "wsgi:app"],
            cwd=ROOT,
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # its own process group: the workers die with it
        )
        try:
            host, port = env["AVREG_BIND"].split(":")
            deadline = time.monotonic() + 60
            while True:
                assert proc.poll() is None, log.read_text()
                conn = http.client.HTTPConnection(host, int(port), timeout=2)
                try:
                    conn.request("GET", "/health")
                    if conn.getresponse().status == 200 and len(_workers(proc.pid)) == 2:
                        break
                except OSError:
                    pass
                finally:
                    conn.close()
                assert time.monotonic() < deadline, "gunicorn did not come up:\n" + log.read_text()
                time.sleep(0.2)
            yield proc
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)  # quick shutdown: streams need not finish
                try:
                    proc.wait(10)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait(5)


def _workers(master: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == master:
                out.append(int(entry.name))
    return sorted(out)


def _worker_of(master: int, port: int, client_port: int) -> int | None:
    """The worker holding the server side of our connection from `client_port` (/proc)."""
    inode = None
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with suppress(OSError):
            for line in Path(table).read_text().splitlines()[1:]:
                fields = line.split()
                local, remote = fields[1], fields[2]
                if (
                    int(local.rsplit(":", 1)[1], 16) == port
                    and int(remote.rsplit(":", 1)[1], 16) == client_port
                ):
                    inode = fields[9]
    for pid in _workers(master):
        with suppress(OSError):
            for fd in Path(f"/proc/{pid}/fd").iterdir():
                with suppress(OSError):
                    if os.readlink(fd) == f"socket:[{inode}]":
                        return pid
    return None


class Subscriber(threading.Thread):
    """One SSE client: records (event id, data, arrival wall time) per message."""

    def __init__(self, port: int, token: str) -> None:
        super().__init__(daemon=True)
        self.port = port
        self.token = token
        self.ready = threading.Event()
        self.received: list[tuple[int, dict[str, Any], float]] = []
        self.error: BaseException | None = None
        self.conn: http.client.HTTPConnection | None = None
        self.client_port = 0

    def run(self) -> None:
        try:
            self.conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=20)
            self.conn.request(
                "GET",
                "/api/v1/events/stream?after=0&max_s=60",
                headers={"Authorization": f"Bearer {self.token}"},
            )
            response = self.conn.getresponse()
            self.client_port = self.conn.sock.getsockname()[1]
            assert response.status == 200, response.read()
            assert response.getheader("Content-Type", "").startswith("text/event-stream")
            message: dict[str, str] = {}
            while True:
                raw = response.fp.readline()
                if not raw:
                    return
                line = raw.decode().rstrip("\n")
                if line.startswith("retry:"):
                    self.ready.set()
                elif line == "":
                    if "id" in message:
                        self.received.append(
                            (int(message["id"]), json.loads(message["data"]), time.time())
                        )
                    message = {}
                elif not line.startswith(":"):
                    key, _, value = line.partition(": ")
                    message[key] = value
        except (OSError, ValueError, AttributeError) as exc:  # closed by close() below
            if not self.ready.is_set():
                self.error = exc
        except BaseException as exc:  # noqa: BLE001  (reported by the test)
            self.error = exc

    def close(self) -> None:
        if self.conn is not None and self.conn.sock is not None:
            with suppress(OSError):
                self.conn.sock.shutdown(socket.SHUT_RDWR)
            self.conn.close()


def _subscribe_on_both_workers(
    proc: subprocess.Popen[bytes], port: int, token: str, per_worker: int = 3
) -> tuple[list[Subscriber], dict[int, int]]:
    """Open streams until each worker serves `per_worker` of them (which worker accepts a
    connection is the kernel's choice: streams beyond the quota are closed again)."""
    kept: dict[int, list[Subscriber]] = {pid: [] for pid in _workers(proc.pid)}
    try:
        for _ in range(80):
            if all(len(subs) >= per_worker for subs in kept.values()):
                break
            sub = Subscriber(port, token)
            sub.start()
            ready = sub.ready.wait(10)
            owner = _worker_of(proc.pid, port, sub.client_port) if ready else None
            if owner in kept and len(kept[owner]) < per_worker:
                kept[owner].append(sub)
            else:
                _close_all([sub])
                assert ready, sub.error
        counts = {pid: len(subs) for pid, subs in kept.items()}
        assert len(counts) == 2 and min(counts.values()) == per_worker, f"streams: {counts}"
    except BaseException:
        _close_all([sub for subs in kept.values() for sub in subs])
        raise
    return [sub for subs in kept.values() for sub in subs], counts


def _close_all(subscribers: list[Subscriber]) -> None:
    for sub in subscribers:
        sub.close()
    for sub in subscribers:
        sub.join(5)


def _per_event(subscribers: list[Subscriber]) -> str:
    worst: dict[int, float] = {}
    for sub in subscribers:
        for event_id, data, arrived in sub.received:
            worst[event_id] = max(worst.get(event_id, 0.0), arrived - data["t"])
    return ", ".join(f"#{i} ≤{d * 1000:.0f} ms" for i, d in sorted(worst.items()))


def _deliver_and_measure(tmp_path: Path, env: dict[str, str], log_name: str) -> list[float]:
    port = int(env["AVREG_BIND"].rsplit(":", 1)[1])
    token = _prepare_database(env)
    with gunicorn(env, tmp_path / log_name) as proc:
        subscribers, counts = _subscribe_on_both_workers(proc, port, token)
        try:
            # The publisher: a separate process, as a job worker or the CLI would be.
            _run([str(BIN / "python"), "-c", PUBLISHER, str(N_EVENTS)], env)
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:
                if all(len(s.received) >= N_EVENTS for s in subscribers):
                    break
                time.sleep(0.05)
            time.sleep(0.3)  # duplicates, if any, would show up now
        finally:
            _close_all(subscribers)
        for sub in subscribers:
            assert sub.error is None, sub.error
            ids = [event_id for event_id, _, _ in sub.received]
            assert ids == list(range(1, N_EVENTS + 1)), f"{ids} (streams per worker {counts})"
            assert [data["i"] for _, data, _ in sub.received] == list(range(N_EVENTS))
        delays = sorted(arrived - data["t"] for s in subscribers for _, data, arrived in s.received)
        print(
            f"\n{log_name}: {len(subscribers)} streams on workers {counts}; delay "
            f"median {delays[len(delays) // 2] * 1000:.0f} ms, max {delays[-1] * 1000:.0f} ms; "
            f"per event: {_per_event(subscribers)}"
        )
        return delays


def test_every_subscriber_sees_every_event_once_without_redis(tmp_path: Path):
    env = _env(tmp_path, _free_port(), AVREG_EVENTS_POLL_INTERVAL_S="0.15")
    delays = _deliver_and_measure(tmp_path, env, "gunicorn-table.log")
    assert max(delays) < 1.0, delays


def _redis_or_skip() -> None:
    import redis

    try:
        redis.Redis.from_url(REDIS_URL, socket_connect_timeout=1).ping()
    except redis.RedisError as exc:
        reason = f"Redis at {REDIS_URL} does not answer ({type(exc).__name__})"
        if os.environ.get("CI") == "true":
            pytest.fail(reason + "; CI has one")
        pytest.skip(reason)


def test_every_subscriber_sees_every_event_once_at_once_with_redis(tmp_path: Path):
    _redis_or_skip()
    env = _env(
        tmp_path,
        _free_port(),
        REDIS_URL=REDIS_URL,
        AVREG_EVENTS_REDIS_CHANNEL=f"avreg:test:{uuid.uuid4().hex[:8]}",
        # The table safety net is made slow, so only Redis can deliver this fast.
        AVREG_EVENTS_REDIS_FALLBACK_POLL_S="30",
    )
    delays = _deliver_and_measure(tmp_path, env, "gunicorn-redis.log")
    assert max(delays) < 0.5, delays
