"""The operators' web UI under /admin (DESIGN §1, §2): server-rendered Jinja with htmx for
forms, three.js for the 3D view, and the JSON API (cookie-authenticated, CSRF-checked) for
what the pages do in the browser."""

from __future__ import annotations

from typing import Any

from flask import Blueprint, Flask, Response, request

bp = Blueprint(
    "admin",
    __name__,
    url_prefix="/admin",
    template_folder="templates",
)


def _skip_session_for_cookieless_requests(app: Flask, manager: Any) -> None:
    """Flask-Login reads the session after every request, which marks every answer
    `Vary: Cookie` — photos and API answers to bearer-token clients included, which would
    defeat shared caches. Only requests that bring a session cookie get that step."""
    funcs = app.after_request_funcs.setdefault(None, [])
    original = manager._update_remember_cookie
    funcs[:] = [f for f in funcs if f != original]

    def update_remember_cookie(response: Response) -> Response:
        cookie = app.config["SESSION_COOKIE_NAME"]
        if cookie in request.cookies or request.path.startswith("/admin"):
            return original(response)  # type: ignore[no-any-return]
        return response

    funcs.append(update_remember_cookie)


UNSAFE = frozenset({"POST", "PUT", "PATCH", "DELETE"})
OPEN_FORMS = frozenset({"admin.login"})  # the only form a signed-out browser may send


def _guard_form_bodies() -> Any:
    from flask import abort, current_app
    from flask_login import current_user

    from app.extensions import login_manager

    if request.method not in UNSAFE or not request.path.startswith("/admin"):
        return None
    limit = int(current_app.config["ADMIN_FORM_MAX_BYTES"])
    if request.content_length is not None and request.content_length > limit:
        abort(413, f"a form of {request.content_length} bytes; at most {limit} are accepted")
    request.max_content_length = limit
    if request.endpoint not in OPEN_FORMS and not current_user.is_authenticated:
        return login_manager.unauthorized()
    return None


def init_app(app: Flask) -> None:
    from app.admin import auth
    from app.api import bp as api_bp
    from app.extensions import csrf, limiter, login_manager

    login_manager.init_app(app)
    _skip_session_for_cookieless_requests(app, login_manager)
    auth.configure_login(login_manager)
    # Before CSRFProtect, which parses the form to find its token: an unsigned-in POST is
    # refused, and every form capped, before a byte of its body is read (issue 12, item 1).
    app.before_request(_guard_form_bodies)
    csrf.init_app(app)
    # The API authenticates by bearer token; a browser session calling it is checked for
    # the CSRF header in app/auth.py instead (a token cannot be forged cross-site).
    csrf.exempt(api_bp)
    limiter.init_app(app)
    app.register_blueprint(bp)
    app.jinja_env.globals["asset_version"] = app.config.get("ASSET_VERSION", "1")
    app.jinja_env.filters["localtime"] = localtime
    app.jinja_env.globals["time_tag"] = time_tag


TIME_FORMAT = "%Y-%m-%d %H:%M:%S %Z"


def localtime(value: Any, tz: str | None = None) -> str:
    """One format for every time the UI shows (issue 15 §3): `2026-12-17 00:49:31 CET`, in
    the site's time zone (UTC when none); static/admin/admin.js `avreg.formatTime` writes
    the same in the browser."""
    import datetime as dt
    from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

    if value is None:
        return "—"
    if isinstance(value, str):
        value = dt.datetime.fromisoformat(value)
    if value.tzinfo is None:
        value = value.replace(tzinfo=dt.UTC)
    try:
        zone: dt.tzinfo = ZoneInfo(tz or "UTC")
    except (ZoneInfoNotFoundError, ValueError):
        zone = dt.UTC
    return value.astimezone(zone).strftime(TIME_FORMAT)


def time_tag(value: Any, tz: str | None = None) -> Any:
    """`<time>` with the site-local text and the UTC ISO time on hover (`title`)."""
    import datetime as dt

    from markupsafe import Markup, escape

    if value is None:
        return Markup("—")
    if isinstance(value, str):
        value = dt.datetime.fromisoformat(value)
    if value.tzinfo is None:
        value = value.replace(tzinfo=dt.UTC)
    iso = value.astimezone(dt.UTC).isoformat().replace("+00:00", "Z")
    text = escape(localtime(value, tz))
    return Markup(f'<time datetime="{escape(iso)}" title="{escape(iso)}">{text}</time>')


import app.admin.annotations as _annotations  # noqa: E402,F401  (`from` would find __future__'s)
from app.admin import alarms as _alarms  # noqa: E402,F401
from app.admin import auth as _auth  # noqa: E402,F401  (views register on bp)
from app.admin import camera as _camera  # noqa: E402,F401
from app.admin import inspection as _inspection  # noqa: E402,F401
from app.admin import overview as _overview  # noqa: E402,F401
from app.admin import scene as _scene  # noqa: E402,F401
from app.admin import setup as _setup  # noqa: E402,F401
from app.admin import tours as _tours  # noqa: E402,F401
