"""Migrations: empty → head on SQLite and PostgreSQL, models and schema agree, one head,
and down to base and up again (STYLE 7)."""

from __future__ import annotations

from pathlib import Path

import sqlalchemy as sa
from alembic import command
from alembic.script import ScriptDirectory

from app.cli import alembic_config
from models import Base


def test_there_is_one_head():
    heads = ScriptDirectory.from_config(alembic_config("sqlite://")).get_heads()
    assert len(heads) == 1, heads


def _roundtrip(url: str) -> None:
    cfg = alembic_config(url)
    command.upgrade(cfg, "head")
    command.check(cfg)  # raises if the models and the migrated schema disagree
    engine = sa.create_engine(url)
    tables = set(sa.inspect(engine).get_table_names()) - {"alembic_version"}
    assert tables == set(Base.metadata.tables)
    engine.dispose()
    command.downgrade(cfg, "base")
    engine = sa.create_engine(url)
    assert set(sa.inspect(engine).get_table_names()) <= {"alembic_version"}
    engine.dispose()
    command.upgrade(cfg, "head")


def test_sqlite_empty_to_head(tmp_path: Path):
    _roundtrip(f"sqlite:///{tmp_path / 'm.sqlite3'}")


def test_postgresql_empty_to_head(fresh_pg_database: str):
    _roundtrip(fresh_pg_database)
