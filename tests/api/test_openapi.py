"""The OpenAPI 3.1 document validates, and a bounded schemathesis run finds no 5xx and no
response that breaks the spec."""

from __future__ import annotations

import os

import pytest
from openapi_spec_validator import validate


def _spec_checks():
    from schemathesis import checks

    return [
        checks.not_a_server_error,
        checks.status_code_conformance,
        checks.content_type_conformance,
        checks.response_schema_conformance,
        checks.response_headers_conformance,
        checks.negative_data_rejection,
    ]


SPEC_CHECKS = _spec_checks()


def test_spec_is_valid_openapi_31(api):
    spec = api.get("/api/v1/openapi.json", role=None).get_json()
    assert spec["openapi"].startswith("3.1")
    validate(spec)
    paths = spec["paths"]
    for path in (
        "/api/v1/sites",
        "/api/v1/sites/{site_id}/assets",
        "/api/v1/assets/{asset_id}/model-keypoints",
        "/api/v1/cameras",
        "/api/v1/cameras/{camera_id}/keypoints",
        "/api/v1/cameras/{camera_id}/calibrate",
        "/api/v1/cameras/{camera_id}/registration",
        "/api/v1/cameras/{camera_id}/registrations",
        "/api/v1/cameras/{camera_id}/registration/quality",
        "/api/v1/health",
        "/api/v1/users/{username}/sessions",
        "/api/v1/users/{username}/end-sessions",
    ):
        assert path in paths, path
    err = paths["/api/v1/sites"]["post"]["responses"]["422"]["content"]
    assert "application/problem+json" in err
    assert spec["components"]["securitySchemes"]
    health = spec["components"]["schemas"]["HealthOut"]["properties"]
    assert "rate_limit" in health and "degraded" in health["rate_limit"]["description"]


@pytest.mark.parametrize("backend", ["sqlite"], indirect=False)
def test_schemathesis_finds_no_server_errors(app, tokens, backend):
    import schemathesis
    from hypothesis import HealthCheck, settings

    from tests.support.scenes import disconnector_scene

    # A little data so that the id-taking endpoints find something.
    client = app.test_client()
    auth = {"Authorization": f"Bearer {tokens['admin']}"}
    site = client.post(
        "/api/v1/sites", json={"name": "S", "kind": "substation"}, headers=auth
    ).get_json()
    asset = client.post(
        f"/api/v1/sites/{site['id']}/assets", json={"name": "Q", "kind": "d"}, headers=auth
    ).get_json()
    scene = disconnector_scene(seed=1, n=8)
    client.put(
        f"/api/v1/assets/{asset['id']}/model-keypoints",
        headers=auth,
        json=[
            {"name": n, "x": float(p[0]), "y": float(p[1]), "z": float(p[2])}
            for n, p in zip(scene.names, scene.points_world, strict=True)
        ],
    )
    cam = client.post(
        f"/api/v1/assets/{asset['id']}/cameras",
        headers=auth,
        json={"name": "C", "mode": "color", "width": scene.width, "height": scene.height},
    ).get_json()
    client.put(
        f"/api/v1/cameras/{cam['id']}/keypoints",
        headers=auth,
        json=[
            {"name": n, "x": float(q[0]), "y": float(q[1])}
            for n, q in zip(scene.names, scene.points_image, strict=True)
        ],
    )

    schema = schemathesis.openapi.from_wsgi("/api/v1/openapi.json", app)
    max_examples = int(os.environ.get("AVREG_SCHEMATHESIS_EXAMPLES", "15"))
    failures = []
    for operation in schema.get_all_operations():
        op = operation.ok()
        strategy = op.as_strategy()

        from hypothesis import given

        @given(case=strategy)
        @settings(
            max_examples=max_examples,
            deadline=None,
            database=None,
            suppress_health_check=list(HealthCheck),
        )
        def run(case):
            case.headers = {**(case.headers or {}), **auth}
            response = case.call(app=app)
            # Every check but "schema-valid data must be accepted": some rules depend on
            # stored data (a keypoint must lie inside *this* camera's image) and are 422s.
            case.validate_response(response, checks=SPEC_CHECKS)

        try:
            run()
        except Exception as exc:  # noqa: BLE001 (collect every failing operation)
            failures.append(f"{op.method.upper()} {op.path}: {exc}")
    assert not failures, "\n\n".join(failures)
