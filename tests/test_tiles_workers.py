"""Issue 17 §2: two real workers (`flask --app wsgi worker`) on the real Redis share one
cloud's chainage tiles; one is killed (SIGKILL) in the middle of a tile, its lease runs out,
the other takes the tile again, and the merged result equals a one-process run of the same
pipeline (`streaming.process_file`)."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
import urllib.request
import uuid
from pathlib import Path

import pytest

from services.inspection import point_clouds, streaming
from services.inspection.synthetic import write_tunnel_las
from tests.support.multipart import multipart
from tests.support.servers import ROOT, create_token, gunicorn, migrate, server_env

# serial: asserts wall-clock bounds (latency, kill/restart timing); make test runs it alone
pytestmark = pytest.mark.serial

REDIS_URL = os.environ.get("AVREG_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")
FAST = {
    "AVREG_JOB_LEASE_S": "3",
    "AVREG_JOB_HEARTBEAT_S": "0.5",
    "AVREG_JOB_REAP_S": "0.5",
}


def _redis_up() -> bool:
    try:
        import redis

        redis.Redis.from_url(REDIS_URL, socket_connect_timeout=1).ping()
        return True
    except Exception:  # noqa: BLE001
        return False


def _worker(env: dict[str, str], log: Path) -> subprocess.Popen[bytes]:
    with log.open("ab") as err:
        return subprocess.Popen(
            [sys.executable, "-m", "flask", "--app", "wsgi", "worker", "--threads", "1"],
            cwd=ROOT,
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=err,
        )


def _tile_jobs(
    db: Path, kind: str = "point_cloud.tile"
) -> list[tuple[int, str, str | None, int, str | None]]:
    with sqlite3.connect(db, timeout=10) as con:
        return con.execute(
            "SELECT id, status, lease_owner, attempts, result FROM jobs WHERE kind = ? ORDER BY id",
            (kind,),
        ).fetchall()


@pytest.mark.skipif(not _redis_up(), reason="no Redis on 127.0.0.1:6379")
def test_two_workers_share_the_tiles_and_a_killed_one_is_replaced(tmp_path: Path):
    cloud = tmp_path / "tunnel.laz"
    write_tunnel_las(cloud, 600_000, seed=9)
    form = {
        "pipeline": "tiles",
        "tile_length_m": "30",
        "min_confidence": "2",
        "range_points": "100000",  # 6 range jobs: the per-point work is shared too
        "export_format": "laz",
    }
    params = point_clouds.check_params(
        {
            "pipeline": "tiles",
            "tile_length_m": 30.0,
            "min_confidence": 2.0,
            "range_points": 100_000,
            "export_format": "laz",
        }
    )
    reference = streaming.process_file(
        cloud, params, tmp_path / "ref", export_path=tmp_path / "ref.laz", compress=True
    )
    assert len(reference["plan"]["ranges"]) == 6
    env = server_env(
        tmp_path,
        JOBS_URL=REDIS_URL,
        AVREG_JOBS_QUEUE=f"avreg-t17-tiles-{uuid.uuid4().hex[:10]}",
        **FAST,
    )
    migrate(env)
    token = create_token(env, role="admin", name="t")
    db = tmp_path / "server.sqlite3"
    procs: list[subprocess.Popen[bytes]] = []
    try:
        with gunicorn(env, workers=1) as port:

            def call(method: str, path: str, body: bytes | None = None, ctype: str = "") -> dict:
                req = urllib.request.Request(
                    f"http://127.0.0.1:{port}/api/v1{path}",
                    method=method,
                    data=body,
                    headers={
                        "Authorization": f"Bearer {token}",
                        **({"Content-Type": ctype} if ctype else {}),
                    },
                )
                with urllib.request.urlopen(req, timeout=30) as r:
                    return json.loads(r.read())

            site = call(
                "POST",
                "/sites",
                json.dumps({"name": "T", "kind": "tunnel"}).encode(),
                "application/json",
            )
            body, ctype = multipart([("file", (cloud.read_bytes(), "t.laz")), *form.items()])
            pc = call("POST", f"/sites/{site['id']}/point-clouds", body, ctype)["point_cloud"]
            a = _worker(env, tmp_path / "worker-a.log")
            b = _worker(env, tmp_path / "worker-b.log")
            procs += [a, b]
            # kill A in the middle of a tile, once it has finished at least one
            deadline = time.monotonic() + 300  # the machine is shared: generous
            killed = None
            while killed is None and time.monotonic() < deadline:
                rows = _tile_jobs(db)
                done_by_a = [
                    r for r in rows if r[1] == "done" and json.loads(r[4])["worker_pid"] == a.pid
                ]
                running_a = [r for r in rows if r[1] == "running" and f":{a.pid}:" in (r[2] or "")]
                if done_by_a and running_a:
                    a.send_signal(signal.SIGKILL)
                    a.wait(10)
                    killed = running_a[0][0]
                elif rows and all(r[1] == "done" for r in rows):
                    break
                time.sleep(0.01)
            assert killed is not None, f"worker A never ran a second tile: {_tile_jobs(db)}"
            while time.monotonic() < deadline:
                got = call("GET", f"/point-clouds/{pc['id']}")
                if got["status"] in ("done", "failed"):
                    break
                time.sleep(0.2)
            if got["status"] == "done":
                req = urllib.request.Request(
                    f"http://127.0.0.1:{port}{got['export_url']}",
                    headers={"Authorization": f"Bearer {token}"},
                )
                with urllib.request.urlopen(req, timeout=60) as r:
                    (tmp_path / "got.laz").write_bytes(r.read())
        assert got["status"] == "done", got
        assert got["ranges"] == {"total": 6, "done": 6}
        # both workers did per-point work (deviation, export part, tile records) of ranges
        range_pids = {json.loads(r[4])["worker_pid"] for r in _tile_jobs(db, "point_cloud.range")}
        assert range_pids == {a.pid, b.pid}
        # the export joined from the ranges' parts is the one process's export, point for point
        import laspy
        import numpy as np

        assert got["export_url"].endswith("/export.laz")
        mine, ref = laspy.read(tmp_path / "got.laz"), laspy.read(tmp_path / "ref.laz")
        assert len(mine.points) == len(ref.points) == 600_000
        for dim in ("X", "Y", "Z", "red", "deviation_mm", "chainage_m", "angle_deg"):
            assert np.array_equal(np.asarray(mine[dim]), np.asarray(ref[dim])), dim
        rows = _tile_jobs(db)
        pids = {json.loads(r[4])["worker_pid"] for r in rows}
        assert pids == {a.pid, b.pid}  # both took tiles
        again = next(r for r in rows if r[0] == killed)
        assert again[1] == "done" and again[3] == 2  # run again after A's lease ran out
        assert json.loads(again[4])["worker_pid"] == b.pid
        assert got["tiles"] == {
            "total": reference["plan"]["n_tiles"],
            "done": reference["plan"]["n_tiles"],
        }
        # the same result as one process running the same pipeline
        assert got["fit"]["radius"] == pytest.approx(reference["summary"]["radius"], abs=1e-9)
        assert got["fit"]["rms_mm"] == pytest.approx(reference["summary"]["rms_mm"], abs=1e-9)
        assert len(got["defects"]) == len(reference["defects"]) >= 2
        for x, y in zip(got["defects"], reference["defects"], strict=True):
            for key in ("chainage_m", "angle_deg", "length_m", "width_deg", "area_m2", "peak_mm"):
                assert x[key] == pytest.approx(y[key], rel=1e-9, abs=1e-9), key
            assert x["n_points"] == y["n_points"]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(10)
