"""Value mapping (IEC 61850 Dbpos / IEC 104 double points, quality) and the ingest service."""

from __future__ import annotations

import asyncio

import pytest
from sqlalchemy import select

from models import ScadaPoint, ScadaRejection, ScadaSample
from services.scada import ingest_batch
from services.scada.ingest import ScadaLimits
from services.scada.report import scada_report
from services.scada.sources import Backoff, FakeSource, HttpPollSource, map_fields
from services.scada.values import (
    normalise_quality,
    quality_from_iec104,
    quality_from_opcua_status,
    state_from_double_point,
)
from tests.services.alarms.factory import at, photo_with_state, tagged_asset


@pytest.mark.parametrize(
    ("bits", "state"), [(0b00, "intermediate"), (0b01, "open"), (0b10, "closed"), (0b11, "bad")]
)
def test_double_points(bits, state):
    assert state_from_double_point(bits) == state


@pytest.mark.parametrize("bad", [4, -1, True, "1", 1.0, None])
def test_double_point_out_of_range(bad):
    with pytest.raises(ValueError, match="dbpos"):
        state_from_double_point(bad)


def test_quality_mapping():
    assert quality_from_opcua_status(0) == "good"
    assert quality_from_opcua_status(0x40000000) == "uncertain"
    assert quality_from_opcua_status(0x80350000) == "bad"  # BadNoCommunication
    assert quality_from_iec104(0x00) == "good"
    assert quality_from_iec104(0x80) == "bad"  # IV
    assert quality_from_iec104(0x40) == "uncertain"  # NT
    assert quality_from_iec104(0x20) == "uncertain"  # SB
    assert quality_from_iec104(0x01) == "uncertain"  # OV
    assert quality_from_iec104(0x10) == "bad"  # BL: frozen at its value before blocking
    assert quality_from_iec104(0x90) == "bad"  # IV | BL
    assert normalise_quality("questionable") == "uncertain"
    assert normalise_quality("invalid") == "bad"
    assert normalise_quality(0x80, kind="iec104") == "bad"
    with pytest.raises(ValueError, match="quality"):
        normalise_quality("fine")


def test_a_batch_is_all_or_nothing_and_every_refusal_is_recorded(session):
    tagged_asset(session, "Q1")
    items = [
        {"tag": "Q1", "state": "open"},
        {"tag": "NOPE", "state": "open"},
        {"tag": "Q1", "state": "ajar"},
        {"tag": "Q1", "dbpos": 7},
        {"tag": "Q1", "state": "open", "source_time": at(60).isoformat()},  # future
        {"tag": "Q1", "state": "open", "source_time": at(-7200).isoformat()},  # stale
        {"tag": "Q1", "state": "open", "source_time": "2026-06-01T12:00:00"},  # naive
        {"tag": 5, "state": "open"},
        "open",
        {"tag": "Q1", "state": "open", "dbpos": 1},
        {"tag": "Q1", "state": "open", "colour": "red"},
    ]
    result = ingest_batch(session, items, source="push", now=at(0), limits=ScadaLimits())
    fields = [p.path for p in result.problems]
    assert fields == [
        "[1].tag",
        "[2].state",
        "[3].dbpos",
        "[4].source_time",
        "[5].source_time",
        "[6].source_time",
        "[7].tag",
        "[8].item",
        "[9].state",
        "[10].colour",
    ]
    assert "unknown tag 'NOPE'" in result.problems[0].message
    assert "future" in result.problems[3].message and "stale" in result.problems[4].message
    assert result.samples == []
    assert session.scalars(select(ScadaSample)).all() == []
    rows = session.scalars(select(ScadaRejection).order_by(ScadaRejection.id)).all()
    assert [r.field for r in rows] == fields and rows[0].payload == items[1]


def test_not_a_list_is_refused_and_recorded(session):
    result = ingest_batch(session, {"tag": "Q1"}, source="push", now=at(0))
    assert [p.path for p in result.problems] == ["body"]
    assert session.scalar(select(ScadaRejection)).field == "body"


def test_feeds_pass_good_items_and_record_bad_ones(session):
    tagged_asset(session, "Q1")
    result = ingest_batch(
        session, [{"tag": "Q1", "dbpos": 2}, {"tag": "X"}], source="opcua", now=at(0), atomic=False
    )
    assert len(result.samples) == 1 and [p.path for p in result.problems] == ["[1].tag"]
    point = session.scalar(select(ScadaPoint))
    assert (point.state, point.quality, point.source) == ("closed", "good", "opcua")


def test_out_of_order_samples_keep_the_newest_value(session):
    tagged_asset(session, "Q1")
    ingest_batch(
        session,
        [{"tag": "Q1", "state": "open", "source_time": at(10).isoformat()}],
        source="push",
        now=at(11),
    )
    ingest_batch(
        session,
        [{"tag": "Q1", "state": "closed", "source_time": at(5).isoformat()}],
        source="push",
        now=at(12),
    )
    point = session.scalar(select(ScadaPoint))
    assert point.state == "open" and len(session.scalars(select(ScadaSample)).all()) == 2


def test_dbpos_11_means_bad_quality(session):
    tagged_asset(session, "Q1")
    ingest_batch(session, [{"tag": "Q1", "dbpos": 3, "quality": "good"}], source="push", now=at(0))
    point = session.scalar(select(ScadaPoint))
    assert (point.state, point.quality) == ("bad", "bad")


def test_report_compares_scada_with_the_latest_usable_photo(session):
    a = tagged_asset(session, "Q1")
    b = tagged_asset(session, "Q2")
    photo_with_state(session, a, "closed", at(0))
    photo_with_state(session, a, None, at(5), usable=False)  # too dark: ignored
    photo_with_state(session, b, "open", at(0))
    ingest_batch(
        session,
        [{"tag": "Q1", "state": "closed"}, {"tag": "Q2", "state": "closed"}],
        source="push",
        now=at(1),
    )
    items = {
        i["scada_tag"]: i for i in scada_report(session, site_id=None, limit=50, cursor=None).items
    }
    assert items["Q1"]["consistent"] is True and items["Q1"]["inferred_state"] == "closed"
    assert items["Q2"]["consistent"] is False and items["Q2"]["angle_deg"] == 90.0


def test_fake_source_and_poller_mapping():
    got = []

    async def sink(source, items):
        got.append((source, items))

    async def main():
        stop = asyncio.Event()
        task = asyncio.create_task(FakeSource([(0, [{"tag": "Q1", "dbpos": 1}])]).run(sink, stop))
        await asyncio.sleep(0.05)
        stop.set()
        await task

    asyncio.run(main())
    assert got == [("simulator", [{"tag": "Q1", "dbpos": 1}])]
    poll = HttpPollSource(
        url="http://127.0.0.1:1/",
        mapping={"tag": "name", "dbpos": "pos.dp"},
        items_path="data.points",
    )
    doc = {"data": {"points": [{"name": "Q1", "pos": {"dp": 2}, "q": "good"}]}}
    assert poll.changed(doc) == [{"tag": "Q1", "dbpos": 2}]
    assert poll.changed(doc) == []  # unchanged: not passed on again
    assert map_fields({"tag": "Q9", "state": "open"}, {}) == {"tag": "Q9", "state": "open"}


def test_poller_backs_off_on_errors_and_recovers():
    calls = []

    def fetch(url, timeout):
        calls.append(url)
        if len(calls) < 3:
            raise OSError("connection refused")
        return [{"tag": "Q1", "state": "open"}]

    got = []

    async def main():
        stop = asyncio.Event()

        async def sink(source, items):
            got.append(items)
            stop.set()

        source = HttpPollSource(
            url="http://127.0.0.1:9/", fetch=fetch, interval_s=0.01, backoff=Backoff(0.01, 0.05)
        )
        await asyncio.wait_for(source.run(sink, stop), 5)

    asyncio.run(main())
    assert len(calls) == 3 and got == [[{"tag": "Q1", "state": "open"}]]


def test_backoff_doubles_up_to_its_maximum():
    b = Backoff(0.5, 4.0)
    ceilings = []
    for _ in range(6):
        ceilings.append(min(b.maximum_s, b.minimum_s * 2**b.attempt))
        assert 0.5 <= b.next_delay() <= 4.0
    assert ceilings == [0.5, 1.0, 2.0, 4.0, 4.0, 4.0]
    b.reset()
    assert b.attempt == 0
