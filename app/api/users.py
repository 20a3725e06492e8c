"""People's sign-in sessions, managed by admins (issue 12 §4)."""

from __future__ import annotations

from typing import Any

from app.api import bp, presenters
from app.api.schemas import SessionsEndedOut, UserSessionList, UserSessionsQuery
from app.auth import token_auth
from app.extensions import db
from services import sessions

ADMIN = {"roles": ["admin"]}


@bp.get("/users/<username>/sessions")
@bp.auth_required(token_auth, **ADMIN)
@bp.input(UserSessionsQuery, location="query", arg_name="query")
@bp.output(UserSessionList)
@bp.doc(responses={404: "no such user"})
def list_user_sessions(username: str, query: UserSessionsQuery) -> dict[str, Any]:
    """List a user's sign-in sessions (live ones unless include_ended), newest first."""
    rows = sessions.list_user_sessions(db.session, username, include_ended=query.include_ended)
    return {"items": [presenters.user_session(s) for s in rows]}


@bp.post("/users/<username>/end-sessions")
@bp.auth_required(token_auth, **ADMIN)
@bp.output(SessionsEndedOut)
@bp.doc(responses={404: "no such user"})
def end_user_sessions(username: str) -> dict[str, Any]:
    """End every live sign-in session of a user (they must sign in again)."""
    return {"username": username, "ended": sessions.end_sessions_of(db.session, username)}
