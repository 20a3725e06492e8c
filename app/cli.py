"""Command line: `flask --app wsgi db upgrade | demo | tokens create | users create`."""

from __future__ import annotations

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
    def users_create(username: str, password: str, role: str) -> None:
        """Create a user with an argon2-hashed password."""
        from services.auth import create_user
        from services.errors import DomainError

        try:
            with db.unit_of_work() as session:
                user = create_user(session, username=username, password=password, role=role)
        except DomainError as exc:
            raise click.ClickException(exc.detail) from exc
        click.echo(f"user {user.id} {user.username} ({user.role})")

    @app.cli.command("demo")
    @click.option("--seed", default=0, show_default=True)
    def demo(seed: int) -> None:
        """Load the demo substation (paper 001's experiments T1–T3, C1–C5), calibrated."""
        from services.demo.load import load_demo

        with db.unit_of_work() as session:
            report = load_demo(session, seed=seed)
        for line in report:
            click.echo(line)
