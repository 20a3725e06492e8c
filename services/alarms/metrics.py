"""Alarm-system performance against the ISA-18.2 (ANSI/ISA-18.2-2016 §16, EEMUA 191) targets.

- average alarms per 10 minutes per operator: ~1 very likely acceptable, 2 maximum manageable;
- flood: more than 10 alarms in 10 minutes per operator; target < 1 % of the time in flood;
- chattering: the same alarm raised 3 or more times within one minute; target 0;
- stale: active for more than 24 hours; target fewer than 5 on any day.
"""

from __future__ import annotations

import datetime as dt
from collections import Counter, defaultdict
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from models import Alarm

TEN_MIN = dt.timedelta(minutes=10)
TARGETS = {
    "per_10min_per_operator_acceptable": 1.0,
    "per_10min_per_operator_max": 2.0,
    "flood_threshold_per_10min": 10,
    "flood_time_pct_max": 1.0,
    "chattering_per_minute": 3,
    "stale_after_hours": 24,
    "stale_max": 5,
}


def alarm_metrics(
    session: Session,
    *,
    now: dt.datetime,
    window: dt.timedelta = dt.timedelta(hours=24),
    operators: int = 1,
    site_id: int | None = None,
) -> dict[str, Any]:
    start = now - window
    stmt = select(Alarm).where(Alarm.raised_at >= start, Alarm.raised_at <= now)
    if site_id is not None:
        stmt = stmt.where(Alarm.site_id == site_id)
    alarms = list(session.scalars(stmt.order_by(Alarm.raised_at)))
    n_windows = max(1, int(window / TEN_MIN))
    buckets: Counter[int] = Counter(int((a.raised_at - start) / TEN_MIN) for a in alarms)
    ops = max(1, operators)
    per_op = [buckets.get(i, 0) / ops for i in range(n_windows)]
    threshold = TARGETS["flood_threshold_per_10min"]
    flood_windows = sum(1 for v in per_op if v > threshold)
    average = len(alarms) / n_windows / ops
    # Chattering: three or more raises of one (asset, condition) within 60 s.
    by_key: dict[tuple[int, str], list[dt.datetime]] = defaultdict(list)
    for a in alarms:
        by_key[(a.asset_id, a.condition)].append(a.raised_at)
    chattering = []
    for (asset_id, condition), times in by_key.items():
        worst = max(
            sum(1 for t in times[i:] if t - times[i] <= dt.timedelta(minutes=1))
            for i in range(len(times))
        )
        if worst >= TARGETS["chattering_per_minute"]:
            chattering.append(
                {"asset_id": asset_id, "condition": condition, "max_per_minute": worst}
            )
    stale_cut = now - dt.timedelta(hours=TARGETS["stale_after_hours"])
    stale_stmt = select(Alarm.id).where(Alarm.active.is_(True), Alarm.raised_at <= stale_cut)
    if site_id is not None:
        stale_stmt = stale_stmt.where(Alarm.site_id == site_id)
    stale = list(session.scalars(stale_stmt))
    top = Counter((a.asset_id, a.condition) for a in alarms).most_common(10)
    if average <= TARGETS["per_10min_per_operator_acceptable"]:
        rating = "very likely acceptable"
    elif average <= TARGETS["per_10min_per_operator_max"]:
        rating = "maximum manageable"
    else:
        rating = "overloaded"
    return {
        "window_start": start,
        "window_end": now,
        "window_hours": window.total_seconds() / 3600,
        "operators": ops,
        "alarms": len(alarms),
        "per_10min_per_operator_avg": average,
        "per_10min_per_operator_peak": max(per_op) if per_op else 0.0,
        # The same rate window by window, oldest first (the overview's trend chart).
        "per_10min_per_operator_series": per_op,
        "rating": rating,
        "flood_windows": flood_windows,
        "flood_time_pct": 100.0 * flood_windows / n_windows,
        "chattering": chattering,
        "stale_alarm_ids": stale,
        "stale": len(stale),
        "top_contributors": [
            {"asset_id": k[0], "condition": k[1], "alarms": n, "pct": 100.0 * n / len(alarms)}
            for k, n in top
        ],
        "targets": TARGETS,
    }
