"""Tokens: hashed storage, cumulative roles, and the per-process principal cache."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import sqlalchemy as sa
from sqlalchemy.orm import Session

from models import ApiToken, Base, UserSession
from services import auth, sessions


def _session(tmp_path: Path) -> Session:
    engine = sa.create_engine(f"sqlite:///{tmp_path / 'a.sqlite3'}")
    Base.metadata.create_all(engine)
    return Session(engine)


def test_roles_are_cumulative():
    assert auth.ROLE_GRANTS["admin"] >= {"viewer", "operator", "uploader", "scada", "admin"}
    assert auth.ROLE_GRANTS["operator"] == {"viewer", "operator"}
    assert "viewer" not in auth.ROLE_GRANTS["uploader"]


def test_cache_remembers_until_ttl_and_forgets_on_local_revoke(tmp_path: Path):
    s = _session(tmp_path)
    token, clear = auth.create_token(s, name="vr", role="viewer")
    s.commit()
    cache = auth.PrincipalCache(ttl_s=60)
    assert auth.authenticate_token(s, clear, cache).role == "viewer"
    # Revoked behind the cache's back (another process): still accepted until the TTL ends.
    s.execute(sa.update(ApiToken).values(revoked_at=dt.datetime.now(dt.UTC)))
    s.commit()
    assert auth.authenticate_token(s, clear, cache) is not None
    assert auth.authenticate_token(s, clear, auth.PrincipalCache(ttl_s=0)) is None
    # Revoked here: forgotten at once.
    auth.revoke_token(s, token.id, cache)
    assert auth.authenticate_token(s, clear, cache) is None
    assert auth.authenticate_token(s, "avr_wrong", cache) is None
    assert auth.authenticate_token(s, "x" * 500, cache) is None


def test_authenticate_user_refuses_unknown_inactive_and_wrong(tmp_path: Path):
    s = _session(tmp_path)
    user = auth.create_user(s, username="ana", password="long enough", role="operator")
    assert auth.authenticate_user(s, "ana", "long enough") is user
    assert auth.authenticate_user(s, " ana ", "long enough") is user  # stray spaces
    assert auth.authenticate_user(s, "ana", "wrong password") is None
    assert auth.authenticate_user(s, "nobody", "long enough") is None
    user.active = False
    assert auth.authenticate_user(s, "ana", "long enough") is None


def test_new_password_or_role_ends_the_users_sessions_and_nobody_elses(tmp_path: Path):
    s = _session(tmp_path)
    bo = auth.create_user(s, username="bo", password="long enough", role="viewer")
    cy = auth.create_user(s, username="cy", password="long enough", role="viewer")
    client = sessions.Client(user_agent="UA/1")
    _, bo_id = sessions.start_session(s, bo, client, lifetime_s=3600)
    _, cy_id = sessions.start_session(s, cy, client, lifetime_s=3600)
    auth.update_user(s, "bo", role="viewer")  # the same role: nothing changes
    assert sessions.resume_session(s, bo_id, client).row is not None
    auth.update_user(s, "bo", role="operator")
    assert sessions.resume_session(s, bo_id, client).row is None
    _, bo_id = sessions.start_session(s, bo, client, lifetime_s=3600)
    auth.update_user(s, "bo", password="another long one")
    assert sessions.resume_session(s, bo_id, client).row is None
    assert sessions.resume_session(s, cy_id, client).row is not None
    reasons = s.scalars(sa.select(UserSession.end_reason).order_by(UserSession.id)).all()
    assert reasons == [sessions.ROLE_CHANGED, None, sessions.PASSWORD_CHANGED]
