"""bench/photos.py's paced counting (issue 19): bench/paced.lua offers requests on an open
schedule and counts, over a steady window, the requests due and those answered; "served in
full" holds only when the server answered what was due without a backlog.

A real wrk runs the script against two small servers in this process: one that keeps up
(every request due is answered, hardly any sent late) and one that answers at most ~20 a
second against 100 offered (far fewer answered than due, most sent late, not served in
full).
"""

from __future__ import annotations

import contextlib
import http.server
import os
import shutil
import subprocess
import threading
import time
from collections.abc import Iterator

import pytest

from bench import photos

pytestmark = pytest.mark.serial  # wrk and a server in this process: run alone

WRK = shutil.which("wrk")
LINE = "paced: due {due} answered {answered} late_1ms {l1} late_10ms {l10} lag_max_ms {lag}"


def _run(due: int, answered: int, l10: int = 0, *, bad: int = 0, errors: str = "") -> dict:
    out = "Running 13s test\n" + LINE.format(due=due, answered=answered, l1=l10, l10=l10, lag=3.5)
    return {**photos.paced_counts(out, 10), "bad": bad, "errors": errors, "rps": 0.0}


def test_counts_are_parsed_and_rated_over_the_window() -> None:
    r = photos.paced_counts(
        "x\n" + LINE.format(due=16012, answered=16001, l1=7, l10=2, lag=12.25), 10
    )
    assert (r["due"], r["answered"], r["late_1ms"], r["late_10ms"]) == (16012, 16001, 7, 2)
    assert r["lag_max_ms"] == pytest.approx(12.25)
    assert r["offered_rps"] == pytest.approx(1601.2)
    assert r["served_rps"] == pytest.approx(1600.1)
    with pytest.raises(RuntimeError, match="no paced counts"):
        photos.paced_counts("Requests/sec: 1600.00\n", 10)


def test_served_in_full_needs_every_request_due_no_backlog_and_no_error() -> None:
    assert photos.served_in_full(_run(16000, 15990))
    assert not photos.served_in_full(_run(16000, 15900))  # 99.4 %: a shortfall
    # answering more than was due is catching up on a backlog: the late sends show it
    assert not photos.served_in_full(_run(16000, 16400, l10=1500))
    assert not photos.served_in_full(_run(16000, 16000, l10=161))  # > 1 % sent > 10 ms late
    assert photos.served_in_full(_run(16000, 16000, l10=160))
    assert not photos.served_in_full(_run(16000, 16000, bad=1))
    assert not photos.served_in_full(_run(16000, 16000, errors="connect 0, read 1"))
    assert not photos.served_in_full(_run(0, 0))
    # the earlier rule, kept beside it: wrk's req/s against 97 % of the nominal rate
    assert photos.served_in_full_old_rule({"rps": 1553.0, "bad": 0, "errors": ""}, 1600)
    assert not photos.served_in_full_old_rule({"rps": 1551.0, "bad": 0, "errors": ""}, 1600)


class _Handler(http.server.BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"  # keep-alive, as the product's clients
    serial: threading.Lock | None = None
    seconds = 0.0

    def do_GET(self) -> None:  # noqa: N802  (http.server's name)
        if self.serial is not None:
            with self.serial:  # one at a time, `seconds` each: a capacity of 1 / seconds
                time.sleep(self.seconds)
        self.send_response(304)
        self.send_header("ETag", '"x"')
        self.end_headers()

    def log_message(self, *args: object) -> None:
        pass


@contextlib.contextmanager
def _server(seconds: float = 0.0) -> Iterator[int]:
    handler = type("H", (_Handler,), {"serial": threading.Lock() if seconds else None})
    handler.seconds = seconds
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    server.daemon_threads = True
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield server.server_address[1]
    finally:
        server.shutdown()
        server.server_close()


def _wrk(port: int) -> dict:
    """4 clients × 25/s = 100 requests/s offered, a 2-s window after 1 s (bench's settings
    scaled down)."""
    env = {
        **os.environ,
        **photos._paced_env(25, 4, warmup_s=1, window_s=2),
    }
    cmd = [
        WRK,
        "-t2",
        "-c4",
        "-d4s",
        "--timeout",
        "5s",
        "-s",
        str(photos.ROOT / "bench" / "paced.lua"),
    ]
    out = subprocess.run(
        [*cmd, f"http://127.0.0.1:{port}/"], capture_output=True, text=True, env=env, check=True
    ).stdout
    return {**photos.paced_counts(out, 2), "bad": 0, "errors": "", "out": out}


@pytest.mark.skipif(WRK is None, reason="wrk is not installed (`make test` installs it)")
def test_a_server_that_keeps_up_is_served_in_full_and_a_slow_one_is_not() -> None:
    with _server() as port:
        fast = _wrk(port)
    # the schedule offered 100/s over the 2-s window (25 per client and second, jittered)
    assert 150 <= fast["due"] <= 250, fast["out"]
    assert abs(fast["answered"] - fast["due"]) <= 4, fast["out"]
    # (a loaded machine stalls wrk or this process now and then: a few late sends, not the
    # bench's 1 % bar, which a quiet machine is for)
    assert fast["late_10ms"] <= 0.1 * fast["due"], fast["out"]

    with _server(seconds=0.05) as port:  # at most 20 answers a second
        slow = _wrk(port)
    assert 150 <= slow["due"] <= 250, slow["out"]
    assert slow["answered"] <= 0.5 * slow["due"], slow["out"]
    assert slow["late_10ms"] >= 0.9 * slow["answered"] > 0, slow["out"]  # a backlog: all late
    assert not photos.served_in_full(slow)
