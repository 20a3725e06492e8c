"""Expensive databases built once per test session (per xdist worker) and copied per test.

The demo site: loading the substation renders and stores ~40 photos (about 10 s of CPU);
tests that only need it loaded, and then exercise the feed, inference or the alarm clock on
it, start from a copy: the SQLite file (through SQLite's backup API, so WAL pages come
along) and the file storage. The load is deterministic for given arguments (seed 0, an
injected clock), so a copy holds exactly what a fresh load would; each template is keyed by
those arguments. The browser tests' fresh install (tests/ui/conftest.py) is copied the same
way."""

from __future__ import annotations

import shutil
import sqlite3
from collections.abc import Callable
from pathlib import Path
from typing import Any

DB_NAME = "test.sqlite3"


def sqlite_url(root: Path) -> str:
    return f"sqlite:///{root / DB_NAME}"


def build_template(root: Path, make_app: Callable[[Path, str], Any], **load_kwargs: Any) -> Path:
    """Create the schema and load the demo into `root` (database and instance/photos)."""
    from app.extensions import db, storage
    from models import Base
    from services.demo.load import load_demo

    app = make_app(root, sqlite_url(root))
    try:
        Base.metadata.create_all(db.engine(app))  # as the `app` fixture does
        with app.app_context(), db.unit_of_work() as session:
            load_demo(session, storage=storage(), **load_kwargs)
    finally:
        db.dispose(app)
    return root


def copy_sqlite(src: Path, dest: Path) -> None:
    """A consistent copy of a SQLite database through its backup API (WAL pages included)."""
    source, target = sqlite3.connect(src), sqlite3.connect(dest)
    try:
        source.backup(target)
    finally:
        target.close()
        source.close()


def copy_template(template: Path, dest: Path) -> Path:
    """Copy a template's database and instance folder (photo storage) into `dest`."""
    dest.mkdir(parents=True, exist_ok=True)
    copy_sqlite(template / DB_NAME, dest / DB_NAME)
    if (template / "instance").is_dir():
        shutil.copytree(template / "instance", dest / "instance", dirs_exist_ok=True)
    return dest
