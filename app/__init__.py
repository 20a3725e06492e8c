"""Application factory (STYLE 1): `create_app()` binds extensions late and wires blueprints."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from apiflask import APIFlask
from flask.json.provider import DefaultJSONProvider
from flask.typing import ResponseReturnValue

from app import config as config_module
from app.extensions import db

ROOT = Path(__file__).resolve().parent.parent


class AvregFlask(APIFlask):
    """APIFlask whose request boundary commits (STYLE 3): a view returns, the unit of work
    commits; an exception anywhere rolls it back (app/errors.py)."""

    def dispatch_request(self) -> ResponseReturnValue:
        rv = super().dispatch_request()
        db.commit()
        return rv


def create_app(test_config: dict[str, Any] | None = None) -> AvregFlask:
    # First: stop on SIGTERM without pycolmap's native stack trace (app/signals.py).
    from app.signals import keep_python_sigterm

    keep_python_sigterm()
    instance_path = Path(
        (test_config or {}).get("INSTANCE_PATH")
        or os.environ.get("AVREG_INSTANCE_PATH")
        or ROOT / "instance"
    )
    app = AvregFlask(
        __name__,
        instance_path=str(instance_path),
        instance_relative_config=True,
        title="avreg: augmented-virtuality registration server",
        version="0.1.0",
        spec_path="/api/v1/openapi.json",
        docs_path="/api/v1/docs",
        static_folder=str(ROOT / "static"),
    )
    _configure(app, test_config)
    _configure_json(app)
    from app.logging import configure_logging

    configure_logging(app)
    db.init_app(app)
    _configure_storage(app)
    _configure_jobs(app)
    _configure_events(app)
    _configure_latest_index(app)
    _configure_blueprints(app)
    _configure_security_headers(app)
    _configure_errors(app)
    _configure_openapi(app)
    _configure_cli(app)
    from app import metrics

    metrics.init_app(app)
    if app.config["LATEST_PHOTO_FAST_PATH"] or app.config["REGISTRATION_FAST_PATH"]:
        from app.fastpath import LatestPhotoFastPath

        app.wsgi_app = LatestPhotoFastPath(app, app.wsgi_app)  # type: ignore[method-assign]
        # app/gunicorn_worker.py answers from memory through this same object
        app.extensions["latest_fast_path"] = app.wsgi_app
    if hops := int(app.config["PROXY_HOPS"]):
        from werkzeug.middleware.proxy_fix import ProxyFix

        app.wsgi_app = ProxyFix(  # type: ignore[method-assign]
            app.wsgi_app, x_for=hops, x_proto=hops, x_host=hops
        )
    return app


def _configure(app: APIFlask, test_config: dict[str, Any] | None) -> None:
    instance = Path(app.instance_path)
    instance.mkdir(parents=True, exist_ok=True)
    app.config.update(config_module.defaults(instance))
    app.config.update(config_module.from_environment(os.environ))
    app.config.from_pyfile("config.py", silent=True)
    if test_config:
        app.config.update(test_config)
    config_module.finalise(app.config)  # type: ignore[arg-type]


class StrictJSONProvider(DefaultJSONProvider):
    """Strict JSON both ways (issue 12, item 3): bodies with bounded nesting and no NaN or
    Infinity constants; answers never carry a non-finite number (a bug surfaces as a logged
    500 rather than a document that clients cannot parse)."""

    def dumps(self, obj: Any, **kwargs: Any) -> str:
        kwargs.setdefault("allow_nan", False)
        return super().dumps(obj, **kwargs)

    def loads(self, s: str | bytes, **kwargs: Any) -> Any:
        from services import safejson

        return safejson.loads(s, field="body", allow_non_finite=True)


def _configure_json(app: APIFlask) -> None:
    app.json = StrictJSONProvider(app)


def _configure_events(app: APIFlask) -> None:
    """One event notifier per app and process; its threads start on first use (so after
    gunicorn forks a worker)."""
    from services import events

    engine = db.engine(app)
    notifier = events.make_notifier(
        engine,
        kind=app.config["EVENTS_NOTIFIER"],
        redis_url=app.config.get("REDIS_URL") or None,
        poll_interval_s=float(app.config["EVENTS_POLL_INTERVAL_S"]),
        redis_channel=app.config["EVENTS_REDIS_CHANNEL"],
        redis_fallback_interval_s=float(app.config["EVENTS_REDIS_FALLBACK_POLL_S"]),
    )
    events.attach(engine, notifier)
    app.extensions["events"] = notifier


def _configure_storage(app: APIFlask) -> None:
    from services.auth import PrincipalCache
    from services.photos.serving import BytesCache
    from services.photos.storage import storage_from_url
    from services.registration_serving import PresentationCache

    app.extensions["principal_cache"] = PrincipalCache(float(app.config["AUTH_CACHE_TTL_S"]))
    app.extensions["storage"] = storage_from_url(app.config["STORAGE_URL"])
    app.extensions["photo_cache"] = BytesCache(int(app.config["PHOTO_CACHE_BYTES"]))
    app.extensions["registration_cache"] = PresentationCache(
        int(app.config["REGISTRATION_CACHE_ENTRIES"])
    )


def _configure_latest_index(app: APIFlask) -> None:
    """The latest photo per camera in memory, kept current by the event log (issue 19)."""
    from app.fastpath import LATEST_CACHE
    from services.photos.latest_index import LatestIndex

    app.extensions["latest_index"] = LatestIndex(
        db.engine(app),
        app.extensions["events"],
        cache_control=LATEST_CACHE,
        local_path=app.extensions["storage"].local_path,
        max_age_s=float(app.config["LATEST_INDEX_MAX_AGE_S"]),
    )


def _configure_jobs(app: APIFlask) -> None:
    from services.jobs import JobContext, JobQueue, JobSettings

    context = JobContext(storage=app.extensions["storage"], config=dict(app.config))
    app.extensions["jobs"] = JobQueue(
        app.config["JOBS_URL"],
        db.session_factory(app),
        context,
        JobSettings.from_config(app.config),
        name=app.config["JOBS_QUEUE"],
    )


def _configure_blueprints(app: APIFlask) -> None:
    from app.api import bp as api_bp
    from app.api.health import health_status

    app.register_blueprint(api_bp)

    from app import admin

    admin.init_app(app)

    @app.get("/")
    @app.doc(hide=True)
    def root() -> Any:
        from flask import redirect, url_for

        return redirect(url_for("admin.dashboard"))

    @app.get("/favicon.ico")
    @app.doc(hide=True)
    def favicon() -> Any:
        """Browsers ask for /favicon.ico on every page; the SVG icon, cached a day."""
        from flask import send_from_directory

        response = send_from_directory(
            app.static_folder or "static", "admin/favicon.svg", mimetype="image/svg+xml"
        )
        response.cache_control.max_age = 86400
        response.cache_control.public = True
        return response

    @app.get("/health")
    @app.doc(hide=True)
    def root_health() -> tuple[dict[str, str], int]:
        return health_status()

    @app.get("/metrics")
    @app.doc(hide=True)
    def root_metrics() -> Any:
        from app.metrics import scrape

        return scrape()


def _configure_security_headers(app: APIFlask) -> None:
    from app.headers import configure_security_headers

    configure_security_headers(app)


def _configure_errors(app: APIFlask) -> None:
    from app.errors import register_error_handlers

    register_error_handlers(app)


def _configure_openapi(app: APIFlask) -> None:
    from app.openapi import docs_csp, finish_spec

    app.spec_processor(finish_spec)
    app.config["DOCS_DECORATORS"] = [docs_csp]


def _configure_cli(app: APIFlask) -> None:
    from app.cli import register_commands

    register_commands(app)
