"""Commands of the demo: `flask demo` (load), `flask demo feed` (the living site),
`flask demo token` (a saved API token), `flask demo wait` (until the server answers).
Registered by app/cli.py; `make demo` runs them around gunicorn and the job worker."""

from __future__ import annotations

import datetime as dt
import json
import os
import signal
import time
import urllib.error
import urllib.request
import uuid
from pathlib import Path
from typing import Any

import click
from flask import Flask, current_app
from flask.cli import with_appcontext

from app.extensions import db
from services.metrics import pid_alive  # one liveness check for every process the server watches

ROLES = ["viewer", "operator", "admin", "uploader", "scada"]
UPLOADER_TOKEN_FILE = "demo_uploader_token"


def default_url() -> str:
    """Where gunicorn listens (gunicorn.conf.py reads the same AVREG_BIND): its first TCP
    address (AVREG_BIND may list several, comma-separated, and `unix:` sockets, which an
    HTTP URL cannot name: with only a socket, pass --url)."""
    binds = [a.strip() for a in os.environ.get("AVREG_BIND", "").split(",") if a.strip()]
    tcp = [a for a in binds if not a.startswith("unix:")]
    return "http://" + (tcp[0] if tcp else "127.0.0.1:8000")


def write_secret(path: Path, text: str) -> None:
    """Write `text` to `path` readable by its owner only (0600), atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text + "\n")
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.chmod(path, 0o600)  # an existing file keeps its mode through os.replace's target


def saved_token(path: Path, *, role: str, name: str) -> tuple[str, bool]:
    """The token kept in `path` if it still signs in with `role`, else a new one, saved
    there (0600) once its row is committed. Returns (token, created)."""
    from services.auth import authenticate_token, create_token

    if path.exists():
        clear = path.read_text().strip()
        principal = authenticate_token(db.session, clear)
        db.session.rollback()
        if principal is not None and principal.role == role:
            return clear, False
    with db.unit_of_work() as session:
        _, clear = create_token(session, name=name, role=role)
    write_secret(path, clear)
    return clear, True


def wait_for_health(url: str, timeout_s: float, *, pid: int | None = None) -> bool:
    """Poll `url`/health until it answers 200 or `timeout_s` passes, or the server's
    process `pid` (when given) is gone."""
    deadline = time.monotonic() + timeout_s
    while pid is None or pid_alive(pid):
        try:
            with urllib.request.urlopen(url.rstrip("/") + "/health", timeout=2.0) as r:
                if r.status == 200:
                    return True
        except (urllib.error.URLError, OSError):
            pass
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.25)
    return False


def _multipart(
    fields: dict[str, str], filename: str, data: bytes, content_type: str
) -> tuple[bytes, str]:
    boundary = "avreg-feed-" + uuid.uuid4().hex
    parts = []
    for k, v in fields.items():
        parts.append(
            f'--{boundary}\r\nContent-Disposition: form-data; name="{k}"\r\n\r\n{v}\r\n'.encode()
        )
    parts.append(
        (
            f'--{boundary}\r\nContent-Disposition: form-data; name="file"; '
            f'filename="{filename}"\r\nContent-Type: {content_type}\r\n\r\n'
        ).encode()
        + data
        + b"\r\n"
    )
    parts.append(f"--{boundary}--\r\n".encode())
    return b"".join(parts), f"multipart/form-data; boundary={boundary}"


def upload_shot(url: str, token: str, shot: Any, timeout_s: float = 30.0) -> tuple[int, Any]:
    """POST one shot to /api/v1/cameras/{id}/photos; (status, parsed JSON answer or text)."""
    body, ctype = _multipart(
        {"captured_at": shot.captured_at.isoformat()}, shot.filename, shot.data, shot.content_type
    )
    req = urllib.request.Request(
        f"{url.rstrip('/')}/api/v1/cameras/{shot.camera_id}/photos",
        data=body,
        method="POST",
        headers={"Authorization": f"Bearer {token}", "Content-Type": ctype},
    )
    try:
        with urllib.request.urlopen(req, timeout=timeout_s) as r:
            status, raw = r.status, r.read()
    except urllib.error.HTTPError as exc:
        status, raw = exc.code, exc.read()
    except (urllib.error.URLError, OSError) as exc:  # the server is gone or restarting
        return 0, str(getattr(exc, "reason", exc))
    try:
        return status, json.loads(raw)
    except ValueError:
        return status, raw.decode(errors="replace")[:200]


def _stop(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def register_demo_commands(app: Flask) -> None:
    @app.cli.group("demo", invoke_without_command=True)
    @click.option("--seed", default=0, show_default=True)
    @click.option("--photos/--no-photos", default=True, help="generated photos per camera")
    @click.option("--tunnel/--no-tunnel", default=True, help="the synthetic tunnel cloud")
    @click.option(
        "--timezone",
        default="UTC",
        show_default=True,
        help="the demo site's IANA time zone: the feed's day and night follow it",
    )
    @click.pass_context
    @with_appcontext  # a group's own callback gets no app context from Flask
    def demo(ctx: click.Context, seed: int, photos: bool, tunnel: bool, timezone: str) -> None:
        """Load the demo substation (paper 001's experiments T1–T3, C1–C5), calibrated, with
        generated photos (inferred by the worker) and the synthetic tunnel of paper 000."""
        if ctx.invoked_subcommand is not None:
            return
        from app.extensions import jobs, storage
        from services.demo.load import load_demo
        from services.errors import DomainError

        cfg = current_app.config
        try:
            with db.unit_of_work() as session:
                report = load_demo(
                    session,
                    seed=seed,
                    storage=storage() if photos else None,
                    queue=jobs(),
                    photo_limits=(cfg["PHOTO_MAX_BYTES"], cfg["PHOTO_MAX_PIXELS"]),
                    tunnel=tunnel,
                    timezone=timezone,
                )
        except DomainError as exc:
            raise click.BadParameter(exc.detail, param_hint=f"--{exc.field}") from exc
        for line in report:
            click.echo(line)

    @demo.command("token")
    @click.option("--role", type=click.Choice(ROLES), default="admin", show_default=True)
    @click.option(
        "--file",
        "path",
        type=click.Path(dir_okay=False, path_type=Path),
        help="where the token is kept (0600); default instance/<role>_token",
    )
    def demo_token(role: str, path: Path | None) -> None:
        """Print an API token of ROLE, alone on the last line: the one saved in the file while
        it still works, else a new one, saved there."""
        path = path or Path(current_app.config["INSTANCE_PATH"]) / f"{role}_token"
        clear, created = saved_token(path, role=role, name=f"demo {role} ({path.name})")
        click.echo(f"{'new' if created else 'saved'} {role} token, kept in {path}:")
        click.echo(clear)

    @demo.command("wait")
    @click.option("--url", default=None, help="the server (default http://$AVREG_BIND)")
    @click.option("--timeout", type=float, default=60.0, show_default=True, help="seconds")
    @click.option("--pid", type=int, default=None, help="give up if this process (the server) ends")
    def demo_wait(url: str | None, timeout: float, pid: int | None) -> None:
        """Wait until the server answers GET /health (exit 1 after --timeout, or once the
        process --pid has ended)."""
        url = url or default_url()
        if not wait_for_health(url, timeout, pid=pid):
            gone = pid is not None and not pid_alive(pid)
            why = f"the server (pid {pid}) ended" if gone else f"not within {timeout:g} s"
            raise click.ClickException(f"{url}/health did not answer: {why}")

    @demo.command("feed")
    @click.option("--url", default=None, help="the server (default http://$AVREG_BIND)")
    @click.option("--every", type=float, default=30.0, show_default=True, help="s between photos")
    @click.option("--site-id", type=int, default=None, help="default: the demo site")
    @click.option("--rounds", type=int, default=0, help="stop after N rounds (0: run on)")
    @click.option(
        "--token-file",
        type=click.Path(dir_okay=False, path_type=Path),
        help=f"the uploader token (0600); default instance/{UPLOADER_TOKEN_FILE}",
    )
    @click.option(
        "--field",
        "field_specs",
        multiple=True,
        help="TAG=STATE: this switch stands open|closed|intermediate in the field "
        "(default: all closed, as loaded); repeatable",
    )
    @click.option(
        "--wait",
        "wait_s",
        type=float,
        default=120.0,
        show_default=True,
        help="s to wait for the server to answer /health",
    )
    def demo_feed(
        url: str | None,
        every: float,
        site_id: int | None,
        rounds: int,
        token_file: Path | None,
        field_specs: tuple[str, ...],
        wait_s: float,
    ) -> None:
        """The living demo: every --every s, each registered camera of the site uploads a
        fresh photo of its disconnector in the field's state (day or night by the site's
        local time) through POST /api/v1/cameras/{id}/photos, as a camera server would.
        Prints what changes (day and night, failures), not every round."""
        from services.demo import feed
        from services.errors import DomainError

        if every <= 0:
            raise click.BadParameter("must be > 0", param_hint="--every")
        url = url or default_url()
        overrides = {}
        for spec in field_specs:
            tag, sep, state = spec.rpartition("=")
            if not sep or not tag:
                raise click.BadParameter(f"{spec!r} is not TAG=STATE", param_hint="--field")
            overrides[tag] = state
        try:
            site = feed.demo_site_id(db.session, site_id)
            n_cameras = len(feed.feed_cameras(db.session, site))
            field = feed.field_states(db.session, site, overrides)
        except DomainError as exc:
            if exc.field == "field":
                raise click.BadParameter(exc.detail, param_hint="--field") from exc
            raise click.ClickException(exc.detail) from exc
        finally:
            db.session.rollback()
        if not n_cameras:
            raise click.ClickException(f"site {site} has no registered camera to feed")
        click.echo(
            f"feed: {n_cameras} cameras of site {site}, a photo each every {every:g} s to {url}"
        )
        # Started in the background by `make demo`, the shell may have us ignore SIGINT, and
        # a library's crash handler (glog, via pycolmap) would dump a stack on SIGTERM: both
        # stop the feed quietly instead.
        previous = signal.signal(signal.SIGINT, signal.default_int_handler)
        previous_term = signal.signal(signal.SIGTERM, _stop)
        try:
            _feed_loop(feed, url, every, site, rounds, token_file, field, wait_s)
        except KeyboardInterrupt:
            click.echo("feed: stopped")
        finally:
            signal.signal(signal.SIGINT, previous)
            signal.signal(signal.SIGTERM, previous_term)


def _feed_loop(
    feed: Any,
    url: str,
    every: float,
    site: int,
    rounds: int,
    token_file: Path | None,
    field: dict[int, str],
    wait_s: float,
) -> None:
    """Upload a round of shots every `every` s until `rounds` are done (0: until stopped)."""
    if not wait_for_health(url, wait_s):
        raise click.ClickException(f"{url}/health did not answer within {wait_s:g} s")
    path = token_file or Path(current_app.config["INSTANCE_PATH"]) / UPLOADER_TOKEN_FILE
    token, _ = saved_token(path, role="uploader", name="demo feed")
    seen: dict[int, bool] = {}  # camera → daytime of its last photo
    failing: set[int] = set()
    n = 0
    next_round = time.monotonic()
    while not rounds or n < rounds:
        try:
            shots = feed.feed_round(db.session, site, dt.datetime.now(dt.UTC), field)
        finally:
            db.session.rollback()  # each round reads the cameras' registrations afresh
        for shot in shots:
            status, answer = upload_shot(url, token, shot)
            if status == 401:  # the saved token was revoked: a new one, once
                path.unlink(missing_ok=True)
                token, _ = saved_token(path, role="uploader", name="demo feed")
                status, answer = upload_shot(url, token, shot)
            if status not in (200, 201):
                if shot.camera_id not in failing:
                    failing.add(shot.camera_id)
                    click.echo(
                        f"feed: {shot.camera_name} upload failed: {status} {answer}", err=True
                    )
                continue
            if shot.camera_id in failing:
                failing.discard(shot.camera_id)
                click.echo(f"feed: {shot.camera_name} uploads again")
            if seen.get(shot.camera_id, shot.daytime) != shot.daytime:
                light = "day" if shot.daytime else "night"
                click.echo(f"feed: {light} at the site; {shot.camera_name} shows {shot.state}")
            seen[shot.camera_id] = shot.daytime
        n += 1
        # A round slower than --every starts the next at once, without a burst to catch up.
        next_round = max(next_round + every, time.monotonic())
        if not rounds or n < rounds:
            time.sleep(max(0.0, next_round - time.monotonic()))
