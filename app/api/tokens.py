"""API tokens, managed by admins."""

from __future__ import annotations

from typing import Any

from app.api import bp, presenters
from app.api.schemas import TokenCreatedOut, TokenIn, TokenList, TokenOut
from app.auth import principal_cache, token_auth
from app.extensions import db
from services import auth

ADMIN = {"roles": ["admin"]}


@bp.post("/tokens")
@bp.auth_required(token_auth, **ADMIN)
@bp.input(TokenIn, location="json", arg_name="body")
@bp.output(TokenCreatedOut, status_code=201)
def create_token(body: TokenIn) -> dict[str, Any]:
    """Create a token; the clear token is in this answer only."""
    token, clear = auth.create_token(db.session, name=body.name, role=body.role)
    return {**presenters.token(token), "token": clear}


@bp.get("/tokens")
@bp.auth_required(token_auth, **ADMIN)
@bp.output(TokenList)
def list_tokens() -> dict[str, Any]:
    """List tokens (never their secrets)."""
    return {"items": [presenters.token(t) for t in auth.list_tokens(db.session)]}


@bp.delete("/tokens/<int:token_id>")
@bp.auth_required(token_auth, **ADMIN)
@bp.output(TokenOut)
def revoke_token(token_id: int) -> dict[str, Any]:
    """Revoke a token."""
    return presenters.token(auth.revoke_token(db.session, token_id, principal_cache()))
