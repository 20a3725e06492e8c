"""Alarm lifecycle on known timelines (ISA-18.2 / OPC UA Part 9 semantics, paper 001 §5.3)."""

from __future__ import annotations

import pytest
from sqlalchemy import select

from models import Alarm, Event
from services import alarms
from services.errors import Conflict, InvalidInput
from services.scada import ingest_batch
from tests.services.alarms.factory import at, photo_with_state, tagged_asset


def push(session, tag, state, t, **extra):
    result = ingest_batch(session, [{"tag": tag, "state": state, **extra}], source="push", now=t)
    assert not result.problems, result.problems
    return result


def alarms_of(session, asset, condition="position_mismatch"):
    return list(
        session.scalars(
            select(Alarm)
            .where(Alarm.asset_id == asset.id, Alarm.condition == condition)
            .order_by(Alarm.id)
        )
    )


def event_types(session):
    return [e.type for e in session.scalars(select(Event).order_by(Event.id))]


def test_mismatch_raises_exactly_after_the_on_delay(session):
    asset = tagged_asset(session)
    photo_with_state(session, asset, "closed", at(0))
    push(session, "Q1", "closed", at(1))
    assert alarms_of(session, asset) == []
    push(session, "Q1", "open", at(10))  # SCADA says open, the photo shows closed
    assert alarms.evaluate_asset(session, asset.id, at(17.999)) == []
    assert alarms_of(session, asset) == []
    raised = alarms.evaluate_asset(session, asset.id, at(18.0))  # on-delay 8 s exactly
    assert [a.condition for a in raised] == ["position_mismatch"]
    alarm = raised[0]
    assert alarm.active and not alarm.acknowledged and alarm.priority == "high"
    assert alarm.condition_since == at(10) and alarm.raised_at == at(18)
    assert alarm.details["scada_state"] == "open" and alarm.details["inferred_state"] == "closed"
    assert [e.action for e in alarm.journal] == ["raised"]
    assert event_types(session).count("alarm.raised") == 1


def test_a_mismatch_that_ends_within_the_on_delay_never_alarms(session):
    asset = tagged_asset(session)
    photo_with_state(session, asset, "closed", at(0))
    push(session, "Q1", "open", at(10))
    push(session, "Q1", "closed", at(17))  # travel ended in time
    alarms.evaluate_asset(session, asset.id, at(30))
    assert alarms_of(session, asset) == []


def test_one_alarm_per_standing_condition_and_a_new_one_after_it_clears(session):
    asset = tagged_asset(session)
    photo_with_state(session, asset, "closed", at(0))
    push(session, "Q1", "open", at(10))
    for t in (18, 19, 25, 60, 61):
        alarms.evaluate_asset(session, asset.id, at(t))
        push(session, "Q1", "open", at(t + 0.5))  # repeated reports of the same state
    assert len(alarms_of(session, asset)) == 1
    # The photo now agrees: the alarm clears (return to normal, still unacknowledged).
    photo_with_state(session, asset, "open", at(70))
    alarms.on_inferred_state(
        session, photo_with_state(session, asset, "open", at(70.5)), now=at(70.6)
    )
    alarms.evaluate_asset(session, asset.id, at(71))
    first = alarms_of(session, asset)[0]
    assert not first.active and first.cleared_at == at(70.6) and not first.acknowledged
    assert [e.action for e in first.journal] == ["raised", "cleared"]
    assert alarms.alarm_dict(first, now=at(71))["state"] == "cleared_unacknowledged"
    # The condition stands again: a new alarm after its own on-delay.
    push(session, "Q1", "closed", at(80))
    alarms.evaluate_asset(session, asset.id, at(87.9))
    assert len(alarms_of(session, asset)) == 1
    alarms.evaluate_asset(session, asset.id, at(88))
    both = alarms_of(session, asset)
    assert len(both) == 2 and both[1].active and both[1].id != first.id
    types = event_types(session)
    assert types.count("alarm.raised") == 2 and types.count("alarm.cleared") == 1


def test_acknowledge_confirm_shelve_unshelve_journal_user_and_comment(session, settings):
    asset = tagged_asset(session)
    photo_with_state(session, asset, "closed", at(0))
    push(session, "Q1", "open", at(10))
    (alarm,) = alarms.evaluate_asset(session, asset.id, at(18))
    with pytest.raises(Conflict, match="acknowledged before"):
        alarms.confirm(session, alarm.id, user="ana", comment=None, now=at(19))
    alarms.acknowledge(session, alarm.id, user="ana", comment="crew informed", now=at(20))
    assert alarm.acknowledged and alarm.acknowledged_by == "ana" and alarm.active
    with pytest.raises(Conflict, match="already acknowledged"):
        alarms.acknowledge(session, alarm.id, user="bo", comment=None, now=at(21))
    alarms.shelve(session, alarm.id, minutes=5, user="ana", comment="maintenance", now=at(30))
    assert alarm.shelved_until == at(330)
    assert alarms.alarm_dict(alarm, now=at(40))["shelved"] is True
    alarms.unshelve(session, alarm.id, user="bo", comment="done early", now=at(100))
    assert alarm.shelved_until is None
    with pytest.raises(Conflict, match="not shelved"):
        alarms.unshelve(session, alarm.id, user="bo", comment=None, now=at(101))
    alarms.confirm(session, alarm.id, user="bo", comment="blade checked on site", now=at(120))
    assert alarm.confirmed and alarm.confirmed_by == "bo"
    journal = [(e.action, e.user, e.comment, e.at) for e in alarm.journal]
    assert journal == [
        ("raised", "system", None, at(18)),
        ("acknowledged", "ana", "crew informed", at(20)),
        ("shelved", "ana", "maintenance", at(30)),
        ("unshelved", "bo", "done early", at(100)),
        ("confirmed", "bo", "blade checked on site", at(120)),
    ]
    # Each transition is on the stream.
    assert event_types(session).count("alarm.changed") == 4
    # Cleared and acknowledged: back to normal.
    push(session, "Q1", "closed", at(130))
    assert not alarm.active and alarms.alarm_dict(alarm, now=at(130))["state"] == "normal"


def test_shelving_has_a_maximum_and_expires(session):
    asset = tagged_asset(session)
    photo_with_state(session, asset, "closed", at(0))
    push(session, "Q1", "open", at(10))
    (alarm,) = alarms.evaluate_asset(session, asset.id, at(18))
    with pytest.raises(InvalidInput) as err:
        alarms.shelve(session, alarm.id, minutes=61, user="ana", comment=None, now=at(20))
    assert err.value.field == "minutes"
    alarms.shelve(session, alarm.id, minutes=1, user="ana", comment=None, now=at(20))
    alarms.tick(session, at(79.9))
    assert alarm.shelved_until == at(80)
    alarms.tick(session, at(80))
    assert alarm.shelved_until is None
    last = alarm.journal[-1]
    assert (last.action, last.user, last.comment) == (
        "unshelved",
        "system",
        "shelving time expired",
    )


def test_suppressed_while_scada_quality_is_bad(session):
    asset = tagged_asset(session)
    photo_with_state(session, asset, "closed", at(0))
    # Bad quality: no mismatch alarm, however long it lasts; a quality alarm instead.
    push(session, "Q1", "open", at(10), quality="bad")
    alarms.evaluate_asset(session, asset.id, at(100))
    assert alarms_of(session, asset) == []
    (quality,) = alarms_of(session, asset, "scada_quality_bad")
    assert quality.active and quality.priority == "medium"
    # Quality good again: the on-delay starts afresh.
    push(session, "Q1", "open", at(110))
    assert not quality.active
    alarms.evaluate_asset(session, asset.id, at(117.9))
    assert alarms_of(session, asset) == []
    (mismatch,) = alarms.evaluate_asset(session, asset.id, at(118))
    assert mismatch.condition == "position_mismatch"
    # A standing alarm is suppressed, not cleared, while quality is bad.
    ingest_batch(session, [{"tag": "Q1", "dbpos": 3}], source="push", now=at(120))
    assert mismatch.active and mismatch.suppressed
    push(session, "Q1", "open", at(130))
    assert mismatch.active and not mismatch.suppressed
    actions = [e.action for e in mismatch.journal]
    assert actions == ["raised", "suppressed", "unsuppressed"]


def test_stuck_intermediate_after_its_delay(session):
    asset = tagged_asset(session)
    photo_with_state(session, asset, "closed", at(0))
    push(session, "Q1", "intermediate", at(10), source_time=at(9.5).isoformat())
    alarms.evaluate_asset(session, asset.id, at(39.4))
    assert alarms_of(session, asset, "stuck_intermediate") == []
    (stuck,) = alarms.evaluate_asset(session, asset.id, at(39.5))  # 30 s after source time
    assert stuck.condition == "stuck_intermediate" and stuck.condition_since == at(9.5)
    push(session, "Q1", "closed", at(45))
    assert not stuck.active
    assert alarms_of(session, asset) == []  # intermediate never counts as a mismatch


def test_image_stale_and_stale_photos_never_drive_a_mismatch(session):
    asset = tagged_asset(session)
    photo_with_state(session, asset, "closed", at(0))
    push(session, "Q1", "open", at(595))
    alarms.evaluate_asset(session, asset.id, at(599))
    assert alarms_of(session, asset) == []
    alarms.tick(session, at(600))
    assert alarms_of(session, asset, "image_stale") == []
    alarms.tick(session, at(600.001))
    (stale,) = alarms_of(session, asset, "image_stale")
    assert stale.active and stale.priority == "low"
    # The mismatch, pending from 595, is dropped: the photo behind it is stale.
    alarms.tick(session, at(700))
    assert alarms_of(session, asset) == []
    photo_with_state(session, asset, "open", at(701))
    alarms.tick(session, at(702))
    assert not stale.active


def test_unusable_photos_never_alarm_on_their_own(session):
    asset = tagged_asset(session)
    photo_with_state(session, asset, None, at(0), usable=False)
    push(session, "Q1", "open", at(1))
    alarms.tick(session, at(100))
    assert alarms_of(session, asset) == []


def test_metrics_against_isa_18_2_targets(session):
    asset = tagged_asset(session)
    photo_with_state(session, asset, "closed", at(0))
    t = 10.0
    for _ in range(4):  # chattering: raised and cleared again and again within a minute
        push(session, "Q1", "open", at(t))
        alarms.evaluate_asset(session, asset.id, at(t + 8))
        push(session, "Q1", "closed", at(t + 9))
        t += 10
    m = alarms.alarm_metrics(session, now=at(3600), window=at(3600) - at(0), operators=1)
    assert m["alarms"] == 4
    assert m["chattering"] == [
        {"asset_id": asset.id, "condition": "position_mismatch", "max_per_minute": 4}
    ]
    assert m["per_10min_per_operator_peak"] == 4 and m["flood_windows"] == 0
    assert abs(m["per_10min_per_operator_avg"] - 4 / 6) < 1e-9
