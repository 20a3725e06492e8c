"""The operators' web UI under /admin (DESIGN §1, §2): server-rendered Jinja with htmx for
forms, three.js for the 3D view, and the JSON API (cookie-authenticated, CSRF-checked) for
what the pages do in the browser."""

from __future__ import annotations

from flask import Blueprint, Flask

bp = Blueprint(
    "admin",
    __name__,
    url_prefix="/admin",
    template_folder="templates",
)


def init_app(app: Flask) -> None:
    from app.admin import auth
    from app.api import bp as api_bp
    from app.extensions import csrf, limiter, login_manager

    login_manager.init_app(app)
    auth.configure_login(login_manager)
    csrf.init_app(app)
    # The API authenticates by bearer token; a browser session calling it is checked for
    # the CSRF header in app/auth.py instead (a token cannot be forged cross-site).
    csrf.exempt(api_bp)
    limiter.init_app(app)
    app.register_blueprint(bp)
    app.jinja_env.globals["asset_version"] = app.config.get("ASSET_VERSION", "1")


from app.admin import alarms as _alarms  # noqa: E402,F401
from app.admin import auth as _auth  # noqa: E402,F401  (views register on bp)
from app.admin import camera as _camera  # noqa: E402,F401
from app.admin import scene as _scene  # noqa: E402,F401
from app.admin import setup as _setup  # noqa: E402,F401
