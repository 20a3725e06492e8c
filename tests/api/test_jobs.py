"""Background jobs through the API (JOBS_URL=immediate in tests: each job runs right after
its request commits)."""

from __future__ import annotations


def test_selftest_job_runs_and_reports(api):
    r = api.post("/jobs/selftest", json={"echo": "hello"})
    assert r.status_code == 202
    job = r.get_json()
    assert job["kind"] == "selftest" and job["url"] == f"/api/v1/jobs/{job['id']}"
    done = api.get(f"/jobs/{job['id']}", role="viewer").get_json()
    assert done["status"] == "done" and done["result"]["echo"] == "hello"
    assert done["progress"] == 1.0 and done["finished_at"] is not None


def test_a_failing_job_is_recorded(api):
    job = api.post("/jobs/selftest", json={"fail": True}).get_json()
    done = api.get(f"/jobs/{job['id']}").get_json()
    assert done["status"] == "failed" and "asked to fail" in done["error"]


def test_jobs_validation_and_roles(api):
    assert api.post("/jobs/selftest", json={}, role="operator").status_code == 403
    assert api.post("/jobs/selftest", json={"echo": 5}).status_code == 422
    assert api.get("/jobs/999").status_code == 404
