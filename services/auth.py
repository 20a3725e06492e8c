"""API tokens and users. Tokens are random 256-bit strings; only their SHA-256 is stored,
which is enough for high-entropy secrets (passwords, being low-entropy, get argon2)."""

from __future__ import annotations

import contextlib
import datetime as dt
import secrets
import threading
import time
from dataclasses import dataclass

from argon2 import PasswordHasher
from argon2.exceptions import VerificationError
from sqlalchemy import select, text
from sqlalchemy.orm import Session

from models import ROLES, ApiToken, User
from services.errors import Conflict, InvalidInput, NotFound
from services.sessions import PASSWORD_CHANGED, ROLE_CHANGED, end_user_sessions, secret_digest

TOKEN_PREFIX = "avr_"

# Roles are cumulative (DESIGN §4): admin ⊇ operator ⊇ viewer; uploader and scada are
# machine roles that admin also holds.
ROLE_GRANTS: dict[str, frozenset[str]] = {
    "viewer": frozenset({"viewer"}),
    "operator": frozenset({"viewer", "operator"}),
    "admin": frozenset(ROLES),
    "uploader": frozenset({"uploader"}),
    "scada": frozenset({"scada"}),
}

_hasher = PasswordHasher()


@dataclass(frozen=True)
class Principal:
    """Who is calling: a token (machine or person) with its granted roles."""

    name: str
    role: str
    token_id: int | None = None
    user_id: int | None = None

    @property
    def roles(self) -> frozenset[str]:
        return ROLE_GRANTS[self.role]


def _check_role(role: str) -> None:
    if role not in ROLES:
        raise InvalidInput(f"role must be one of {', '.join(ROLES)}", field="role")


def create_token(session: Session, *, name: str, role: str) -> tuple[ApiToken, str]:
    """Create a token; returns the row and the clear token, which is never stored."""
    _check_role(role)
    if not name.strip():
        raise InvalidInput("name must not be empty", field="name")
    clear = TOKEN_PREFIX + secrets.token_urlsafe(32)
    token = ApiToken(
        name=name.strip(), role=role, token_hash=secret_digest(clear), prefix=clear[:10]
    )
    session.add(token)
    session.flush()
    return token, clear


# One plain statement for the hot path (every API request): no ORM identity map and no
# SQL compilation per call.
_TOKEN_SQL = text(
    "SELECT id, name, role, user_id FROM api_tokens WHERE token_hash = :h AND revoked_at IS NULL"
)


class PrincipalCache:
    """Tokens seen in the last `ttl_s` seconds (per process). A revoked token keeps working
    for at most `ttl_s` in other processes; in this one, revocation clears it at once."""

    def __init__(self, ttl_s: float, max_entries: int = 10_000) -> None:
        self.ttl_s = ttl_s
        self.max_entries = max_entries
        self._items: dict[str, tuple[float, Principal]] = {}
        self._lock = threading.Lock()

    def get(self, digest: str) -> Principal | None:
        if self.ttl_s <= 0:
            return None
        hit = self._items.get(digest)
        if hit is None or hit[0] < time.monotonic():
            return None
        return hit[1]

    def put(self, digest: str, principal: Principal) -> None:
        if self.ttl_s <= 0:
            return
        with self._lock:
            if len(self._items) >= self.max_entries:
                self._items.clear()
            self._items[digest] = (time.monotonic() + self.ttl_s, principal)

    def forget_token(self, token_id: int) -> None:
        with self._lock:
            for digest in [d for d, (_, p) in self._items.items() if p.token_id == token_id]:
                del self._items[digest]


def cached_principal(clear: str, cache: PrincipalCache) -> Principal | None:
    """The principal of a token verified less than the cache's TTL ago, without a database
    read; None when it is not cached (the caller then asks `authenticate_token`)."""
    if not clear or len(clear) > 200 or cache.ttl_s <= 0:
        return None
    return cache.get(secret_digest(clear))


def authenticate_token(
    session: Session, clear: str, cache: PrincipalCache | None = None
) -> Principal | None:
    if not clear or len(clear) > 200:
        return None
    digest = secret_digest(clear)
    if cache is not None and (hit := cache.get(digest)) is not None:
        return hit
    row = session.connection().execute(_TOKEN_SQL, {"h": digest}).first()
    if row is None:
        return None
    principal = Principal(name=row.name, role=row.role, token_id=row.id, user_id=row.user_id)
    if cache is not None:
        cache.put(digest, principal)
    return principal


def list_tokens(session: Session) -> list[ApiToken]:
    return list(session.scalars(select(ApiToken).order_by(ApiToken.id)))


def revoke_token(session: Session, token_id: int, cache: PrincipalCache | None = None) -> ApiToken:
    token = session.get(ApiToken, token_id) if 0 < token_id <= 2**31 - 1 else None
    if token is None:
        raise NotFound(f"token {token_id} does not exist")
    if token.revoked_at is None:
        token.revoked_at = dt.datetime.now(dt.UTC)
    session.flush()
    if cache is not None:
        cache.forget_token(token.id)
    return token


def create_user(session: Session, *, username: str, password: str, role: str) -> User:
    _check_role(role)
    if not username.strip():
        raise InvalidInput("username must not be empty", field="username")
    if len(password) < 8:
        raise InvalidInput("password must have at least 8 characters", field="password")
    if session.scalar(select(User).where(User.username == username)) is not None:
        raise Conflict(f"user {username!r} exists", field="username")
    user = User(username=username, password_hash=_hasher.hash(password), role=role)
    session.add(user)
    session.flush()
    return user


def verify_password(user: User, password: str) -> bool:
    if not user.password_hash or not user.active:
        return False
    try:
        return _hasher.verify(user.password_hash, password)
    except VerificationError:
        return False


# Verified against when the username is unknown, so a miss costs as much as a wrong password
# and the answer time does not tell which usernames exist.
_DUMMY_HASH = _hasher.hash(secrets.token_hex(16))


def authenticate_user(session: Session, username: str, password: str) -> User | None:
    """The active user with this username and password, or None (unknown, inactive, or a
    wrong password: the caller cannot tell which). Rehashes when argon2's parameters moved."""
    user = session.scalar(select(User).where(User.username == username.strip()))
    if user is None or not user.password_hash:
        with contextlib.suppress(VerificationError):
            _hasher.verify(_DUMMY_HASH, password)
        return None
    if not verify_password(user, password):
        return None
    if _hasher.check_needs_rehash(user.password_hash):
        user.password_hash = _hasher.hash(password)
        session.flush()
    return user


def set_password(session: Session, user: User, password: str) -> None:
    """A new password; every session signed in with the old one ends (services/sessions)."""
    if len(password) < 8:
        raise InvalidInput("password must have at least 8 characters", field="password")
    user.password_hash = _hasher.hash(password)
    session.flush()
    end_user_sessions(session, user.id, PASSWORD_CHANGED)


def update_user(
    session: Session, username: str, *, password: str | None = None, role: str | None = None
) -> User:
    """A new password and/or role; either ends the user's sessions (a demoted person must
    sign in again to get the new role's pages, a promoted one too)."""
    user = session.scalar(select(User).where(User.username == username.strip()))
    if user is None:
        raise NotFound(f"no user {username!r}", field="username")
    if role is not None:
        _check_role(role)
        if role != user.role:
            user.role = role
            session.flush()
            end_user_sessions(session, user.id, ROLE_CHANGED)
    if password is not None:
        set_password(session, user, password)
    session.flush()
    return user
