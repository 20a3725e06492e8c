"""Real worker processes (`flask --app wsgi worker`, SqliteHuey, a real gunicorn): a job
whose worker is killed with SIGKILL is done after a worker comes back; SIGTERM stops the
worker within 10 s without a native stack trace and hands its job back; the alarm clock runs
in the worker (no `alarms tick` process) and raises a contradicting SCADA state's
position_mismatch after the on-delay."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
import urllib.request
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from tests.support.servers import ROOT, create_token, gunicorn, migrate, server_env

# serial: asserts wall-clock bounds (latency, kill/restart timing); make test runs it alone
pytestmark = pytest.mark.serial

# Short leases so that a dead worker's job is retried in seconds, not half a minute.
FAST = {
    "AVREG_JOB_LEASE_S": "3",
    "AVREG_JOB_HEARTBEAT_S": "0.5",
    "AVREG_JOB_REAP_S": "0.5",
    "AVREG_ALARM_TICK_S": "0.5",
}


@contextmanager
def worker(env: dict[str, str], log: Path) -> Iterator[subprocess.Popen[bytes]]:
    with log.open("ab") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "flask", "--app", "wsgi", "worker"],
            cwd=ROOT,
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=err,
        )
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)


def _setup(tmp_path: Path, **extra: str) -> tuple[dict[str, str], str]:
    env = server_env(tmp_path, **FAST, **extra)
    migrate(env)
    return env, create_token(env, role="admin", name="t")


def _client(port: int, token: str) -> Callable[..., Any]:
    def call(method: str, path: str, body: Any = None) -> Any:
        req = urllib.request.Request(
            f"http://127.0.0.1:{port}/api/v1{path}",
            method=method,
            data=None if body is None else json.dumps(body).encode(),
            headers={"Authorization": f"Bearer {token}", "Content-Type": "application/json"},
        )
        with urllib.request.urlopen(req, timeout=10) as r:
            return json.loads(r.read())

    return call


def _wait(call: Callable[..., Any], job_id: int, until: Callable[[dict], bool], timeout_s: float):
    deadline = time.monotonic() + timeout_s
    while True:
        got = call("GET", f"/jobs/{job_id}")
        if until(got) or time.monotonic() > deadline:
            return got
        time.sleep(0.1)


def test_a_job_whose_worker_is_killed_is_done_after_restart(tmp_path: Path):
    env, token = _setup(tmp_path)
    log = tmp_path / "worker.log"
    with gunicorn(env, workers=1) as port:
        call = _client(port, token)
        job = call("POST", "/jobs/selftest", {"echo": "again", "sleep_s": 3})
        with worker(env, log) as first:
            got = _wait(call, job["id"], lambda j: j["progress"] > 0.1, 30)
            # Progress is visible while it runs (committed in its own short transactions).
            assert got["status"] == "running" and 0.1 < got["progress"] < 1.0, got
            first.send_signal(signal.SIGKILL)
            first.wait(10)
        assert call("GET", f"/jobs/{job['id']}")["status"] == "running"  # nobody knows yet
        with worker(env, log) as second:
            got = _wait(call, job["id"], lambda j: j["status"] in ("done", "failed"), 40)
            assert got["status"] == "done", got
            assert got["attempts"] == 2 and got["result"]["pid"] == second.pid
            assert got["result"]["echo"] == "again"


def test_sigterm_stops_the_worker_quietly_and_hands_its_job_back(tmp_path: Path):
    env, token = _setup(tmp_path)
    log = tmp_path / "worker.log"
    with gunicorn(env, workers=1) as port:
        call = _client(port, token)
        job = call("POST", "/jobs/selftest", {"echo": "handed back", "sleep_s": 60})
        with worker(env, log) as first:
            got = _wait(call, job["id"], lambda j: j["status"] == "running", 30)
            assert got["status"] == "running", got
            time.sleep(0.5)
            sent = time.monotonic()
            first.send_signal(signal.SIGTERM)
            rc = first.wait(10)  # raises TimeoutExpired if it takes longer
            took = time.monotonic() - sent
        stderr = log.read_text()
        assert rc == 0 and took < 10.0, (rc, took)
        assert "*** Aborted" not in stderr and "stack trace" not in stderr, stderr[-2000:]
        assert f"handed back job(s) [{job['id']}]" in stderr, stderr[-2000:]
        got = call("GET", f"/jobs/{job['id']}")
        assert got["status"] == "queued" and got["attempts"] == 0, got
        # The next worker takes it up again (its 60 s are not waited for here).
        with worker(env, log):
            got = _wait(call, job["id"], lambda j: j["status"] == "running", 30)
            assert got["status"] == "running" and got["attempts"] == 1, got


def test_sigterm_on_every_cli_process_prints_no_native_trace(tmp_path: Path):
    """`flask alarms tick --every` (the tool that stays) imports pycolmap through the app:
    SIGTERM ends it the Python way, without glog's ~35-line trace."""
    env, _ = _setup(tmp_path)
    proc = subprocess.Popen(
        [sys.executable, "-m", "flask", "--app", "wsgi", "alarms", "tick", "--every", "0.5"],
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    time.sleep(3)  # mid-start-up or in the loop: either way no native trace
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=10)
    assert proc.returncode == -signal.SIGTERM, (proc.returncode, err[-2000:])
    assert b"*** Aborted" not in err and b"SIGTERM received" not in err, err[-2000:]


@pytest.mark.parametrize("on_delay_s", [2.0])
def test_the_worker_raises_position_mismatch_after_the_on_delay(tmp_path: Path, on_delay_s):
    """Issue 13: with only gunicorn and the worker running, a contradicting SCADA state
    posted through the API becomes a position_mismatch alarm after the on-delay."""
    import datetime as dt

    from app.extensions import db
    from models import Camera
    from services import alarms
    from tests.conftest import Api, _make_app
    from tests.support.api_setup import camera_with_keypoints
    from tests.support.inference_rows import store_inference
    from tests.support.scenes import disconnector_scene

    env, token = _setup(tmp_path, AVREG_ALARM_ON_DELAY_S=str(on_delay_s))
    app = _make_app(tmp_path / "setup", env["DATABASE_URL"])
    try:
        api = Api(app.test_client(), {"admin": token, "operator": token})
        scene = disconnector_scene(seed=3, focal_scale=1.8)
        _, asset, cam = camera_with_keypoints(
            api,
            scene.names,
            scene.points_world,
            scene.points_image,
            scene.width,
            scene.height,
            asset={"name": "Q1", "kind": "disconnector", "scada_tag": "Q1"},
        )
        assert api.post(f"/cameras/{cam['id']}/calibrate", json={}).status_code == 201
        with app.app_context(), db.unit_of_work() as session:
            captured = dt.datetime.now(dt.UTC) - dt.timedelta(seconds=1)
            inferred = store_inference(session, session.get(Camera, cam["id"]), "closed", captured)
            alarms.on_inferred_state(session, inferred)
    finally:
        db.dispose(app)
    scada_token = create_token(env, role="scada", name="s")
    with gunicorn(env, workers=1) as port, worker(env, tmp_path / "worker.log"):
        call, push = _client(port, token), _client(port, scada_token)
        push("POST", "/scada/states", [{"tag": "Q1", "state": "closed"}])
        time.sleep(1.0)
        pushed = time.monotonic()
        push("POST", "/scada/states", [{"tag": "Q1", "state": "open"}])  # contradicts
        early = call("GET", "/alarms")["items"]
        if time.monotonic() - pushed < on_delay_s - 0.5:  # answered within the on-delay
            assert early == [], early  # pending, not raised
        deadline = pushed + on_delay_s + 15
        while time.monotonic() < deadline:
            items = call("GET", "/alarms")["items"]
            if items:
                break
            time.sleep(0.2)
        raised_after = time.monotonic() - pushed
        assert [a["condition"] for a in items] == ["position_mismatch"], items
        assert items[0]["asset_id"] == asset["id"]
        assert raised_after >= on_delay_s - 0.3, raised_after
        since = dt.datetime.fromisoformat(items[0]["condition_since"].replace("Z", "+00:00"))
        raised = dt.datetime.fromisoformat(items[0]["raised_at"].replace("Z", "+00:00"))
        assert (raised - since).total_seconds() >= on_delay_s - 1e-3, (since, raised)


def test_sigterm_stops_gunicorn_within_10_s_despite_an_open_event_stream(tmp_path: Path):
    """An SSE stream never ends by itself; gunicorn's graceful timeout bounds the shutdown
    (8 s), and no worker prints glog's native trace."""
    import http.client

    from tests.support.servers import free_port, kill_group, wait_for_app, wait_for_port

    env, token = _setup(tmp_path)
    port = free_port()
    with (tmp_path / "gunicorn.log").open("wb") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "gunicorn", "-c", "gunicorn.conf.py", "wsgi:app"],
            cwd=ROOT,
            env={**env, "AVREG_BIND": f"127.0.0.1:{port}", "AVREG_WORKERS": "2"},
            stdout=subprocess.DEVNULL,
            stderr=err,
            start_new_session=True,
        )
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    try:
        wait_for_port(port)
        wait_for_app(port)
        conn.request("GET", "/api/v1/events/stream", headers={"Authorization": f"Bearer {token}"})
        assert conn.getresponse().status == 200  # open, never read to its end
        sent = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        proc.wait(10)
        assert time.monotonic() - sent < 10.0
    finally:
        conn.close()
        if proc.poll() is None:
            kill_group(proc)
    log = (tmp_path / "gunicorn.log").read_text()
    assert "*** Aborted" not in log and "SIGTERM received" not in log, log[-2000:]
