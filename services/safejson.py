"""JSON from outside, parsed safely: bounded nesting, finite numbers only.

Python's `json.loads` recurses once per nesting level, so `"[" * 1000` raises RecursionError
(an unhandled 500 in a request, a crashed job in a worker); it also turns `1e999` into
`inf` and accepts the non-standard `NaN` and `Infinity`, which later leak out as invalid
JSON. Every document that comes from a client — request bodies, trajectory manifests, glTF
documents, BCF sidecars — goes through `loads` here.

The depth is measured before parsing, in C-speed passes (a regular expression drops the
strings, numpy counts the brackets), so a hostile document costs a few milliseconds per MiB
and nothing recursive runs on it.
"""

from __future__ import annotations

import json
import math
import re
from typing import Any

import numpy as np

from services.errors import InvalidInput

MAX_DEPTH = 64
# An integer this long cannot be a finite float (1.8e308), so no field of ours can take it;
# refusing it here also spares int → float conversions their OverflowError.
MAX_INT_DIGITS = 308

_STRING = re.compile(rb'"(?:[^"\\]|\\.)*"', re.DOTALL)
# bytes.translate keeps only the brackets, as int8 steps: +1 opens, -1 (0xff) closes
_NOT_BRACKETS = bytes(b for b in range(256) if b not in b"[]{}")
_OPEN_CLOSE = bytes.maketrans(b"[{]}", b"\x01\x01\xff\xff")


def nesting_depth(data: bytes) -> int:
    """The deepest nesting of `[`/`{` in a JSON text (strings ignored)."""
    if b"[" not in data and b"{" not in data:
        return 0
    brackets = _STRING.sub(b"", data).translate(_OPEN_CLOSE, _NOT_BRACKETS)
    if not brackets:
        return 0
    return int(np.cumsum(np.frombuffer(brackets, dtype=np.int8), dtype=np.int32).max())


def _constant(name: str) -> Any:
    raise ValueError(f"{name} is not a JSON number")


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"{text} is not a finite number")
    return value


def _bounded_int(text: str) -> int:
    if len(text.lstrip("-")) > MAX_INT_DIGITS:
        raise ValueError(f"an integer of {len(text)} digits is too large")
    return int(text)


def loads(
    data: bytes | str,
    *,
    field: str,
    max_depth: int = MAX_DEPTH,
    allow_non_finite: bool = False,
) -> Any:
    """Parse a JSON text from a client, or raise InvalidInput naming `field`.

    With `allow_non_finite`, an overflowing literal such as `1e999` and the non-standard
    `NaN`/`Infinity` parse to floats, so that a schema downstream (which must refuse them)
    can name the exact field they were sent for; without it they are refused here.
    """
    raw = data.encode("utf-8", "surrogatepass") if isinstance(data, str) else bytes(data)
    depth = nesting_depth(raw)
    if depth > max_depth:
        raise InvalidInput(
            f"JSON nested {depth} levels deep; at most {max_depth} are accepted", field=field
        )
    try:
        text = raw.decode("utf-8-sig")
        return json.loads(
            text,
            parse_constant=float if allow_non_finite else _constant,
            parse_float=float if allow_non_finite else _finite_float,
            parse_int=_bounded_int,
        )
    except (ValueError, RecursionError) as exc:
        raise InvalidInput(f"not valid JSON: {exc}", field=field) from exc


def dumps(value: Any, **kwargs: Any) -> str:
    """Strict JSON out: a non-finite number is a bug to surface, never `NaN` on the wire."""
    return json.dumps(value, allow_nan=False, **kwargs)
