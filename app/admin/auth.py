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
from services.auth import ROLE_GRANTS, Principal, authenticate_user, session_fingerprint

F = TypeVar("F", bound=Callable[..., Any])


class SessionUser:
    """The signed-in person as Flask-Login sees them. The id carries a fingerprint of the
    password hash and role, so changing either ends older sessions."""

    is_active = True
    is_authenticated = True
    is_anonymous = False

    def __init__(self, user: User) -> None:
        self.id = user.id
        self.username = user.username
        self.role = user.role
        self._fingerprint = session_fingerprint(user)

    def get_id(self) -> str:
        return f"{self.id}.{self._fingerprint}"

    @property
    def roles(self) -> frozenset[str]:
        return ROLE_GRANTS[self.role]

    def can(self, role: str) -> bool:
        return role in self.roles

    def principal(self) -> Principal:
        return Principal(name=self.username, role=self.role, user_id=self.id)


def configure_login(manager: LoginManager) -> None:
    manager.login_view = "admin.login"
    manager.login_message = "Sign in to continue."
    manager.login_message_category = "info"
    # "strong": a session whose client address or user agent changed is dropped.
    manager.session_protection = "strong"

    @manager.user_loader
    def _load(session_id: str) -> SessionUser | None:
        user_id, _, fingerprint = session_id.partition(".")
        if not user_id.isdigit():
            return None
        user = db.session.get(User, int(user_id))
        if user is None or not user.active or session_fingerprint(user) != fingerprint:
            return None
        return SessionUser(user)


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
            session.clear()  # no fixation: a fresh session for the signed-in person
            session.permanent = True
            login_user(SessionUser(user))
            current_app.logger.info("sign-in", extra={"user": user.username})
            return redirect(_safe_next(request.args.get("next")))
        form.password.errors = [*form.password.errors, "Wrong username or password."]
        return render_template("admin/login.html", form=form), 401
    status = 400 if request.method == "POST" else 200
    return render_template("admin/login.html", form=form), status


@bp.post("/logout")
@login_required
def logout() -> Response:
    logout_user()
    session.clear()
    flash("Signed out.", "info")
    return redirect(url_for("admin.login"))
