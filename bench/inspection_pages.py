"""What the issue 15 pages cost the server: the API answers they read, on the demo's tunnel
(300,000 points, processed as `flask --app wsgi demo` does) and a corridor trajectory frame.

References measured in the same run: `GET /point-clouds/{id}` (the JSON every cloud page
reads anyway) and `GET …/unrolled.png` (the server's own deviation image, which the page
would otherwise show) for the preview; `view=render` (the stored render, decoded and
re-encoded) for `view=render_corrected` (the render reprojected through the corrected pose).
The issue sets no number to meet: the table is for scale. Wall times are medians over
repeats and depend on the load average printed beside them; CPU times (process_time) less so.

Writes the "Inspection pages (issue 15)" section of bench/RESULTS.md.
"""

from __future__ import annotations

import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench._results import machine_description, write_section  # noqa: E402


def _measure(client, url, headers, repeats):
    walls, cpus, size = [], [], 0
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        r = client.get(url, headers=headers)
        data = r.get_data()
        walls.append((time.perf_counter() - t0) * 1000)
        cpus.append((time.process_time() - c0) * 1000)
        r.close()
        if r.status_code != 200:
            raise SystemExit(f"{url}: {r.status_code} {data[:200]!r}")
        size = len(data)
    return statistics.median(walls), statistics.median(cpus), size


def main() -> None:
    from app.extensions import db, storage
    from models.base import Base
    from services.auth import create_token
    from services.demo.tunnel import load_tunnel_site
    from tests.api.test_trajectories import _zip
    from tests.conftest import _make_app

    tmp = Path(tempfile.mkdtemp(prefix="bench-pages-"))
    app = _make_app(tmp, f"sqlite:///{tmp / 'bench.sqlite3'}")
    Base.metadata.create_all(db.engine(app))
    with app.app_context(), db.unit_of_work() as session:
        load_tunnel_site(session, storage())
        _, token = create_token(session, name="bench", role="operator")
    headers = {"Authorization": f"Bearer {token}"}
    client = app.test_client()
    clouds = client.get("/api/v1/sites/1/point-clouds", headers=headers).get_json()["items"]
    pc = clouds[0]
    r = client.post(
        "/api/v1/trajectories",
        headers=headers,
        data={"file": (__import__("io").BytesIO(_zip(1)), "walk.zip")},
        content_type="multipart/form-data",
    )
    traj = r.get_json()["id"]
    n = int(os.environ.get("BENCH_REPEATS", "5"))
    base = f"/api/v1/point-clouds/{pc['id']}"
    rows = [
        ("reference: cloud JSON", f"{base}", n),
        ("reference: unrolled.png (deviation)", f"{base}/unrolled.png?layer=deviation", n),
        ("preview, 20,000 points", f"{base}/preview?max_points=20000", n),
        ("preview, 50,000 points (the cloud page)", f"{base}/preview?max_points=50000", n),
        ("preview, 200,000 points (the limit)", f"{base}/preview?max_points=200000", max(2, n // 2)),
        ("surface-point", f"{base}/surface-point?chainage_m=87&angle_deg=60", n * 10),
        ("reference: frame render (PNG)", f"/api/v1/trajectories/{traj}/frames/0.png?view=render", n),
        ("frame render at the corrected pose", f"/api/v1/trajectories/{traj}/frames/0.png?view=render_corrected", n),
    ]  # fmt: skip
    lines = [
        "| request | median wall, ms | median CPU, ms | answer bytes |",
        "|---|---:|---:|---:|",
    ]
    load = []
    for name, url, repeats in rows:
        wall, cpu, size = _measure(client, url, headers, repeats)
        load.append(os.getloadavg()[0])
        lines.append(f"| {name} | {wall:,.1f} | {cpu:,.1f} | {size:,} |")
    db.dispose(app)
    body = (
        f"`bench/inspection_pages.py`: the demo tunnel ({pc['n_points']:,} points, "
        f"{pc['n_used']:,} used), Flask test client, SQLite, {n} repeats (surface-point "
        f"{n * 10}). Load average (1 min) during the run: {min(load):.1f}–{max(load):.1f}.\n"
        "No target: issue 15 sets none for these; the references are what a page reads "
        "without the new endpoints.\n\n" + "\n".join(lines)
    )
    print(body)
    write_section("Inspection pages (issue 15)", body, machine_description())


if __name__ == "__main__":
    main()
