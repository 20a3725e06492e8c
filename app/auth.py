"""Bearer tokens with cumulative roles (DESIGN §4, §6)."""

from __future__ import annotations

from apiflask import HTTPTokenAuth
from flask import current_app, g

from app.extensions import db
from services.auth import Principal, PrincipalCache, authenticate_token

token_auth = HTTPTokenAuth(
    scheme="Bearer",
    description="`Authorization: Bearer <token>`; create one with "
    "`flask --app wsgi tokens create --role ROLE --name NAME`.",
)


def principal_cache() -> PrincipalCache:
    cache: PrincipalCache = current_app.extensions["principal_cache"]
    return cache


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
