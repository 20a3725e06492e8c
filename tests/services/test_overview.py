"""services/overview.py with an injected clock: a photo goes stale past the limit and says
why, an unusable inference says its reason, the board pairs SCADA with the inferred state
and its most urgent alarm, and the worker is alive only while it holds a lease."""

from __future__ import annotations

import datetime as dt
from typing import Any

from models import Alarm, Camera, ScadaPoint
from models.job import Lease
from services import overview
from tests.services.alarms.factory import at, tagged_asset
from tests.support.alarm_fixtures import session, settings  # noqa: F401
from tests.support.inference_rows import store_inference


def test_wall_board_summary_and_health(session: Any) -> None:  # noqa: F811
    asset = tagged_asset(session, "Q7")
    camera = session.query(Camera).filter_by(asset_id=asset.id).one()
    store_inference(session, camera, "closed", at(0))
    session.add(
        ScadaPoint(
            asset_id=asset.id,
            tag="Q7",
            state="open",
            quality="good",
            source="push",
            source_time=at(5),
            received_at=at(5),
        )
    )
    for priority in ("low", "high"):
        session.add(
            Alarm(
                asset_id=asset.id,
                site_id=asset.site_id,
                condition="position_mismatch",
                priority=priority,
                severity=500,
                message=f"{priority} one",
                active=True,
                acknowledged=False,
                condition_since=at(5),
                raised_at=at(6),
                details={},
            )
        )
    session.flush()

    fresh = overview.camera_wall(session, now=at(60), stale_s=600.0)
    (cam,) = [c for c in fresh if c["id"] == camera.id]
    assert not cam["stale"] and cam["photo"]["age_s"] == 60.0
    assert cam["inferred"]["state"] == "closed" and "not registered" in cam["problems"]
    late = overview.camera_wall(session, now=at(1800), stale_s=600.0)
    (cam,) = [c for c in late if c["id"] == camera.id]
    assert cam["stale"] and cam["problems"][0] == "stale: no photo for 30 min (limit 10 min)"
    store_inference(session, camera, None, at(1700), usable=False)
    (cam,) = [
        c
        for c in overview.camera_wall(session, now=at(1800), stale_s=600.0)
        if c["id"] == camera.id
    ]
    assert cam["unusable"] and not cam["stale"] and "unusable: too dark" in cam["problems"]

    (site,) = [s for s in overview.asset_board(session, now=at(60)) if s["id"] == asset.site_id]
    (row,) = site["assets"]
    assert (row["scada_state"], row["inferred_state"], row["consistent"]) == (
        "open",
        "closed",
        False,
    )
    assert row["alarm"]["priority"] == "high" and row["open_alarms"] == 2
    assert row["last_change"] == at(5)

    summary = overview.alarm_summary(session, now=at(60))
    assert summary["by_priority"]["high"]["active_unacknowledged"] >= 1

    def health(now: dt.datetime) -> dict[str, Any]:
        return overview.health(
            session, now=now, database="ok", storage="ok", queue_pending=None, immediate_jobs=False
        )

    session.query(Lease).delete()
    assert health(at(0))["worker"]["alive"] is False
    session.add(Lease(name="alarms.tick", owner="host:42", expires_at=at(30)))
    session.flush()
    assert health(at(10))["worker"] == {"mode": "queue", "alive": True, "owners": ["host:42"]}
    assert health(at(31))["worker"]["alive"] is False
    sources = health(at(65))["scada_sources"]
    assert {"source": "push", "age_s": 60.0} in sources
