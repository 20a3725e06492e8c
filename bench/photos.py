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
"""

from __future__ import annotations

import http.client
import io
import json
import os
import re
import shutil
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
from tests.support.servers import flask_cli, gunicorn, server_env  # noqa: E402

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
        env["WRK_HZ"] = str(hz)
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


if __name__ == "__main__":
    main()
