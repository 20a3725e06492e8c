"""Issue 19: app/gunicorn_worker.py's PhotoWorker in a real gunicorn on 127.0.0.1.

Two gunicorns on one database: gthread (gunicorn's stock worker, the fast path inside the
WSGI app) and PhotoWorker (the fast path called from its event loop). The same raw requests
get byte-identical status lines, headers (but Date) and bodies from both, for every kind the
latest-photo route answers — 200, HEAD, 304, 206, and the errors Flask answers (401, 403,
404) — and a non-photo route goes through Flask in the worker's pool. Beyond gthread:
pipelined requests answered in order (a non-photo one among them), a head left incomplete
answered 408 after AVREG_HEADER_TIMEOUT_S while other connections are served, an oversized
head 431, the latest photo answered while every pool thread is held by an event stream, and
a revoked token refused at once in the process that revoked it.
"""

from __future__ import annotations

import contextlib
import json
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass

import pytest
import requests

from tests.support import images
from tests.support.servers import (
    ROOT,
    free_port,
    kill_group,
    server_env,
    wait_for_app,
    wait_for_port,
)
from tests.test_latest_photo_serving import _setup, _upload

# serial: a head timeout of 1 s and the pool held by streams are wall-clock bounds
pytestmark = pytest.mark.serial

WORKER = "app.gunicorn_worker.PhotoWorker"
HEAD_TIMEOUT_S = 1.0


@dataclass
class Servers:
    gthread: int
    worker: int
    worker_proc: subprocess.Popen[bytes]
    camera: int
    admin: str
    viewer: str
    uploader: str
    photo: dict
    data: bytes


@contextlib.contextmanager
def _server(
    env: dict[str, str],
    worker_class: str,
    log,
    threads: int,  # noqa: ANN001
) -> Iterator[tuple[int, subprocess.Popen[bytes]]]:
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "gunicorn", "-c", "gunicorn.conf.py", "wsgi:app"],
        cwd=ROOT,
        env={
            **env,
            "AVREG_BIND": f"127.0.0.1:{port}",
            "AVREG_WORKERS": "1",
            "AVREG_WORKER_CLASS": worker_class,
            "AVREG_THREADS": str(threads),
        },
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    try:
        yield port, proc
    finally:
        kill_group(proc)


@pytest.fixture(scope="module")
def servers(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Servers]:
    tmp = tmp_path_factory.mktemp("photo-worker")
    env = server_env(
        tmp,
        AVREG_HEADER_TIMEOUT_S=str(HEAD_TIMEOUT_S),
        AVREG_EVENTS_KEEPALIVE_S="0.5",  # a closed event stream frees its thread soon
        AVREG_EVENTS_NOTIFIER="table",
        AVREG_MISS_WAIT_S="10",  # the cold-token test holds the pool for a while
    )
    camera, admin, _, viewer = _setup(env)
    with (tmp / "servers.log").open("ab") as log, contextlib.ExitStack() as stack:
        g, _ = stack.enter_context(_server(env, "gthread", log, 4))
        w, worker_proc = stack.enter_context(_server(env, WORKER, log, 2))
        for port in (g, w):
            wait_for_port(port, 60)
            wait_for_app(port)
        data = images.jpeg(seed=19)
        uploader = _make_token(g, admin, "cam", "uploader")["token"]
        photo = _upload(f"http://127.0.0.1:{g}", admin, camera, data)
        time.sleep(0.3)  # the worker's table follower hears of the photo
        yield Servers(g, w, worker_proc, camera, admin, viewer, uploader, photo, data)


def _make_token(port: int, admin: str, name: str, role: str) -> dict:
    made = requests.post(
        f"http://127.0.0.1:{port}/api/v1/tokens",
        json={"name": name, "role": role},
        headers={"Authorization": f"Bearer {admin}"},
        timeout=10,
    )
    assert made.status_code == 201, made.text
    return made.json()  # type: ignore[no-any-return]


def _connect(port: int) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), timeout=10)
    s.settimeout(10)
    return s


class Reader:
    """Reads HTTP/1.1 answers off one socket."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock, self.buf = sock, b""

    def _fill(self) -> bool:
        chunk = self.sock.recv(65536)
        self.buf += chunk
        return bool(chunk)

    def answer(self, head_request: bool = False) -> tuple[str, list[tuple[str, str]], bytes]:
        while b"\r\n\r\n" not in self.buf:
            assert self._fill(), f"connection closed mid-answer: {self.buf!r}"
        head, self.buf = self.buf.split(b"\r\n\r\n", 1)
        lines = head.decode("latin-1").split("\r\n")
        headers = [tuple(line.split(": ", 1)) for line in lines[1:]]
        length = next((int(v) for k, v in headers if k.lower() == "content-length"), 0)
        status = int(lines[0].split(" ")[1])
        if head_request or status == 304:
            length = 0
        while len(self.buf) < length:
            assert self._fill(), "connection closed mid-body"
        body, self.buf = self.buf[:length], self.buf[length:]
        return lines[0], headers, body  # type: ignore[return-value]

    def closed(self) -> bool:
        try:
            return not self._fill()
        except ConnectionResetError:
            return True


def _request(path: str, token: str | None, method: str = "GET", **headers: str) -> bytes:
    lines = [f"{method} {path} HTTP/1.1", "Host: 127.0.0.1", "X-Request-ID: t19-fixed"]
    if token is not None:
        lines.append(f"Authorization: Bearer {token}")
    lines += [f"{k.replace('_', '-')}: {v}" for k, v in headers.items()]
    return ("\r\n".join(lines) + "\r\n\r\n").encode()


def _exchange(port: int, raw: bytes, head_request: bool = False):  # noqa: ANN202
    with _connect(port) as s:
        s.sendall(raw)
        status, headers, body = Reader(s).answer(head_request)
    return status, [(k, v) for k, v in headers if k != "Date"], body


def test_both_workers_answer_byte_identically(servers: Servers) -> None:
    s = servers
    latest = f"/api/v1/cameras/{s.camera}/photos/latest"
    etag = f'"{s.photo["sha256"]}"'
    cases = [
        (_request(latest, s.viewer), False, "200"),
        (_request(latest, s.viewer, "HEAD"), True, "200"),
        (_request(latest, s.viewer, If_None_Match=etag), False, "304"),
        (_request(latest, s.viewer, If_None_Match=f'"x", {etag}'), False, "304"),
        (_request(latest, s.viewer, If_None_Match='"x"'), False, "200"),
        (_request(latest, s.viewer, Range="bytes=0-99"), False, "206"),
        (_request(latest, s.viewer, Range="bytes=-50"), False, "206"),
        (_request(latest, s.viewer, "HEAD", Range="bytes=10-"), True, "206"),
        (_request(latest, s.viewer, Connection="close"), False, "200"),
        (_request(latest, "nope"), False, "401"),
        (_request(latest, None), False, "401"),
        (_request(latest, s.uploader), False, "403"),
        (_request("/api/v1/cameras/999999/photos/latest", s.viewer), False, "404"),
        (_request(f"/api/v1/cameras/{s.camera}", s.viewer), False, "200"),  # Flask, in the pool
    ]
    for raw, head, expected in cases:
        # twice: the first may read the database (the pool), the second comes from memory
        for _ in range(2):
            g = _exchange(s.gthread, raw, head)
            w = _exchange(s.worker, raw, head)
            assert g[0].split(" ")[1] == expected, (raw, g[0])
            assert w == g, raw
    status, headers, body = _exchange(s.worker, cases[5][0])
    assert body == s.data[:100] and ("Content-Range", f"bytes 0-99/{len(s.data)}") in headers
    assert _exchange(s.worker, cases[6][0])[2] == s.data[-50:]
    assert _exchange(s.worker, cases[0][0])[2] == s.data
    names = [k for k, _ in _exchange(s.worker, cases[0][0])[1]]
    assert {"X-Content-Type-Options", "X-Frame-Options", "Referrer-Policy"} <= set(names)
    problem = _exchange(s.worker, cases[9][0])
    assert ("Content-Type", "application/problem+json") in problem[1]


def test_keep_alive_and_pipelined_requests_in_order(servers: Servers) -> None:
    s = servers
    latest = f"/api/v1/cameras/{s.camera}/photos/latest"
    etag = f'"{s.photo["sha256"]}"'
    with _connect(s.worker) as sock:
        reader = Reader(sock)
        sock.sendall(
            _request(latest, s.viewer, If_None_Match=etag)
            + _request(latest, s.viewer, "HEAD")
            + _request("/health", None)  # through Flask, between two inline answers
            + _request(latest, s.viewer)
            + _request(latest, s.viewer, Range="bytes=5-9")
        )
        assert reader.answer()[0] == "HTTP/1.1 304 NOT MODIFIED"
        status, headers, body = reader.answer(head_request=True)
        assert status == "HTTP/1.1 200 OK" and body == b""
        assert ("Content-Length", str(len(s.data))) in headers
        status, _, body = reader.answer()
        assert status == "HTTP/1.1 200 OK" and json.loads(body)
        assert reader.answer()[2] == s.data
        assert reader.answer()[2] == s.data[5:10]
        # the connection stays open for more
        for _ in range(3):
            sock.sendall(_request(latest, s.viewer, If_None_Match=etag))
            status, headers, _ = reader.answer()
            assert status.startswith("HTTP/1.1 304") and ("Connection", "keep-alive") in headers
        sock.sendall(_request(latest, s.viewer, If_None_Match=etag, Connection="close"))
        assert ("Connection", "close") in reader.answer()[1]
        assert reader.closed()


def test_an_incomplete_head_is_answered_408_and_others_are_served(servers: Servers) -> None:
    s = servers
    latest = f"/api/v1/cameras/{s.camera}/photos/latest"
    with _connect(s.worker) as slow:
        slow.sendall(f"GET {latest} HTTP/1.1\r\nHost: x\r\nAuthorization: Bea".encode())
        t0 = time.monotonic()
        # meanwhile, another client is served at once
        status, _, body = _exchange(s.worker, _request(latest, s.viewer))
        assert status == "HTTP/1.1 200 OK" and body == s.data
        assert time.monotonic() - t0 < HEAD_TIMEOUT_S
        reader = Reader(slow)
        status, headers, body = reader.answer()
        waited = time.monotonic() - t0
        assert reader.closed()
    assert status == "HTTP/1.1 408 REQUEST TIMEOUT"
    assert HEAD_TIMEOUT_S * 0.9 <= waited < HEAD_TIMEOUT_S + 2.0
    assert ("Content-Type", "application/problem+json") in headers
    assert ("Connection", "close") in headers and ("X-Frame-Options", "DENY") in headers
    problem = json.loads(body)
    assert problem["status"] == 408 and problem["errors"][0]["field"] == "headers"


def test_oversized_heads_are_refused(servers: Servers) -> None:
    s = servers
    latest = f"/api/v1/cameras/{s.camera}/photos/latest"
    # larger than the loop's cap (32 KiB), without an end: 431 from the loop
    with _connect(s.worker) as sock:
        sock.sendall(f"GET {latest} HTTP/1.1\r\nX-Big: ".encode() + b"a" * 40_000)
        reader = Reader(sock)
        status, headers, body = reader.answer()
        assert status == "HTTP/1.1 431 REQUEST HEADER FIELDS TOO LARGE"
        assert json.loads(body)["errors"][0]["field"] == "headers"
        assert ("Content-Type", "application/problem+json") in headers
        assert reader.closed()
    # complete and under the cap, but one field over gunicorn's limit (8190): gunicorn's
    # own parser, in the pool, refuses it as under gthread
    raw = _request(latest, s.viewer, X_Big="a" * 9000)
    g, w = _exchange(s.gthread, raw), _exchange(s.worker, raw)
    assert w[0] == g[0] and w[0].split(" ")[1] in ("400", "431")
    # the worker still serves
    assert _exchange(s.worker, _request(latest, s.viewer))[2] == s.data


def test_odd_heads_go_to_gunicorns_parser(servers: Servers) -> None:
    """What the loop's strict parser refuses is judged by gunicorn's, as under gthread."""
    s = servers
    latest = f"/api/v1/cameras/{s.camera}/photos/latest"
    auth = f"Authorization: Bearer {s.viewer}\r\n"
    odd = [
        f"GET {latest} HTTP/1.0\r\n{auth}\r\n",
        f"GET {latest} HTTP/1.1\r\n{auth}Authorization: Bearer x\r\n\r\n",
        f"GET {latest} HTTP/1.1\r\n{auth}X-A: 1\r\n  folded\r\n\r\n",
        f"GET {latest.replace('latest', '%6catest')} HTTP/1.1\r\n{auth}\r\n",
        f"BREW {latest} HTTP/1.1\r\n{auth}\r\n",
    ]
    for text in odd:
        g, w = _exchange(s.gthread, text.encode()), _exchange(s.worker, text.encode())
        assert w[0] == g[0], text
        assert w[2] == g[2], text


def _hold_pool(s: Servers) -> list[socket.socket]:
    """Both pool threads of the worker held by event streams (each ends on its next
    keep-alive, 0.5 s, after its socket closes)."""
    streams = []
    for _ in range(2):
        sock = _connect(s.worker)
        sock.sendall(_request("/api/v1/events/stream", s.viewer, Accept="text/event-stream"))
        reader = Reader(sock)
        while b"\r\n\r\n" not in reader.buf:
            assert reader._fill()
        assert reader.buf.startswith(b"HTTP/1.1 200")
        streams.append(sock)
    return streams


def test_the_photo_is_answered_while_every_pool_thread_is_busy(servers: Servers) -> None:
    """The worker's pool has 2 threads; two event streams hold both. A request the loop
    answers from memory is served; gthread would queue it behind the streams."""
    s = servers
    latest = f"/api/v1/cameras/{s.camera}/photos/latest"
    streams = _hold_pool(s)
    try:
        t0 = time.monotonic()
        status, _, body = _exchange(s.worker, _request(latest, s.viewer))
        assert status == "HTTP/1.1 200 OK" and body == s.data
        assert time.monotonic() - t0 < 2.0
    finally:
        for sock in streams:
            sock.close()
    # the streams end (keep-alive comment every 0.5 s): the pool serves Flask routes again
    deadline = time.monotonic() + 10
    while True:
        try:
            r = requests.get(f"http://127.0.0.1:{s.worker}/health", timeout=2)
            assert r.status_code == 200
            break
        except requests.exceptions.Timeout:
            assert time.monotonic() < deadline


def test_a_revoked_token_is_refused_at_once_by_the_worker(servers: Servers) -> None:
    s = servers
    base = f"http://127.0.0.1:{s.worker}"
    # a token of its own, cached by the worker's loop
    made = _make_token(s.worker, s.admin, "vr", "viewer")
    token, token_id = made["token"], made["id"]
    latest = f"/api/v1/cameras/{s.camera}/photos/latest"
    for _ in range(3):
        assert _exchange(s.worker, _request(latest, token))[0] == "HTTP/1.1 200 OK"
    gone = requests.delete(
        f"{base}/api/v1/tokens/{token_id}",
        headers={"Authorization": f"Bearer {s.admin}"},
        timeout=10,
    )
    assert gone.status_code == 200, gone.text
    assert _exchange(s.worker, _request(latest, token))[0].split(" ")[1] == "401"


def _handoffs(port: int) -> dict[str, float]:
    text = requests.get(f"http://127.0.0.1:{port}/metrics", timeout=10).text
    out = {"pooled": 0.0, "waited": 0.0}
    for line in text.splitlines():
        if line.startswith("avreg_photo_worker_handoffs_total{"):
            name, value = line.rsplit(" ", 1)
            out[name.split('outcome="')[1].split('"')[0]] = float(value)
    return out


def _burst(s: Servers, raw: bytes, n: int, hold: bool) -> list[tuple[str, list, bytes]]:
    """`n` connections send `raw` at once; with `hold`, while the pool is held, so that the
    first request's pool answer comes after every request has arrived."""
    streams = _hold_pool(s) if hold else []
    socks = [_connect(s.worker) for _ in range(n)]
    try:
        for sock in socks:
            sock.sendall(raw)
        time.sleep(0.3 if hold else 0)
        for sock in streams:
            sock.close()
        return [Reader(sock).answer() for sock in socks]
    finally:
        for sock in socks + streams:
            sock.close()


def test_a_cold_token_is_read_once_for_many_connections(servers: Servers) -> None:
    """24 VR clients ask at once with a token the worker has not verified yet (after a
    restart, or when its cached verification has just expired): one request goes to the
    pool and reads the database; the others wait for it and are answered from memory
    (without that, each took a pool thread and a database read, and every answer of the
    worker queued behind them)."""
    s = servers
    token = _make_token(s.gthread, s.admin, "headsets", "viewer")["token"]
    latest = f"/api/v1/cameras/{s.camera}/photos/latest"
    raw = _request(latest, token)
    # the photo is in the worker's memory (another token read it): only the token is cold
    assert _exchange(s.worker, _request(latest, s.viewer))[0] == "HTTP/1.1 200 OK"
    before = _handoffs(s.worker)
    # the pool held: the first request's database read waits until every request arrived
    answers = _burst(s, raw, 24, hold=True)
    assert all(a[0] == "HTTP/1.1 200 OK" and a[2] == s.data for a in answers)
    after = _handoffs(s.worker)
    # less the two streams and the second /metrics request itself
    pooled = after["pooled"] - before["pooled"] - 3
    waited = after["waited"] - before["waited"]
    assert pooled == pytest.approx(1), (pooled, waited)
    assert waited == pytest.approx(23), (pooled, waited)
    # and the loop answers the token from memory from now on
    before = _handoffs(s.worker)
    assert _exchange(s.worker, raw)[0] == "HTTP/1.1 200 OK"
    after = _handoffs(s.worker)
    assert after["pooled"] - before["pooled"] - 1 == pytest.approx(0)


def test_misses_memory_cannot_fill_stop_waiting(servers: Servers) -> None:
    """A token the database refuses: the requests that waited for the first are then refused
    by Flask (401) each, and the next misses of that token go to the pool at once instead of
    waiting again (memory cannot answer them; the same holds for bytes in S3)."""
    s = servers
    raw = _request(f"/api/v1/cameras/{s.camera}/photos/latest", "avr_not-a-token-of-ours")
    before = _handoffs(s.worker)
    answers = _burst(s, raw, 12, hold=True)
    assert [a[0].split(" ")[1] for a in answers] == ["401"] * 12
    mid = _handoffs(s.worker)
    assert mid["waited"] - before["waited"] == pytest.approx(11)
    answers = _burst(s, raw, 12, hold=False)
    assert [a[0].split(" ")[1] for a in answers] == ["401"] * 12
    after = _handoffs(s.worker)
    assert after["waited"] - mid["waited"] == pytest.approx(0)
    assert after["pooled"] - mid["pooled"] - 1 == pytest.approx(12)  # less its /metrics


def test_sigterm_stops_gracefully(servers: Servers) -> None:
    """Last in this module (it stops the worker's server): SIGTERM closes idle keep-alive
    connections at once, and gunicorn exits cleanly."""
    s = servers
    latest = f"/api/v1/cameras/{s.camera}/photos/latest"
    with _connect(s.worker) as idle:
        idle.sendall(_request(latest, s.viewer))
        reader = Reader(idle)
        assert reader.answer()[2] == s.data
        t0 = time.monotonic()
        s.worker_proc.send_signal(signal.SIGTERM)
        assert reader.closed()  # the loop closed the idle connection…
        assert time.monotonic() - t0 < 2.0  # …at once, not after keepalive or graceful_timeout
    # the app's own exit (its threads, the engine) takes seconds here, as under gthread
    assert s.worker_proc.wait(20) == 0
