"""One declarative base for every model, with a constraint naming convention (STYLE 6)."""

from __future__ import annotations

import datetime as dt
import math
from typing import Annotated, Any

from sqlalchemy import JSON, DateTime, Integer, MetaData, String, event
from sqlalchemy import inspect as sa_inspect
from sqlalchemy.dialects.postgresql import JSONB
from sqlalchemy.orm import DeclarativeBase, mapped_column
from sqlalchemy.types import TypeDecorator

NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


class UTCDateTime(TypeDecorator[dt.datetime]):
    """Timezone-aware UTC datetimes on every backend (SQLite stores naive values)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: dt.datetime | None, dialect: Any) -> dt.datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime; store timezone-aware UTC values")
        return value.astimezone(dt.UTC)

    def process_result_value(self, value: dt.datetime | None, dialect: Any) -> dt.datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=dt.UTC) if value.tzinfo is None else value.astimezone(dt.UTC)


# JSON documents: JSONB on PostgreSQL, JSON text elsewhere.
JSONDoc = JSON().with_variant(JSONB(), "postgresql")

intpk = Annotated[int, mapped_column(Integer, primary_key=True)]
created_at_col = Annotated[dt.datetime, mapped_column(UTCDateTime, default=utcnow, nullable=False)]
name_col = Annotated[str, mapped_column(String(120), nullable=False)]


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)
    type_annotation_map = {dict[str, Any]: JSONDoc, list[Any]: JSONDoc}


# ---- values the backends would treat differently (issue 12, items 3 and 10) ----------------
#
# SQLite stores a 500-character name in a String(120) column, a NUL inside text and NaN in a
# float; PostgreSQL refuses the first two with a DataError (a 500) and keeps NaN, which then
# leaks out as invalid JSON. Every insert and update is checked here, before any SQL is sent,
# so both backends answer the same 422 naming the column, whichever route or job wrote it.


class UnstorableValue(ValueError):
    """A value no column of ours may hold; `field` is the mapped attribute's name."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


def unstorable_reason(value: Any, depth: int = 0) -> str | None:
    """Why a JSON document cannot be stored on every backend, or None."""
    if isinstance(value, str):
        return "text must not contain NUL (\\u0000) characters" if "\x00" in value else None
    if isinstance(value, float):
        return None if math.isfinite(value) else f"{value} is not a finite number"
    if depth > 64:
        return "nested too deeply"
    if isinstance(value, dict):
        for key, item in value.items():
            problem = unstorable_reason(key, depth + 1) or unstorable_reason(item, depth + 1)
            if problem:
                return problem
    elif isinstance(value, (list, tuple)):
        for item in value:
            problem = unstorable_reason(item, depth + 1)
            if problem:
                return problem
    return None


def check_storable(target: Any) -> None:
    """Raise UnstorableValue for the first column value that a backend could not store
    faithfully: text longer than its column, NUL in text or in a JSON document, a
    non-finite float."""
    state = sa_inspect(target)
    for attr in state.mapper.column_attrs:
        if len(attr.columns) != 1:
            continue
        hist = state.attrs[attr.key].history
        if not hist.added:
            continue
        value = hist.added[0]
        if value is None:
            continue
        column_type = attr.columns[0].type
        if isinstance(value, str):
            if "\x00" in value:
                raise UnstorableValue(attr.key, "text must not contain NUL (\\u0000) characters")
            length = getattr(column_type, "length", None)
            if length is not None and len(value) > length:
                raise UnstorableValue(attr.key, f"at most {length} characters")
        elif isinstance(value, float):
            if not math.isfinite(value):
                raise UnstorableValue(attr.key, f"{value} is not a finite number")
        elif isinstance(value, (dict, list)):
            problem = unstorable_reason(value)
            if problem:
                raise UnstorableValue(attr.key, problem)


@event.listens_for(Base, "before_insert", propagate=True)
@event.listens_for(Base, "before_update", propagate=True)
def _check_before_write(mapper: Any, connection: Any, target: Any) -> None:
    check_storable(target)
