"""GET /cameras/{id}/focal-scan: d_pnp against the focal length scale (paper 001 Fig. 14)."""

from __future__ import annotations

import pytest

from tests.api.test_registration import build
from tests.support.scenes import disconnector_scene

PROBLEM = "application/problem+json"


def _fields(response) -> set[str]:
    return {e["field"] for e in response.get_json().get("errors", [])}


def test_scan_has_its_minimum_at_the_true_focal_scale_and_on_the_ternary_trace(api):
    scene = disconnector_scene(seed=3, n=16, focal_scale=1.8)
    _, _, cam = build(api, scene)
    r = api.get(f"/cameras/{cam['id']}/focal-scan?f_min=0.4&f_max=4&n=91", role="viewer")
    assert r.status_code == 200, r.get_json()
    body = r.get_json()
    assert (body["f_min"], body["f_max"], body["n"]) == (0.4, 4.0, 91)
    assert body["camera_id"] == cam["id"] and body["n_keypoints"] == 16
    assert body["height"] == scene.height
    fs = [p["focal_length_scale"] for p in body["points"]]
    assert len(fs) == 91 and fs[0] == 0.4 and fs[-1] == 4.0
    assert all(b > a for a, b in zip(fs, fs[1:], strict=False))
    d = [p["d_pnp"] for p in body["points"]]
    assert body["best"]["d_pnp"] == min(d)
    assert abs(body["best"]["focal_length_scale"] - 1.8) <= 0.05  # grid step 0.04
    assert d[0] > 5 * min(d)

    # The ternary search's evaluations lie on the curve (same objective, same PnP).
    reg = api.post(
        f"/cameras/{cam['id']}/calibrate", json={"method": "ternary", "max_iterations": 3}
    ).get_json()
    f, expected = reg["search_trace"][0]
    one = api.get(f"/cameras/{cam['id']}/focal-scan?f_min={f!r}&f_max={f + 1!r}&n=2").get_json()
    assert one["points"][0]["d_pnp"] == pytest.approx(expected, rel=1e-9)


def test_defaults_are_the_calibration_range(api):
    _, _, cam = build(api, disconnector_scene(seed=4, n=8))
    body = api.get(f"/cameras/{cam['id']}/focal-scan", role="viewer").get_json()
    assert (body["f_min"], body["f_max"], body["n"]) == (0.4, 4.0, 60)


@pytest.mark.parametrize(
    ("query", "field"),
    [
        ("f_min=0", "query.f_min"),
        ("f_min=-1", "query.f_min"),
        ("f_min=abc", "query.f_min"),
        ("f_max=1000", "query.f_max"),
        ("f_max=nan", "query.f_max"),
        ("f_min=2&f_max=1", "query.f_min"),
        ("f_min=2&f_max=2", "query.f_min"),
        ("n=1", "query.n"),
        ("n=401", "query.n"),
        ("n=2.5", "query.n"),
        ("extra=1", "query.extra"),
    ],
)
def test_bad_range_or_count_is_a_422_naming_the_field(api, query, field):
    _, _, cam = build(api, disconnector_scene(seed=5, n=8))
    r = api.get(f"/cameras/{cam['id']}/focal-scan?{query}", role="viewer")
    assert r.status_code == 422 and r.mimetype == PROBLEM
    assert field in _fields(r), r.get_json()


def test_camera_without_enough_matching_keypoints_is_a_clear_422(api):
    scene = disconnector_scene(seed=6, n=8)
    _, _, cam = build(api, scene)
    assert api.put(f"/cameras/{cam['id']}/keypoints", json=[]).status_code == 200
    r = api.get(f"/cameras/{cam['id']}/focal-scan", role="viewer")
    assert r.status_code == 422 and r.mimetype == PROBLEM
    assert _fields(r) == {"keypoints"} and "at least 4 keypoints" in r.get_json()["detail"]

    kps = [
        {"name": n, "x": float(q[0]), "y": float(q[1])}
        for n, q in zip(scene.names[:3], scene.points_image[:3], strict=True)
    ]
    kps.append({"name": "NOT-IN-MODEL", "x": 10.0, "y": 10.0})
    assert api.put(f"/cameras/{cam['id']}/keypoints", json=kps).status_code == 200
    r = api.get(f"/cameras/{cam['id']}/focal-scan", role="viewer")
    assert r.status_code == 422 and "NOT-IN-MODEL" in r.get_json()["detail"]


def test_roles_and_missing_camera(api):
    _, _, cam = build(api, disconnector_scene(seed=7, n=8))
    assert api.get(f"/cameras/{cam['id']}/focal-scan", role=None).status_code == 401
    assert api.get(f"/cameras/{cam['id']}/focal-scan", role="uploader").status_code == 403
    r = api.get("/cameras/999999/focal-scan", role="viewer")
    assert r.status_code == 404 and r.mimetype == PROBLEM


def test_documented_in_the_openapi(api):
    spec = api.get("/openapi.json", role=None).get_json()
    op = spec["paths"]["/api/v1/cameras/{camera_id}/focal-scan"]["get"]
    assert "Fig. 14" in op["summary"]
    assert {p["name"] for p in op["parameters"]} >= {"camera_id", "f_min", "f_max", "n"}
    assert "200" in op["responses"] and "422" in op["responses"]


def test_scan_over_the_keypoints_a_registration_kept(api):
    """Issue 15 §3: with an outlier among the saved keypoints the all-keypoint curve's
    minimum is far above the registration's d_pnp; over the kept ones it matches it."""
    import numpy as np

    scene = disconnector_scene(seed=13, n=16)
    obs = scene.points_image.copy()
    bad = [2, 9]
    obs[bad] = np.random.default_rng(1).uniform([0, 0], [scene.width, scene.height], size=(2, 2))
    kps = [
        {"name": n, "x": float(q[0]), "y": float(q[1])}
        for n, q in zip(scene.names, obs, strict=True)
    ]
    _, _, cam = build(api, scene, keypoints=kps)
    reg = api.post(f"/cameras/{cam['id']}/calibrate", json={}).get_json()
    assert sorted(reg["rejected_keypoints"]) == sorted(scene.names[i] for i in bad)
    url = f"/cameras/{cam['id']}/focal-scan?f_min=0.4&f_max=4&n=91"
    every = api.get(url, role="viewer").get_json()
    assert every["registration_id"] is None and every["excluded_keypoints"] == []
    assert every["n_keypoints"] == 16
    kept = api.get(f"{url}&registration_id={reg['id']}", role="viewer").get_json()
    assert kept["registration_id"] == reg["id"] and kept["n_keypoints"] == 14
    assert sorted(kept["excluded_keypoints"]) == sorted(reg["rejected_keypoints"])
    assert every["best"]["d_pnp"] > 5 * reg["d_pnp"]
    assert kept["best"]["d_pnp"] == pytest.approx(reg["d_pnp"], rel=0.5, abs=0.5)
    assert abs(kept["best"]["focal_length_scale"] - reg["focal_length_scale"]) <= 0.05

    # Another camera's registration, or none at all, is refused naming the field.
    from tests.support.api_setup import camera_with_keypoints

    s2 = disconnector_scene(seed=4, n=8)
    _, _, other = camera_with_keypoints(
        api,
        s2.names,
        s2.points_world,
        s2.points_image,
        s2.width,
        s2.height,
        site={"name": "Other site", "kind": "substation"},
    )
    r = api.get(f"/cameras/{other['id']}/focal-scan?registration_id={reg['id']}", role="viewer")
    assert r.status_code == 422 and r.mimetype == PROBLEM
    assert _fields(r) == {"query.registration_id"}
    for bad_id in ("0", "abc", "999999"):
        r = api.get(f"/cameras/{cam['id']}/focal-scan?registration_id={bad_id}", role="viewer")
        assert r.status_code == 422 and "query.registration_id" in _fields(r), r.get_json()
