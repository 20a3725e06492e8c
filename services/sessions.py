"""Server-side sign-in sessions for the admin UI (issue 12 §4).

Flask's session cookie is signed, not stored: clearing it at sign-out leaves a saved copy
valid until it expires. So every sign-in gets a row in `user_sessions` and the cookie carries
only a random 256-bit id, stored as its SHA-256 (enough for a high-entropy secret, as for API
tokens). Every request that brings the cookie resumes the session here, so a session ends
everywhere at once when its row is revoked: at sign-out, when the password or role changes,
when an admin ends the user's sessions, and when the request's User-Agent is not the one the
session was started with.

What binds a session: the User-Agent, always; the client address only when asked for
(`bind_address`), because control-room and field clients change addresses legitimately
(Wi-Fi to LTE, NAT pools, a proxy in front without ProxyFix), and each change would sign the
person out. The User-Agent is no secret, but a cookie lifted into another browser or tool
has to forge it too, and any mismatch revokes the session for good (not merely this request).
"""

from __future__ import annotations

import datetime as dt
import hashlib
import secrets
from dataclasses import dataclass

from sqlalchemy import delete, select, update
from sqlalchemy.orm import Session

from models import User, UserSession
from services.errors import NotFound

USER_AGENT_MAX = 512
ADDRESS_MAX = 64
# Ended sessions stay listed (who signed in from where, why it ended) this long after their
# expiry; a user's next sign-in deletes older rows, so the table does not grow without end.
KEEP_ENDED = dt.timedelta(days=30)

# Why a session ended (user_sessions.end_reason).
SIGNED_OUT = "signed out"
PASSWORD_CHANGED = "password changed"
ROLE_CHANGED = "role changed"
ENDED_BY_ADMIN = "ended by an admin"
USER_AGENT_CHANGED = "user agent changed"
ADDRESS_CHANGED = "address changed"


def secret_digest(clear: str) -> str:
    """What is stored of a high-entropy secret (a session id here, an API token in
    services/auth.py): its SHA-256, hex."""
    return hashlib.sha256(clear.encode()).hexdigest()


def _now(now: dt.datetime | None) -> dt.datetime:
    return now if now is not None else dt.datetime.now(dt.UTC)


@dataclass(frozen=True)
class Client:
    """What a request says about the browser: its User-Agent and address."""

    user_agent: str
    address: str | None = None

    @property
    def bound_user_agent(self) -> str:
        return self.user_agent[:USER_AGENT_MAX]

    @property
    def bound_address(self) -> str | None:
        return self.address[:ADDRESS_MAX] if self.address else None


def start_session(
    session: Session,
    user: User,
    client: Client,
    *,
    lifetime_s: float,
    now: dt.datetime | None = None,
) -> tuple[UserSession, str]:
    """A new session for `user`; returns the row and the clear id for the cookie (never
    stored). The user's sessions that expired over `KEEP_ENDED` ago are deleted."""
    at = _now(now)
    session.execute(
        delete(UserSession)
        .where(UserSession.user_id == user.id, UserSession.expires_at < at - KEEP_ENDED)
        .execution_options(synchronize_session=False)
    )
    clear = secrets.token_urlsafe(32)
    row = UserSession(
        id_hash=secret_digest(clear),
        user_id=user.id,
        created_at=at,
        last_seen_at=at,
        expires_at=at + dt.timedelta(seconds=lifetime_s),
        user_agent=client.bound_user_agent,
        address=client.bound_address,
    )
    session.add(row)
    session.flush()
    return row, clear


@dataclass(frozen=True)
class Resumed:
    """The outcome of `resume_session`: the live session, or why there is none. `ended` is
    true when this call revoked the session (the caller must keep that even if its request
    fails)."""

    row: UserSession | None
    ended: bool = False
    reason: str | None = None  # why this call ended it
    username: str | None = None


def resume_session(
    session: Session,
    clear: str,
    client: Client,
    *,
    bind_address: bool = False,
    touch_interval_s: float = 60.0,
    now: dt.datetime | None = None,
) -> Resumed:
    """The live session whose id is `clear`, with its user, checked against the request's
    client; a mismatch revokes it. `last_seen_at` moves at most every `touch_interval_s`
    (a write per request would serialise a busy page's calls on SQLite)."""
    if not clear or len(clear) > 200:
        return Resumed(None)
    at = _now(now)
    row = session.scalar(select(UserSession).where(UserSession.id_hash == secret_digest(clear)))
    if row is None or row.revoked_at is not None or row.expires_at <= at:
        return Resumed(None)
    user = row.user
    if not user.active:
        return Resumed(None)
    reason = None
    if client.bound_user_agent != row.user_agent:
        reason = USER_AGENT_CHANGED
    elif bind_address and client.bound_address != row.address:
        reason = ADDRESS_CHANGED
    if reason is not None:
        row.revoked_at = at
        row.end_reason = reason
        session.flush()
        return Resumed(None, ended=True, reason=reason, username=user.username)
    if (at - row.last_seen_at).total_seconds() >= touch_interval_s:
        row.last_seen_at = at
        session.flush()
    return Resumed(row)


def end_session(
    session: Session, clear: str, reason: str = SIGNED_OUT, *, now: dt.datetime | None = None
) -> bool:
    """Revoke the session whose id is `clear`; false when there was no live one."""
    if not clear or len(clear) > 200:
        return False
    done = session.execute(
        update(UserSession)
        .where(UserSession.id_hash == secret_digest(clear), UserSession.revoked_at.is_(None))
        .values(revoked_at=_now(now), end_reason=reason)
        .execution_options(synchronize_session=False)
    )
    session.flush()
    return bool(done.rowcount)


def end_user_sessions(
    session: Session, user_id: int, reason: str, *, now: dt.datetime | None = None
) -> int:
    """Revoke every live session of the user; returns how many."""
    at = _now(now)
    done = session.execute(
        update(UserSession)
        .where(
            UserSession.user_id == user_id,
            UserSession.revoked_at.is_(None),
            UserSession.expires_at > at,
        )
        .values(revoked_at=at, end_reason=reason)
        .execution_options(synchronize_session=False)
    )
    session.flush()
    return int(done.rowcount)


def _user(session: Session, username: str) -> User:
    user = session.scalar(select(User).where(User.username == username.strip()))
    if user is None:
        raise NotFound(f"no user {username!r}", field="username")
    return user


def list_user_sessions(
    session: Session, username: str, *, include_ended: bool = False, now: dt.datetime | None = None
) -> list[UserSession]:
    """The user's sessions, newest first: live ones only unless `include_ended`."""
    user = _user(session, username)
    query = select(UserSession).where(UserSession.user_id == user.id)
    if not include_ended:
        query = query.where(UserSession.revoked_at.is_(None), UserSession.expires_at > _now(now))
    return list(session.scalars(query.order_by(UserSession.id.desc())))


def end_sessions_of(
    session: Session, username: str, reason: str = ENDED_BY_ADMIN, *, now: dt.datetime | None = None
) -> int:
    """An admin ends every live session of `username`; returns how many."""
    return end_user_sessions(session, _user(session, username).id, reason, now=now)


def is_live(row: UserSession, now: dt.datetime | None = None) -> bool:
    return row.revoked_at is None and row.expires_at > _now(now)
