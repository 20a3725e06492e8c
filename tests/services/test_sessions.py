"""Sign-in sessions (services/sessions.py) with an injected clock: expiry, the throttled
last-seen time, the User-Agent and optional address binding, ending one or all."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import sqlalchemy as sa
from sqlalchemy.orm import Session

from models import Base, UserSession
from services import auth, sessions

T0 = dt.datetime(2026, 12, 17, 8, 0, tzinfo=dt.UTC)
UA = sessions.Client(user_agent="Chrome/131", address="10.0.0.5")


def _session(tmp_path: Path) -> Session:
    engine = sa.create_engine(f"sqlite:///{tmp_path / 's.sqlite3'}")
    Base.metadata.create_all(engine)
    return Session(engine)


def _at(minutes: float) -> dt.datetime:
    return T0 + dt.timedelta(minutes=minutes)


def test_the_cookie_id_is_random_and_only_its_digest_is_stored(tmp_path: Path):
    s = _session(tmp_path)
    user = auth.create_user(s, username="ana", password="long enough", role="viewer")
    row, clear = sessions.start_session(s, user, UA, lifetime_s=3600, now=T0)
    _, other = sessions.start_session(s, user, UA, lifetime_s=3600, now=T0)
    assert clear != other and len(clear) >= 40
    assert clear not in row.id_hash and len(row.id_hash) == 64
    assert row.expires_at == _at(60) and row.address == "10.0.0.5"
    assert sessions.resume_session(s, clear[:-1] + "x", UA, now=T0).row is None
    assert sessions.resume_session(s, "y" * 500, UA, now=T0).row is None


def test_a_session_expires_on_the_server_whatever_the_cookie_says(tmp_path: Path):
    s = _session(tmp_path)
    user = auth.create_user(s, username="ana", password="long enough", role="viewer")
    _, clear = sessions.start_session(s, user, UA, lifetime_s=3600, now=T0)
    assert sessions.resume_session(s, clear, UA, now=_at(59.9)).row is not None
    assert sessions.resume_session(s, clear, UA, now=_at(60)).row is None
    assert sessions.list_user_sessions(s, "ana", now=_at(60)) == []
    assert len(sessions.list_user_sessions(s, "ana", include_ended=True, now=_at(60))) == 1


def test_last_seen_moves_at_most_once_per_interval(tmp_path: Path):
    s = _session(tmp_path)
    user = auth.create_user(s, username="ana", password="long enough", role="viewer")
    _, clear = sessions.start_session(s, user, UA, lifetime_s=3600, now=T0)
    row = sessions.resume_session(s, clear, UA, touch_interval_s=60, now=_at(0.5)).row
    assert row is not None and row.last_seen_at == T0
    row = sessions.resume_session(s, clear, UA, touch_interval_s=60, now=_at(1.5)).row
    assert row is not None and row.last_seen_at == _at(1.5)


def test_the_user_agent_binds_always_the_address_only_when_asked(tmp_path: Path):
    s = _session(tmp_path)
    user = auth.create_user(s, username="ana", password="long enough", role="viewer")
    moved = sessions.Client(user_agent="Chrome/131", address="10.9.9.9")
    _, clear = sessions.start_session(s, user, UA, lifetime_s=3600, now=T0)
    assert sessions.resume_session(s, clear, moved, now=T0).row is not None
    resumed = sessions.resume_session(s, clear, moved, bind_address=True, now=T0)
    assert resumed.row is None and resumed.ended
    assert s.scalar(sa.select(UserSession.end_reason)) == sessions.ADDRESS_CHANGED
    assert sessions.resume_session(s, clear, UA, now=T0).row is None  # ended for good

    _, clear = sessions.start_session(s, user, UA, lifetime_s=3600, now=T0)
    long_ua = sessions.Client(user_agent="X" * 2000)
    _, long_id = sessions.start_session(s, user, long_ua, lifetime_s=3600, now=T0)
    assert sessions.resume_session(s, long_id, long_ua, now=T0).row is not None  # truncated
    resumed = sessions.resume_session(s, clear, sessions.Client(user_agent="curl/8"), now=T0)
    assert resumed.ended and resumed.row is None


def test_an_inactive_user_has_no_session(tmp_path: Path):
    s = _session(tmp_path)
    user = auth.create_user(s, username="ana", password="long enough", role="viewer")
    _, clear = sessions.start_session(s, user, UA, lifetime_s=3600, now=T0)
    user.active = False
    s.flush()
    assert sessions.resume_session(s, clear, UA, now=T0).row is None


def test_ending_one_session_or_all_of_a_users(tmp_path: Path):
    s = _session(tmp_path)
    ana = auth.create_user(s, username="ana", password="long enough", role="viewer")
    bo = auth.create_user(s, username="bo", password="long enough", role="viewer")
    ids = [sessions.start_session(s, ana, UA, lifetime_s=3600, now=T0)[1] for _ in range(3)]
    _, bo_id = sessions.start_session(s, bo, UA, lifetime_s=3600, now=T0)
    assert sessions.end_session(s, ids[0], now=T0) is True
    assert sessions.end_session(s, ids[0], now=T0) is False  # already ended
    assert sessions.end_sessions_of(s, "ana", now=T0) == 2
    assert sessions.end_sessions_of(s, "ana", now=T0) == 0
    assert all(sessions.resume_session(s, i, UA, now=T0).row is None for i in ids)
    assert sessions.resume_session(s, bo_id, UA, now=T0).row is not None


def test_a_sign_in_deletes_the_users_sessions_expired_a_month_ago(tmp_path: Path):
    s = _session(tmp_path)
    ana = auth.create_user(s, username="ana", password="long enough", role="viewer")
    bo = auth.create_user(s, username="bo", password="long enough", role="viewer")
    sessions.start_session(s, ana, UA, lifetime_s=3600, now=T0)
    sessions.start_session(s, bo, UA, lifetime_s=3600, now=T0)
    kept = T0 + sessions.KEEP_ENDED  # T0's sessions expired 30 days minus an hour ago
    sessions.start_session(s, ana, UA, lifetime_s=3600, now=kept)
    assert len(sessions.list_user_sessions(s, "ana", include_ended=True, now=kept)) == 2
    later = kept + dt.timedelta(hours=2)
    sessions.start_session(s, ana, UA, lifetime_s=3600, now=later)
    assert len(sessions.list_user_sessions(s, "ana", include_ended=True, now=later)) == 2
    assert len(sessions.list_user_sessions(s, "bo", include_ended=True, now=later)) == 1
