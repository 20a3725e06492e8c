"""Tokens: hashed storage, cumulative roles, and the per-process principal cache."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import sqlalchemy as sa
from sqlalchemy.orm import Session

from models import ApiToken, Base
from services import auth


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


def test_session_fingerprint_changes_with_password_and_role(tmp_path: Path):
    s = _session(tmp_path)
    user = auth.create_user(s, username="bo", password="long enough", role="viewer")
    first = auth.session_fingerprint(user)
    assert auth.session_fingerprint(user) == first
    auth.update_user(s, "bo", role="operator")
    second = auth.session_fingerprint(user)
    auth.update_user(s, "bo", password="another long one")
    assert len({first, second, auth.session_fingerprint(user)}) == 3
