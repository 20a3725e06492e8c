"""Start the real server (gunicorn) on loopback for tests that need processes."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for_port(port: int, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            return
        except OSError:
            time.sleep(0.05)
    raise TimeoutError(f"nothing listens on 127.0.0.1:{port}")


def wait_for_app(port: int, timeout_s: float = 90.0) -> None:
    """gunicorn's master listens before its worker has built the app, which takes seconds on
    a loaded machine: wait until a request is answered (any status)."""
    import urllib.error
    import urllib.request

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=30):
                return
        except urllib.error.HTTPError:
            return  # answered
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def server_env(instance: Path, **extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "REDIS_URL"}
    env.update(
        AVREG_INSTANCE_PATH=str(instance),
        SECRET_KEY="test-secret",
        DATABASE_URL=f"sqlite:///{instance / 'server.sqlite3'}",
        AVREG_LOG_LEVEL="WARNING",
        **extra,
    )
    return env


def flask_cli(env: dict[str, str], *args: str) -> str:
    out = subprocess.run(
        [sys.executable, "-m", "flask", "--app", "wsgi", *args],
        cwd=ROOT,
        env=env,
        check=True,
        capture_output=True,
        text=True,
    )
    return out.stdout


def migrate(env: dict[str, str]) -> None:
    """What `flask db upgrade` does (app/cli.py) to `env`'s database, in this process: a
    subprocess would import the app again, seconds of CPU per test for nothing under test."""
    from alembic import command

    from app.cli import alembic_config

    command.upgrade(alembic_config(env["DATABASE_URL"]), "head")
    if env["DATABASE_URL"].startswith("sqlite:"):
        # The app's engine turns WAL on at its first connection (app/extensions.py), so the
        # file `flask db upgrade` + `flask tokens create` leave is in WAL mode; servers started
        # on a file still in rollback-journal mode would race to switch it.
        import sqlalchemy as sa

        engine = sa.create_engine(env["DATABASE_URL"])
        try:
            with engine.connect() as conn:
                conn.exec_driver_sql("PRAGMA journal_mode=WAL")
        finally:
            engine.dispose()


def create_token(env: dict[str, str], *, role: str, name: str) -> str:
    """What `flask tokens create` does (app/cli.py) on `env`'s database, in this process;
    returns the clear token."""
    import sqlalchemy as sa
    from sqlalchemy.orm import Session

    from services import auth

    engine = sa.create_engine(env["DATABASE_URL"])
    try:
        with Session(engine) as session, session.begin():
            _, clear = auth.create_token(session, name=name, role=role)
    finally:
        engine.dispose()
    return clear


@contextmanager
def gunicorn(env: dict[str, str], *, workers: int = 2) -> Iterator[int]:
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "gunicorn", "-c", "gunicorn.conf.py", "wsgi:app"],
        cwd=ROOT,
        env={**env, "AVREG_BIND": f"127.0.0.1:{port}", "AVREG_WORKERS": str(workers)},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        wait_for_port(port)
        wait_for_app(port)
        yield port
    finally:
        kill_group(proc)


def kill_group(proc: subprocess.Popen[bytes], sig: int = signal.SIGKILL) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, sig)
    proc.wait(10)


def _wait_for_process_port(proc: subprocess.Popen[bytes], port: int, deadline: float) -> bool:
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            return False  # died: most likely the port was taken between probe and bind
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return True
        except OSError:
            time.sleep(0.1)
    return False


def stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


@contextmanager
def moto_s3(log_path: Path, timeout_s: float = 30.0) -> Iterator[str]:
    """A moto S3 server process on loopback; yields `http://127.0.0.1:<port>`."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("AWS_")}
    env["AWS_EC2_METADATA_DISABLED"] = "true"
    for _attempt in range(3):
        port = free_port()
        # A file, not a pipe, for its request log: a full pipe would stall the server.
        with log_path.open("ab") as log:
            proc = subprocess.Popen(
                [sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=env,
            )
        if _wait_for_process_port(proc, port, time.monotonic() + timeout_s):
            break
        stop(proc)
    else:
        raise RuntimeError(f"moto S3 server did not start; log:\n{log_path.read_text()[-2000:]}")
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        stop(proc)
