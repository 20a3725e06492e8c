"""The Unity package's C# client (clients/unity) under Mono against the demo site, beside the
issue's targets (issue 18 §1):

- Unity's camera model (C#, `UnityCameraModel`: SetPositionAndRotation, vertical fieldOfView,
  lensShift, WorldToScreenPoint) on every registered demo camera's model keypoints, against
  the server's reprojection and against "reported residual + 0.01 px";
- an SSE stream followed through BENCH_CYCLES client-side drops, 3 events published while it is
  away each time and 1 live after: events missed, duplicated, out of order (target 0), and the
  time from the last publish to the replay's arrival;
- the latest photo: a full download against a 304 revalidation (ETag) by the same client.

The server is the app on werkzeug's threaded server in this process over SQLite (the test's
set-up, tests/support/unity_package.py), not gunicorn: the wall times are the client's and
this set-up's, on a shared machine. Needs Debian's mono-mcs (`make mono`). Writes the
"Unity package (C# client under Mono)" section of bench/RESULTS.md.
"""

from __future__ import annotations

import os
import re
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench._results import machine_description, write_section  # noqa: E402
from tests.support import unity_package  # noqa: E402

CYCLES = int(os.environ.get("BENCH_CYCLES", "20"))
PHOTOS = int(os.environ.get("BENCH_PHOTOS", "50"))
SLACK_PX = 0.01


def _load() -> str:
    return ", ".join(f"{x:.2f}" for x in os.getloadavg())


def main() -> None:
    with tempfile.TemporaryDirectory(
        prefix="avreg-unity-bench-", ignore_cleanup_errors=True
    ) as tmp:
        tmpdir = Path(tmp)
        (tmpdir / "build").mkdir()
        paths = unity_package.build(tmpdir / "build")
        load_before = _load()
        with unity_package.demo_server(tmpdir) as server:
            args = server.client_args()[:6]  # base URL and the two tokens
            r = unity_package.run_mono(
                paths["tests"],
                "bench",
                *args,
                "--cycles",
                str(CYCLES),
                "--photos",
                str(PHOTOS),
                timeout=900,
            )
        load_after = _load()
    if r.returncode != 0:
        sys.exit(f"the C# bench failed:\n{r.stdout}\n{r.stderr}")
    b = {k: float(v) for k, v in re.findall(r"^BENCH (\S+) (\S+)$", r.stdout, flags=re.M)}

    def met(ok: bool) -> str:
        return "met" if ok else "NOT met"

    over = b["projection.max_over_residual_px"]
    sse_ok = b["sse.missed"] == 0 and b["sse.duplicated"] == 0 and b["sse.in_order"] == 1
    rows = [
        "| measure | n | result | target / reference |",
        "|---|---|---|---|",
        f"| Unity camera model (C#) vs the server's reprojection | "
        f"{b['projection.points']:.0f} keypoints, {b['projection.cameras']:.0f} cameras "
        f"({b['projection.shifted']:.0f} with a lens shift) | "
        f"max {b['projection.max_vs_reprojected_px']:.2e} px | — |",
        f"| Unity projection − observed keypoint, minus its reported residual | "
        f"{b['projection.points']:.0f} | max {over:.2e} px (largest residual "
        f"{b['projection.max_residual_px']:.3f} px) | ≤ {SLACK_PX} px ({met(over <= SLACK_PX)}) |",
        f"| SSE through client-side drops, Last-Event-ID resume | "
        f"{b['sse.cycles']:.0f} drops, {b['sse.connections']:.0f} connections, "
        f"{b['sse.expected']:.0f} events | {b['sse.received']:.0f} received, "
        f"{b['sse.missed']:.0f} missed, {b['sse.duplicated']:.0f} duplicated, "
        f"{'in order' if b['sse.in_order'] == 1 else 'OUT OF ORDER'} | "
        f"0 missed, 0 duplicated ({met(sse_ok)}) |",
        f"| last publish while away → its replay delivered (wall) | {b['sse.cycles']:.0f} | "
        f"p50 {b['sse.replay_p50_ms']:.1f} ms, max {b['sse.replay_max_ms']:.1f} ms | — |",
        f"| latest photo, 304 revalidation (wall) | {b['photo.rounds']:.0f} | "
        f"p50 {b['photo.304_p50_ms']:.1f} ms, p95 {b['photo.304_p95_ms']:.1f} ms, 0 bytes | "
        f"reference: the full download below |",
        f"| latest photo, full download (wall) | {b['photo.rounds']:.0f} | "
        f"p50 {b['photo.full_p50_ms']:.1f} ms, p95 {b['photo.full_p95_ms']:.1f} ms, "
        f"{b['photo.bytes'] / 1024:.0f} KiB | — |",
    ]
    table = "\n".join(rows)
    print(table)
    body = (
        f"`make mono && .venv/bin/python bench/unity_client.py` (BENCH_CYCLES={CYCLES}, "
        f"BENCH_PHOTOS={PHOTOS}). The package's C# core compiled with `mcs -langversion:7`, run "
        "by `mono`, against the demo site (one camera given an off-centre principal point) on "
        "werkzeug's threaded server in the bench's process over SQLite, not gunicorn. Load "
        f"average {load_before} before, {load_after} after (wall times on a shared machine).\n\n"
        + table
    )
    write_section("Unity package (C# client under Mono)", body, machine_description())


if __name__ == "__main__":
    main()
