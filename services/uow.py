"""Hooks on the unit of work: run compensations when a transaction rolls back (e.g. remove a
photo file whose row was never committed) and follow-ups once it commits. Services register
them; the request/job boundary that commits or rolls back triggers them.

A compensation runs once whenever its transaction ends without a commit: on a rollback, when
the COMMIT itself raised (SQLAlchemy rolls back then), and when the rollback could not reach
the database either (the session is closed with its transaction undone: `after_transaction_end`
catches what `after_rollback` never saw)."""

from __future__ import annotations

import logging
from collections.abc import Callable

from sqlalchemy import event
from sqlalchemy.orm import Session, SessionTransaction

log = logging.getLogger(__name__)

_ROLLBACK = "avreg_on_rollback"
_COMMIT = "avreg_after_commit"


def on_rollback(session: Session, callback: Callable[[], None]) -> None:
    session.info.setdefault(_ROLLBACK, []).append(callback)


def after_commit(session: Session, callback: Callable[[], None]) -> None:
    session.info.setdefault(_COMMIT, []).append(callback)


def _run(callbacks: list[Callable[[], None]], what: str) -> None:
    for callback in callbacks:
        try:
            callback()
        except Exception:  # noqa: BLE001  (a failed follow-up must not hide the outcome)
            log.exception("%s hook failed", what)


@event.listens_for(Session, "after_commit")
def _committed(session: Session) -> None:
    session.info.pop(_ROLLBACK, None)
    _run(session.info.pop(_COMMIT, []), "after-commit")


@event.listens_for(Session, "after_rollback")
def _rolled_back(session: Session) -> None:
    session.info.pop(_COMMIT, None)
    _run(session.info.pop(_ROLLBACK, []), "rollback")


@event.listens_for(Session, "after_transaction_end")
def _ended(session: Session, transaction: SessionTransaction) -> None:
    """The outermost transaction ended; compensations still pending mean it never committed
    (after_commit pops them) and after_rollback did not run (a DBAPI rollback that failed)."""
    if transaction.parent is None and session.info.get(_ROLLBACK):
        session.info.pop(_COMMIT, None)
        _run(session.info.pop(_ROLLBACK, []), "rollback")
