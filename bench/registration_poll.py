"""VR clients polling `GET /cameras/{id}/registration` as they poll the latest photo
(issue 13 item 5: 286 requests/s before, against 1,835 for the latest photo; target
≥ 1,500 requests/s and p99 ≤ 30 ms at the photo bench's paced load).

Starts gunicorn (2 gthread workers, SQLite) on loopback with a calibrated 32-keypoint camera
and a photo, then measures with wrk, in one run: `/health` (the floor), the latest photo,
the registration (200, and 304 on If-None-Match) — saturating with 40 connections and
paced like bench/photos.py (50 clients × 32 Hz) — and, for comparison, the registration
through Flask alone (REGISTRATION_FAST_PATH off, the presentation cache still on).
Writes the "Registration polling" section of bench/RESULTS.md. BENCH_DURATION (s) per run.
"""

from __future__ import annotations

import http.client
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench._results import machine_description, write_section  # noqa: E402
from bench.photos import PACED_HZ, photo_jpeg, upload, wrk  # noqa: E402
from tests.support.scenes import disconnector_scene  # noqa: E402
from tests.support.servers import flask_cli, gunicorn, server_env  # noqa: E402

DURATION = int(os.environ.get("BENCH_DURATION", "10"))
SATURATING = 40  # the wrk run
PACED_CLIENTS = 50


def call(port: int, token: str, method: str, path: str, body: object) -> dict:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    try:
        conn.request(
            method,
            "/api/v1" + path,
            body=json.dumps(body),
            headers={"Authorization": f"Bearer {token}", "Content-Type": "application/json"},
        )
        r = conn.getresponse()
        payload = json.loads(r.read() or b"{}")
        if r.status >= 300:
            raise RuntimeError(f"{method} {path}: {r.status} {payload}")
        return payload
    finally:
        conn.close()


def calibrated_camera(port: int, token: str) -> tuple[int, str, int]:
    scene = disconnector_scene(seed=32, n=32, width=1280, height=1024, focal_scale=1.8)
    site = call(port, token, "POST", "/sites", {"name": "Bench", "kind": "substation"})
    asset = call(port, token, "POST", f"/sites/{site['id']}/assets", {"name": "Q", "kind": "d"})
    model = [
        {"name": n, "x": float(p[0]), "y": float(p[1]), "z": float(p[2])}
        for n, p in zip(scene.names, scene.points_world, strict=True)
    ]
    call(port, token, "PUT", f"/assets/{asset['id']}/model-keypoints", model)
    cam = call(
        port,
        token,
        "POST",
        f"/assets/{asset['id']}/cameras",
        {"name": "C", "mode": "color", "width": scene.width, "height": scene.height},
    )
    kps = [
        {"name": n, "x": float(q[0]), "y": float(q[1])}
        for n, q in zip(scene.names, scene.points_image, strict=True)
    ]
    call(port, token, "PUT", f"/cameras/{cam['id']}/keypoints", kps)
    call(port, token, "POST", f"/cameras/{cam['id']}/calibrate", {})
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    conn.request(
        "GET",
        f"/api/v1/cameras/{cam['id']}/registration",
        headers={"Authorization": f"Bearer {token}"},
    )
    r = conn.getresponse()
    size = len(r.read())
    etag = r.getheader("ETag")
    conn.close()
    return int(cam["id"]), str(etag), size


def load() -> str:
    return "/".join(Path("/proc/loadavg").read_text().split()[:3])


def lscpu() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return "lscpu unavailable"
    keep = ("Model name", "CPU(s)", "Thread(s) per core", "Hypervisor vendor")
    fields = dict(line.split(":", 1) for line in out.splitlines() if ":" in line)
    return "lscpu: " + ", ".join(f"{k} {fields[k].strip()}" for k in keep if k in fields)


def warm(port: int, token: str, path: str, n: int = 40) -> None:
    """Until every worker has imported the app and answered (gunicorn's master listens
    before its workers are ready; a wrk run must not start into that)."""
    for _ in range(n):
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
        conn.request("GET", path, headers={"Authorization": f"Bearer {token}"})
        r = conn.getresponse()
        r.read()
        conn.close()
        if r.status != 200:
            raise RuntimeError(f"warm-up: {path} answered {r.status}")


def main() -> None:
    if not shutil.which("wrk"):
        raise SystemExit("wrk is needed: apt-get install wrk")
    tmp = Path(tempfile.mkdtemp(prefix="avreg-bench-regpoll-"))
    env = server_env(tmp)
    flask_cli(env, "db", "upgrade")
    token = flask_cli(env, "tokens", "create", "--role", "admin", "--name", "b").split()[-1]
    rows: dict[str, dict[str, float]] = {}
    loads = [load()]
    with gunicorn(env, workers=2) as port:
        camera, etag, size = calibrated_camera(port, token)
        upload(port, token, camera, photo_jpeg(0))
        warm(port, token, f"/api/v1/cameras/{camera}/registration")
        warm(port, token, f"/api/v1/cameras/{camera}/photos/latest")
        base = f"http://127.0.0.1:{port}"
        auth = {"Authorization": f"Bearer {token}"}
        reg = f"{base}/api/v1/cameras/{camera}/registration"
        photo = f"{base}/api/v1/cameras/{camera}/photos/latest"
        targets = [
            ("`GET /health` (floor)", f"{base}/health", {}),
            ("`GET …/photos/latest` → 200", photo, auth),
            ("`GET …/registration` → 200", reg, auth),
            ("`GET …/registration` → 304", reg, {**auth, "If-None-Match": etag}),
        ]
        for label, url, headers in targets:
            print(f"saturating {label}…", flush=True)
            rows[f"sat {label}"] = wrk(url, headers, DURATION, connections=SATURATING)
        for label, url, headers in targets:
            print(f"paced {label}…", flush=True)
            rows[f"paced {label}"] = wrk(
                url, headers, DURATION, hz=PACED_HZ, connections=PACED_CLIENTS
            )
        loads.append(load())
    env_flask = {**env, "AVREG_REGISTRATION_FAST_PATH": "false"}
    with gunicorn(env_flask, workers=2) as port:
        reg = f"http://127.0.0.1:{port}/api/v1/cameras/{camera}/registration"
        warm(port, token, f"/api/v1/cameras/{camera}/registration")
        print("saturating registration through Flask alone…", flush=True)
        rows["flask 200"] = wrk(reg, auth, DURATION, connections=SATURATING)
        rows["flask 304"] = wrk(
            reg, {**auth, "If-None-Match": etag}, DURATION, connections=SATURATING
        )
        loads.append(load())
    shutil.rmtree(tmp, ignore_errors=True)

    def row(label: str, r: dict[str, float]) -> str:
        return f"| {label} | {r['p50']:.2f} | {r['p99']:.2f} | {r['rps']:.0f} | {r['bad']} |"

    head = ["| request | median ms | p99 ms | requests/s | non-2xx/3xx |", "|---|---|---|---|---|"]
    sat_reg = rows["sat `GET …/registration` → 200"]
    paced_reg = rows["paced `GET …/registration` → 200"]
    paced_304 = rows["paced `GET …/registration` → 304"]
    ok = lambda c: "met" if c else "**not met**"  # noqa: E731
    lines = [
        "gunicorn, 2 gthread workers × 64 threads with SO_REUSEPORT, SQLite (WAL); a camera "
        f"calibrated from 32 keypoints, answers in the Unity frame ({size:,} bytes of JSON); "
        f"{lscpu()}; wrk on the "
        f"same 2-core machine, {DURATION} s per line, all lines from one run. Load averages "
        f"(1/5/15 min) at the start, after the fast-path runs and at the end: "
        f"{' → '.join(loads)} (2 cores: above 2 the CPU is oversubscribed; wrk and gunicorn "
        "share them, and BENCH_NOTE says what else ran). " + os.environ.get("BENCH_NOTE", ""),
        "",
        f"**Saturating, {SATURATING} connections** (the issue's measurement: 286 requests/s "
        "for the registration before this change, 1,835 for the latest photo):",
        "",
        *head,
        *(row(label, rows[f"sat {label}"]) for label, _, _ in targets),
        row("`GET …/registration` → 200, Flask alone (no fast path)", rows["flask 200"]),
        row("`GET …/registration` → 304, Flask alone (no fast path)", rows["flask 304"]),
        "",
        f"**Paced: {PACED_CLIENTS} clients × {PACED_HZ} Hz** "
        f"({PACED_CLIENTS * PACED_HZ:,} requests/s offered; bench/paced.lua, as bench/photos.py):",
        "",
        *head,
        *(row(label, rows[f"paced {label}"]) for label, _, _ in targets),
        "",
        "| target | measured | |",
        "|---|---|---|",
        f"| ≥ 1,500 requests/s (saturating, 40 connections) | {sat_reg['rps']:.0f} (200) | "
        f"{ok(sat_reg['rps'] >= 1500)} |",
        f"| p99 ≤ 30 ms at the paced load | {paced_reg['p99']:.2f} ms (200), "
        f"{paced_304['p99']:.2f} ms (304) | {ok(paced_reg['p99'] <= 30)} / "
        f"{ok(paced_304['p99'] <= 30)} |",
    ]
    text = "\n".join(lines)
    print(text)
    write_section("Registration polling", text, machine_description())


if __name__ == "__main__":
    main()
