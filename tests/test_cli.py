"""The command line: db upgrade, tokens create, users create, demo."""

from __future__ import annotations

from pathlib import Path

import sqlalchemy as sa

from app import create_app
from app.extensions import db


def _fresh_app(tmp_path: Path):
    return create_app(
        {
            "ENV": "testing",
            "SECRET_KEY": "k",
            "LOG_LEVEL": "WARNING",
            "JSON_LOGS": False,
            "DATABASE_URL": f"sqlite:///{tmp_path / 'cli.sqlite3'}",
            "INSTANCE_PATH": str(tmp_path / "instance"),
        }
    )


def test_db_upgrade_then_demo_then_token(tmp_path: Path):
    app = _fresh_app(tmp_path)
    runner = app.test_cli_runner()
    r = runner.invoke(args=["db", "upgrade"])
    assert r.exit_code == 0, r.output
    tables = sa.inspect(db.engine(app)).get_table_names()
    assert "registrations" in tables and "alembic_version" in tables

    r = runner.invoke(args=["demo"])
    assert r.exit_code == 0, r.output
    assert "T1" in r.output and "C5" in r.output
    # The yard's GLB for the 3D view, and one anomaly cast onto it from T1.
    assert "site model:" in r.output and "'hot contact' on the mesh" in r.output, r.output
    r2 = runner.invoke(args=["demo"])
    assert r2.exit_code == 0 and "already loaded" in r2.output

    r = runner.invoke(args=["tokens", "create", "--role", "viewer", "--name", "vr-1"])
    assert r.exit_code == 0, r.output
    token = r.output.strip().splitlines()[-1]
    client = app.test_client()
    cams = client.get("/api/v1/cameras", headers={"Authorization": f"Bearer {token}"}).get_json()
    names = sorted(c["name"] for c in cams["items"])
    assert names == ["C1", "C2", "C3", "C4", "C5", "T1", "T2", "T3"]
    # Every demo camera is calibrated: a newcomer sees registrations at once.
    for cam in cams["items"]:
        reg = client.get(
            f"/api/v1/cameras/{cam['id']}/registration",
            headers={"Authorization": f"Bearer {token}"},
        ).get_json()
        assert reg["d_pnp"] < 2.0, (cam["name"], reg["d_pnp"])
    r = runner.invoke(args=["tokens", "create", "--role", "emperor", "--name", "x"])
    assert r.exit_code != 0
    db.dispose(app)


def test_users_create(tmp_path: Path):
    app = _fresh_app(tmp_path)
    runner = app.test_cli_runner()
    runner.invoke(args=["db", "upgrade"])
    r = runner.invoke(
        args=[
            "users",
            "create",
            "--username",
            "ana",
            "--password",
            "correct horse",
            "--role",
            "operator",
        ]
    )
    assert r.exit_code == 0, r.output
    r = runner.invoke(
        args=[
            "users",
            "create",
            "--username",
            "ana",
            "--password",
            "correct horse",
            "--role",
            "operator",
        ]
    )
    assert r.exit_code != 0 and "exists" in r.output
    r = runner.invoke(
        args=["users", "create", "--username", "bo", "--password", "short", "--role", "viewer"]
    )
    assert r.exit_code != 0 and "8 characters" in r.output
    from models import User
    from services.auth import verify_password

    with app.app_context():
        user = db.session.scalar(sa.select(User).where(User.username == "ana"))
        assert user.password_hash.startswith("$argon2")
        assert verify_password(user, "correct horse") and not verify_password(user, "wrong")
    db.dispose(app)


def test_production_refuses_to_start_without_secret_key(tmp_path: Path, monkeypatch):
    import pytest

    from app.config import ConfigError

    monkeypatch.delenv("SECRET_KEY", raising=False)
    with pytest.raises(ConfigError, match="SECRET_KEY"):
        create_app(
            {
                "ENV": "production",
                "INSTANCE_PATH": str(tmp_path / "i"),
                "DATABASE_URL": f"sqlite:///{tmp_path / 'x.sqlite3'}",
            }
        )


def test_users_create_update_existing_and_set_password(tmp_path: Path):
    from models import User
    from services.auth import verify_password

    app = _fresh_app(tmp_path)
    runner = app.test_cli_runner()
    runner.invoke(args=["db", "upgrade"])
    base = ["users", "create", "--username", "cy", "--role", "viewer"]
    assert runner.invoke(args=[*base, "--password", "first password"]).exit_code == 0
    r = runner.invoke(
        args=[
            "users",
            "create",
            "--username",
            "cy",
            "--role",
            "admin",
            "--password",
            "second password",
            "--update-existing",
        ]
    )
    assert r.exit_code == 0 and "updated" in r.output, r.output
    with app.app_context():
        user = db.session.scalar(sa.select(User).where(User.username == "cy"))
        assert user.role == "admin" and verify_password(user, "second password")
    r = runner.invoke(
        args=["users", "set-password", "--username", "cy", "--password", "third one!"]
    )
    assert r.exit_code == 0, r.output
    r = runner.invoke(args=["users", "set-password", "--username", "nobody", "--password", "x" * 9])
    assert r.exit_code != 0 and "no user" in r.output
    r = runner.invoke(args=["users", "set-password", "--username", "cy", "--password", "short"])
    assert r.exit_code != 0 and "8 characters" in r.output
    with app.app_context():
        user = db.session.scalar(sa.select(User).where(User.username == "cy"))
        assert verify_password(user, "third one!") and not verify_password(user, "second password")
    db.dispose(app)
