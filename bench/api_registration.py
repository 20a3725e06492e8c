"""POST /calibrate round trip through gunicorn on loopback (target ≤ 20 ms median), beside
paper 001 Table 2's Δt_calib (≈ 1.0–1.1 s, client to server on one machine).

Starts its own gunicorn (2 gthread workers) on a free 127.0.0.1 port with a fresh SQLite
database, builds a 32-keypoint scene through the API, and times calibrations with a
keep-alive HTTP client. Writes the "Registration API" section of bench/RESULTS.md.
"""

from __future__ import annotations

import http.client
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench._results import machine_description, write_section  # noqa: E402
from tests.support.scenes import disconnector_scene  # noqa: E402

REPEATS = int(os.environ.get("BENCH_REPEATS", "200"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Client:
    def __init__(self, port: int, token: str) -> None:
        self.conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
        self.headers = {"Authorization": f"Bearer {token}", "Content-Type": "application/json"}

    def call(self, method: str, path: str, body: object | None = None) -> tuple[int, dict]:
        data = None if body is None else json.dumps(body)
        self.conn.request(method, "/api/v1" + path, body=data, headers=self.headers)
        r = self.conn.getresponse()
        payload = r.read()
        return r.status, json.loads(payload) if payload else {}


def main() -> None:
    tmp = Path(tempfile.mkdtemp(prefix="avreg-bench-"))
    env = {
        **os.environ,
        "AVREG_INSTANCE_PATH": str(tmp),
        "SECRET_KEY": "bench-only-secret",
        "DATABASE_URL": f"sqlite:///{tmp / 'bench.sqlite3'}",
        "AVREG_LOG_LEVEL": "WARNING",
    }
    flask = [sys.executable, "-m", "flask", "--app", "wsgi"]
    subprocess.run([*flask, "db", "upgrade"], cwd=ROOT, env=env, check=True, capture_output=True)
    out = subprocess.run(
        [*flask, "tokens", "create", "--role", "operator", "--name", "bench"],
        cwd=ROOT,
        env=env,
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    token = out.strip().splitlines()[-1]
    port = _free_port()
    server = subprocess.Popen(
        [sys.executable, "-m", "gunicorn", "-c", "gunicorn.conf.py", "wsgi:app"],
        cwd=ROOT,
        env={**env, "AVREG_BIND": f"127.0.0.1:{port}", "AVREG_WORKERS": "2"},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        for _ in range(100):
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                break
            except OSError:
                time.sleep(0.1)
        client = Client(port, token)
        rows = []
        for label, n, method in [
            ("32 keypoints", 32, "auto"),
            ("32 keypoints", 32, "ternary"),
            ("1,000 keypoints", 1000, "auto"),
        ]:
            scene = disconnector_scene(seed=n, n=n, width=1280, height=1024, focal_scale=1.8)
            _, site = client.call(
                "POST", "/sites", {"name": f"bench {label} {method}", "kind": "substation"}
            )
            _, asset = client.call(
                "POST", f"/sites/{site['id']}/assets", {"name": "Q", "kind": "d"}
            )
            client.call(
                "PUT",
                f"/assets/{asset['id']}/model-keypoints",
                [
                    {"name": nm, "x": float(p[0]), "y": float(p[1]), "z": float(p[2])}
                    for nm, p in zip(scene.names, scene.points_world, strict=True)
                ],
            )
            _, cam = client.call(
                "POST",
                f"/assets/{asset['id']}/cameras",
                {"name": "C", "mode": "color", "width": scene.width, "height": scene.height},
            )
            client.call(
                "PUT",
                f"/cameras/{cam['id']}/keypoints",
                [
                    {"name": nm, "x": float(q[0]), "y": float(q[1])}
                    for nm, q in zip(scene.names, scene.points_image, strict=True)
                ],
            )
            repeats = REPEATS if method == "auto" else max(20, REPEATS // 10)
            times, solve = [], []
            for i in range(repeats + 5):
                t0 = time.perf_counter()
                status, reg = client.call(
                    "POST", f"/cameras/{cam['id']}/calibrate", {"method": method}
                )
                dt = (time.perf_counter() - t0) * 1000
                if status != 201:
                    raise SystemExit(f"calibrate failed: {status} {reg}")
                if i >= 5:  # warm-up
                    times.append(dt)
                    solve.append(reg["elapsed_ms"])
            times.sort()
            rows.append(
                (
                    label,
                    method,
                    repeats,
                    statistics.median(times),
                    times[int(0.99 * (len(times) - 1))],
                    statistics.median(solve),
                )
            )
    finally:
        server.terminate()
        server.wait(10)

    lines = [
        "Round trip of `POST /cameras/{id}/calibrate` from a keep-alive HTTP client to gunicorn "
        "(2 gthread workers, SQLite) on loopback: validation, solve, overlay, storage, the "
        "Unity-frame answer. Paper 001 Table 2 measured Δt_calib ≈ 0.97–1.12 s for 30–32 "
        "keypoints (ternary search, Core i5-7400).",
        "",
        "| input | method | calls | median ms | p99 ms | solve ms (median `elapsed_ms`) "
        "| paper Δt_calib |",
        "|---|---|---|---|---|---|---|",
    ]
    for label, method, n, med, p99, sol in rows:
        lines.append(
            f"| {label} | {method} | {n} | {med:.2f} | {p99:.2f} | {sol:.3f} | 968–1,119 ms |"
        )
    target = rows[0][3]
    lines += [
        "",
        f"Target: median ≤ 20 ms for 32 keypoints (auto): **{target:.2f} ms — "
        f"{'met' if target <= 20 else 'NOT met'}**.",
    ]
    text = "\n".join(lines)
    print(text)
    write_section("Registration API", text, machine_description())


if __name__ == "__main__":
    main()
