"""Extensions created unbound and bound late with init_app (STYLE 1)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from flask import Flask, g
from flask_limiter import Limiter
from flask_limiter.util import get_remote_address
from flask_login import LoginManager
from flask_wtf.csrf import CSRFProtect
from sqlalchemy import Engine, create_engine, event
from sqlalchemy.orm import Session, sessionmaker


class Database:
    """Engine per app, one session per request/CLI command; the boundary commits (STYLE 3)."""

    def __init__(self) -> None:
        self._apps: dict[int, tuple[Engine, sessionmaker[Session]]] = {}

    def init_app(self, app: Flask) -> None:
        url: str = app.config["DATABASE_URL"]
        kwargs: dict[str, Any] = {}
        if url.startswith("sqlite"):
            kwargs["connect_args"] = {
                "check_same_thread": False,
                "timeout": app.config["SQLITE_BUSY_TIMEOUT_MS"] / 1000,
            }
        else:
            kwargs["pool_pre_ping"] = True
        engine = create_engine(url, **kwargs)
        if url.startswith("sqlite"):
            _configure_sqlite(engine, app.config["SQLITE_BUSY_TIMEOUT_MS"])
        factory = sessionmaker(engine, expire_on_commit=False)
        self._apps[id(app)] = (engine, factory)
        app.extensions["db"] = self
        app.teardown_appcontext(self._close_session)

    def session_factory(self, app: Flask) -> sessionmaker[Session]:
        """For workers and threads that need sessions outside a request."""
        return self._apps[id(app)][1]

    def engine(self, app: Flask | None = None) -> Engine:
        from flask import current_app

        return self._apps[id(app or current_app._get_current_object())][0]  # type: ignore[attr-defined]

    @property
    def session(self) -> Session:
        """The session of the current request or command, created on first use."""
        from flask import current_app

        if "db_session" not in g:
            factory = self._apps[id(current_app._get_current_object())][1]  # type: ignore[attr-defined]
            g.db_session = factory()
        session: Session = g.db_session
        return session

    def has_session(self) -> bool:
        return "db_session" in g

    def commit(self) -> None:
        if self.has_session():
            g.db_session.commit()

    def rollback(self) -> None:
        if self.has_session():
            g.db_session.rollback()

    @contextmanager
    def unit_of_work(self) -> Iterator[Session]:
        """For CLI commands and jobs: one transaction, committed or rolled back."""
        session = self.session
        try:
            yield session
            session.commit()
        except BaseException:
            session.rollback()
            raise

    def _close_session(self, exc: BaseException | None) -> None:
        session: Session | None = g.pop("db_session", None)
        if session is not None:
            if exc is not None:
                session.rollback()
            session.close()

    def dispose(self, app: Flask) -> None:
        engine, _ = self._apps.pop(id(app))
        if (index := app.extensions.get("latest_index")) is not None:
            index.stop()  # its thread reads the events table: done before the pool goes
        if (notifier := app.extensions.get("events")) is not None:
            notifier.stop()  # the index kept its follower busy; nothing listens any more
        engine.dispose()


def _configure_sqlite(engine: Engine, busy_timeout_ms: int) -> None:
    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn: Any, _record: Any) -> None:
        cur = dbapi_conn.cursor()
        # WAL lets readers (VR clients) go on while a writer commits (DESIGN §12).
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute("PRAGMA foreign_keys=ON")
        cur.execute(f"PRAGMA busy_timeout={int(busy_timeout_ms)}")
        cur.execute("PRAGMA synchronous=NORMAL")
        cur.close()


db = Database()

# The admin UI's people: sessions, CSRF on every form and cookie-authenticated API call,
# and the sign-in rate limit (app/admin/auth.py configures them).
login_manager = LoginManager()
csrf = CSRFProtect()
limiter = Limiter(key_func=get_remote_address, default_limits=[])


def storage() -> Any:
    """The photo storage of the current app (services/photos/storage.py)."""
    from flask import current_app

    return current_app.extensions["storage"]


def photo_cache() -> Any:
    from flask import current_app

    return current_app.extensions["photo_cache"]


def jobs() -> Any:
    """The job queue of the current app (services/jobs.py)."""
    from flask import current_app

    return current_app.extensions["jobs"]
