"""Command line: `flask --app wsgi db upgrade | tokens create | users … | worker`; the demo's
commands are in app/cli_demo.py, SCADA and alarms in app/cli_scada.py."""

from __future__ import annotations

import os
from pathlib import Path

import click
from alembic import command
from alembic.config import Config as AlembicConfig
from flask import Flask, current_app

from app.extensions import db

ROOT = Path(__file__).resolve().parent.parent


def alembic_config(url: str) -> AlembicConfig:
    cfg = AlembicConfig()
    cfg.set_main_option("script_location", str(ROOT / "migrations"))
    cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return cfg


def register_commands(app: Flask) -> None:
    from app.cli_demo import register_demo_commands
    from app.cli_scada import register_scada_commands

    register_scada_commands(app)
    register_demo_commands(app)

    @app.cli.group("db")
    def db_group() -> None:
        """Database migrations (Alembic) for the database DATABASE_URL names."""

    @db_group.command("upgrade")
    @click.argument("revision", default="head")
    def upgrade(revision: str) -> None:
        """Migrate up to REVISION (default: head)."""
        command.upgrade(alembic_config(current_app.config["DATABASE_URL"]), revision)
        click.echo(f"database at {revision}")

    @db_group.command("downgrade")
    @click.argument("revision")
    def downgrade(revision: str) -> None:
        """Migrate down to REVISION."""
        command.downgrade(alembic_config(current_app.config["DATABASE_URL"]), revision)

    @db_group.command("current")
    def current() -> None:
        """Show the database's revision."""
        command.current(alembic_config(current_app.config["DATABASE_URL"]))

    @db_group.command("check")
    def check() -> None:
        """Fail if the models and the migrated schema disagree."""
        command.check(alembic_config(current_app.config["DATABASE_URL"]))

    @db_group.command("revision")
    @click.option("-m", "--message", required=True)
    def revision(message: str) -> None:
        """Autogenerate a new migration from the models."""
        command.revision(
            alembic_config(current_app.config["DATABASE_URL"]), message=message, autogenerate=True
        )

    @app.cli.group("tokens")
    def tokens_group() -> None:
        """API tokens."""

    @tokens_group.command("create")
    @click.option(
        "--role",
        required=True,
        type=click.Choice(["viewer", "operator", "admin", "uploader", "scada"]),
    )
    @click.option("--name", required=True)
    def tokens_create(role: str, name: str) -> None:
        """Create a token; the token is printed alone on the last line."""
        from services.auth import create_token

        with db.unit_of_work() as session:
            token, clear = create_token(session, name=name, role=role)
            click.echo(f"token {token.id} ({token.name}, role {token.role}); shown once:")
        click.echo(clear)

    @tokens_group.command("list")
    def tokens_list() -> None:
        """List tokens."""
        from services.auth import list_tokens

        for t in list_tokens(db.session):
            state = "revoked" if t.revoked_at else "active"
            click.echo(f"{t.id}\t{t.prefix}…\t{t.role}\t{state}\t{t.name}")

    @tokens_group.command("revoke")
    @click.argument("token_id", type=int)
    def tokens_revoke(token_id: int) -> None:
        """Revoke a token."""
        from services.auth import revoke_token

        with db.unit_of_work() as session:
            revoke_token(session, token_id)
        click.echo(f"token {token_id} revoked")

    @app.cli.group("users")
    def users_group() -> None:
        """People who sign in to the admin UI."""

    @users_group.command("create")
    @click.option("--username", required=True)
    @click.option("--password", required=True)
    @click.option(
        "--role",
        required=True,
        type=click.Choice(["viewer", "operator", "admin", "uploader", "scada"]),
    )
    @click.option(
        "--update-existing",
        is_flag=True,
        help="if the user exists, set this password and role instead of failing",
    )
    def users_create(username: str, password: str, role: str, update_existing: bool) -> None:
        """Create a user with an argon2-hashed password (they sign in at /admin/login)."""
        from services.auth import create_user, update_user
        from services.errors import Conflict, DomainError

        try:
            with db.unit_of_work() as session:
                try:
                    user = create_user(session, username=username, password=password, role=role)
                    verb = "created"
                except Conflict:
                    if not update_existing:
                        raise
                    session.rollback()
                    user = update_user(session, username, password=password, role=role)
                    verb = "updated"
        except DomainError as exc:
            raise click.ClickException(exc.detail) from exc
        click.echo(f"user {user.id} {user.username} ({user.role}) {verb}")

    @users_group.command("set-password")
    @click.option("--username", required=True)
    @click.option("--password", required=True)
    def users_set_password(username: str, password: str) -> None:
        """A new password; the user's open sessions end."""
        from services.auth import update_user
        from services.errors import DomainError

        try:
            with db.unit_of_work() as session:
                user = update_user(session, username, password=password)
        except DomainError as exc:
            raise click.ClickException(exc.detail) from exc
        click.echo(f"user {user.id} {user.username}: password changed")

    @users_group.command("end-sessions")
    @click.option("--username", required=True)
    def users_end_sessions(username: str) -> None:
        """End every sign-in session of a user (they must sign in again)."""
        from services.errors import DomainError
        from services.sessions import end_sessions_of

        try:
            with db.unit_of_work() as session:
                ended = end_sessions_of(session, username)
        except DomainError as exc:
            raise click.ClickException(exc.detail) from exc
        click.echo(f"user {username}: {ended} session(s) ended")

    @users_group.command("sessions")
    @click.option("--username", required=True)
    def users_sessions(username: str) -> None:
        """List a user's live sign-in sessions."""
        from services.errors import DomainError
        from services.sessions import list_user_sessions

        try:
            rows = list_user_sessions(db.session, username)
        except DomainError as exc:
            raise click.ClickException(exc.detail) from exc
        for s in rows:
            seen = s.last_seen_at.isoformat(timespec="seconds")
            click.echo(f"{s.id}\t{seen}\t{s.address or '-'}\t{s.user_agent}")

    _register_photo_commands(app)

    @app.cli.command("worker")
    @click.option("--threads", type=int, default=None, help="default: WORKER_THREADS")
    def worker(threads: int | None) -> None:
        """Run background jobs (state inference, trajectories, point clouds) and the
        periodic alarm evaluation until stopped (SIGTERM/Ctrl-C hands running jobs back)."""
        from app.worker import run_worker

        if not current_app.testing:
            # Job metrics go to the folder gunicorn's /metrics reads (services/metrics.py);
            # set before anything imports prometheus_client.
            folder = os.environ.setdefault(
                "PROMETHEUS_MULTIPROC_DIR", current_app.config["METRICS_DIR"]
            )
            os.makedirs(folder, exist_ok=True)
        run_worker(
            current_app._get_current_object(), threads or int(current_app.config["WORKER_THREADS"])
        )  # type: ignore[attr-defined]


def _ingest_one(camera_id: int, uploaded_by: str):  # type: ignore[no-untyped-def]
    """Each file in its own transaction: a bad file does not undo the good ones."""
    from app.extensions import storage
    from services.photos.ingest import ingest_photo

    cfg = current_app.config

    def ingest_one(data: bytes, captured_at):  # type: ignore[no-untyped-def]
        with db.unit_of_work() as session:
            return ingest_photo(
                session,
                storage(),
                camera_id,
                data,
                captured_at=captured_at,
                uploaded_by=uploaded_by,
                max_bytes=cfg["PHOTO_MAX_BYTES"],
                max_pixels=cfg["PHOTO_MAX_PIXELS"],
                max_clock_skew_s=float(cfg["PHOTO_MAX_CLOCK_SKEW_S"]),
            )

    return ingest_one


def _register_photo_commands(app: Flask) -> None:
    from services.errors import DomainError

    @app.cli.group("photos")
    def photos_group() -> None:
        """Photo import, watching, replay and storage sweeps."""

    @photos_group.command("import")
    @click.argument("folder", type=click.Path(file_okay=False, path_type=Path))
    @click.option("--camera", "camera_id", type=int, required=True)
    @click.option("--recursive", is_flag=True)
    def photos_import(folder: Path, camera_id: int, recursive: bool) -> None:
        """Import every JPEG/PNG/TIFF of FOLDER as photos of a camera."""
        from services.catalog import get_camera
        from services.photos.importer import image_files, import_files

        try:
            get_camera(db.session, camera_id)
            paths = image_files(folder, recursive=recursive)
        except DomainError as exc:
            raise click.ClickException(exc.detail) from exc
        report = import_files(paths, _ingest_one(camera_id, f"import:{folder.name}"))
        for line in report.lines():
            click.echo(line)

    @photos_group.command("watch")
    @click.argument("folder", type=click.Path(file_okay=False, path_type=Path))
    @click.option("--camera", "camera_id", type=int, required=True)
    @click.option("--interval", default=1.0, show_default=True, help="seconds between polls")
    @click.option(
        "--move-to",
        type=click.Path(file_okay=False, path_type=Path),
        help="move each file here once it is stored (else it is left in place)",
    )
    def photos_watch(folder: Path, camera_id: int, interval: float, move_to: Path | None) -> None:
        """Watch FOLDER and import each new file once it has stopped growing."""
        from services.catalog import get_camera
        from services.photos.importer import watch

        try:
            get_camera(db.session, camera_id)
        except DomainError as exc:
            raise click.ClickException(exc.detail) from exc

        def after(path: Path, outcome: str) -> None:
            if move_to is not None and not outcome.startswith("rejected"):
                move_to.mkdir(parents=True, exist_ok=True)
                path.replace(move_to / path.name)

        click.echo(f"watching {folder} for camera {camera_id} (Ctrl-C to stop)")
        try:
            for path, outcome in watch(
                folder, _ingest_one(camera_id, "watch"), interval_s=interval, after=after
            ):
                click.echo(f"{path.name}: {outcome}")
        except KeyboardInterrupt:
            click.echo("stopped")

    @photos_group.command("replay")
    @click.argument("folder", type=click.Path(file_okay=False, path_type=Path))
    @click.option("--camera", "camera_id", type=int, required=True)
    @click.option("--speed", default=1.0, show_default=True, help="N× real time")
    @click.option("--keep-times", is_flag=True, help="keep the original capture times")
    def photos_replay(folder: Path, camera_id: int, speed: float, keep_times: bool) -> None:
        """Feed a timestamped folder in capture order at N× speed (paper 001 §6)."""
        from services.catalog import get_camera
        from services.photos.importer import image_files, replay

        try:
            get_camera(db.session, camera_id)
            paths = image_files(folder)
            for path, stamp, outcome in replay(
                paths, _ingest_one(camera_id, "replay"), speed=speed, keep_times=keep_times
            ):
                click.echo(f"{stamp.isoformat()} {path.name}: {outcome}")
        except DomainError as exc:
            raise click.ClickException(exc.detail) from exc

    @photos_group.command("sweep")
    @click.option(
        "--grace",
        "grace_s",
        type=float,
        default=None,
        help="seconds: younger files may belong to uploads in flight",
    )
    @click.option("--dry-run", is_flag=True)
    @click.option(
        "--delete-missing", is_flag=True, help="also delete photo rows whose file is gone"
    )
    def photos_sweep(grace_s: float | None, dry_run: bool, delete_missing: bool) -> None:
        """Remove files without a photo row and stale temporary files; report rows
        without a file."""
        from app.extensions import storage
        from services.photos.sweep import sweep

        grace = current_app.config["PHOTO_SWEEP_GRACE_S"] if grace_s is None else grace_s
        with db.unit_of_work() as session:
            report = sweep(
                session, storage(), grace_s=grace, dry_run=dry_run, delete_missing=delete_missing
            )
        for line in report.lines(dry_run=dry_run):
            click.echo(line)
