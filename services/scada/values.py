"""Value mapping for switch positions (DESIGN §7).

IEC 61850 `Dbpos` and IEC 60870-5-104 double points (M_DP_NA_1 DIQ bits 0–1) encode the same
four values: 0 = intermediate (00), 1 = off / open (01), 2 = on / closed (10), 3 = bad (11).
Quality maps onto OPC UA's three severities `good | uncertain | bad`:

- OPC UA StatusCode: top two bits 00 good, 01 uncertain, 10/11 bad;
- IEC 60870-5-104 quality descriptor (IEC 60870-5-101 §7.2.6.3/§7.2.6.4): IV (0x80) invalid and
  BL (0x10) blocked → bad (a blocked value is frozen at what it was before blocking, so it
  does not say where the switch is now: it suppresses like OPC UA bad); NT (0x40) not
  topical, SB (0x20) substituted, OV (0x01) overflow → uncertain;
- IEC 61850 `q.validity`: good / questionable → uncertain / invalid → bad.

A double point of 11 ("bad state") always has bad quality, whatever the quality says.
"""

from __future__ import annotations

from typing import Any

DOUBLE_POINT = {0: "intermediate", 1: "open", 2: "closed", 3: "bad"}
STATE_TO_DOUBLE_POINT = {v: k for k, v in DOUBLE_POINT.items()}
QUALITY_WORDS = {
    "good": "good",
    "uncertain": "uncertain",
    "questionable": "uncertain",
    "bad": "bad",
    "invalid": "bad",
}
# IEC 60870-5-104 quality descriptor bits.
IEC104_IV, IEC104_NT, IEC104_SB, IEC104_BL, IEC104_OV = 0x80, 0x40, 0x20, 0x10, 0x01


class ValueError_(ValueError):
    """A value that does not map; `field` names the input field."""

    def __init__(self, message: str, field: str) -> None:
        super().__init__(message)
        self.field = field


def state_from_double_point(value: Any) -> str:
    if isinstance(value, bool) or not isinstance(value, int) or value not in DOUBLE_POINT:
        raise ValueError_(
            "dbpos must be an integer 0..3 (00 intermediate, 01 open, 10 closed, 11 bad), "
            f"not {value!r}",
            "dbpos",
        )
    return DOUBLE_POINT[value]


def quality_from_opcua_status(code: int) -> str:
    severity = (int(code) >> 30) & 0b11
    return "good" if severity == 0 else "uncertain" if severity == 1 else "bad"


def quality_from_iec104(qds: int) -> str:
    if qds & (IEC104_IV | IEC104_BL):
        return "bad"
    if qds & (IEC104_NT | IEC104_SB | IEC104_OV):
        return "uncertain"
    return "good"


def normalise_quality(value: Any, *, kind: str | None = None) -> str:
    """`value` is a word (good, uncertain/questionable, bad/invalid) or, with `kind`
    "opcua" or "iec104", that standard's integer code."""
    if value is None:
        return "good"
    if isinstance(value, str):
        word = QUALITY_WORDS.get(value.strip().lower())
        if word is None:
            raise ValueError_(
                f"quality must be good, uncertain or bad (or questionable, invalid), not {value!r}",
                "quality",
            )
        return word
    if isinstance(value, int) and not isinstance(value, bool) and value >= 0:
        if kind == "iec104":
            return quality_from_iec104(value)
        if kind in (None, "opcua"):
            return quality_from_opcua_status(value)
    raise ValueError_(
        f"quality must be a word or a non-negative status code, not {value!r}", "quality"
    )


def effective_quality(state: str, quality: str) -> str:
    return "bad" if state == "bad" else quality
