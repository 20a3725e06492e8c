"""The scale-out deployment on loopback (issue 13 item 5): Debian's nginx, configured with
deploy/nginx/avreg-proxy.conf, in front of two gunicorn instances with separate instance
folders on one PostgreSQL database, Redis and an S3 server (moto), and two job workers.

It shows: a photo uploaded through instance A is served by B; an SSE client on A gets an
event published on B; every job runs exactly once and both workers take jobs (and their
job metrics reach the /metrics of the instance sharing their folder); killing the instance
that holds a stream, the client reconnects through nginx with Last-Event-ID and misses
nothing; the alarm clock runs in one worker at a time (one lease holder renewing each
period), and the other takes it over when that worker is killed.

Short form by default; RUN_SLOW=1 publishes more events around the kill and more photos.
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
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import requests
import sqlalchemy as sa
from prometheus_client.parser import text_string_to_metric_families

from tests.support import images
from tests.support.servers import ROOT, free_port, moto_s3, wait_for_port

REDIS_URL = os.environ.get("AVREG_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")
FULL = os.environ.get("RUN_SLOW") == "1"
N_JOBS = 20
N_GAP_EVENTS = 12 if FULL else 4  # photos uploaded while the stream's instance is dead
NGINX = shutil.which("nginx") or ("/usr/sbin/nginx" if Path("/usr/sbin/nginx").exists() else None)

pytestmark = [
    pytest.mark.serial,  # wall-clock bounds: make test runs it alone
    pytest.mark.slow,
    pytest.mark.postgres,
    pytest.mark.skipif(
        NGINX is None and os.environ.get("CI") != "true",
        reason="nginx is not installed (`make test` installs Debian's nginx-light)",
    ),
]

NGINX_CONF = """
{user}
worker_processes 1;
pid {d}/nginx.pid;
error_log {d}/error.log info;
events {{ worker_connections 512; }}
http {{
    access_log {d}/access.log;
    client_body_temp_path {d}/body;
    proxy_temp_path {d}/proxy;
    fastcgi_temp_path {d}/fastcgi;
    uwsgi_temp_path {d}/uwsgi;
    scgi_temp_path {d}/scgi;
    upstream avreg {{
        server 127.0.0.1:{a} max_fails=1 fail_timeout=30s;
        server 127.0.0.1:{b} max_fails=1 fail_timeout=30s;
        keepalive 16;
    }}
    upstream avreg_local {{
        server 127.0.0.1:{a};
    }}
    server {{
        listen 127.0.0.1:{port};
        set $avreg_photos {d}/photos;  # unused here: photos are in S3
        include {snippet};
    }}
}}
"""


@dataclass
class Instance:
    name: str
    port: int
    folder: Path
    log: Path
    proc: subprocess.Popen[bytes]

    def url(self, path: str) -> str:
        return f"http://127.0.0.1:{self.port}{path}"

    def stream_requests(self) -> int:
        """Event-stream requests this instance's access log has recorded."""
        text = self.log.read_text(errors="replace")
        return sum(1 for line in text.splitlines() if '"path": "/api/v1/events/stream"' in line)


@dataclass
class Cluster:
    a: Instance
    b: Instance
    nginx_port: int
    workers: list[tuple[subprocess.Popen[bytes], Path]]
    admin: str
    viewer: str
    database_url: str = ""
    procs: list[subprocess.Popen[bytes]] = field(default_factory=list)

    def via_nginx(self, path: str) -> str:
        return f"http://127.0.0.1:{self.nginx_port}{path}"


def _spawn(args: list[str], env: dict[str, str], log: Path) -> subprocess.Popen[bytes]:
    with log.open("ab") as out:
        return subprocess.Popen(
            args,
            cwd=ROOT,
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,  # its own process group: its workers die with it
        )


def _kill(proc: subprocess.Popen[bytes]) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(10)


PREPARE = """
from alembic import command
from app import create_app
from app.cli import alembic_config
from app.extensions import db
from services.auth import create_token

app = create_app()
command.upgrade(alembic_config(app.config["DATABASE_URL"]), "head")
with app.app_context(), db.unit_of_work() as session:
    for role in ("admin", "viewer"):
        print(create_token(session, name=f"scale {role}", role=role)[1])
"""


def _prepare(env: dict[str, str]) -> tuple[str, str]:
    """Migrate the database and return (admin token, viewer token)."""
    done = subprocess.run(
        [sys.executable, "-c", PREPARE],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    admin, viewer = done.stdout.strip().splitlines()[-2:]
    return admin, viewer


def _wait_health(instance: Instance, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert instance.proc.poll() is None, instance.log.read_text()[-3000:]
        with contextlib.suppress(requests.RequestException):
            if requests.get(instance.url("/health"), timeout=2).status_code == 200:
                return
        time.sleep(0.2)
    raise AssertionError(f"{instance.name} did not come up:\n{instance.log.read_text()[-3000:]}")


@pytest.fixture
def cluster(tmp_path: Path, fresh_pg_database: str) -> Iterator[Cluster]:
    assert NGINX is not None, "nginx must be installed in CI (`make test` installs it)"
    import boto3

    tag = uuid.uuid4().hex[:10]
    bucket = f"avreg-scale-{tag}"
    with contextlib.ExitStack() as stack:
        endpoint = stack.enter_context(moto_s3(tmp_path / "moto.log"))
        boto3.session.Session().client(
            "s3",
            endpoint_url=endpoint,
            region_name="us-east-1",
            aws_access_key_id="test",
            aws_secret_access_key="test",
        ).create_bucket(Bucket=bucket)
        drop = ("AVREG_", "AWS_", "PROMETHEUS_")
        base = {k: v for k, v in os.environ.items() if not k.startswith(drop)}
        for name in ("REDIS_URL", "DATABASE_URL", "STORAGE_URL", "JOBS_URL", "SECRET_KEY"):
            base.pop(name, None)
        for name in ("HTTP_PROXY", "HTTPS_PROXY", "http_proxy", "https_proxy", "ALL_PROXY"):
            base.pop(name, None)
        base.update(
            SECRET_KEY="scale-out-test",
            DATABASE_URL=fresh_pg_database,
            REDIS_URL=REDIS_URL,
            JOBS_URL=REDIS_URL,
            # this run's own queue and event channel on the shared Redis
            AVREG_JOBS_QUEUE=f"avreg-scale-{tag}",
            AVREG_EVENTS_REDIS_CHANNEL=f"avreg:events:scale-{tag}",
            STORAGE_URL=f"s3://{bucket}/photos?endpoint_url={endpoint}&region=us-east-1",
            AWS_ACCESS_KEY_ID="test",
            AWS_SECRET_ACCESS_KEY="test",
            AWS_DEFAULT_REGION="us-east-1",
            AWS_CONFIG_FILE=str(tmp_path / "no-aws-config"),
            AWS_SHARED_CREDENTIALS_FILE=str(tmp_path / "no-aws-credentials"),
            AWS_EC2_METADATA_DISABLED="true",
            NO_PROXY="127.0.0.1,localhost",
            AVREG_LOG_LEVEL="INFO",
            AVREG_WORKERS="1",
            AVREG_THREADS="16",
            AVREG_AUTH_CACHE_TTL_S="0",
            AVREG_EVENTS_KEEPALIVE_S="1",
            AVREG_EVENTS_RETRY_MS="200",
            AVREG_PROXY_HOPS="1",
            PYTHONUNBUFFERED="1",
            PYTHONPATH=str(ROOT),
        )
        folders = {n: tmp_path / n for n in ("a", "b")}
        envs = {}
        for name, folder in folders.items():
            folder.mkdir()
            envs[name] = {**base, "AVREG_INSTANCE_PATH": str(folder)}
        instances = {}
        for name, folder in folders.items():
            port = free_port()
            log = tmp_path / f"gunicorn-{name}.log"
            env = {**envs[name], "AVREG_BIND": f"127.0.0.1:{port}"}
            proc = _spawn(
                [sys.executable, "-m", "gunicorn", "-c", "gunicorn.conf.py", "wsgi:app"], env, log
            )
            stack.callback(_kill, proc)
            instances[name] = Instance(name, port, folder, log, proc)
        workers = []
        for name in ("a", "b"):  # worker 1 shares A's instance folder, worker 2 B's
            log = tmp_path / f"worker-{name}.log"
            proc = _spawn(
                [sys.executable, "-m", "flask", "--app", "wsgi", "worker", "--threads", "2"],
                envs[name],
                log,
            )
            stack.callback(_kill, proc)
            workers.append((proc, log))

        nginx_dir = tmp_path / "nginx"
        nginx_dir.mkdir()
        nginx_port = free_port()
        (nginx_dir / "nginx.conf").write_text(
            NGINX_CONF.format(
                user="user root;" if os.geteuid() == 0 else "",
                d=nginx_dir,
                a=instances["a"].port,
                b=instances["b"].port,
                port=nginx_port,
                snippet=ROOT / "deploy" / "nginx" / "avreg-proxy.conf",
            )
        )
        nginx = _spawn(
            [
                NGINX,
                "-p",
                str(nginx_dir),
                "-c",
                str(nginx_dir / "nginx.conf"),
                "-e",
                str(nginx_dir / "error.log"),
                "-g",
                "daemon off;",
            ],
            base,
            nginx_dir / "stdout.log",
        )
        stack.callback(_kill, nginx)
        # while the servers import: migrate and make the tokens, in one process
        admin, viewer = _prepare(envs["a"])
        for instance in instances.values():
            _wait_health(instance)
        try:
            wait_for_port(nginx_port, 10)
        except TimeoutError:
            pytest.fail("nginx did not start:\n" + (nginx_dir / "error.log").read_text())
        yield Cluster(
            instances["a"],
            instances["b"],
            nginx_port,
            workers,
            admin,
            viewer,
            fresh_pg_database,
        )


class Subscriber(threading.Thread):
    """An SSE client that behaves like EventSource: on a dropped connection it waits the
    server's `retry:` and reconnects with Last-Event-ID, until told to stop."""

    def __init__(self, port: int, token: str, types: str = "photo.created") -> None:
        super().__init__(daemon=True)
        self.port, self.token, self.types = port, token, types
        self.events: list[tuple[int, dict[str, Any]]] = []
        self.connected = threading.Event()
        self.connections = 0
        self.sent_last_event_ids: list[str | None] = []
        self.statuses: list[int] = []
        self.retry_s = 0.2
        self.stopping = threading.Event()
        self.conn: http.client.HTTPConnection | None = None

    @property
    def last_id(self) -> str | None:
        return str(self.events[-1][0]) if self.events else None

    def run(self) -> None:
        while not self.stopping.is_set():
            with contextlib.suppress(OSError, http.client.HTTPException):
                self._once()
            self.connected.clear()
            if not self.stopping.is_set():
                time.sleep(self.retry_s)

    def _once(self) -> None:
        headers = {"Authorization": f"Bearer {self.token}", "Accept": "text/event-stream"}
        last = self.last_id
        if last is not None:
            headers["Last-Event-ID"] = last
        if self.conn is not None:
            self.conn.close()
        self.conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=10)
        self.conn.request("GET", f"/api/v1/events/stream?types={self.types}", headers=headers)
        response = self.conn.getresponse()
        self.statuses.append(response.status)
        if response.status != 200:
            response.read()
            return
        self.connections += 1
        self.sent_last_event_ids.append(last)
        event_id, data = None, None
        while not self.stopping.is_set():
            line = response.fp.readline()
            if not line:
                return  # the server (or nginx) closed the stream
            text = line.decode().rstrip("\n")
            if text.startswith("retry:"):
                self.retry_s = int(text[6:].strip()) / 1000
                self.connected.set()
            elif text.startswith("id:"):
                event_id = int(text[3:].strip())
            elif text.startswith("data:"):
                data = json.loads(text[5:].strip())
            elif text == "" and event_id is not None:
                self.events.append((event_id, data or {}))
                event_id, data = None, None

    def stop(self) -> None:
        self.stopping.set()
        if self.conn is not None:
            with contextlib.suppress(OSError):
                self.conn.sock and self.conn.sock.shutdown(2)
        self.join(5)
        if self.conn is not None:
            self.conn.close()


def _auth(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def _camera(url: str, token: str) -> int:
    site = requests.post(
        url + "/api/v1/sites",
        json={"name": f"S-{uuid.uuid4().hex[:6]}", "kind": "substation"},
        headers=_auth(token),
        timeout=10,
    )
    assert site.status_code == 201, site.text
    asset = requests.post(
        url + f"/api/v1/sites/{site.json()['id']}/assets",
        json={"name": "Q1", "kind": "disconnector"},
        headers=_auth(token),
        timeout=10,
    )
    cam = requests.post(
        url + f"/api/v1/assets/{asset.json()['id']}/cameras",
        json={"name": "C1", "mode": "color", "width": 64, "height": 48},
        headers=_auth(token),
        timeout=10,
    )
    assert cam.status_code == 201, cam.text
    return int(cam.json()["id"])


def _upload(url: str, token: str, camera_id: int, data: bytes) -> dict[str, Any]:
    r = requests.post(
        url + f"/api/v1/cameras/{camera_id}/photos",
        files={"file": ("p.jpg", io.BytesIO(data), "image/jpeg")},
        headers=_auth(token),
        timeout=20,
    )
    assert r.status_code == 201, r.text
    return dict(r.json())


def _wait(condition: Any, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def _samples(text: str) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    out = {}
    for family in text_string_to_metric_families(text):
        for s in family.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def test_two_instances_behind_nginx_share_everything(cluster: Cluster) -> None:
    a, b = cluster.a, cluster.b
    admin, viewer = cluster.admin, cluster.viewer
    camera_id = _camera(a.url(""), admin)

    # 1. A photo uploaded through A is served by B (PostgreSQL + S3, no shared disk).
    first = images.jpeg(seed=101)
    photo = _upload(a.url(""), admin, camera_id, first)
    latest = requests.get(
        b.url(f"/api/v1/cameras/{camera_id}/photos/latest"), headers=_auth(viewer), timeout=10
    )
    assert latest.status_code == 200 and latest.content == first
    assert latest.headers["ETag"] == f'"{photo["sha256"]}"'
    by_id = requests.get(b.url(photo["url"]), headers=_auth(viewer), timeout=10)
    assert by_id.status_code == 200 and by_id.content == first

    # 2. An SSE client on A gets the event of an upload through B (Redis fan-out).
    on_a = Subscriber(a.port, viewer)
    on_a.start()
    try:
        assert on_a.connected.wait(10), on_a.statuses
        second = _upload(b.url(""), admin, camera_id, images.jpeg(seed=102))
        _wait(lambda: len(on_a.events) >= 1, 10, "the event on A")
        assert [e[1]["photo_id"] for e in on_a.events] == [second["id"]]
    finally:
        on_a.stop()

    # 3. Every job runs exactly once, and both workers take jobs.
    jobs = []
    for i in range(N_JOBS):
        r = requests.post(
            cluster.via_nginx("/api/v1/jobs/selftest"),
            json={"echo": f"job-{i}"},
            headers=_auth(admin),
            timeout=10,
        )
        assert r.status_code == 202, r.text
        jobs.append(r.json())
    assert len({j["id"] for j in jobs}) == N_JOBS
    results: dict[int, dict[str, Any]] = {}

    def all_done() -> bool:
        for job in jobs:
            if job["id"] in results:
                continue
            got = requests.get(cluster.via_nginx(job["url"]), headers=_auth(viewer), timeout=10)
            if got.json()["status"] in ("done", "failed"):
                results[job["id"]] = got.json()
        return len(results) == N_JOBS

    _wait(all_done, 60, "every job to finish")
    assert all(r["status"] == "done" for r in results.values()), results
    assert sorted(r["result"]["echo"] for r in results.values()) == sorted(
        f"job-{i}" for i in range(N_JOBS)
    )
    worker_pids = [proc.pid for proc, _ in cluster.workers]
    ran_by = {pid: sum(r["result"]["pid"] == pid for r in results.values()) for pid in worker_pids}
    assert sum(ran_by.values()) == N_JOBS and all(n >= 1 for n in ran_by.values()), ran_by

    def executions() -> list[int]:
        return [
            len(re.findall(r"Executing \S*avreg\.run_job: ", log.read_text(errors="replace")))
            for _, log in cluster.workers
        ]

    # 4. /metrics: through nginx only with a token; the database's gauges agree on every
    # instance; each worker's job durations reach the instance sharing its folder.
    assert requests.get(cluster.via_nginx("/metrics"), timeout=10).status_code == 401

    def job_counts() -> dict[str, float]:
        r = requests.get(cluster.via_nginx("/metrics"), headers=_auth(viewer), timeout=10)
        assert r.status_code == 200
        samples = _samples(r.text)
        return {k[1][0][1]: v for k, v in samples.items() if k[0] == "avreg_jobs"}

    # the photo uploads queued state-inference jobs too: wait for the queue to drain
    _wait(lambda: job_counts()["queued"] + job_counts()["running"] == 0, 30, "an empty queue")
    counts = job_counts()
    assert counts["done"] >= N_JOBS
    key = ("avreg_job_duration_seconds_count", (("kind", "selftest"), ("status", "done")))
    for instance, pid in zip((a, b), worker_pids, strict=True):
        direct = _samples(requests.get(instance.url("/metrics"), timeout=10).text)
        assert direct.get(key, 0.0) == pytest.approx(ran_by[pid]), instance.name
        assert direct[("avreg_jobs", (("status", "done"),))] == pytest.approx(counts["done"])

    # huey logs each delivery it executes: as many in all as there are jobs (each was
    # delivered once), and each worker at least the selftests that name it.
    total = sum(counts.values())
    _wait(lambda: sum(executions()) >= total, 5, "the workers' logs")
    time.sleep(0.5)
    assert sum(executions()) == total
    assert all(n >= ran_by[pid] for n, pid in zip(executions(), worker_pids, strict=True))

    # 5. Kill the instance holding a stream (opened through nginx): the client reconnects
    # through nginx with Last-Event-ID and gets every event, once, in order.
    counts = {i.name: i.stream_requests() for i in (a, b)}
    client = Subscriber(cluster.nginx_port, viewer)
    client.start()
    try:
        assert client.connected.wait(10), client.statuses
        _wait(lambda: any(i.stream_requests() > counts[i.name] for i in (a, b)), 5, "the log")
        holder, other = (a, b) if a.stream_requests() > counts["a"] else (b, a)
        before = _upload(other.url(""), admin, camera_id, images.jpeg(seed=200))
        _wait(lambda: len(client.events) >= 1, 10, "the event before the kill")
        _kill(holder.proc)
        gap = [
            _upload(other.url(""), admin, camera_id, images.jpeg(seed=201 + i))["id"]
            for i in range(N_GAP_EVENTS)
        ]
        _wait(lambda: len(client.events) >= 1 + N_GAP_EVENTS, 20, "the events after the kill")
        time.sleep(0.3)  # nothing more (no duplicate) arrives
        assert [e[1]["photo_id"] for e in client.events] == [before["id"], *gap]
        ids = [e[0] for e in client.events]
        assert ids == sorted(set(ids))
        assert client.connections >= 2, client.statuses
        assert client.sent_last_event_ids[1] == str(ids[0])
        assert 502 not in client.statuses  # nginx moved to the live instance itself
    finally:
        client.stop()

    # 6. The alarm clock runs once per period: of the two workers exactly one holds the
    # alarm clock's lease and renews it each period; when it dies, the other takes over
    # within a few periods (services/leases.py; the unit tests count the evaluations).
    engine = sa.create_engine(cluster.database_url)
    owners = {f"{socket.gethostname()}:{proc.pid}": proc for proc, _ in cluster.workers}

    def holder() -> tuple[str | None, Any]:
        with engine.connect() as conn:
            row = conn.execute(
                sa.text("SELECT owner, expires_at FROM leases WHERE name = 'alarms.tick'")
            ).first()
        return (row[0], row[1]) if row else (None, None)

    try:
        _wait(lambda: holder()[0] in owners, 15, "a worker to hold the alarm clock")
        seen = []
        for _ in range(4):
            seen.append(holder())
            time.sleep(1.1)  # ALARM_TICK_S is 1 s: one renewal a period
        assert {owner for owner, _ in seen} == {seen[0][0]}, seen  # one holder, not two
        expiries = [expires for _, expires in seen]
        assert expiries == sorted(expiries) and expiries[-1] > expiries[0], seen
        dead = seen[0][0]
        _kill(owners[dead])
        _wait(lambda: holder()[0] not in (None, dead), 15, "the other worker to take over")
        assert holder()[0] in owners
    finally:
        engine.dispose()
