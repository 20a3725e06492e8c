"""The living demo (issue 13 item 2): the feed renders each camera's view of the field's
state, day or night by the site's local time; the loaded photos end with a daylight one; and
with an injected clock, hours of demo time later an idle demo has raised no alarm while a
contradicting SCADA state has raised exactly one position_mismatch."""

from __future__ import annotations

import datetime as dt
import os

import pytest
from sqlalchemy import func, select

from app.extensions import db, storage
from models import Alarm, Asset, Camera, InferredState, Photo
from services import alarms
from services.demo import feed
from services.demo.load import load_demo
from services.errors import InvalidInput, NotFound
from services.inference import deflection
from services.inference.service import infer_photo
from services.scada.ingest import ingest_batch

UTC = dt.UTC
# 16:00 in Lisbon in June is 15:00 UTC; six hours later it is 22:00 there: the run crosses dusk.
T0 = dt.datetime(2026, 6, 1, 15, 0, tzinfo=UTC)
LIMITS = (50 * 1024 * 1024, 64_000_000)
# Colour photos (8-bit): a daylight one is far brighter than this, a night one far darker.
DAY_MEAN_ABOVE, NIGHT_MEAN_BELOW = 60.0, 20.0


def test_daytime_follows_the_sites_local_time():
    noon_utc = dt.datetime(2026, 6, 1, 12, 0, tzinfo=UTC)
    assert feed.is_daytime(noon_utc, "UTC")
    assert feed.is_daytime(noon_utc, "Europe/Lisbon")  # 13:00 there
    assert not feed.is_daytime(noon_utc, "Asia/Tokyo")  # 21:00 there
    assert not feed.is_daytime(noon_utc, "America/Los_Angeles")  # 05:00 there
    # The edges: day from 07:00 inclusive to 19:00 exclusive, local time.
    lisbon_summer = dt.timezone(dt.timedelta(hours=1))
    assert feed.is_daytime(dt.datetime(2026, 6, 1, 7, 0, tzinfo=lisbon_summer), "Europe/Lisbon")
    assert not feed.is_daytime(
        dt.datetime(2026, 6, 1, 6, 59, tzinfo=lisbon_summer), "Europe/Lisbon"
    )
    assert not feed.is_daytime(
        dt.datetime(2026, 6, 1, 19, 0, tzinfo=lisbon_summer), "Europe/Lisbon"
    )
    # Daylight saving: 07:30 UTC is 07:30 in Lisbon in winter (night), 08:30 in summer (day).
    assert not feed.is_daytime(dt.datetime(2026, 1, 15, 6, 30, tzinfo=UTC), "Europe/Lisbon")
    assert feed.is_daytime(dt.datetime(2026, 6, 15, 6, 30, tzinfo=UTC), "Europe/Lisbon")


def _load(app, *, now=T0, timezone="Europe/Lisbon"):
    with app.app_context(), db.unit_of_work() as session:
        load_demo(session, storage=storage(), tunnel=False, timezone=timezone, now=now)
        site_id = feed.demo_site_id(session)
    return site_id


def _loaded(request, backend="sqlite", *, now=T0):
    """(app, demo site id) with the demo loaded at `now` in Lisbon: on SQLite a copy of the
    session's one load with these arguments (`demo_app`, tests/support/templates.py), on
    PostgreSQL loaded here into the `app` fixture's database."""
    if backend == "sqlite":
        app = request.getfixturevalue("demo_app")(tunnel=False, timezone="Europe/Lisbon", now=now)
        with app.app_context():
            return app, feed.demo_site_id(db.session)
    app = request.getfixturevalue("app")
    return app, _load(app, now=now)


def _infer_all(session, now):
    """What the worker does: infer every photo not inferred yet, at the clock's time."""
    done = select(InferredState.photo_id)
    for photo_id in session.scalars(select(Photo.id).where(Photo.id.not_in(done))):
        infer_photo(session, storage(), photo_id, now=now)


def _mean(data: bytes) -> float:
    return float(deflection.decode(data).mean())


def test_a_bad_time_zone_is_refused_naming_the_field(app):
    with app.app_context(), db.unit_of_work() as session, pytest.raises(InvalidInput) as exc:
        load_demo(session, storage=storage(), tunnel=False, timezone="Mars/Olympus")
    assert exc.value.field == "timezone"


def test_no_demo_site_is_not_found(app):
    with app.app_context(), pytest.raises(NotFound) as exc:
        feed.demo_site_id(db.session)
    assert exc.value.field == "site_id"


@pytest.mark.parametrize("backend", ["sqlite"])
def test_loaded_photos_end_fresh_with_daylight(request, backend):
    app, _ = _loaded(request, backend)
    with app.app_context():
        session = db.session
        cameras = list(session.scalars(select(Camera).order_by(Camera.id)))
        assert len(cameras) == 8
        for cam in cameras:
            latest = session.get(Photo, cam.latest_photo_id)
            # The newest photo of every camera is taken at load time: none is stale soon.
            assert abs((latest.captured_at - T0).total_seconds()) < 1.0, cam.name
            if cam.mode == "color":
                mean = _mean(storage().get(latest.storage_key))
                assert mean > DAY_MEAN_ABOVE, (cam.name, mean)
                # The night frame is still there, but as the oldest photo.
                oldest = session.scalar(
                    select(Photo).where(Photo.camera_id == cam.id).order_by(Photo.captured_at)
                )
                assert _mean(storage().get(oldest.storage_key)) < NIGHT_MEAN_BELOW, cam.name


def test_field_states_default_to_the_loaded_state_and_take_overrides(request, backend):
    app, site_id = _loaded(request, backend)
    with app.app_context():
        session = db.session
        ids = list(session.scalars(select(Asset.id).order_by(Asset.id)))
        assert feed.field_states(session, site_id) == dict.fromkeys(ids, "closed")
        got = feed.field_states(session, site_id, {"SS1.Q2": "open", "Disconnector 3": "open"})
        assert got == {ids[0]: "closed", ids[1]: "open", ids[2]: "open"}
        for bad in ({"SS1.Q9": "open"}, {"SS1.Q1": "ajar"}):
            with pytest.raises(InvalidInput) as exc:
                feed.field_states(session, site_id, bad)
            assert exc.value.field == "field"


def test_a_shot_shows_the_field_state_by_day_and_night(request):
    app, site_id = _loaded(request)
    with app.app_context(), db.unit_of_work() as session:
        _infer_all(session, T0)
        cam = session.scalar(select(Camera).where(Camera.name == "C1"))
        day = feed.render_shot(session, cam, T0)  # 16:00 in Lisbon
        night = feed.render_shot(session, cam, T0 + dt.timedelta(hours=7))  # 23:00
        assert (day.daytime, night.daytime) == (True, False)
        assert day.captured_at == T0 and day.content_type == "image/jpeg"
        assert _mean(day.data) > DAY_MEAN_ABOVE > NIGHT_MEAN_BELOW > _mean(night.data)
        assert day.data != feed.render_shot(session, cam, T0 + dt.timedelta(seconds=1)).data
        q2 = session.scalar(select(Asset.id).where(Asset.scada_tag == "SS1.Q2"))
        shots = feed.feed_round(session, site_id, T0, {q2: "open"})
        assert sorted(s.camera_name for s in shots) == [f"C{i}" for i in range(1, 6)] + [
            "T1",
            "T2",
            "T3",
        ]
        # Each shot is what the camera's registration predicts: the method reads the state
        # the field gives it (Disconnector 2 open, the others closed), by colour and thermal.
        from services.inference.service import effective_geometry

        for shot in shots:
            assert shot.state == ("open" if shot.asset_id == q2 else "closed")
            camera = session.get(Camera, shot.camera_id)
            geometry, _ = effective_geometry(session, camera)
            result = deflection.infer(deflection.decode(shot.data), shot.mode, geometry)
            assert (result.usable, result.state) == (True, shot.state), shot.camera_name
        with pytest.raises(InvalidInput):
            feed.render_shot(session, cam, T0, "ajar")


def _long_run(app, site_id, *, start, hours, step_s, contradict_at_s):
    """Feed every camera every `step_s` through the ingest service, infer, and tick the
    alarm clock every 60 s of demo time; at `contradict_at_s` SCADA starts to report
    Disconnector 1 open (the field stays closed). Returns the alarms and per-step counts."""
    seen_night = seen_day = False
    with app.app_context():
        session = db.session
        q1 = session.scalar(select(Asset).where(Asset.name == "Disconnector 1"))
        tags = list(session.scalars(select(Asset.scada_tag).order_by(Asset.id)))
        t = start
        with db.unit_of_work() as s:
            _infer_all(s, t)
            ingest_batch(
                s,
                [{"tag": tag, "state": "closed", "source_time": t.isoformat()} for tag in tags],
                source="simulator",
                principal="simulator",
                now=t,
                atomic=True,
            )
        alarms_before_contradiction = None
        next_feed = start + dt.timedelta(seconds=step_s)
        contradicted = False
        while t < start + dt.timedelta(hours=hours):
            t += dt.timedelta(seconds=60)
            with db.unit_of_work() as s:
                if not contradicted and (t - start).total_seconds() >= contradict_at_s:
                    alarms_before_contradiction = s.scalar(select(func.count(Alarm.id)))
                    ingest_batch(
                        s,
                        [{"tag": q1.scada_tag, "state": "open", "source_time": t.isoformat()}],
                        source="simulator",
                        principal="simulator",
                        now=t,
                        atomic=True,
                    )
                    contradicted = True
                if t >= next_feed:
                    for photo in feed.ingest_round(s, storage(), site_id, t, limits=LIMITS):
                        infer_photo(s, storage(), photo.id, now=t)
                        shot_daytime = feed.is_daytime(t, "Europe/Lisbon")
                        seen_day |= shot_daytime
                        seen_night |= not shot_daytime
                    next_feed = t + dt.timedelta(seconds=step_s)
                alarms.tick(s, t)
        rows = list(session.scalars(select(Alarm).order_by(Alarm.id)))
        return rows, alarms_before_contradiction, (seen_day, seen_night), q1.id


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["sqlite"])
def test_hours_of_demo_time_idle_raise_nothing_a_contradiction_raises_one(request, backend):
    # Six hours from 16:00 in Lisbon with RUN_SLOW=1 (about 80 s of CPU), else the two hours
    # around dusk (18:00 → 20:00); a photo per camera every 14 minutes (just under the 15 min
    # staleness; the demo's feed sends one every 30 s); SCADA contradicts the field (reports
    # Disconnector 1 open while it stands closed) for the second half.
    hours = 6 if os.environ.get("RUN_SLOW") == "1" else 2
    start = T0 if hours == 6 else T0 + dt.timedelta(hours=2)
    app, site_id = _loaded(request, backend, now=start)
    rows, before, (seen_day, seen_night), q1_id = _long_run(
        app, site_id, start=start, hours=hours, step_s=840, contradict_at_s=hours * 1800
    )
    assert seen_day and seen_night  # the run crosses 19:00 in Lisbon: day, then night
    assert before == 0, "an idle demo raised an alarm"
    assert [(a.condition, a.asset_id, a.active) for a in rows] == [
        ("position_mismatch", q1_id, True)
    ]
    with app.app_context():
        session = db.session
        # The field stayed closed throughout: the photos never followed SCADA.
        states = set(
            session.scalars(
                select(InferredState.state).where(
                    InferredState.asset_id == q1_id,
                    InferredState.usable.is_(True),
                    InferredState.captured_at > start,
                )
            )
        )
        assert states == {"closed"}
        # At night the colour photos were too dark to judge; the thermal ones carried on.
        night = start.replace(hour=18, minute=0)  # 19:00 in Lisbon
        reasons = set(
            session.scalars(
                select(InferredState.reason)
                .join(Camera, InferredState.camera_id == Camera.id)
                .where(Camera.mode == "color", InferredState.captured_at >= night)
            )
        )
        assert reasons == {"too_dark"}
        thermal_at_night = session.scalar(
            select(func.count(InferredState.id))
            .join(Camera, InferredState.camera_id == Camera.id)
            .where(
                Camera.mode == "thermal",
                InferredState.captured_at >= night,
                InferredState.usable.is_(True),
            )
        )
        assert thermal_at_night >= 3
        n_photos = session.scalar(
            select(func.count(Photo.id)).where(Photo.uploaded_by == "demo feed")
        )
        assert n_photos == 8 * (hours * 60 // 14)  # every 14 min after the start, 8 cameras


def test_a_demo_started_again_after_a_pause_gets_fresh_photos(request):
    app, site_id = _loaded(request)
    later = T0 + dt.timedelta(hours=20)  # 12:00 the next day in Lisbon
    with app.app_context(), db.unit_of_work() as session:
        report = load_demo(session, storage=storage(), tunnel=False, now=later)
        assert "already loaded" in report[0] and "8 fresh photos" in report[1], report
    with app.app_context(), db.unit_of_work() as session:
        _infer_all(session, later)
        for cam in session.scalars(select(Camera)):
            latest = session.get(Photo, cam.latest_photo_id)
            assert latest.captured_at == later and latest.uploaded_by == "demo feed", cam.name
        assert alarms.tick(session, later + dt.timedelta(seconds=1))["raised"] == 0
        assert feed.feed_cameras(session, site_id)
