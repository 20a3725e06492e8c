"""Kill the server (SIGKILL, master and workers) in the middle of a stream of uploads: after
`flask photos sweep` no photo row lacks its file and no file lacks its row."""

from __future__ import annotations

import http.client
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import sqlalchemy as sa

from tests.support import images
from tests.support.multipart import multipart
from tests.support.servers import (
    ROOT,
    create_token,
    flask_cli,
    free_port,
    migrate,
    server_env,
    wait_for_port,
)

# serial: asserts wall-clock bounds (latency, kill/restart timing); make test runs it alone
pytestmark = pytest.mark.serial


def test_kill_mid_upload_then_sweep(tmp_path: Path):
    env = server_env(tmp_path)
    migrate(env)
    token = create_token(env, role="admin", name="t")
    setup = (
        "from app import create_app; from app.extensions import db; from services import catalog\n"
        "app = create_app()\n"
        "with app.app_context(), db.unit_of_work() as s:\n"
        "    site = catalog.create_site(s, name='S', kind='substation')\n"
        "    a = catalog.create_asset(s, site.id, name='Q', kind='d')\n"
        "    c = catalog.create_camera(s, a.id, name='C', mode='color', width=320, height=240)\n"
        "    print(c.id)\n"
    )
    cam = (
        subprocess.run(
            [sys.executable, "-c", setup],
            cwd=ROOT,
            env=env,
            check=True,
            capture_output=True,
            text=True,
        )
        .stdout.strip()
        .splitlines()[-1]
    )
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "gunicorn", "-c", "gunicorn.conf.py", "wsgi:app"],
        cwd=ROOT,
        env={**env, "AVREG_BIND": f"127.0.0.1:{port}", "AVREG_WORKERS": "2"},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    wait_for_port(port)
    sent = {"ok": 0, "failed": 0}
    stop = threading.Event()

    def uploader(offset: int) -> None:
        i = offset
        while not stop.is_set():
            body, ctype = multipart([("file", (images.jpeg(320, 240, seed=i), "p.jpg"))])
            i += 2
            conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
            try:
                conn.request(
                    "POST",
                    f"/api/v1/cameras/{cam}/photos",
                    body=body,
                    headers={"Authorization": f"Bearer {token}", "Content-Type": ctype},
                )
                status = conn.getresponse().status
                sent["ok" if status == 201 else "failed"] += 1
            except OSError:
                sent["failed"] += 1
                time.sleep(0.01)
            finally:
                conn.close()

    threads = [threading.Thread(target=uploader, args=(k,)) for k in (0, 1)]
    for t in threads:
        t.start()
    deadline = time.monotonic() + 20
    while sent["ok"] < 20 and time.monotonic() < deadline:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(10)
    stop.set()
    for t in threads:
        t.join(10)
    assert sent["ok"] >= 20

    out = flask_cli(env, "photos", "sweep", "--grace", "0")
    assert "photo row(s) whose file is missing" in out
    engine = sa.create_engine(env["DATABASE_URL"])
    with engine.connect() as conn:
        keys = {row[0] for row in conn.execute(sa.text("SELECT storage_key FROM photos"))}
    engine.dispose()
    root = tmp_path / "photos"
    files = {str(p.relative_to(root)) for p in (root / "cameras").rglob("*") if p.is_file()}
    assert keys == files, keys ^ files
    assert len(keys) >= 20
    assert not [p for p in root.rglob("*") if ".tmp-" in p.name]
