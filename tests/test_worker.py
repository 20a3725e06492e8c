"""The real worker process (`flask --app wsgi worker`, SqliteHuey) runs a queued job."""

from __future__ import annotations

import json
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from tests.support.servers import ROOT, create_token, gunicorn, migrate, server_env

# serial: asserts wall-clock bounds (latency, kill/restart timing); make test runs it alone
pytestmark = pytest.mark.serial


def test_worker_process_runs_jobs(tmp_path: Path):
    env = server_env(tmp_path)
    migrate(env)
    token = create_token(env, role="admin", name="t")
    worker = subprocess.Popen(
        [sys.executable, "-m", "flask", "--app", "wsgi", "worker"],
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        with gunicorn(env, workers=1) as port:

            def call(method: str, path: str, body: dict | None = None) -> dict:
                req = urllib.request.Request(
                    f"http://127.0.0.1:{port}/api/v1{path}",
                    method=method,
                    data=None if body is None else json.dumps(body).encode(),
                    headers={
                        "Authorization": f"Bearer {token}",
                        "Content-Type": "application/json",
                    },
                )
                with urllib.request.urlopen(req, timeout=10) as r:
                    return json.loads(r.read())

            job = call("POST", "/jobs/selftest", {"echo": "from the worker"})
            assert job["status"] == "queued"
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline:
                got = call("GET", f"/jobs/{job['id']}")
                if got["status"] in ("done", "failed"):
                    break
                time.sleep(0.1)
            assert got["status"] == "done", got
            assert got["result"]["echo"] == "from the worker"
            assert got["result"]["pid"] == worker.pid
    finally:
        worker.terminate()
        worker.wait(10)
