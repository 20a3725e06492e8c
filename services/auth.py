"""API tokens and users. Tokens are random 256-bit strings; only their SHA-256 is stored,
which is enough for high-entropy secrets (passwords, being low-entropy, get argon2)."""

from __future__ import annotations

import datetime as dt
import hashlib
import secrets
from dataclasses import dataclass

from argon2 import PasswordHasher
from argon2.exceptions import VerificationError
from sqlalchemy import select
from sqlalchemy.orm import Session

from models import ROLES, ApiToken, User
from services.errors import Conflict, InvalidInput, NotFound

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


def _digest(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def _check_role(role: str) -> None:
    if role not in ROLES:
        raise InvalidInput(f"role must be one of {', '.join(ROLES)}", field="role")


def create_token(session: Session, *, name: str, role: str) -> tuple[ApiToken, str]:
    """Create a token; returns the row and the clear token, which is never stored."""
    _check_role(role)
    if not name.strip():
        raise InvalidInput("name must not be empty", field="name")
    clear = TOKEN_PREFIX + secrets.token_urlsafe(32)
    token = ApiToken(name=name.strip(), role=role, token_hash=_digest(clear), prefix=clear[:10])
    session.add(token)
    session.flush()
    return token, clear


def authenticate_token(session: Session, clear: str) -> Principal | None:
    if not clear or len(clear) > 200:
        return None
    token = session.scalar(select(ApiToken).where(ApiToken.token_hash == _digest(clear)))
    if token is None or token.revoked_at is not None:
        return None
    return Principal(name=token.name, role=token.role, token_id=token.id, user_id=token.user_id)


def list_tokens(session: Session) -> list[ApiToken]:
    return list(session.scalars(select(ApiToken).order_by(ApiToken.id)))


def revoke_token(session: Session, token_id: int) -> ApiToken:
    token = session.get(ApiToken, token_id) if 0 < token_id <= 2**31 - 1 else None
    if token is None:
        raise NotFound(f"token {token_id} does not exist")
    if token.revoked_at is None:
        token.revoked_at = dt.datetime.now(dt.UTC)
    session.flush()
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
