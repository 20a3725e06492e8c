"""Issue 19: the latest photo answered from memory, and its bytes sent by nginx.

- Two gunicorn instances on one database with the event log's table follower: a photo
  uploaded through one is served by the other within the documented bound (its notifier's
  poll), although the other holds the old one in memory (LATEST_INDEX_MAX_AGE_S is an hour
  here, so only the event can refresh it); a token revoked through one stops working on the
  other within AUTH_CACHE_TTL_S, and at once on the one that revoked it.
- A real nginx with deploy/nginx/avreg-proxy.conf in front of gunicorn with
  PHOTO_ACCEL_REDIRECT: the bytes come from nginx's internal location with the server's
  ETag, a 304 for If-None-Match, a 206 for a Range, and a 401 for a bad token that names no
  internal path. As deploy/ has it, nginx reaches gunicorn over its unix-domain socket
  (AVREG_BIND names that socket and a TCP address, which the tests use directly): nginx's
  log shows every proxied request went over the socket.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import stat
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import requests

from tests.support import images
from tests.support.servers import (
    ROOT,
    free_port,
    kill_group,
    migrate,
    server_env,
    wait_for_app,
    wait_for_port,
)

# serial: asserts wall-clock bounds (latency, kill/restart timing); make test runs it alone
pytestmark = pytest.mark.serial

NGINX = shutil.which("nginx") or ("/usr/sbin/nginx" if Path("/usr/sbin/nginx").exists() else None)
TTL_S = 1.0

SETUP = """
from app import create_app
from app.extensions import db
from services import catalog
from services.auth import create_token
app = create_app()
with app.app_context(), db.unit_of_work() as s:
    site = catalog.create_site(s, name='S', kind='substation')
    a = catalog.create_asset(s, site.id, name='Q', kind='disconnector')
    c = catalog.create_camera(s, a.id, name='C', mode='color', width=64, height=48)
    admin = create_token(s, name='admin', role='admin')[1]
    viewer, clear = create_token(s, name='viewer', role='viewer')
    s.flush()
    print(c.id, admin, viewer.id, clear)
"""


def _setup(env: dict[str, str]) -> tuple[int, str, int, str]:
    migrate(env)
    out = subprocess.run(
        [sys.executable, "-c", SETUP], cwd=ROOT, env=env, check=True, capture_output=True, text=True
    ).stdout
    cam, admin, viewer_id, viewer = out.strip().splitlines()[-1].split()
    return int(cam), admin, int(viewer_id), viewer


@contextlib.contextmanager
def _gunicorn(env: dict[str, str], log: Path, unix: Path | None = None) -> Iterator[int]:
    """A gunicorn (one worker) on a free port, and on the unix-domain socket `unix` too
    (AVREG_BIND with two addresses); the caller waits for it (`_ready`), so that several
    start at once."""
    port = free_port()
    bind = f"127.0.0.1:{port}" if unix is None else f"unix:{unix},127.0.0.1:{port}"
    with log.open("ab") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "gunicorn", "-c", "gunicorn.conf.py", "wsgi:app"],
            cwd=ROOT,
            env={**env, "AVREG_BIND": bind, "AVREG_WORKERS": "1"},
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    try:
        yield port
    finally:
        kill_group(proc)


def _ready(port: int) -> None:
    wait_for_port(port, 60)
    wait_for_app(port)


def _bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def _upload(base: str, token: str, camera: int, data: bytes) -> dict:
    r = requests.post(
        f"{base}/api/v1/cameras/{camera}/photos",
        files={"file": ("p.jpg", data, "image/jpeg")},
        headers=_bearer(token),
        timeout=30,
    )
    assert r.status_code == 201, r.text
    return r.json()


def _latest(base: str, token: str, camera: int, **headers: str) -> requests.Response:
    return requests.get(
        f"{base}/api/v1/cameras/{camera}/photos/latest",
        headers={**_bearer(token), **headers},
        timeout=10,
    )


@dataclass
class Deployment:
    a: str  # gunicorn A, behind nginx (PHOTO_ACCEL_REDIRECT), over TCP
    b: str  # gunicorn B, direct (sendfile)
    nginx: str
    a_socket: Path  # A's unix-domain socket, nginx's upstream
    nginx_log: Path
    camera: int
    admin: str
    viewer_id: int
    viewer: str


@pytest.fixture(scope="module")
def deployment(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Deployment]:
    """Two gunicorn instances on one SQLite database and one photo folder, the table
    follower as event bus; nginx with the deploy/ recipe in front of A."""
    tmp = tmp_path_factory.mktemp("latest")
    env = server_env(
        tmp,
        AVREG_AUTH_CACHE_TTL_S=str(TTL_S),
        AVREG_LATEST_INDEX_MAX_AGE_S="3600",
        AVREG_EVENTS_NOTIFIER="table",
        AVREG_PROXY_HOPS="1",
    )
    camera, admin, viewer_id, viewer = _setup(env)
    # a short path: a unix socket's is limited to 107 bytes
    a_socket = Path(tempfile.mkdtemp(prefix="avreg-")) / "a.sock"
    with contextlib.ExitStack() as stack:
        stack.callback(shutil.rmtree, a_socket.parent, True)
        port_a = stack.enter_context(
            _gunicorn(
                {**env, "AVREG_PHOTO_ACCEL_REDIRECT": "/internal-photos/"}, tmp / "a.log", a_socket
            )
        )
        port_b = stack.enter_context(_gunicorn({**env, "AVREG_PROXY_HOPS": "0"}, tmp / "b.log"))
        _ready(port_a)
        _ready(port_b)
        nginx = ""
        if NGINX is not None:
            port = stack.enter_context(
                nginx_in_front(tmp / "nginx", f"unix:{a_socket}", tmp / "photos")
            )
            nginx = f"http://127.0.0.1:{port}"
        yield Deployment(
            f"http://127.0.0.1:{port_a}",
            f"http://127.0.0.1:{port_b}",
            nginx,
            a_socket,
            tmp / "nginx" / "access.log",
            camera,
            admin,
            viewer_id,
            viewer,
        )


def test_new_photos_and_revocations_reach_every_process(deployment: Deployment) -> None:
    d = deployment
    camera, admin, viewer_id, viewer = d.camera, d.admin, d.viewer_id, d.viewer
    a, b = d.nginx or d.a, d.b
    first = _upload(a, admin, camera, images.jpeg(seed=1))
    for _ in range(3):  # B reads it once, then holds it (and the token) in memory
        r = _latest(b, viewer, camera)
        assert r.status_code == 200 and r.headers["X-Photo-Id"] == str(first["id"])
    assert (
        _latest(b, viewer, camera, **{"If-None-Match": f'"{first["sha256"]}"'}).status_code == 304
    )

    second = _upload(a, admin, camera, images.jpeg(seed=2))
    t0 = time.monotonic()
    while True:
        r = _latest(b, viewer, camera)
        assert r.status_code == 200
        if r.headers["X-Photo-Id"] == str(second["id"]):
            break
        assert time.monotonic() - t0 < 2.0, "B still serves the old photo after 2 s"
        time.sleep(0.02)
    assert r.headers["ETag"] == f'"{second["sha256"]}"'
    assert r.content == images.jpeg(seed=2)
    stale = _latest(b, viewer, camera, **{"If-None-Match": f'"{first["sha256"]}"'})
    assert stale.status_code == 200 and stale.headers["X-Photo-Id"] == str(second["id"])

    # Revocation: at once where it happened, within AUTH_CACHE_TTL_S everywhere else.
    assert _latest(a, viewer, camera).status_code == 200
    assert _latest(b, viewer, camera).status_code == 200
    revoked = requests.delete(f"{a}/api/v1/tokens/{viewer_id}", headers=_bearer(admin), timeout=10)
    t_revoke = time.monotonic()
    assert revoked.status_code == 200, revoked.text
    assert _latest(a, viewer, camera).status_code == 401
    while _latest(b, viewer, camera).status_code == 200:
        assert time.monotonic() - t_revoke < TTL_S + 1.0, "revoked token still works on B"
        time.sleep(0.05)
    denied = _latest(b, viewer, camera)
    assert denied.status_code == 401
    assert denied.headers["Content-Type"].startswith("application/problem+json")


NGINX_CONF = """
{user}
worker_processes 1;
pid {d}/nginx.pid;
error_log {d}/error.log info;
events {{ worker_connections 256; }}
http {{
    log_format upstream '$request_method $uri $status $upstream_addr';
    access_log {d}/access.log upstream;
    client_body_temp_path {d}/body;
    proxy_temp_path {d}/proxy;
    fastcgi_temp_path {d}/fastcgi;
    uwsgi_temp_path {d}/uwsgi;
    scgi_temp_path {d}/scgi;
    # as deploy/nginx/avreg.conf: gunicorn's unix-domain socket
    upstream avreg {{
        server {a};
        keepalive 8;
        keepalive_timeout 4s;
        keepalive_requests 10000;
    }}
    upstream avreg_local {{
        server {a};
    }}
    server {{
        listen 127.0.0.1:{port};
        set $avreg_photos {photos};
        include {snippet};
    }}
}}
"""


@contextlib.contextmanager
def nginx_in_front(folder: Path, upstream: str, photos: Path) -> Iterator[int]:
    """nginx with the deploy/ snippet in front of `upstream` (nginx's `server` address)."""
    assert NGINX is not None
    folder.mkdir()
    port = free_port()
    (folder / "nginx.conf").write_text(
        NGINX_CONF.format(
            user="user root;" if os.geteuid() == 0 else "",
            d=folder,
            a=upstream,
            port=port,
            photos=photos,
            snippet=ROOT / "deploy" / "nginx" / "avreg-proxy.conf",
        )
    )
    proc = subprocess.Popen(
        [NGINX, "-p", str(folder), "-c", str(folder / "nginx.conf")]
        + ["-e", str(folder / "error.log"), "-g", "daemon off;"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        try:
            wait_for_port(port, 10)
        except TimeoutError:
            pytest.fail("nginx did not start:\n" + (folder / "error.log").read_text())
        yield port
    finally:
        kill_group(proc)


@pytest.mark.skipif(
    NGINX is None and os.environ.get("CI") != "true",
    reason="nginx is not installed (`make test` installs Debian's nginx-light)",
)
def test_nginx_sends_the_bytes_with_the_servers_semantics(deployment: Deployment) -> None:
    camera, admin = deployment.camera, deployment.admin
    made = requests.post(
        f"{deployment.b}/api/v1/tokens",
        json={"name": "nginx viewer", "role": "viewer"},
        headers=_bearer(admin),
        timeout=10,
    )
    assert made.status_code == 201, made.text
    viewer = made.json()["token"]
    data = images.jpeg(seed=3)
    base = deployment.nginx
    photo = _upload(base, admin, camera, data)
    etag = f'"{photo["sha256"]}"'
    for _ in range(2):  # the first from the database, the second from memory
        r = _latest(base, viewer, camera)
        assert r.status_code == 200, r.text
        assert r.content == data
        assert r.headers["ETag"] == etag
        assert r.headers["Content-Type"] == "image/jpeg"
        assert r.headers["Content-Length"] == str(len(data))
        assert r.headers["Cache-Control"] == "private, no-cache"
        assert r.headers["X-Photo-Id"] == str(photo["id"])
        assert r.headers["Content-Location"] == f"/api/v1/photos/{photo['id']}"
        assert r.headers["X-Content-Type-Options"] == "nosniff"
        assert r.headers["Accept-Ranges"] == "bytes"
        assert "X-Accel-Redirect" not in r.headers
    # 304: answered by the server, with the same validators
    r = _latest(base, viewer, camera, **{"If-None-Match": etag})
    assert r.status_code == 304 and r.content == b""
    assert r.headers["ETag"] == etag
    r = _latest(base, viewer, camera, **{"If-None-Match": '"other"'})
    assert r.status_code == 200 and r.content == data
    # Range: nginx cuts the file
    r = _latest(base, viewer, camera, Range="bytes=10-109")
    assert r.status_code == 206
    assert r.content == data[10:110]
    assert r.headers["Content-Range"] == f"bytes 10-109/{len(data)}"
    assert r.headers["ETag"] == etag
    r = _latest(base, viewer, camera, Range=f"bytes={len(data) + 10}-")
    assert r.status_code == 416
    # HEAD
    r = requests.head(
        f"{base}/api/v1/cameras/{camera}/photos/latest", headers=_bearer(viewer), timeout=10
    )
    assert r.status_code == 200 and r.headers["ETag"] == etag
    # the full route (a photo by id) goes through nginx too; If-Modified-Since → 304
    r = requests.get(f"{base}/api/v1/photos/{photo['id']}", headers=_bearer(viewer), timeout=10)
    assert r.status_code == 200 and r.content == data and r.headers["ETag"] == etag
    ims = r.headers["Last-Modified"]
    r = requests.get(
        f"{base}/api/v1/photos/{photo['id']}",
        headers={**_bearer(viewer), "If-Modified-Since": ims},
        timeout=10,
    )
    assert r.status_code == 304
    # Authentication failures: problem+json, and no word of the internal location
    for headers in ({"Authorization": "Bearer nope"}, {}):
        r = requests.get(
            f"{base}/api/v1/cameras/{camera}/photos/latest", headers=headers, timeout=10
        )
        assert r.status_code == 401
        assert r.headers["Content-Type"].startswith("application/problem+json")
        assert "internal-photos" not in r.text
        assert not any("internal-photos" in v for v in r.headers.values())
    # a missing photo: the full route's 404, through nginx
    r = _latest(base, viewer, camera + 1000)
    assert r.status_code == 404
    # straight to gunicorn A (never done in a deployment): the redirect, no bytes
    r = _latest(deployment.a, viewer, camera)
    assert r.status_code == 200 and r.content == b""
    internal = r.headers["X-Accel-Redirect"]
    assert internal.startswith("/internal-photos/cameras/")
    # the internal location cannot be asked for from outside
    r = requests.get(f"{base}{internal}", headers=_bearer(viewer), timeout=10)
    assert r.status_code == 404 and r.content != data
    # every request nginx proxied went to gunicorn's unix-domain socket (mode 0777, as
    # deploy/systemd/avreg-web.service says: nginx's user must reach it)
    assert stat.S_ISSOCK(deployment.a_socket.stat().st_mode)
    assert stat.S_IMODE(deployment.a_socket.stat().st_mode) == 0o777
    proxied = [
        line.split()
        for line in deployment.nginx_log.read_text().splitlines()
        if line.split()[3:4] != ["-"]  # answered by nginx alone (the internal 404)
    ]
    assert ["GET", f"/api/v1/cameras/{camera}/photos/latest", "304"] in [p[:3] for p in proxied]
    assert len(proxied) >= 10  # uploads, 200s (their internal redirects), 304s, 401s, 404s
    assert {p[3] for p in proxied} == {f"unix:{deployment.a_socket}"}
