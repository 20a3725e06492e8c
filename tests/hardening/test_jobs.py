"""Issue 12 items 5–6, issue 13 item 1: jobs that are never lost, progress in short
transactions, one alarm clock among many workers. Every test on SQLite and PostgreSQL; time
is an injected clock, workers are owners of leases in this process (the real processes are
in tests/test_worker_leases.py)."""

from __future__ import annotations

import datetime as dt
from typing import Any

import pytest
from sqlalchemy import func, select, text

from app.extensions import db
from models import InferredState, Job
from services import jobs
from services.leases import LeasedTask, acquire, holder
from tests.support.inference_rows import store_inference

T0 = dt.datetime(2026, 12, 17, 3, 0, tzinfo=dt.UTC)
SETTINGS = jobs.JobSettings(lease_s=30.0, heartbeat_s=5.0, max_attempts=3)


class Clock:
    def __init__(self, now: dt.datetime = T0) -> None:
        self.now = now

    def __call__(self) -> dt.datetime:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += dt.timedelta(seconds=seconds)


def _factory(app: Any) -> Any:
    return db.session_factory(app)


def _queued(app: Any, kind: str = "selftest", payload: dict[str, Any] | None = None) -> int:
    """A job row as `submit` leaves it, not put on huey (the test delivers it)."""
    with _factory(app)() as session:
        job = Job(kind=kind, status="queued", payload=payload or {"echo": "x"}, max_attempts=3)
        session.add(job)
        session.commit()
        return job.id


def _job(app: Any, job_id: int) -> Job:
    with _factory(app)() as session:
        job = session.get(Job, job_id)
        assert job is not None
        return job


def _context(app: Any) -> jobs.JobContext:
    return app.extensions["jobs"].context


# ---------------------------------------------------------------------------- claims


def test_two_workers_never_both_claim_a_job(app):
    job_id = _queued(app)
    f = _factory(app)
    assert jobs.claim(f, job_id, "w1", SETTINGS, T0) is True
    assert jobs.claim(f, job_id, "w2", SETTINGS, T0 + dt.timedelta(seconds=29)) is False
    job = _job(app, job_id)
    assert (job.status, job.lease_owner, job.attempts) == ("running", "w1", 1)
    assert job.lease_expires_at == T0 + dt.timedelta(seconds=30)
    # Once w1's lease expired (no heartbeat for lease_s), w2 may take it over: a second run.
    assert jobs.claim(f, job_id, "w2", SETTINGS, T0 + dt.timedelta(seconds=31)) is True
    job = _job(app, job_id)
    assert (job.lease_owner, job.attempts) == ("w2", 2)


def test_a_finished_job_is_never_claimed_again(app):
    job_id = _queued(app)
    assert jobs.run_job(_factory(app), job_id, _context(app), settings=SETTINGS) == "done"
    # A duplicate delivery (huey redelivers, the reaper raced) finds nothing to do.
    assert jobs.run_job(_factory(app), job_id, _context(app), settings=SETTINGS) == "skipped"
    job = _job(app, job_id)
    assert job.status == "done" and job.attempts == 1 and job.lease_owner is None
    assert job.progress == pytest.approx(1.0)


# ---------------------------------------------------------------------------- the reaper


def test_a_job_whose_worker_died_is_retried_then_done(app):
    """Issue 12 item 5: a worker claims the job and is killed (no heartbeat, no outcome);
    the reaper of any live worker queues it again after the lease and it is done."""
    job_id = _queued(app, payload={"echo": "survivor"})
    queue = app.extensions["jobs"]  # JOBS_URL=immediate: enqueue runs the job at commit
    assert jobs.claim(_factory(app), job_id, "dead-worker", SETTINGS, T0)
    with _factory(app)() as session:  # before the lease expires: nothing to reap
        assert queue.reap(session, T0 + dt.timedelta(seconds=20)) == {
            "requeued": 0,
            "failed": 0,
            "redelivered": 0,
        }
        session.commit()
    assert _job(app, job_id).status == "running"
    with _factory(app)() as session:
        assert queue.reap(session, T0 + dt.timedelta(seconds=31)) == {
            "requeued": 1,
            "failed": 0,
            "redelivered": 0,
        }
        session.commit()  # after the commit the job is on the queue again, and runs
    job = _job(app, job_id)
    assert job.status == "done", job.error
    assert job.result["echo"] == "survivor" and job.attempts == 2


def test_a_job_that_keeps_killing_its_worker_fails_with_the_reason(app):
    job_id = _queued(app)
    f = _factory(app)
    clock = Clock()
    for attempt in (1, 2, 3):
        assert jobs.claim(f, job_id, f"dead-{attempt}", SETTINGS, clock())
        clock.advance(31)
        with f() as session:
            result = jobs.reap(session, clock())  # no queue: the test claims it again itself
            session.commit()
        assert result == (
            {"requeued": 1, "failed": 0, "redelivered": 0}
            if attempt < 3
            else {"requeued": 0, "failed": 1, "redelivered": 0}
        )
    job = _job(app, job_id)
    assert job.status == "failed" and job.lease_owner is None
    assert job.error.startswith("worker lost 3 times")
    assert job.finished_at == clock()
    # Not claimable any more, even though its lease is gone.
    assert jobs.claim(f, job_id, "w", SETTINGS, clock()) is False


def test_a_queued_job_whose_message_was_lost_is_put_on_the_queue_again(app):
    """The web process died between its commit and the enqueue: the row says queued, huey
    has nothing. After `redeliver_after_s` the reaper sends it again, once per period."""
    job_id = _queued(app, payload={"echo": "late"})  # committed, never enqueued
    with _factory(app)() as session:
        created = session.get(Job, job_id).created_at
    queue = app.extensions["jobs"]
    wait = queue.settings.redeliver_after_s
    with _factory(app)() as session:
        assert queue.reap(session, created + dt.timedelta(seconds=wait - 1))["redelivered"] == 0
        session.commit()
    assert _job(app, job_id).status == "queued"
    with _factory(app)() as session:
        assert queue.reap(session, created + dt.timedelta(seconds=wait + 1))["redelivered"] == 1
        session.commit()  # on the queue again: JOBS_URL=immediate runs it now
    job = _job(app, job_id)
    assert job.status == "done" and job.result["echo"] == "late" and job.attempts == 1


def test_a_running_job_from_before_leases_is_reaped(app):
    """Rows left `running` by a worker that died before migration 0008 have no lease."""
    job_id = _queued(app)
    with _factory(app)() as session:
        session.execute(text("UPDATE jobs SET status = 'running' WHERE id = :i"), {"i": job_id})
        session.commit()
    with _factory(app)() as session:
        assert jobs.reap(session, T0)["requeued"] == 1
        session.commit()
    assert _job(app, job_id).status == "queued"


def test_the_outcome_of_a_worker_that_lost_its_lease_is_refused(app):
    """A worker that stalled past its lease must not overwrite the run that replaced it."""
    job_id = _queued(app)
    f = _factory(app)

    def stall(payload: dict[str, Any], ctx: jobs.JobContext) -> dict[str, Any]:
        # Meanwhile the lease expired and another worker took the job over.
        with f() as session:
            session.execute(
                text("UPDATE jobs SET lease_owner = 'successor' WHERE id = :i"), {"i": job_id}
            )
            session.commit()
        return {"by": "the stalled worker"}

    jobs.staged(
        "test.stall",
        jobs.Stages(prepare=lambda s, p, c: p, compute=stall, store=lambda s, o, c: o),
    )
    with f() as session:
        session.get(Job, job_id).kind = "test.stall"
        session.commit()
    assert jobs.run_job(f, job_id, _context(app), settings=SETTINGS) == "lost"
    job = _job(app, job_id)
    assert (job.status, job.lease_owner, job.result) == ("running", "successor", None)


def test_hand_back_requeues_without_counting_the_attempt(app):
    job_id = _queued(app)
    f = _factory(app)
    assert jobs.claim(f, job_id, "stopping-worker", SETTINGS, T0)
    running = {job_id: "stopping-worker"}
    assert jobs.hand_back(f, running) == [job_id]
    job = _job(app, job_id)
    assert (job.status, job.lease_owner, job.attempts) == ("queued", None, 0)
    assert jobs.hand_back(f, running) == []  # no longer ours


# ---------------------------------------------------------------------------- idempotence


def test_a_retried_inference_does_not_duplicate_its_rows(app, api):
    """The inference of a photo whose worker died runs again: one InferredState, not two;
    a duplicate delivery after it is done adds nothing either."""
    site = api.post("/sites", json={"name": "S", "kind": "substation"}).get_json()
    asset = api.post(f"/sites/{site['id']}/assets", json={"name": "Q", "kind": "disconnector"})
    cam = api.post(
        f"/assets/{asset.get_json()['id']}/cameras",
        json={"name": "C", "mode": "color", "width": 64, "height": 48},
    ).get_json()
    with app.app_context(), db.unit_of_work() as session:
        from models import Camera

        photo_id = store_inference(session, session.get(Camera, cam["id"]), "open", T0).photo_id
        session.execute(text("DELETE FROM inferred_states"))
    job_id = _queued(app, kind="infer_state", payload={"photo_id": photo_id})
    f = _factory(app)
    assert jobs.claim(f, job_id, "dead-worker", SETTINGS, T0)
    with f() as session:
        assert app.extensions["jobs"].reap(session, T0 + dt.timedelta(seconds=31))["requeued"] == 1
        session.commit()
    assert _job(app, job_id).status == "done"
    assert jobs.run_job(f, job_id, _context(app), settings=SETTINGS) == "skipped"
    with f() as session:
        n = session.scalar(
            select(func.count())
            .select_from(InferredState)
            .where(InferredState.photo_id == photo_id)
        )
    assert n == 1


# ---------------------------------------------------------------------------- progress


def test_progress_is_committed_while_the_job_runs_and_no_write_lock_is_held(app):
    """Issue 12 item 6: during the compute another connection sees the progress, and can
    write at once (on SQLite a transaction held across the work made it wait, then fail
    with `database is locked`)."""
    job_id = _queued(app)
    f = _factory(app)
    seen: dict[str, Any] = {}

    def compute(payload: dict[str, Any], ctx: jobs.JobContext) -> dict[str, Any]:
        ctx.report(0.25, "stage one")
        with db.engine(app).connect() as conn:  # another connection, as a web request
            if conn.dialect.name == "sqlite":
                conn.exec_driver_sql("PRAGMA busy_timeout = 50")
            else:
                conn.exec_driver_sql("SET lock_timeout = '50ms'")
            row = conn.execute(
                text("SELECT progress, stage, status FROM jobs WHERE id = :i"), {"i": job_id}
            ).one()
            seen["row"] = tuple(row)
            conn.execute(text("UPDATE jobs SET created_by = 'concurrent' WHERE id = :i"),
                         {"i": job_id})  # fmt: skip
            conn.commit()
        ctx.report(0.75, "stage two")
        return {"ok": True}

    jobs.staged(
        "test.progress",
        jobs.Stages(prepare=lambda s, p, c: p, compute=compute, store=lambda s, o, c: o),
    )
    with f() as session:
        session.get(Job, job_id).kind = "test.progress"
        session.commit()
    assert jobs.run_job(f, job_id, _context(app), settings=SETTINGS) == "done"
    progress, stage, status = seen["row"]
    assert progress == pytest.approx(0.25) and stage == "stage one" and status == "running"
    job = _job(app, job_id)
    assert job.created_by == "concurrent" and job.status == "done"
    assert job.progress == pytest.approx(1.0) and job.stage == "stage two"


def test_progress_through_the_api_and_out_of_range_reports(app, api):
    job = api.post("/jobs/selftest", json={"echo": "e", "sleep_s": 0.3}).get_json()
    got = api.get(f"/jobs/{job['id']}").get_json()
    assert got["status"] == "done" and got["attempts"] == 1 and got["max_attempts"] == 3
    assert got["stage"].startswith("sleeping") and got["heartbeat_at"] is not None
    r = api.post("/jobs/selftest", json={"sleep_s": 1000})
    assert r.status_code == 422 and "sleep_s" in r.get_data(as_text=True)
    r = api.post("/jobs/selftest", json={"sleep_s": -1})
    assert r.status_code == 422 and "sleep_s" in r.get_data(as_text=True)


# ---------------------------------------------------------------------------- leases


def test_exactly_one_of_two_workers_runs_each_period_and_the_other_takes_over(app):
    """Issue 13 item 1: two worker-like runners sharing the database and one clock; each
    period both try; exactly one evaluates. When the holder stops renewing (it died), the
    other takes over within a few periods."""
    clock = Clock()
    f = _factory(app)
    ran: list[tuple[str, dt.datetime]] = []

    def task(name: str) -> Any:
        def fn(session: Any, now: dt.datetime) -> None:
            ran.append((name, now))

        return fn

    period = 1.0
    a = LeasedTask("test.clock", period, task("a"), f, "worker-a", clock=clock)
    b = LeasedTask("test.clock", period, task("b"), f, "worker-b", clock=clock)
    for i in range(6):
        first, second = (a, b) if i % 2 == 0 else (b, a)  # either may ask first
        outcomes = [first.run_once(), second.run_once()]
        assert sorted(outcomes) == [False, True], (i, outcomes)
        clock.advance(period)
    assert len(ran) == 6 and {name for name, _ in ran} == {"a"}  # the first holder keeps it
    # worker-a dies: only worker-b asks now.
    takeover = None
    for i in range(1, 10):
        if b.run_once():
            takeover = i
            break
        clock.advance(period)
    assert takeover is not None and takeover <= 4, takeover  # lease = 3 periods
    assert ran[-1][0] == "b"
    with f() as session:
        assert holder(session, "test.clock", clock()) == "worker-b"
    # worker-a comes back: it no longer holds the lease, so it does not run.
    clock.advance(period)
    assert [a.run_once(), b.run_once()] == [False, True]


def test_a_released_lease_is_taken_at_the_next_period(app):
    clock = Clock()
    f = _factory(app)
    a = LeasedTask("test.release", 1.0, lambda s, n: None, f, "a", clock=clock)
    b = LeasedTask("test.release", 1.0, lambda s, n: None, f, "b", clock=clock)
    assert a.run_once() and not b.run_once()
    a.release()  # a stopping worker gives it up
    assert b.run_once()


def test_the_first_acquire_is_atomic_under_a_rival_insert(app):
    f = _factory(app)
    with f() as s1:
        assert acquire(s1, "test.race", "a", T0, 3.0)
        s1.commit()
    with f() as s2:  # the rival finds the row and does not take a live lease
        assert not acquire(s2, "test.race", "b", T0 + dt.timedelta(seconds=1), 3.0)
        s2.commit()
    with f() as s3:
        assert acquire(s3, "test.race", "b", T0 + dt.timedelta(seconds=4), 3.0)
        s3.commit()


def test_a_failing_period_rolls_back_and_keeps_nothing(app):
    clock = Clock()
    f = _factory(app)

    def boom(session: Any, now: dt.datetime) -> None:
        session.add(Job(kind="selftest", status="queued", payload={}, max_attempts=3))
        session.flush()
        raise RuntimeError("evaluation failed")

    task = LeasedTask("test.boom", 1.0, boom, f, "a", clock=clock)
    assert task.run_once() is False
    with f() as session:
        assert session.scalar(select(func.count()).select_from(Job)) == 0
        assert holder(session, "test.boom", clock()) is None  # the lease was rolled back too


def test_the_alarm_tick_runs_under_the_worker_lease(app, api):
    """The worker's alarm clock: a contradicting SCADA state is raised after the on-delay by
    whichever of two workers holds the lease, exactly once."""
    from app.worker import ALARM_LEASE, periodic_tasks
    from tests.api.test_alarms import build, infer
    from tests.support.scenes import disconnector_scene

    _, asset, cam = build(api, disconnector_scene(seed=3, focal_scale=1.8))
    infer(app, cam["id"], "closed")
    before = dt.datetime.now(dt.UTC)
    r = api.post("/scada/states", json=[{"tag": "Q1", "state": "open"}], role="scada")
    after = dt.datetime.now(dt.UTC)
    assert r.status_code == 200
    assert api.get("/alarms", role="viewer").get_json()["items"] == []  # on-delay: pending
    on_delay = float(app.config["ALARM_ON_DELAY_S"])
    clock = Clock(dt.datetime.now(dt.UTC) + dt.timedelta(seconds=on_delay / 2))
    ticks = []
    for owner in ("worker-a", "worker-b"):
        (task,) = [t for t in periodic_tasks(app, owner) if t.name == ALARM_LEASE]
        task.clock = clock
        ticks.append(task)
    assert ticks[0].period_s == pytest.approx(float(app.config["ALARM_TICK_S"]))
    raised_at = []
    for step in range(int(on_delay) + 3):  # one period at a time, past the on-delay
        order = ticks if step % 2 == 0 else ticks[::-1]  # either may ask first
        ran = [t for t in order if t.run_once()]
        assert len(ran) == 1, step  # exactly one evaluates each period
        if ran[0].last_result["raised"]:
            raised_at.append(clock())
        clock.advance(1.0)
    # Raised once, in the period that crossed the on-delay; none while it stands.
    assert len(raised_at) == 1, raised_at
    delay = dt.timedelta(seconds=on_delay)
    assert before + delay <= raised_at[0] < after + delay + dt.timedelta(seconds=1.0)
    items = api.get("/alarms", role="viewer").get_json()["items"]
    assert [(a["condition"], a["asset_id"]) for a in items] == [("position_mismatch", asset["id"])]


@pytest.fixture
def reports(monkeypatch: pytest.MonkeyPatch) -> list[tuple[float, str | None, str]]:
    """Every progress report committed, with the job's status another connection saw then."""
    seen: list[tuple[float, str | None, str]] = []
    original = jobs._Progress.__call__

    def record(self: Any, fraction: float, stage: str | None = None) -> None:
        original(self, fraction, stage)
        session_factory, job_id = self.args[0], self.args[1]
        with session_factory() as s:
            row = s.execute(
                text("SELECT progress, stage, status FROM jobs WHERE id = :i"), {"i": job_id}
            ).one()
        seen.append((row[0], row[1], row[2]))

    monkeypatch.setattr(jobs._Progress, "__call__", record)
    return seen


def test_trajectory_progress_per_frame_is_visible_while_it_runs(app, api, reports):
    from tests.api.test_trajectories import _zip, upload

    r = upload(api, _zip(frames=3), name="walk")
    assert r.status_code == 202, r.get_json()
    stages = [stage for _, stage, _ in reports]
    assert stages == ["frame 0/3", "frame 1/3", "frame 2/3", "frame 3/3", "plots"], stages
    assert all(status == "running" for _, _, status in reports)
    fractions = [p for p, _, _ in reports]
    assert fractions[:4] == pytest.approx([0.0, 1 / 3, 2 / 3, 0.99])
    frames = api.get(f"/trajectories/{r.get_json()['id']}/frames", role="viewer").get_json()
    assert len(frames["items"]) == 3


def test_point_cloud_progress_per_stage_is_visible_while_it_runs(app, api, reports, tmp_path):
    from services.inspection import point_io
    from services.inspection.synthetic import make_tunnel
    from tests.support.multipart import multipart

    t = make_tunnel(8_000, length_m=12.0, seed=5, azimuth_deg=0.0, slope=0.0)
    point_io.write_ply(tmp_path / "t.ply", t.points, colors=t.colors, confidence=t.confidence)
    site = api.post("/sites", json={"name": "T", "kind": "tunnel"}).get_json()
    body, ctype = multipart([("file", ((tmp_path / "t.ply").read_bytes(), "t.ply"))])
    r = api.post(f"/sites/{site['id']}/point-clouds", data=body, content_type=ctype,
                 role="operator")  # fmt: skip
    assert r.status_code == 202, r.get_json()
    stages = [stage for _, stage, _ in reports]
    assert stages == ["read", "fit", "deviation and unrolling", "images", "LAS export", "saving"]
    assert all(status == "running" for _, _, status in reports)
    pc = api.get(f"/point-clouds/{r.get_json()['point_cloud']['id']}", role="viewer").get_json()
    assert pc["status"] == "done", pc


def test_a_selftest_cannot_sleep_longer_than_the_deployment_allows(api, app):
    """With JOBS_URL=immediate a selftest runs inside its request; its sleep is bounded by
    JOB_SELFTEST_MAX_SLEEP_S (0.5 s in the tests), so generated requests cannot hold it."""
    assert app.config["JOB_SELFTEST_MAX_SLEEP_S"] == pytest.approx(0.5)
    r = api.post("/jobs/selftest", json={"sleep_s": 60})
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "sleep_s"
    assert api.post("/jobs/selftest", json={"sleep_s": 0.1}).status_code == 202
