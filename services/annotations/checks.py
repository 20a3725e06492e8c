"""What an annotation may hold, checked the same on SQLite and PostgreSQL, and when two
annotations are "the same" (the BCF import's `unchanged`).

Strings: no NUL (PostgreSQL refuses it in text and JSONB, SQLite keeps it), no lone
surrogate (no UTF-8 encoding exists for it, so the driver fails), no other character XML 1.0
cannot carry (C0 controls but tab, LF, CR; U+FFFE, U+FFFF: the BCF export would write a
file no BCF reader, ours included, can parse), and no longer than the column (PostgreSQL
refuses, SQLite keeps): one rule on both backends, so a document that imports on a laptop
imports on the server, and whatever is stored exports as valid BCF.

Numbers: finite, and coordinates within ±`MAX_COORD_M`. A bound is needed because the
arithmetic done on a pin (distance to the viewpoint, frame offsets, reprojection) overflows
to infinity for finite inputs near 1e308, and an infinity stored is an invalid JSON answer
later. 1e9 m is a thousand times any projected or geocentric coordinate on Earth (UTM
northings stay below 1e7 m, ECEF below 6.4e6 m), and its squares (1e18) are far from
overflow.

Tolerances of "unchanged" (BCF round trips): the viewpoint is re-derived on import
(direction normalised, up re-orthogonalised), which may move a unit-vector component by a
few ulp (1e-16) depending on the CPU's fused multiply-adds; positions are written with
`repr` and read back exactly. So: positions equal within `POSITION_TOL_M` = 1e-9 m (a
nanometre, six orders below survey accuracy, yet above the ulp of any coordinate up to
1e6 m), unit-vector components within `UNIT_TOL` = 1e-12 (a 1e-12 rad rotation: a
nanometre at a kilometre), the field of view within `ANGLE_TOL_DEG` = 1e-9° and the aspect
ratio within a relative `RATIO_TOL` = 1e-12.
"""

from __future__ import annotations

import math
import re
from typing import Any

import numpy as np

from services.errors import InvalidInput

MAX_COORD_M = 1e9
# The farthest two points in the ±MAX_COORD_M cube are 2·√3·1e9 ≈ 3.5e9 m apart.
MAX_DISTANCE_M = 4e9

POSITION_TOL_M = 1e-9
UNIT_TOL = 1e-12
ANGLE_TOL_DEG = 1e-9
RATIO_TOL = 1e-12

# Column lengths of models/annotation.py (note and comment text are Text columns; the
# service caps them at 20,000 characters).
LABEL_MAX = 200
PERSON_MAX = 120
TEXT_MAX = 20000

# NUL, lone surrogates and the other characters XML 1.0 cannot carry
NOT_XML = re.compile("[\x00-\x08\x0b\x0c\x0e-\x1f\ud800-\udfff\ufffe\uffff]")


def clean_text(
    value: str | None, where: str, limit: int, *, field: str, required: bool = False
) -> str | None:
    """`value` stripped, or None when blank; InvalidInput(field=`field`) naming `where` for
    a NUL or a lone surrogate, more than `limit` characters, or a blank required value."""
    if value is None:
        if required:
            raise InvalidInput(f"{where} is required", field=field)
        return None
    bad = NOT_XML.search(value)
    if bad is not None:
        char = bad.group()
        what = (
            "a NUL character"
            if char == "\x00"
            else "a lone surrogate"
            if "\ud800" <= char <= "\udfff"
            else f"U+{ord(char):04X}, a character XML 1.0 cannot carry"
        )
        raise InvalidInput(f"{where} contains {what} (at {bad.start()})", field=field)
    value = value.strip()
    if required and not value:
        raise InvalidInput(f"{where} must not be blank", field=field)
    if len(value) > limit:
        raise InvalidInput(
            f"{where} is {len(value)} characters long; at most {limit} are accepted", field=field
        )
    return value or None


def finite_number(value: Any, where: str, *, field: str, bound: float = MAX_COORD_M) -> float:
    """A JSON number (not a bool) that is finite and within ±`bound`, as a float."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InvalidInput(f"{where} must be a number", field=field)
    try:
        number = float(value)
    except OverflowError as exc:  # an int beyond 1.8e308
        raise InvalidInput(f"{where} is too large", field=field) from exc
    if not math.isfinite(number):
        raise InvalidInput(f"{where} must be a finite number", field=field)
    if abs(number) > bound:
        raise InvalidInput(f"{where} must lie within ±{bound:g}", field=field)
    return number


def coordinates(value: Any, where: str, *, field: str, n: int = 3) -> np.ndarray:
    """`n` finite numbers within ±MAX_COORD_M (metres), as a float64 array."""
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if not isinstance(value, list | tuple) or len(value) != n:
        raise InvalidInput(f"{where} must be {n} numbers", field=field)
    return np.array(
        [finite_number(v, f"{where}[{i}]", field=field) for i, v in enumerate(value)],
        dtype=np.float64,
    )


def check_point(point: np.ndarray, where: str, *, field: str) -> np.ndarray:
    """A computed or converted WCS point: finite and within ±MAX_COORD_M."""
    p = np.asarray(point, dtype=np.float64)
    if not (np.all(np.isfinite(p)) and np.all(np.abs(p) <= MAX_COORD_M)):
        raise InvalidInput(
            f"{where} must be finite and within ±{MAX_COORD_M:g} m of the origin", field=field
        )
    return p


# --------------------------------------------------------------------------- sameness


def _close(a: Any, b: Any, tol: float) -> bool:
    try:
        va = np.asarray(a, dtype=np.float64).reshape(-1)
        vb = np.asarray(b, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        return a == b
    return va.shape == vb.shape and bool(np.all(np.abs(va - vb) <= tol))


def same_position(a: Any, b: Any) -> bool:
    """Two WCS points (3 numbers each) within POSITION_TOL_M per coordinate."""
    return _close(a, b, POSITION_TOL_M)


def same_viewpoint(a: dict[str, Any] | None, b: dict[str, Any] | None) -> bool:
    """Two stored viewpoints ({position, direction, up, vertical_fov_deg, aspect_ratio})
    equal within the tolerances above (none: both absent)."""
    if a is None or b is None:
        return a is b
    try:
        ra, rb = float(a["aspect_ratio"]), float(b["aspect_ratio"])
        return (
            _close(a["position"], b["position"], POSITION_TOL_M)
            and _close(a["direction"], b["direction"], UNIT_TOL)
            and _close(a["up"], b["up"], UNIT_TOL)
            and _close(a["vertical_fov_deg"], b["vertical_fov_deg"], ANGLE_TOL_DEG)
            and abs(ra - rb) <= RATIO_TOL * max(abs(ra), abs(rb))
        )
    except (KeyError, TypeError, ValueError):
        return a == b
