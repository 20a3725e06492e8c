"""Hostile bodies against a real gunicorn (issue 12, item 1): what a 36 MiB body costs the
server when it may be refused before it is read.

gunicorn (1 gthread worker) serves a migrated SQLite database on loopback. Each request's
body is sent from a thread while the main thread waits for the status line; the time is from
the first byte sent to the status line received, and the memory is the worker's peak RSS
(VmHWM) growth over the run of that row. The reference row is the same refusal without any
body, measured in the same run. The issue's "before" figures (5 s, +1.5 GB for one request)
are quoted from its report, not re-measured.

Writes the "Hostile bodies" section of bench/RESULTS.md. BENCH_N sets the repeats.
"""

from __future__ import annotations

import os
import socket
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench._results import machine_description, write_section  # noqa: E402
from tests.support.servers import flask_cli, gunicorn, server_env  # noqa: E402

MiB = 1 << 20


def _worker_pid(port: int) -> int:
    """The gunicorn worker's pid: the process whose parent is the master that listens."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes()
            status = (entry / "status").read_text()
        except OSError:
            continue
        if b"gunicorn" in cmd and b"wsgi:app" in cmd:
            ppid = int(next(ln for ln in status.splitlines() if ln.startswith("PPid")).split()[1])
            parent = Path(f"/proc/{ppid}/cmdline")
            if parent.exists() and b"gunicorn" in parent.read_bytes():
                return int(entry.name)
    raise RuntimeError("no gunicorn worker found")


def _hwm_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM"):
            return int(line.split()[1])
    return 0


def _request(port: int, head: bytes, body_size: int, unit: bytes) -> tuple[float, str]:
    sock = socket.create_connection(("127.0.0.1", port))
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    chunk = unit * (MiB // len(unit))

    def send_body() -> None:
        sent = 0
        try:
            while sent < body_size:
                n = min(len(chunk), body_size - sent)
                sock.sendall(chunk[:n])
                sent += n
        except OSError:
            pass  # the server answered and closed: exactly what we hope for

    started = time.perf_counter()
    sock.sendall(head)
    sender = threading.Thread(target=send_body, daemon=True)
    sender.start()
    status = sock.recv(64).split(b"\r\n", 1)[0].decode()
    elapsed = time.perf_counter() - started
    sock.close()
    sender.join(10)
    return elapsed, status


def main() -> int:
    n = int(os.environ.get("BENCH_N", "5"))
    tmp = Path(tempfile.mkdtemp(prefix="avreg-hostile-"))
    env = server_env(tmp / "instance")
    flask_cli(env, "db", "upgrade")
    token = flask_cli(env, "tokens", "create", "--role", "admin", "--name", "b").split()[-1]
    size = 36 * MiB
    rows = [
        ("no body, no token (reference)", "POST", "/api/v1/sites", "application/json", None, 0),
        ("36 MiB JSON, no token", "POST", "/api/v1/sites", "application/json", None, size),
        (
            "36 MiB JSON, admin token (over the 4 MiB cap)",
            "POST",
            "/api/v1/sites",
            "application/json",
            token,
            size,
        ),
        (
            "36 MiB multipart, no token",
            "POST",
            "/api/v1/cameras/1/photos",
            "multipart/form-data; boundary=x",
            None,
            size,
        ),
        (
            "36 MiB text/plain to a multipart route, no token",
            "POST",
            "/api/v1/cameras/1/photos",
            "text/plain",
            None,
            size,
        ),
    ]
    table = [
        "| request | answer | median ms | max ms | worker peak RSS growth (MB) |",
        "|---|---|---:|---:|---:|",
    ]
    with gunicorn(env, workers=1) as port:
        time.sleep(1.0)
        pid = _worker_pid(port)
        # warm up the worker (imports, first connection) before measuring memory
        _request(port, b"GET /api/v1/health HTTP/1.1\r\nHost: x\r\n\r\n", 0, b"x")
        for label, method, path, ctype, tok, body_size in rows:
            before = _hwm_kb(pid)
            times, statuses = [], set()
            for _ in range(n):
                head = (
                    f"{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n"
                    f"Content-Type: {ctype}\r\nContent-Length: {body_size}\r\n"
                    + (f"Authorization: Bearer {tok}\r\n" if tok else "")
                    + "\r\n"
                ).encode()
                elapsed, status = _request(
                    port, head, body_size, b"[{}," if "json" in ctype else b"x"
                )
                times.append(elapsed * 1000)
                statuses.add(status.split(" ", 2)[1] if " " in status else status)
            growth = (_hwm_kb(pid) - before) / 1024
            table.append(
                f"| {label} | {'/'.join(sorted(statuses))} | {statistics.median(times):.1f} | "
                f"{max(times):.1f} | {growth:.1f} |"
            )
            print(table[-1], flush=True)
    body = "\n".join(table) + (
        f"\n\n{n} requests per row, one connection each. Target (issue 12): the pre-auth "
        "36 MiB body answered in ≤ 50 ms with ≤ 10 MB of extra peak memory. Before this change "
        "(issue 12's report) the same request took ~5 s and grew a worker by ~1.5 GB.\n"
    )
    print(body)
    write_section(
        "Hostile bodies", body, machine_description() + f"; load {os.getloadavg()[0]:.1f}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
