"""Bearer tokens with cumulative roles (DESIGN §4, §6)."""

from __future__ import annotations

from typing import Any

from apiflask import HTTPTokenAuth
from flask import current_app, g, request
from werkzeug.exceptions import Forbidden

from app.extensions import db
from services.auth import Principal, PrincipalCache, authenticate_token


class TokenOrSessionAuth(HTTPTokenAuth):
    """Bearer tokens for machines; without an Authorization header, the admin UI's signed-in
    session (its pages call this API from the browser)."""

    def authenticate(self, auth: Any, stored_password: Any) -> Any:
        if "preauthenticated" in g:
            return g.preauthenticated  # checked before the body was read (preauthenticate)
        if getattr(auth, "token", None):
            return super().authenticate(auth, stored_password)
        if "Authorization" in request.headers:
            return None  # a malformed or foreign Authorization header is not a session
        principal = _session_principal()
        if principal is not None:
            g.principal = principal
        return principal


token_auth = TokenOrSessionAuth(
    scheme="Bearer",
    description="`Authorization: Bearer <token>`; create one with "
    "`flask --app wsgi tokens create --role ROLE --name NAME`. The admin UI's pages call "
    "the API with their session cookie instead, sending `X-CSRFToken` on unsafe methods.",
)


def preauthenticate(view: Any) -> Any:
    """Authenticate and authorise a request for `view` from its headers alone, before its
    body is read; answers (returns) the same 401/403 the view's `auth_required` would, or
    None. The view's own check then reuses the principal found here."""
    spec = getattr(view, "_spec", None) or {}
    auth = spec.get("auth")
    if auth is None:
        return None
    roles = spec.get("roles") or None
    credentials = auth.get_auth()
    user = auth.authenticate(credentials, auth.get_auth_password(credentials))
    if user in (False, None):
        return auth.auth_error_callback(401)
    if not auth.authorize(roles, user, credentials):
        return auth.auth_error_callback(403)
    g.preauthenticated = user
    return None


def principal_cache() -> PrincipalCache:
    cache: PrincipalCache = current_app.extensions["principal_cache"]
    return cache


SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})


def _session_principal() -> Principal | None:
    """A person signed in to the admin UI calling the API from its pages: the session
    cookie stands for a token, and every unsafe request must carry the page's CSRF token
    in `X-CSRFToken` (SameSite=Lax alone does not stop a same-site attacker)."""
    from flask_login import current_user
    from flask_wtf.csrf import ValidationError, validate_csrf

    if not current_user.is_authenticated:
        return None
    if request.method not in SAFE_METHODS:
        try:
            validate_csrf(request.headers.get("X-CSRFToken"))
        except ValidationError as exc:
            raise Forbidden(
                f"a signed-in browser must send the page's CSRF token in X-CSRFToken: {exc}"
            ) from exc
    principal: Principal = current_user.principal()
    return principal


@token_auth.verify_token
def _verify(token: str) -> Principal | None:
    principal = authenticate_token(db.session, token, principal_cache())
    if principal is not None:
        g.principal = principal
    return principal


@token_auth.get_user_roles
def _roles(principal: Principal) -> list[str]:
    return sorted(principal.roles)


def current_principal() -> Principal:
    principal: Principal = token_auth.current_user  # type: ignore[assignment]
    return principal
