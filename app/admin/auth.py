"""Sign-in for people (issue 5 §1): Flask-Login sessions over argon2 passwords, roles shared
with the API tokens (services/auth.ROLE_GRANTS), CSRF on every form (Flask-WTF), and a
rate-limited sign-in form."""

from __future__ import annotations

from collections.abc import Callable
from functools import wraps
from typing import Any, TypeVar
from urllib.parse import urlsplit

from flask import abort, current_app, flash, redirect, render_template, request, session, url_for
from flask_login import LoginManager, current_user, login_required, login_user, logout_user
from flask_wtf import FlaskForm
from werkzeug.wrappers import Response
from wtforms import PasswordField, StringField
from wtforms.validators import DataRequired, Length

from app.admin import bp
from app.extensions import db, limiter
from models import User
from services import sessions
from services.auth import ROLE_GRANTS, Principal, authenticate_user

F = TypeVar("F", bound=Callable[..., Any])


class SessionUser:
    """The signed-in person as Flask-Login sees them. The id is the clear id of their row in
    `user_sessions` (services/sessions.py), so ending that row ends the session."""

    is_active = True
    is_authenticated = True
    is_anonymous = False

    def __init__(self, user: User, session_id: str) -> None:
        self.id = user.id
        self.username = user.username
        self.role = user.role
        self._session_id = session_id

    def get_id(self) -> str:
        return self._session_id

    @property
    def roles(self) -> frozenset[str]:
        return ROLE_GRANTS[self.role]

    def can(self, role: str) -> bool:
        return role in self.roles

    def principal(self) -> Principal:
        return Principal(name=self.username, role=self.role, user_id=self.id)


def _client() -> sessions.Client:
    return sessions.Client(
        user_agent=request.headers.get("User-Agent", ""), address=request.remote_addr
    )


def configure_login(manager: LoginManager) -> None:
    manager.login_view = "admin.login"
    manager.login_message = "Sign in to continue."
    manager.login_message_category = "info"
    # Flask-Login's own protection only marks a *permanent* session "not fresh" when the
    # client changes, and every session here is permanent; services/sessions.py binds the
    # session to its User-Agent (and, if configured, address) and revokes it on a mismatch.
    manager.session_protection = None

    @manager.user_loader
    def _load(session_id: str) -> SessionUser | None:
        # Every request with a session cookie comes here once (the admin pages and the
        # API's session fallback in app/auth.py alike).
        resumed = sessions.resume_session(
            db.session,
            session_id,
            _client(),
            bind_address=bool(current_app.config["SESSION_BIND_ADDRESS"]),
        )
        if resumed.ended:
            # Kept even if this request fails: the loader is this revocation's boundary.
            db.commit()
            current_app.logger.warning(
                "session ended: %s", resumed.reason, extra={"user": resumed.username}
            )
        if resumed.row is None:
            # Forget the dead id (not the whole session: the page may have put its CSRF
            # token there already).
            for key in ("_user_id", "_fresh", "_id"):
                session.pop(key, None)
            return None
        return SessionUser(resumed.row.user, session_id)


def role_required(role: str) -> Callable[[F], F]:
    """Signed in and holding `role` (cumulative: admin ⊇ operator ⊇ viewer), else 403."""

    def decorate(view: F) -> F:
        @wraps(view)
        @login_required
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            if not current_user.can(role):
                abort(403)
            return view(*args, **kwargs)

        return wrapper  # type: ignore[return-value]

    return decorate


class LoginForm(FlaskForm):  # type: ignore[misc]
    username = StringField("Username", validators=[DataRequired(), Length(max=80)])
    password = PasswordField("Password", validators=[DataRequired(), Length(max=1024)])


def _safe_next(target: str | None) -> str:
    """Only a path on this site (no scheme, no host): an open redirect is refused."""
    if target:
        parts = urlsplit(target)
        if not parts.scheme and not parts.netloc and target.startswith("/admin"):
            return target
    return url_for("admin.dashboard")


def _login_limit() -> str:
    return str(current_app.config["LOGIN_RATE_LIMIT"])


@bp.route("/login", methods=["GET", "POST"])
@limiter.limit(_login_limit, methods=["POST"])
def login() -> Response | str | tuple[str, int]:
    form = LoginForm()
    if form.validate_on_submit():
        user = authenticate_user(db.session, form.username.data or "", form.password.data or "")
        if user is not None:
            if current_user.is_authenticated:  # signing in over a live session ends it
                sessions.end_session(db.session, current_user.get_id(), sessions.SIGNED_OUT)
            session.clear()  # no fixation: a fresh session for the signed-in person
            session.permanent = True
            _, session_id = sessions.start_session(
                db.session,
                user,
                _client(),
                lifetime_s=current_app.permanent_session_lifetime.total_seconds(),
            )
            login_user(SessionUser(user, session_id))
            current_app.logger.info("sign-in", extra={"user": user.username})
            return redirect(_safe_next(request.args.get("next")))
        form.password.errors = [*form.password.errors, "Wrong username or password."]
        return render_template("admin/login.html", form=form), 401
    status = 400 if request.method == "POST" else 200
    return render_template("admin/login.html", form=form), status


@bp.post("/logout")
@login_required
def logout() -> Response:
    sessions.end_session(db.session, current_user.get_id(), sessions.SIGNED_OUT)
    logout_user()
    session.clear()
    flash("Signed out.", "info")
    return redirect(url_for("admin.login"))
