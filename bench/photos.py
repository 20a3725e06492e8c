"""Photos and events under load, against gunicorn (2 gthread workers) on loopback, beside
paper 001 Table 3 (Δt_photo ≈ 380–450 ms per image request).

- `GET /cameras/{id}/photos/latest`: 50 concurrent connections for 20 s with wrk — 200s
  (full 1280×1024 JPEG) and 304 revalidations (If-None-Match), with `/health` measured in
  the same run as the floor of any request;
- upload throughput of distinct 1280×1024 JPEGs (4 concurrent uploaders);
- delay from an upload to its `photo.created` event reaching 50 SSE subscribers, without
  Redis (the table follower) and with the Redis at 127.0.0.1:6379.

Needs `wrk` (Debian package). Writes the "Photos and events" section of bench/RESULTS.md.
BENCH_DURATION (s) shortens the wrk runs.

`python bench/photos.py nginx` (issue 19, ~6 min): the latest photo's cost against nginx
serving the same bytes from the same file in the same run — server CPU per request (utime +
stime of every process of the server over the run, ÷ requests) for a 200 and a 304,
directly (gunicorn, sendfile) and behind nginx (X-Accel-Redirect: nginx's CPU counted too;
over gunicorn's unix-domain socket as deploy/ has it, and over loopback TCP to compare),
saturating and paced (50 clients × 32/s on bench/paced.lua's open schedule, counted over a
steady window: requests due against requests answered, and those sent late). Writes the
"Latest photo against nginx" section, keeping its hand-written "Notes" paragraphs.
BENCH_COST_S (s per saturating wrk run), BENCH_PACED_S (the paced runs' steady window, s;
each run lasts BENCH_PACED_WARMUP_S + it + 1 s), BENCH_REPEATS (interleaved saturating repeats),
BENCH_WORKER_CLASSES (gunicorn worker classes measured directly, default photo,gthread,sync,gevent;
"photo" = app.gunicorn_worker.PhotoWorker), BENCH_ACCEL_CLASSES (behind nginx: photo,gthread).
"""

from __future__ import annotations

import contextlib
import http.client
import io
import json
import os
import re
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from PIL import Image

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench._results import machine_description, write_section  # noqa: E402
from tests.support.multipart import multipart  # noqa: E402
from tests.support.servers import (  # noqa: E402
    flask_cli,
    free_port,
    gunicorn,
    kill_group,
    server_env,
    wait_for_app,
    wait_for_port,
)

DURATION = int(os.environ.get("BENCH_DURATION", "20"))
CONNECTIONS = 50
PACED_HZ = 32  # per client: 50 × 32 = 1,600 requests/s offered
SUBSCRIBERS = 50


def photo_jpeg(seed: int, width: int = 1280, height: int = 1024) -> bytes:
    """A photo-like JPEG (smooth gradients plus texture), ~150–250 kB at quality 85."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    base = 120 + 60 * np.sin(x / 97 + seed) * np.cos(y / 131)
    img = np.stack([base + 20, base, base - 25], axis=-1) + rng.normal(0, 12, (height, width, 3))
    out = io.BytesIO()
    Image.fromarray(np.clip(img, 0, 255).astype(np.uint8)).save(out, "JPEG", quality=85)
    return out.getvalue()


def upload(port: int, token: str, camera: int, data: bytes) -> dict:
    body, ctype = multipart([("file", (data, "p.jpg"))])
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    try:
        conn.request(
            "POST",
            f"/api/v1/cameras/{camera}/photos",
            body=body,
            headers={"Authorization": f"Bearer {token}", "Content-Type": ctype},
        )
        r = conn.getresponse()
        payload = json.loads(r.read())
        if r.status not in (200, 201):
            raise RuntimeError(f"upload failed: {r.status} {payload}")
        return payload
    finally:
        conn.close()


_UNITS = {"us": 1e-3, "ms": 1.0, "s": 1000.0}


def _ms(text: str) -> float:
    m = re.match(r"([\d.]+)(us|ms|s)", text)
    if not m:
        raise ValueError(text)
    return float(m.group(1)) * _UNITS[m.group(2)]


def wrk(
    url: str,
    headers: dict[str, str],
    duration: int,
    *,
    hz: float | None = None,
    connections: int = CONNECTIONS,
) -> dict[str, float]:
    """Saturating (each connection sends as soon as it has its answer) or, with `hz`, paced:
    each of the `connections` clients polls `hz` times a second (bench/paced.lua)."""
    cmd = ["wrk", "-t2", f"-c{connections}", f"-d{duration}s", "--latency", "--timeout", "5s"]
    env = dict(os.environ)
    if hz is not None:
        cmd += ["-s", str(ROOT / "bench" / "paced.lua")]
        # the schedule covers the whole run (no steady window: these sections report req/s)
        env.update(_paced_env(hz, connections, warmup_s=0, window_s=duration))
    for k, v in headers.items():
        cmd += ["-H", f"{k}: {v}"]
    out = subprocess.run([*cmd, url], check=True, capture_output=True, text=True, env=env).stdout
    lat = dict(re.findall(r"^\s+(50|99)(?:\.0+)?%\s+(\S+)$", out, re.M))
    if "99" not in lat:
        raise RuntimeError(f"no latency distribution from wrk:\n{out}")
    rps = float(re.search(r"Requests/sec:\s+([\d.]+)", out).group(1))
    non2xx = re.search(r"Non-2xx or 3xx responses: (\d+)", out)
    errors = re.search(r"Socket errors: (.*)", out)
    return {
        "p50": _ms(lat["50"]),
        "p99": _ms(lat["99"]),
        "rps": rps,
        "bad": int(non2xx.group(1)) if non2xx else 0,
        "socket_errors": errors.group(1) if errors else "",
    }


class Subscriber(threading.Thread):
    """An SSE client that notes when each photo.created event arrives."""

    def __init__(self, port: int, token: str) -> None:
        super().__init__(daemon=True)
        self.port, self.token = port, token
        self.arrivals: dict[int, float] = {}
        self.ready = threading.Event()
        self.sock: socket.socket | None = None

    def run(self) -> None:
        s = socket.create_connection(("127.0.0.1", self.port))
        self.sock = s
        s.sendall(
            (
                f"GET /api/v1/events/stream?types=photo.created HTTP/1.1\r\nHost: x\r\n"
                f"Authorization: Bearer {self.token}\r\nAccept: text/event-stream\r\n\r\n"
            ).encode()
        )
        buf = b""
        try:
            while True:
                chunk = s.recv(65536)
                if not chunk:
                    return
                now = time.perf_counter()
                buf += chunk
                if not self.ready.is_set() and b"\r\n\r\n" in buf:
                    self.ready.set()
                for m in re.finditer(rb'"photo_id": ?(\d+)', buf):
                    self.arrivals.setdefault(int(m.group(1)), now)
                buf = buf[-200:]
        except OSError:
            return


def event_delivery(port: int, token: str, camera: int, photos: list[bytes]) -> dict[str, float]:
    subs = [Subscriber(port, token) for _ in range(SUBSCRIBERS)]
    for s in subs:
        s.start()
    for s in subs:
        s.ready.wait(10)
    time.sleep(1.0)
    sent: dict[int, tuple[float, float]] = {}
    for data in photos:
        t0 = time.perf_counter()
        meta = upload(port, token, camera, data)
        sent[meta["id"]] = (t0, time.perf_counter())
        time.sleep(0.25)
    time.sleep(2.0)
    delays, after_response, missing = [], [], 0
    for s in subs:
        for pid, (t0, t1) in sent.items():
            if pid in s.arrivals:
                delays.append((s.arrivals[pid] - t0) * 1000)
                after_response.append((s.arrivals[pid] - t1) * 1000)
            else:
                missing += 1
        if s.sock:
            s.sock.close()
    delays.sort()
    return {
        "n": len(delays),
        "missing": missing,
        "p50": statistics.median(delays),
        "p99": delays[int(0.99 * (len(delays) - 1))],
        "max": delays[-1],
        "after_response_p99": sorted(after_response)[int(0.99 * (len(after_response) - 1))],
    }


def upload_throughput(port: int, token: str, camera: int, photos: list[bytes]) -> float:
    queue = list(photos)
    lock = threading.Lock()

    def worker() -> None:
        while True:
            with lock:
                if not queue:
                    return
                data = queue.pop()
            upload(port, token, camera, data)

    threads = [threading.Thread(target=worker) for _ in range(4)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return len(photos) / (time.perf_counter() - t0)


def setup(env: dict[str, str]) -> tuple[str, int]:
    flask_cli(env, "db", "upgrade")
    token = flask_cli(env, "tokens", "create", "--role", "admin", "--name", "bench")
    script = (
        "from app import create_app; from app.extensions import db; from services import catalog\n"
        "app = create_app()\n"
        "with app.app_context(), db.unit_of_work() as s:\n"
        "    site = catalog.create_site(s, name='Bench', kind='substation')\n"
        "    a = catalog.create_asset(s, site.id, name='Q', kind='disconnector')\n"
        "    c = catalog.create_camera(s, a.id, name='C1', mode='color', width=1280, height=1024)\n"
        "    print(c.id)\n"
    )
    cam = (
        subprocess.run(
            [sys.executable, "-c", script],
            cwd=ROOT,
            env=env,
            check=True,
            capture_output=True,
            text=True,
        )
        .stdout.strip()
        .splitlines()[-1]
    )
    return token.strip().splitlines()[-1], int(cam)


def main() -> None:
    if not shutil.which("wrk"):
        raise SystemExit("wrk is needed: apt-get install wrk")
    print("making photos…", flush=True)
    photos = [photo_jpeg(i) for i in range(160)]
    sizes = [len(p) for p in photos]
    results: dict[str, object] = {}
    for label, extra in (("no Redis", {}), ("Redis", {"REDIS_URL": "redis://127.0.0.1:6379/0"})):
        tmp = Path(tempfile.mkdtemp(prefix="avreg-bench-photos-"))
        env = server_env(tmp, **extra)
        token, camera = setup(env)
        with gunicorn(env, workers=2) as port:
            first = upload(port, token, camera, photos[0])
            if label == "no Redis":
                base = f"http://127.0.0.1:{port}"
                auth = {"Authorization": f"Bearer {token}"}
                print("wrk /health, latest 200, latest 304…", flush=True)
                results["health"] = wrk(f"{base}/health", {}, DURATION)
                results["latest_200"] = wrk(
                    f"{base}/api/v1/cameras/{camera}/photos/latest", auth, DURATION
                )
                results["latest_304"] = wrk(
                    f"{base}/api/v1/cameras/{camera}/photos/latest",
                    {**auth, "If-None-Match": f'"{first["sha256"]}"'},
                    DURATION,
                )
                latest = f"{base}/api/v1/cameras/{camera}/photos/latest"
                print(f"wrk paced: {CONNECTIONS} clients × {PACED_HZ} Hz…", flush=True)
                results["paced_health"] = wrk(f"{base}/health", {}, DURATION, hz=PACED_HZ)
                results["paced_200"] = wrk(latest, auth, DURATION, hz=PACED_HZ)
                results["paced_304"] = wrk(
                    latest, {**auth, "If-None-Match": f'"{first["sha256"]}"'}, DURATION, hz=PACED_HZ
                )
                print("uploads…", flush=True)
                results["uploads_per_s"] = upload_throughput(port, token, camera, photos[1:121])
            print(f"event delivery ({label})…", flush=True)
            results[f"events_{label}"] = event_delivery(
                port, token, camera, photos[121:141] if label == "no Redis" else photos[141:160]
            )
        shutil.rmtree(tmp, ignore_errors=True)

    h, l2, l3 = results["health"], results["latest_200"], results["latest_304"]
    ph, p2, p3 = results["paced_health"], results["paced_200"], results["paced_304"]
    ev0, ev1 = results["events_no Redis"], results["events_Redis"]
    ups = results["uploads_per_s"]
    mean_kb = statistics.mean(sizes) / 1024
    ok = lambda c: "met" if c else "**not met**"  # noqa: E731
    lines = [
        f"gunicorn, 2 gthread workers × 64 threads with SO_REUSEPORT, SQLite (WAL), local files; wrk -t2 -c{CONNECTIONS} "
        f"-d{DURATION}s on the same 2-core machine (the load generator shares the CPU). Photo: "
        f"1280×1024 JPEG, mean {mean_kb:.0f} kB. Paper 001 Table 3: Δt_photo 380–450 ms per image "
        "request (average of 20, one client).",
        "",
        f"**Paced: {CONNECTIONS} VR clients each polling {PACED_HZ} times a second** "
        f"({CONNECTIONS * PACED_HZ:,} requests/s offered on average, think times jittered so the "
        "clients are not in lock-step; wrk with bench/paced.lua):",
        "",
        "| request | median ms | p99 ms | requests/s served | non-2xx/3xx | paper Δt_photo |",
        "|---|---|---|---|---|---|",
        f"| `GET /health` (floor) | {ph['p50']:.2f} | {ph['p99']:.2f} | {ph['rps']:.0f} | {ph['bad']} | |",
        f"| `GET …/photos/latest` → 200 | {p2['p50']:.2f} | {p2['p99']:.2f} | {p2['rps']:.0f} | {p2['bad']} | 380–450 ms |",
        f"| `GET …/photos/latest` → 304 | {p3['p50']:.2f} | {p3['p99']:.2f} | {p3['rps']:.0f} | {p3['bad']} | |",
        "",
        f"**Saturating: {CONNECTIONS} connections, each sending as soon as it has its answer** "
        "(the server's capacity; latency here is queueing, by Little's law 50 / throughput):",
        "",
        "| request | median ms | p99 ms | requests/s | non-2xx/3xx | paper Δt_photo |",
        "|---|---|---|---|---|---|",
        f"| `GET /health` (floor) | {h['p50']:.2f} | {h['p99']:.2f} | {h['rps']:.0f} | {h['bad']} | |",
        f"| `GET …/photos/latest` → 200 | {l2['p50']:.2f} | {l2['p99']:.2f} | {l2['rps']:.0f} | {l2['bad']} | 380–450 ms |",
        f"| `GET …/photos/latest` → 304 | {l3['p50']:.2f} | {l3['p99']:.2f} | {l3['rps']:.0f} | {l3['bad']} | |",
        "",
        f"Latest-photo cost against `/health` in the same run: median ×{l2['p50'] / h['p50']:.2f} (200), "
        f"×{l3['p50'] / h['p50']:.2f} (304); requests/s ÷{h['rps'] / l2['rps']:.2f} (200), "
        f"÷{h['rps'] / l3['rps']:.2f} (304).",
        "",
        f"Uploads (distinct 1280×1024 JPEGs, 4 concurrent clients, decode + hash + fsync + row + "
        f"event): **{ups:.1f} uploads/s**.",
        "",
        f"| event delivery to {SUBSCRIBERS} SSE subscribers | deliveries | missing | median ms | p99 ms | max ms | p99 after the upload's response, ms |",
        "|---|---|---|---|---|---|---|",
        f"| without Redis (table follower, 50 ms poll) | {ev0['n']} | {ev0['missing']} | {ev0['p50']:.1f} | {ev0['p99']:.1f} | {ev0['max']:.1f} | {ev0['after_response_p99']:.1f} |",
        f"| with Redis pub/sub | {ev1['n']} | {ev1['missing']} | {ev1['p50']:.1f} | {ev1['p99']:.1f} | {ev1['max']:.1f} | {ev1['after_response_p99']:.1f} |",
        "",
        "Delays are from the start of the upload request (so they include the upload itself).",
        "",
        "| target | measured | |",
        "|---|---|---|",
        f"| latest-photo median ≤ 5 ms (paced, 50 clients) | {p2['p50']:.2f} ms (200), {p3['p50']:.2f} ms (304) | 200: {ok(p2['p50'] <= 5)}, 304: {ok(p3['p50'] <= 5)} |",
        f"| latest-photo p99 ≤ 30 ms (paced, 50 clients) | {p2['p99']:.2f} ms (200), {p3['p99']:.2f} ms (304) | 200: {ok(p2['p99'] <= 30)}, 304: {ok(p3['p99'] <= 30)} |",
        f"| ≥ 1,500 requests/s (capacity, saturating run) | {l2['rps']:.0f} (200), {l3['rps']:.0f} (304); the paced run served {p2['rps']:.0f} / {p3['rps']:.0f} of 1,600 offered | {ok(l2['rps'] >= 1500 and l3['rps'] >= 1500)} |",
        f"| saturating median ≤ 5 ms (50 connections, closed loop) | {l2['p50']:.2f} ms (200), {l3['p50']:.2f} ms (304) | {ok(l2['p50'] <= 5)}: by Little's law it would need ≥ 10,000 requests/s |",
        f"| ≥ 50 uploads/s | {ups:.1f} | {ok(ups >= 50)} |",
        f"| event delivery p99 ≤ 100 ms, from the upload's start | {ev0['p99']:.1f} ms (no Redis), {ev1['p99']:.1f} ms (Redis) | Redis: {ok(ev1['p99'] <= 100)}, no Redis: {ok(ev0['p99'] <= 100)} |",
        f"| event delivery p99 ≤ 100 ms, from the upload's response (committed) | {ev0['after_response_p99']:.1f} ms (no Redis), {ev1['after_response_p99']:.1f} ms (Redis) | Redis: {ok(ev1['after_response_p99'] <= 100)}, no Redis: {ok(ev0['after_response_p99'] <= 100)} |",
    ]
    text = "\n".join(lines)
    print(text)
    write_section("Photos and events", text, machine_description())


# ---- issue 19: the latest photo at nginx's cost -------------------------------------------

COST_S = int(os.environ.get("BENCH_COST_S", "3"))
# Paced runs (bench/paced.lua, an open schedule): counted over a steady window of PACED_S s
# that starts PACED_WARMUP_S s after the clients' first requests; the run lasts 1 s more.
PACED_S = int(os.environ.get("BENCH_PACED_S", "10"))
PACED_WARMUP_S = int(os.environ.get("BENCH_PACED_WARMUP_S", "2"))
WRK_THREADS = 2
# "Served in full" (issue 19): the server answered, within the steady window, at least this
# share of the requests the schedule made due in it — the rest can only be the requests in
# flight at the window's edges (1,600/s × a few ms) — with no error and no non-2xx/3xx;
# and no backlog: at most BACKLOG_SHARE of them went out more than BACKLOG_MS late (every
# connection busy), else a server catching up on earlier requests would pass.
SERVED_IN_FULL = 0.995
BACKLOG_MS = 10
BACKLOG_SHARE = 0.01
# The rule of the earlier runs: wrk's requests/s over the whole run ≥ 97 % of the offered
# rate (its clients waited for each answer, then thought: a slower server was offered less).
OLD_RULE_SHARE = 0.97
REPEATS = int(os.environ.get("BENCH_REPEATS", "3"))
# "photo" is app/gunicorn_worker.py's PhotoWorker (the default since issue 19's measurement)
WORKER_CLASSES = os.environ.get("BENCH_WORKER_CLASSES", "photo,gthread,sync,gevent").split(",")
WORKER_CLASS_NAMES = {"photo": "app.gunicorn_worker.PhotoWorker"}
# behind nginx: the worker classes measured there (the first is the one paced)
ACCEL_CLASSES = os.environ.get("BENCH_ACCEL_CLASSES", "photo,gthread").split(",")
TICK_S = 1 / os.sysconf("SC_CLK_TCK")
IDLE_S = float(os.environ.get("BENCH_IDLE_S", "3"))  # the idle CPU measurement

NGINX_BENCH_CONF = """
{user}
worker_processes 2;
pid {d}/nginx.pid;
error_log {d}/error.log warn;
events {{ worker_connections 1024; }}
http {{
    access_log off;
    sendfile on;
    tcp_nopush on;
    keepalive_requests 100000;
    client_body_temp_path {d}/body;
    proxy_temp_path {d}/proxy;
    fastcgi_temp_path {d}/fastcgi;
    uwsgi_temp_path {d}/uwsgi;
    scgi_temp_path {d}/scgi;
    types {{ image/jpeg jpg; }}
    # the reference: nginx serving the photo's file itself
    server {{
        listen 127.0.0.1:{static_port};
        location /photo.jpg {{
            alias {photo_file};
        }}
    }}
    # the product behind nginx: deploy/nginx/avreg-proxy.conf as deployed
    # as deploy/nginx/avreg.conf: gunicorn's unix-domain socket (or, to compare, TCP)
    upstream avreg {{
        server {upstream};
        keepalive 64;
        keepalive_timeout 4s;
        keepalive_requests 10000;
    }}
    upstream avreg_local {{
        server {upstream};
    }}
    server {{
        listen 127.0.0.1:{proxy_port};
        keepalive_requests 100000;
        set $avreg_photos {photos};
        include {snippet};
    }}
}}
"""


def _paced_env(hz: float, connections: int, *, warmup_s: float, window_s: float) -> dict[str, str]:
    """bench/paced.lua's settings: `connections` clients × `hz` (spread over wrk's threads)."""
    return {
        "WRK_HZ": str(hz),
        "WRK_CLIENTS": str(connections // WRK_THREADS),
        "WRK_WARMUP_S": str(warmup_s),
        "WRK_WINDOW_S": str(window_s),
    }


_PACED_LINE = re.compile(
    r"^paced: due (\d+) answered (\d+) late_1ms (\d+) late_10ms (\d+) lag_max_ms ([\d.]+)$",
    re.M,
)


def paced_counts(out: str, window_s: float) -> dict[str, float]:
    """bench/paced.lua's line from wrk's output: the requests due and answered in the steady
    window (and their rates), the requests sent more than 1 / 10 ms late, the largest lag."""
    m = _PACED_LINE.search(out)
    if m is None:
        raise RuntimeError(f"no paced counts from wrk (bench/paced.lua):\n{out}")
    due, answered, late1, late10 = (int(m.group(i)) for i in range(1, 5))
    return {
        "due": due,
        "answered": answered,
        "late_1ms": late1,
        "late_10ms": late10,
        "lag_max_ms": float(m.group(5)),
        "offered_rps": due / window_s,
        "served_rps": answered / window_s,
    }


def served_in_full(r: dict) -> bool:
    """Issue 19's "served in full", on the steady window: every request due was answered
    (≥ SERVED_IN_FULL of them: the rest are in flight at the edges), at most BACKLOG_SHARE
    of them sent more than BACKLOG_MS late (no backlog), no error, no non-2xx/3xx answer."""
    return (
        r["due"] > 0
        and r["answered"] >= SERVED_IN_FULL * r["due"]
        and r["late_10ms"] <= BACKLOG_SHARE * r["due"]
        and r["bad"] == 0
        and not r["errors"]
    )


def served_in_full_old_rule(r: dict, offered: float) -> bool:
    """The earlier runs' rule: wrk's requests/s ≥ 97 % of the nominal offered rate."""
    return r["rps"] >= OLD_RULE_SHARE * offered and r["bad"] == 0 and not r["errors"]


def group_cpu_s(pgid: int) -> float:
    """utime + stime (s) of every live process in process group `pgid` (a server's master
    and workers: each is started in a session of its own)."""
    total = 0
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
        except OSError:
            continue
        fields = text[text.rindex(")") + 2 :].split()
        if int(fields[2]) == pgid:  # pgrp
            total += int(fields[11]) + int(fields[12])  # utime, stime
    return total * TICK_S


def wrk_counted(url: str, headers: dict[str, str], duration: int, pgids: list[int], hz=None):
    """One wrk run with the CPU that `pgids` spent during it; retried once if wrk printed
    no latency distribution (seen on a loaded machine)."""
    for _attempt in range(2):
        before = [group_cpu_s(g) for g in pgids]
        t0 = time.perf_counter()
        run_s = duration if hz is None else PACED_WARMUP_S + duration + 1
        cmd = ["wrk", f"-t{WRK_THREADS}", f"-c{CONNECTIONS}", f"-d{run_s}s", "--latency"]
        cmd += ["--timeout", "5s"]
        env = dict(os.environ)
        if hz is not None:
            cmd += ["-s", str(ROOT / "bench" / "paced.lua")]
            env.update(_paced_env(hz, CONNECTIONS, warmup_s=PACED_WARMUP_S, window_s=duration))
        for k, v in headers.items():
            cmd += ["-H", f"{k}: {v}"]
        out = subprocess.run(
            [*cmd, url], check=True, capture_output=True, text=True, env=env
        ).stdout
        after = [group_cpu_s(g) for g in pgids]
        wall = time.perf_counter() - t0
        lat = dict(re.findall(r"^\s+(50|99)(?:\.0+)?%\s+([\d.]+(?:us|ms|s))\s*$", out, re.M))
        if "99" in lat and "50" in lat:
            break
        print(f"wrk printed no latency distribution, once more:\n{out}", flush=True)
    n = int(re.search(r"(\d+) requests in", out).group(1))
    non2xx = re.search(r"Non-2xx or 3xx responses: (\d+)", out)
    errors = re.search(r"Socket errors: (.*)", out)
    nan = float("nan")
    return {
        **(paced_counts(out, duration) if hz is not None else {}),
        "n": n,
        "rps": float(re.search(r"Requests/sec:\s+([\d.]+)", out).group(1)),
        "p50": _ms(lat["50"]) if "50" in lat else nan,
        "p99": _ms(lat["99"]) if "99" in lat else nan,
        "bad": int(non2xx.group(1)) if non2xx else 0,
        "errors": errors.group(1) if errors else "",
        "cpu_us": [(a - b) / max(n, 1) * 1e6 for a, b in zip(after, before, strict=True)],
        "wall": wall,
    }


def big_photo(target: int = 735_000) -> bytes:
    """A 1280×1024 JPEG of about `target` bytes (issue 19's 735 kB photo)."""
    rng = np.random.default_rng(19)
    y, x = np.mgrid[0:1024, 0:1280].astype(np.float32)
    base = 120 + 60 * np.sin(x / 97) * np.cos(y / 131)
    img = np.stack([base + 20, base, base - 25], axis=-1) + rng.normal(0, 20, (1024, 1280, 3))
    pixels = Image.fromarray(np.clip(img, 0, 255).astype(np.uint8))
    best = b""
    for quality in range(80, 100):
        out = io.BytesIO()
        pixels.save(out, "JPEG", quality=quality)
        if abs(out.tell() - target) < abs(len(best) - target):
            best = out.getvalue()
    return best


@contextlib.contextmanager
def started(args: list[str], env: dict[str, str], log: Path):
    with log.open("ab") as out:
        proc = subprocess.Popen(
            args, cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True
        )
    try:
        yield proc
    finally:
        kill_group(proc)


def _worker_env(wc: str) -> dict[str, str]:
    env = {"AVREG_WORKER_CLASS": WORKER_CLASS_NAMES.get(wc, wc)}
    if wc == "sync":
        env["AVREG_THREADS"] = "1"
    return env


def _wait_healthy(port: int, timeout_s: float = 120.0) -> None:
    """Until /health answers 200 through `port` (nginx answers 502 while the gunicorn behind
    it still loads the app)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
            conn.request("GET", "/health")
            if conn.getresponse().status == 200:
                conn.close()
                return
            conn.close()
        except OSError:
            pass
        if time.monotonic() > deadline:
            raise TimeoutError(f"nothing healthy behind 127.0.0.1:{port}")
        time.sleep(0.3)


def _nginx(stack, nginx_bin, tmp, name, upstream, photo_file, env):
    """nginx with the bench's configuration; `upstream` as nginx's `server` names it
    (`unix:/path` or `127.0.0.1:port`)."""
    ndir = tmp / name
    ndir.mkdir()
    static_port, proxy_port = free_port(), free_port()
    (ndir / "nginx.conf").write_text(
        NGINX_BENCH_CONF.format(
            user="user root;" if os.geteuid() == 0 else "",
            d=ndir,
            static_port=static_port,
            proxy_port=proxy_port,
            photo_file=photo_file,
            upstream=upstream,
            photos=tmp / "photos",
            snippet=ROOT / "deploy" / "nginx" / "avreg-proxy.conf",
        )
    )
    proc = stack.enter_context(
        started(
            [nginx_bin, "-p", str(ndir), "-c", str(ndir / "nginx.conf"), "-g", "daemon off;"],
            env,
            ndir / "stdout.log",
        )
    )
    wait_for_port(static_port, 10)
    wait_for_port(proxy_port, 10)
    return proc, static_port, proxy_port


def cost_main() -> None:
    if not shutil.which("wrk"):
        raise SystemExit("wrk is needed: apt-get install wrk")
    nginx_bin = shutil.which("nginx") or "/usr/sbin/nginx"
    if not Path(nginx_bin).exists():
        raise SystemExit("nginx is needed: apt-get install nginx-light")
    data = big_photo()
    tmp = Path(tempfile.mkdtemp(prefix="avreg-bench-cost-"))
    env = server_env(tmp)
    token, camera = setup(env)
    gunicorn_cmd = [sys.executable, "-m", "gunicorn", "-c", "gunicorn.conf.py", "wsgi:app"]
    runs: dict[str, list[dict]] = {}
    paced: dict[str, dict] = {}
    accel = {"AVREG_PHOTO_ACCEL_REDIRECT": "/internal-photos/", "AVREG_PROXY_HOPS": "1"}
    ac0 = ACCEL_CLASSES[0]
    with contextlib.ExitStack() as stack:
        servers = {}  # name → (port or nginx's `unix:` address, pid)
        for name, extra in [
            *((f"direct-{wc}", _worker_env(wc)) for wc in WORKER_CLASSES),
            ("flask", {"AVREG_LATEST_PHOTO_FAST_PATH": "false", "AVREG_WORKER_CLASS": "gthread"}),
            # behind nginx as deploy/ has it: over gunicorn's unix-domain socket
            *((f"accel-{wc}", {**accel, **_worker_env(wc)}) for wc in ACCEL_CLASSES),
            # and, to compare, the first class over loopback TCP (the recipe before)
            (f"accel-tcp-{ac0}", {**accel, **_worker_env(ac0)}),
        ]:
            if name.startswith("accel-") and not name.startswith("accel-tcp-"):
                address = f"unix:{tmp / (name + '.sock')}"
                bind = address
            else:
                address = free_port()
                bind = f"127.0.0.1:{address}"
            proc = stack.enter_context(
                started(
                    gunicorn_cmd,
                    {**env, **extra, "AVREG_BIND": bind, "AVREG_WORKERS": "2"},
                    tmp / f"{name}.log",
                )
            )
            servers[name] = (address, proc.pid)
        for address, _ in servers.values():
            if isinstance(address, int):
                wait_for_port(address, 90)
                wait_for_app(address)
        first_port = servers[f"direct-{WORKER_CLASSES[0]}"][0]
        photo = upload(first_port, token, camera, data)
        photo_file = tmp / "photos" / "cameras"
        photo_file = next(p for p in photo_file.rglob("*.jpg"))
        floor_port = free_port()
        floor = stack.enter_context(
            started(
                [*gunicorn_cmd[:-1], "bench._floor_app:app"],
                {
                    **env,
                    "BENCH_FLOOR_FILE": str(photo_file),
                    "AVREG_BIND": f"127.0.0.1:{floor_port}",
                    "AVREG_WORKERS": "2",
                    "AVREG_WORKER_CLASS": "gthread",
                },
                tmp / "floor.log",
            )
        )
        wait_for_port(floor_port, 60)
        nginxes = {
            name.removeprefix("accel-"): _nginx(
                stack,
                nginx_bin,
                tmp,
                f"nginx-{name.removeprefix('accel-')}",
                address if isinstance(address, str) else f"127.0.0.1:{address}",
                photo_file,
                env,
            )
            for name, (address, _) in servers.items()
            if name.startswith("accel-")
        }
        for _, _, proxy_port in nginxes.values():
            _wait_healthy(proxy_port)
        nginx, static_port, _ = nginxes[ac0]
        # nginx's own ETag for the reference's 304s
        conn = http.client.HTTPConnection("127.0.0.1", static_port, timeout=10)
        conn.request("GET", "/photo.jpg")
        r = conn.getresponse()
        assert r.read() == data, "nginx does not serve the photo's bytes"
        nginx_etag = r.getheader("ETag")
        conn.close()
        auth = {"Authorization": f"Bearer {token}"}
        etag = f'"{photo["sha256"]}"'
        latest = f"/api/v1/cameras/{camera}/photos/latest"
        targets = {
            "nginx": (f"http://127.0.0.1:{static_port}/photo.jpg", {}, nginx_etag, [nginx.pid]),
            **{
                f"direct-{wc}": (
                    f"http://127.0.0.1:{servers[f'direct-{wc}'][0]}{latest}",
                    auth,
                    etag,
                    [servers[f"direct-{wc}"][1]],
                )
                for wc in WORKER_CLASSES
            },
            "flask route": (
                f"http://127.0.0.1:{servers['flask'][0]}{latest}",
                auth,
                etag,
                [servers["flask"][1]],
            ),
            "gunicorn floor": (
                f"http://127.0.0.1:{floor_port}/",
                {},
                '"floor"',
                [floor.pid],
            ),
            **{
                f"behind nginx-{wc}": (
                    f"http://127.0.0.1:{nginxes[wc][2]}{latest}",
                    auth,
                    etag,
                    [nginxes[wc][0].pid, servers[f"accel-{wc}"][1]],
                )
                for wc in [*ACCEL_CLASSES, f"tcp-{ac0}"]
            },
        }
        # every target answers the same bytes before anything is timed
        for name, (url, headers, _, _) in targets.items():
            got = subprocess.run(
                ["curl", "-sf", *sum((["-H", f"{k}: {v}"] for k, v in headers.items()), []), url],
                capture_output=True,
                check=True,
            ).stdout
            assert got == data, f"{name} does not answer the photo's bytes"
        # What each server spends with no request at all (the app's event follower and
        # latest-photo index poll the database; nginx spends nothing), in CPU s per s
        idle_before = {name: sum(group_cpu_s(g) for g in t[3]) for name, t in targets.items()}
        time.sleep(IDLE_S)
        idle = {
            name: (sum(group_cpu_s(g) for g in t[3]) - idle_before[name]) / IDLE_S
            for name, t in targets.items()
        }
        print(f"photo {len(data) / 1000:.0f} kB; saturating runs of {COST_S} s × {REPEATS}…")
        loads = []
        for rep in range(REPEATS):
            for name, (url, headers, tag, pgids) in targets.items():
                for kind in ("200", "304"):
                    h = headers if kind == "200" else {**headers, "If-None-Match": tag}
                    res = wrk_counted(url, h, COST_S, pgids)
                    loads.append(os.getloadavg()[0])
                    runs.setdefault(f"{name}/{kind}", []).append(res)
                    print(f"  {rep} {name} {kind}: {res['rps']:.0f}/s, cpu µs {res['cpu_us']}")
        print(f"paced runs of {PACED_S} s…")
        paced_loads = []
        paced_names = ["nginx", f"direct-{WORKER_CLASSES[0]}", f"behind nginx-{ACCEL_CLASSES[0]}"]
        paced_names += [f"direct-{wc}" for wc in WORKER_CLASSES[1:2]]  # the runner-up, to compare
        for name in paced_names:
            url, headers, tag, pgids = targets[name]
            for kind in ("200", "304"):
                h = headers if kind == "200" else {**headers, "If-None-Match": tag}
                paced_loads.append(os.getloadavg()[0])
                paced[f"{name}/{kind}"] = wrk_counted(url, h, PACED_S, pgids, hz=PACED_HZ)
                print(f"  paced {name} {kind}: {paced[f'{name}/{kind}']['rps']:.0f}/s")
    shutil.rmtree(tmp, ignore_errors=True)
    write_cost_section(runs, paced, len(data), loads, paced_loads, idle)


def write_cost_section(
    runs, paced, size: int, loads: list[float], paced_loads: list[float], idle: dict[str, float]
) -> None:
    med = statistics.median

    def cpu(key: str, part: int | None = None) -> float:
        return med(sum(r["cpu_us"]) if part is None else r["cpu_us"][part] for r in runs[key])

    def marginal(key: str) -> float:
        """CPU per request above what the server spends idle over the run's wall time."""
        name = key.split("/")[0]
        return med(
            (sum(r["cpu_us"]) * r["n"] / 1e6 - idle[name] * r["wall"]) / max(r["n"], 1) * 1e6
            for r in runs[key]
        )

    ok = lambda c: "met" if c else "**not met**"  # noqa: E731
    wc0, ac0 = WORKER_CLASSES[0], ACCEL_CLASSES[0]
    first, behind = f"direct-{wc0}", f"behind nginx-{ac0}"
    label_of = lambda wc: "PhotoWorker (app/gunicorn_worker.py)" if wc == "photo" else wc  # noqa: E731
    lines = [
        f"Photo: 1280×1024 JPEG, {size / 1000:.0f} kB, one file served by all. Servers: gunicorn "
        "(2 workers; gthread and PhotoWorker's pool = 64 threads; sync = 1; gevent = 1,000 "
        "connections), SQLite, file storage; nginx 2 workers, sendfile on. "
        f"wrk -t2 -c{CONNECTIONS} on the same 2-core machine. CPU per request = (utime + stime "
        "of every process of the server over the run, from /proc) ÷ requests answered, median of "
        f"{REPEATS} interleaved {COST_S}-s saturating runs. Behind nginx = nginx + gunicorn "
        "(X-Accel-Redirect; nginx sends the file; both processes' CPU counted). Load average "
        f"(1 min) during the saturating runs: {min(loads):.1f}–{max(loads):.1f} (the machine was "
        "shared: CPU per request is robust to that, latency and req/s are not).",
        "",
        "| serving | CPU µs / 200 | × nginx | CPU µs / 304 | × nginx | saturating req/s (200 / 304) | idle CPU ms/s | above idle µs / 200, 304 |",
        "|---|---|---|---|---|---|---|---|",
    ]
    n2, n3 = cpu("nginx/200"), cpu("nginx/304")
    names = ["nginx", "gunicorn floor", "flask route", *(f"direct-{wc}" for wc in WORKER_CLASSES)]
    behind_names = [*(f"behind nginx-{wc}" for wc in ACCEL_CLASSES), f"behind nginx-tcp-{ac0}"]
    for name in [*names, *behind_names]:
        c2, c3 = cpu(f"{name}/200"), cpu(f"{name}/304")
        rps2 = med(r["rps"] for r in runs[f"{name}/200"])
        rps3 = med(r["rps"] for r in runs[f"{name}/304"])
        if name.startswith("behind nginx-tcp-"):
            wc = name.removeprefix("behind nginx-tcp-")
            label = f"server behind nginx over loopback TCP (the recipe before; nginx + gunicorn {label_of(wc)})"
        elif name.startswith("behind nginx-"):
            wc = name.removeprefix("behind nginx-")
            label = (
                f"server behind nginx over a unix socket (deploy/; nginx + gunicorn {label_of(wc)})"
            )
        elif name.startswith("direct-"):
            label = f"server direct, gunicorn {label_of(name.removeprefix('direct-'))}"
        else:
            label = {
                "nginx": "nginx, static file (reference)",
                "gunicorn floor": "gunicorn gthread floor: a WSGI app answering a constant 304 / "
                "sendfile of the file (bench/_floor_app.py)",
                "flask route": "server direct, the full Flask route (LATEST_PHOTO_FAST_PATH=false: "
                "what answered before the fast path), gthread",
            }[name]
        extra = ""
        if name.startswith("behind nginx-"):
            extra = f" (nginx {cpu(f'{name}/200', 0):.0f} + gunicorn {cpu(f'{name}/200', 1):.0f}; 304: {cpu(f'{name}/304', 0):.0f} + {cpu(f'{name}/304', 1):.0f})"
        lines.append(
            f"| {label} | {c2:.0f}{extra} | ×{c2 / n2:.2f} | {c3:.0f} | ×{c3 / n3:.2f} | {rps2:.0f} / {rps3:.0f} "
            f"| {idle[name] * 1000:.1f} | {marginal(f'{name}/200'):.0f}, {marginal(f'{name}/304'):.0f} |"
        )
    f2, f3 = cpu("gunicorn floor/200"), cpu("gunicorn floor/304")
    lines += [
        "",
        '"Idle CPU" is what the server spent per second with no request (the app\'s event '
        'follower and latest-photo index poll the database: EVENTS_POLL_INTERVAL_S); "above '
        "idle\" subtracts it over each run's wall time. The targets are judged on the full "
        "CPU per request (the first columns): on a loaded machine fewer requests share the "
        "idle cost, which inflates them.",
        "",
        f"gthread's own floor in this run (a WSGI app doing nothing but answer) is ×{f2 / n2:.2f} "
        f"nginx's CPU for a 200 and {f3:.0f} µs for a 304; the server under "
        f"{label_of(wc0)} costs {cpu(f'{first}/200'):.0f} µs (200) and {cpu(f'{first}/304'):.0f} µs "
        "(304): below the floor of gunicorn's stock worker, since its loop answers the "
        "latest photo without gunicorn's WSGI parsing, writing and thread hand-offs.",
        "",
        f"**Paced: {CONNECTIONS} clients × {PACED_HZ}/s = {CONNECTIONS * PACED_HZ:,} requests/s offered** "
        f"(bench/paced.lua, an open schedule: each request is due at a time fixed in advance, "
        f"whatever the server's latency; counted over a steady window of {PACED_S} s that starts "
        f"{PACED_WARMUP_S} s after the first requests; load average (1 min) "
        f"{min(paced_loads):.1f}–{max(paced_loads):.1f}):",
        "",
        "| serving | request | due in the window /s | answered in it /s | answered ÷ due | sent > 10 ms late | largest lag ms | served in full | wrk req/s, whole run (old rule: ≥ 97 % of 1,600) | median ms | p99 ms | non-2xx/3xx | socket errors | CPU µs / request |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for key, r in paced.items():
        name, kind = key.split("/")
        shown = name
        if name.startswith("direct-"):
            shown = f"direct, {label_of(name.removeprefix('direct-'))}"
        elif name.startswith("behind nginx-"):
            shown = f"behind nginx, {label_of(name.removeprefix('behind nginx-'))}"
        offered = CONNECTIONS * PACED_HZ
        lines.append(
            f"| {shown} | {kind} | {r['offered_rps']:.0f} | {r['served_rps']:.0f} "
            f"| {r['answered'] / max(r['due'], 1):.2%} | {r['late_10ms']} | {r['lag_max_ms']:.1f} "
            f"| {'yes' if served_in_full(r) else '**no**'} "
            f"| {r['rps']:.0f} ({'yes' if served_in_full_old_rule(r, offered) else 'no'}) "
            f"| {r['p50']:.2f} | {r['p99']:.2f} | {r['bad']} | {r['errors'] or '—'} | {sum(r['cpu_us']):.0f} |"
        )
    offered = CONNECTIONS * PACED_HZ
    full = served_in_full
    d2, d3 = paced[f"{first}/200"], paced[f"{first}/304"]
    b2, b3 = paced[f"{behind}/200"], paced[f"{behind}/304"]
    c2d, c3d = cpu(f"{first}/200"), cpu(f"{first}/304")
    c2b, c3b = cpu(f"{behind}/200"), cpu(f"{behind}/304")
    lines += [
        "",
        f'"Served in full": in the steady window the server answered ≥ {SERVED_IN_FULL:.1%} of the '
        "requests due (the rest can only be the few in flight at the window's edges), at most "
        f"{BACKLOG_SHARE:.0%} of them went out more than {BACKLOG_MS} ms late (no backlog: a "
        "request goes out late only when every connection of its wrk thread is busy), with no "
        "error and no non-2xx/3xx answer. The old rule's column is wrk's requests/s over the "
        "whole run against 97 % of 1,600: with the former paced.lua each client waited for "
        "its answer and then thought 0.5–1.5 × 31.25 ms (rounded down to whole ms), so a "
        "server was offered 50 ÷ (think + latency + wrk's timer slack) < 1,600/s, and less "
        "the slower it answered; the first requests also went out staggered.",
        "",
        f"Targets, for the default worker ({label_of(wc0)}):",
        "",
        "| target | direct | behind nginx |",
        "|---|---|---|",
        f"| server CPU per 200 ≤ 3 × nginx's | ×{c2d / n2:.2f} ({c2d:.0f} µs vs {n2:.0f}): {ok(c2d <= 3 * n2)} | ×{c2b / n2:.2f} ({c2b:.0f} µs, nginx's share included): {ok(c2b <= 3 * n2)} |",
        f"| server CPU per 304 ≤ 150 µs | {c3d:.0f} µs (×{c3d / n3:.1f} nginx's): {ok(c3d <= 150)} | {c3b:.0f} µs (×{c3b / n3:.1f}; nginx {cpu(f'{behind}/304', 0):.0f} + gunicorn {cpu(f'{behind}/304', 1):.0f}; over TCP {cpu(f'behind nginx-tcp-{ac0}/304'):.0f}): {ok(c3b <= 150)} |",
        f"| paced 1,600/s served in full (answered ÷ due in the steady window ≥ {SERVED_IN_FULL:.1%}, ≤ {BACKLOG_SHARE:.0%} sent > {BACKLOG_MS} ms late, no errors) "
        f"| {d2['answered'] / max(d2['due'], 1):.2%} (200), {d3['answered'] / max(d3['due'], 1):.2%} (304): {ok(full(d2) and full(d3))} "
        f"| {b2['answered'] / max(b2['due'], 1):.2%}, {b3['answered'] / max(b3['due'], 1):.2%}: {ok(full(b2) and full(b3))} |",
        f"| (old rule: wrk req/s ≥ 97 % of 1,600) | {d2['rps']:.0f}, {d3['rps']:.0f}: {ok(served_in_full_old_rule(d2, offered) and served_in_full_old_rule(d3, offered))} "
        f"| {b2['rps']:.0f}, {b3['rps']:.0f}: {ok(served_in_full_old_rule(b2, offered) and served_in_full_old_rule(b3, offered))} |",
        f"| paced p99 ≤ 20 ms (200) | {d2['p99']:.2f} ms: {ok(d2['p99'] <= 20)} | {b2['p99']:.2f} ms: {ok(b2['p99'] <= 20)} |",
        f"| paced p99 ≤ 10 ms (304) | {d3['p99']:.2f} ms: {ok(d3['p99'] <= 10)} | {b3['p99']:.2f} ms: {ok(b3['p99'] <= 10)} |",
    ]
    text = "\n".join(lines)
    print(text)
    title = "Latest photo against nginx (issue 19)"
    notes = kept_notes(title)
    write_section(title, text + ("\n\n" + notes if notes else ""), machine_description())


def kept_notes(title: str) -> str:
    """The hand-written notes of the section (from its first line starting "Notes"), kept
    when the bench rewrites the tables above them."""
    from bench._results import RESULTS

    if not RESULTS.exists():
        return ""
    m = re.search(rf"^## {re.escape(title)}\n(.*?)(?=^## |\Z)", RESULTS.read_text(), re.M | re.S)
    if m is None:
        return ""
    at = re.search(r"^Notes\b", m.group(1), re.M)
    return m.group(1)[at.start() :].strip() if at else ""


def _exit_on_signal(signum: int, _frame: object) -> None:
    """SIGTERM/SIGHUP unwind like Ctrl-C: the ExitStacks stop every server and nginx they
    started (each runs in a session of its own, so nothing else would)."""
    raise SystemExit(128 + signum)


if __name__ == "__main__":
    signal.signal(signal.SIGTERM, _exit_on_signal)
    signal.signal(signal.SIGHUP, _exit_on_signal)
    if sys.argv[1:] == ["nginx"]:
        cost_main()
    else:
        main()
