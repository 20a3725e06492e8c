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
