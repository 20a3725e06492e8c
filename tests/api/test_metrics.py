"""GET /metrics: scraped and parsed with prometheus-client's own parser, on SQLite and
PostgreSQL. Counters are process-wide, so each test compares a scrape before with one after."""

from __future__ import annotations

import datetime as dt
import io

import pytest
from prometheus_client.parser import text_string_to_metric_families

from app.extensions import db
from models import Alarm, Asset, ScadaPoint, Site
from services import metrics
from tests.support import images
from tests.support.api_setup import camera_with_keypoints
from tests.support.scenes import disconnector_scene

OUTSIDE = {"REMOTE_ADDR": "192.0.2.7"}  # TEST-NET-1: not in the default METRICS_ALLOW


def scrape(api, **kw) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    r = api.client.get("/metrics", **kw)
    assert r.status_code == 200, r.get_data(as_text=True)
    assert r.mimetype == "text/plain"
    out = {}
    for family in text_string_to_metric_families(r.get_data(as_text=True)):
        for s in family.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def build_calibrated(api, scene):
    _, _, cam = camera_with_keypoints(
        api, scene.names, scene.points_world, scene.points_image, scene.width, scene.height
    )
    r = api.post(f"/cameras/{cam['id']}/calibrate", json={}, role="operator")
    assert r.status_code == 201, r.get_json()
    return cam, r.get_json()


def value(samples, name: str, **labels: str) -> float:
    return samples.get((name, tuple(sorted(labels.items()))), 0.0)


def test_request_latency_per_route_counts_every_request(api):
    site = api.post("/sites", json={"name": "S", "kind": "substation"}).get_json()
    rule = "/api/v1/sites/<int:site_id>"
    before = scrape(api)
    for _ in range(3):
        assert api.get(f"/sites/{site['id']}", role="viewer").status_code == 200
    assert api.get("/sites/999999", role="viewer").status_code == 404
    after = scrape(api)
    count = "avreg_http_request_duration_seconds_count"
    assert value(after, count, route=rule, method="GET") - value(
        before, count, route=rule, method="GET"
    ) == pytest.approx(4)
    total = "avreg_http_requests_total"
    assert value(after, total, route=rule, method="GET", status="200") - value(
        before, total, route=rule, method="GET", status="200"
    ) == pytest.approx(3)
    assert value(after, total, route=rule, method="GET", status="404") - value(
        before, total, route=rule, method="GET", status="404"
    ) == pytest.approx(1)
    # the latency sum grew by a positive, sane amount
    grown = value(after, "avreg_http_request_duration_seconds_sum", route=rule, method="GET")
    grown -= value(before, "avreg_http_request_duration_seconds_sum", route=rule, method="GET")
    assert 0 < grown < 30


def test_photo_ingests_and_rejections(api):
    site = api.post("/sites", json={"name": "S", "kind": "substation"}).get_json()
    asset = api.post(f"/sites/{site['id']}/assets", json={"name": "Q", "kind": "breaker"})
    cam = api.post(
        f"/assets/{asset.get_json()['id']}/cameras",
        json={"name": "C", "mode": "color", "width": 64, "height": 48},
    ).get_json()

    def upload(data: bytes):
        return api.post(
            f"/cameras/{cam['id']}/photos",
            data={"file": (io.BytesIO(data), "p.jpg")},
            content_type="multipart/form-data",
            role="uploader",
        )

    before = scrape(api)
    data = images.jpeg(seed=11)
    assert upload(data).status_code == 201
    assert upload(data).status_code == 200  # same bytes: the existing photo
    assert upload(b"not an image").status_code == 422
    after = scrape(api)

    def delta(name, **labels):
        return value(after, name, **labels) - value(before, name, **labels)

    assert delta("avreg_photo_ingests_total", outcome="stored") == pytest.approx(1)
    assert delta("avreg_photo_ingests_total", outcome="duplicate") == pytest.approx(1)
    assert delta("avreg_photo_rejections_total", status="422") == pytest.approx(1)


def test_registration_quality_per_camera_is_read_from_the_database(api):
    cam, reg = build_calibrated(api, disconnector_scene(seed=3, focal_scale=1.8))
    samples = scrape(api)
    labels = {"camera_id": str(cam["id"]), "camera": "C1", "site": "Site"}
    assert value(samples, "avreg_registration_d_pnp_pixels", **labels) == pytest.approx(
        reg["d_pnp"], rel=1e-9
    )
    assert value(samples, "avreg_registration_ex_percent", **labels) == pytest.approx(
        reg["ex_pct"], rel=1e-9
    )
    assert value(samples, "avreg_registration_rejected_keypoints", **labels) == pytest.approx(0)


def test_jobs_depth_and_duration(api):
    before = scrape(api)
    r = api.post("/jobs/selftest", json={"echo": "m"}, role="admin")
    assert r.status_code == 202
    assert api.get(r.get_json()["url"], role="viewer").get_json()["status"] == "done"
    after = scrape(api)
    assert value(after, "avreg_jobs", status="done") - value(
        before, "avreg_jobs", status="done"
    ) == pytest.approx(1)
    assert value(after, "avreg_jobs", status="queued") == pytest.approx(0)
    count = "avreg_job_duration_seconds_count"
    assert value(after, count, kind="selftest", status="done") - value(
        before, count, kind="selftest", status="done"
    ) == pytest.approx(1)


def test_alarms_by_state_and_scada_age_per_source_use_the_injected_clock(app):
    now = dt.datetime(2026, 1, 2, 12, 0, tzinfo=dt.UTC)
    with app.app_context(), db.unit_of_work() as session:
        site = Site(name="S", kind="substation")
        session.add(site)
        session.flush()
        assets = [Asset(site_id=site.id, name=f"Q{i}", kind="disconnector") for i in range(4)]
        session.add_all(assets)
        session.flush()

        def alarm(asset, **kw):
            base = {
                "asset_id": asset.id,
                "site_id": site.id,
                "condition": "position_mismatch",
                "priority": "high",
                "severity": 700,
                "message": "m",
                "condition_since": now,
                "raised_at": now,
                "details": {},
            }
            return Alarm(**{**base, **kw})

        session.add_all(
            [
                alarm(assets[0]),
                alarm(assets[1]),
                alarm(assets[2], acknowledged=True),
                alarm(assets[3], active=False),
                alarm(assets[0], active=False, acknowledged=True),  # history: not counted
                alarm(assets[1], shelved_until=now + dt.timedelta(minutes=5), raised_at=now),
            ]
        )
        session.add_all(
            [
                ScadaPoint(tag="T0", asset_id=assets[0].id, source="push", received_at=now),
                ScadaPoint(
                    tag="T1",
                    asset_id=assets[1].id,
                    source="push",
                    received_at=now - dt.timedelta(seconds=90),
                ),
                ScadaPoint(
                    tag="T2",
                    asset_id=assets[2].id,
                    source="opcua",
                    received_at=now - dt.timedelta(seconds=42.5),
                ),
            ]
        )
    collector = metrics.DatabaseCollector(
        db.session_factory(app), clock=lambda: now + dt.timedelta(seconds=10)
    )
    samples = {}
    for family in collector.collect():
        for s in family.samples:
            samples[(s.name, tuple(sorted(s.labels.items())))] = s.value
    alarms = "avreg_alarms"
    assert value(
        samples, alarms, state="active_unacked", shelved="false", suppressed="false"
    ) == pytest.approx(2)
    assert value(
        samples, alarms, state="active_unacked", shelved="true", suppressed="false"
    ) == pytest.approx(1)
    assert value(
        samples, alarms, state="active_acked", shelved="false", suppressed="false"
    ) == pytest.approx(1)
    assert value(
        samples, alarms, state="cleared_unacked", shelved="false", suppressed="false"
    ) == pytest.approx(1)
    assert not any(k[0] == alarms and ("state", "cleared_acked") in k[1] for k in samples)
    age = "avreg_scada_last_update_age_seconds"
    assert value(samples, age, source="push") == pytest.approx(10.0, abs=1e-6)
    assert value(samples, age, source="opcua") == pytest.approx(52.5, abs=1e-6)


def test_protection_by_address_and_token(api, app):
    assert api.client.get("/metrics").status_code == 200  # loopback
    outside = api.client.get("/metrics", environ_base=OUTSIDE)
    assert outside.status_code == 401 and outside.mimetype == "application/problem+json"
    # a proxy on loopback relaying a client does not make the client local
    relayed = api.client.get("/metrics", headers={"X-Forwarded-For": "203.0.113.9"})
    assert relayed.status_code == 401
    bearer = {"Authorization": f"Bearer {api.tokens['viewer']}"}
    ok = api.client.get("/api/v1/metrics", headers=bearer, environ_base=OUTSIDE)
    assert ok.status_code == 200
    assert "avreg_http_request_duration_seconds" in ok.get_data(as_text=True)
    bad = {"Authorization": "Bearer not-a-token"}
    assert api.client.get("/metrics", headers=bad, environ_base=OUTSIDE).status_code == 401
    app.config["METRICS_ROLE"] = "operator"
    assert api.client.get("/metrics", headers=bearer, environ_base=OUTSIDE).status_code == 403


def test_metrics_allow_accepts_cidrs_and_refuses_nonsense():
    from app.config import ConfigError
    from app.metrics import parse_allow

    nets = parse_allow("10.0.0.0/8, ::1/128,")
    assert [str(n) for n in nets] == ["10.0.0.0/8", "::1/128"]
    with pytest.raises(ConfigError, match="METRICS_ALLOW"):
        parse_allow("10.0.0.0/8,not-an-address")


def test_cleaning_the_multiprocess_dir_keeps_live_processes(tmp_path):
    for name in ("histogram_111.db", "counter_222.db", "gauge_livesum_111.db", "notes.txt"):
        (tmp_path / name).write_bytes(b"x")
    removed = metrics.clean_multiprocess_dir(str(tmp_path), alive=lambda pid: pid == 222)
    assert removed == ["gauge_livesum_111.db", "histogram_111.db"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["counter_222.db", "notes.txt"]


def test_event_fanout_lag_counts_live_events_not_the_replay(api):
    from app.api.events import _sse

    now = dt.datetime.now(dt.UTC)
    old = {"id": 1, "type": "photo.created", "data": {}, "created_at": now - dt.timedelta(days=2)}
    live = {"id": 2, "type": "photo.created", "data": {}, "created_at": now}
    before = scrape(api)
    lines = list(_sse(iter([[old], [], [live]]), retry_ms=100))
    after = scrape(api)
    assert lines[0] == "retry: 100\n\n" and lines[2] == ": keep-alive\n\n"
    assert lines[1].startswith("id: 1\n") and lines[3].startswith("id: 2\n")
    name = "avreg_event_fanout_lag_seconds"
    assert value(after, f"{name}_count") - value(before, f"{name}_count") == pytest.approx(1)
    lag = value(after, f"{name}_sum") - value(before, f"{name}_sum")
    assert 0 <= lag < 60  # the live event's age, not the replayed one's two days
