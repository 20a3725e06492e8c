"""`/api/v1` and `/api/v1/` answer an index of links, with no token (issue 13 §3); the docs
page loads Swagger UI from our own static files under a policy of its own."""

from __future__ import annotations

import re

import pytest

LINKS = {
    "openapi": "/api/v1/openapi.json",
    "openapi_30": "/api/v1/openapi-3.0.json",
    "docs": "/api/v1/docs",
    "health": "/api/v1/health",
    "sites": "/api/v1/sites",
    "cameras": "/api/v1/cameras",
    "alarms": "/api/v1/alarms",
    "scada_report": "/api/v1/scada/report",
    "events": "/api/v1/events",
    "event_stream": "/api/v1/events/stream",
}


@pytest.mark.parametrize("path", ["/api/v1", "/api/v1/"])
def test_the_api_root_lists_links_without_a_token(client, path):
    response = client.get(path)  # no Authorization header
    assert response.status_code == 200  # neither 404 nor a redirect
    body = response.get_json()
    assert body["name"] == "avreg"
    assert body["links"] == LINKS
    assert "Bearer" in body["auth"]


def test_every_index_link_exists_and_the_collections_want_a_token(client, tokens):
    links = client.get("/api/v1").get_json()["links"]
    auth = {"Authorization": f"Bearer {tokens['viewer']}"}
    for name in ("openapi", "openapi_30", "docs", "health"):
        with client.get(links[name]) as response:
            assert response.status_code == 200, name
    for name in ("sites", "cameras", "alarms", "scada_report", "events"):
        assert client.get(links[name]).status_code == 401, name
        assert client.get(links[name], headers=auth).status_code == 200, name


def test_the_index_is_in_the_spec(client):
    spec = client.get("/api/v1/openapi.json").get_json()
    operation = spec["paths"]["/api/v1/"]["get"]
    assert operation["summary"] == "API index"
    assert not operation.get("security")
    schemas = spec["components"]["schemas"]
    links_ref = schemas["ApiIndexOut"]["properties"]["links"]["$ref"]
    assert set(schemas[links_ref.rsplit("/", 1)[1]]["properties"]) == set(LINKS)


def test_the_docs_page_loads_swagger_ui_from_our_static_files(client):
    response = client.get("/api/v1/docs")
    assert response.status_code == 200
    html = response.get_data(as_text=True)
    assets = set(re.findall(r'(?:src|href)="([^"]*)"', html))
    assert assets == {
        "/static/vendor/swagger-ui/swagger-ui.css",
        "/static/vendor/swagger-ui/swagger-ui-bundle.js",
        "/static/vendor/swagger-ui/swagger-ui-standalone-preset.js",
        "/static/vendor/swagger-ui/favicon-32x32.png",
    }  # nothing from a CDN
    for asset in assets:
        with client.get(asset) as served:  # closes the static file it streams
            assert served.status_code == 200, asset
    csp = response.headers["Content-Security-Policy"]
    assert "default-src 'none'" in csp and "connect-src 'self'" in csp
    assert "script-src 'self' 'sha256-" in csp  # the inline set-up script, by hash only
    assert "unsafe-eval" not in csp and "script-src 'self' 'unsafe-inline'" not in csp
