"""Issue 12, items 1–3 and 10: bodies are refused before they are read when they may be;
JSON is bounded in depth and finite; text is the same on both backends."""

from __future__ import annotations

import io
from typing import Any

import pytest
from werkzeug.test import EnvironBuilder, TestResponse, run_wsgi_app

PROBLEM = "application/problem+json"


class CountingStream(io.RawIOBase):
    """A request body of `size` bytes made up on demand; it records how much was read."""

    def __init__(self, size: int, unit: bytes = b"{},") -> None:
        self.size = size
        self.unit = unit
        self.read_bytes = 0

    def readable(self) -> bool:
        return True

    def readinto(self, buffer: Any) -> int:
        n = min(len(buffer), self.size - self.read_bytes)
        if n <= 0:
            return 0
        chunk = (self.unit * (n // len(self.unit) + 1))[:n]
        buffer[:n] = chunk
        self.read_bytes += n
        return n


def _post_stream(
    client: Any,
    path: str,
    stream: CountingStream,
    *,
    headers: dict[str, str] | None = None,
    content_type: str = "application/json",
    chunked: bool = False,
) -> Any:
    """POST `stream` as the raw WSGI input (the test client would read it to measure it)."""
    environ = EnvironBuilder(
        path=path, method="POST", headers=headers or {}, content_type=content_type
    ).get_environ()
    environ["wsgi.input"] = stream
    if chunked:
        environ.pop("CONTENT_LENGTH", None)
        environ["HTTP_TRANSFER_ENCODING"] = "chunked"
        environ["wsgi.input_terminated"] = True  # as gunicorn says of a chunked body
    else:
        environ["CONTENT_LENGTH"] = str(stream.size)
    app_iter, status, response_headers = run_wsgi_app(client.application, environ, buffered=True)
    return TestResponse(b"".join(app_iter), status, response_headers, request=None)


def test_a_big_body_without_a_token_is_refused_unread(client):
    stream = CountingStream(36 << 20)
    r = _post_stream(client, "/api/v1/sites", stream)
    assert r.status_code == 401 and r.mimetype == PROBLEM
    assert stream.read_bytes == 0


def test_a_big_body_with_a_bad_or_foreign_token_is_refused_unread(client, tokens):
    for headers, status in (
        ({"Authorization": "Bearer not-a-token"}, 401),
        ({"Authorization": "Basic YTpi"}, 401),
        ({"Authorization": f"Bearer {tokens['viewer']}"}, 403),  # a viewer may not create
    ):
        stream = CountingStream(36 << 20)
        r = _post_stream(client, "/api/v1/sites", stream, headers=headers)
        assert r.status_code == status and r.mimetype == PROBLEM, headers
        assert stream.read_bytes == 0


def test_a_multipart_route_checks_the_token_before_the_content_type(client):
    stream = CountingStream(10 << 20)
    r = _post_stream(client, "/api/v1/cameras/1/photos", stream, content_type="text/plain")
    assert r.status_code == 401
    assert stream.read_bytes == 0


def test_a_json_body_over_the_cap_is_refused_by_its_length_unread(app, client, tokens):
    cap = app.config["JSON_MAX_BYTES"]
    stream = CountingStream(cap + 1)
    auth = {"Authorization": f"Bearer {tokens['admin']}"}
    r = _post_stream(client, "/api/v1/sites", stream, headers=auth)
    assert r.status_code == 413 and r.mimetype == PROBLEM
    assert r.get_json()["errors"][0]["field"] == "body"
    assert stream.read_bytes == 0


def test_a_chunked_body_over_the_cap_stops_being_read_at_the_cap(app, client, tokens):
    app.config["JSON_MAX_BYTES"] = 64 * 1024
    stream = CountingStream(8 << 20)
    auth = {"Authorization": f"Bearer {tokens['admin']}"}
    r = _post_stream(client, "/api/v1/sites", stream, headers=auth, chunked=True)
    assert r.status_code == 413 and r.mimetype == PROBLEM
    assert stream.read_bytes <= 64 * 1024 + 65536  # the cap plus one read buffer


def test_a_multipart_upload_over_its_cap_is_refused_unread(app, client, tokens):
    app.config["MAX_CONTENT_LENGTH"] = 1 << 20
    stream = CountingStream(2 << 20)
    r = _post_stream(
        client,
        "/api/v1/cameras/1/photos",
        stream,
        headers={"Authorization": f"Bearer {tokens['uploader']}"},
        content_type="multipart/form-data; boundary=x",
    )
    assert r.status_code == 413 and r.mimetype == PROBLEM
    assert stream.read_bytes == 0


@pytest.mark.parametrize("depth", [65, 1000, 100_000])
def test_deep_nesting_is_a_400_naming_the_body(api, depth):
    body = "[" * depth + "]" * depth
    r = api.post("/sites", data=body, content_type="application/json")
    assert r.status_code == 400 and r.mimetype == PROBLEM
    assert r.get_json()["errors"][0]["field"] == "body"
    assert "nested" in r.get_json()["detail"]
    # …and an object nesting does the same without a token: the token is checked first.
    r = api.post(
        "/sites",
        data='{"a":' * depth + "1" + "}" * depth,
        role=None,
        content_type="application/json",
    )
    assert r.status_code == 401


def test_moderate_nesting_reaches_the_schema(api):
    r = api.post(
        "/sites",
        data='{"name": [[[[["x"]]]]], "kind": "substation"}',
        content_type="application/json",
    )
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"] == "name"


@pytest.mark.parametrize("literal", ["1e999", "-1e999", "NaN", "Infinity", "-Infinity"])
def test_non_finite_numbers_are_422s_naming_the_field(api, literal):
    site = api.post("/sites", json={"name": "S", "kind": "substation"}).get_json()
    asset = api.post(f"/sites/{site['id']}/assets", json={"name": "Q", "kind": "d"}).get_json()
    r = api.put(
        f"/assets/{asset['id']}/model-keypoints",
        data=f'[{{"name": "A", "x": 0, "y": 0, "z": 0}}, {{"name": "B", "x": {literal}, '
        '"y": 0, "z": 0}]',
        content_type="application/json",
    )
    assert r.status_code == 422 and r.mimetype == PROBLEM
    assert r.get_json()["errors"][0]["field"].startswith("1.x")
    assert api.get(f"/assets/{asset['id']}/model-keypoints").get_json()["items"] == []


def test_a_huge_integer_is_refused_not_overflowed(api):
    r = api.post(
        "/sites",
        data='{"name": "S", "kind": "substation", "x": ' + "9" * 400 + "}",
        content_type="application/json",
    )
    assert r.status_code == 400 and r.get_json()["errors"][0]["field"] == "body"


@pytest.mark.parametrize(
    "path, body, field",
    [
        ("/sites", {"name": "a\u0000b", "kind": "substation"}, "name"),
        ("/sites", {"name": "S", "kind": "substation", "description": "x\u0000"}, "description"),
    ],
)
def test_nul_in_text_is_the_same_422_on_both_backends(api, path, body, field):
    r = api.post(path, json=body)
    assert r.status_code == 422 and r.mimetype == PROBLEM
    assert r.get_json()["errors"][0]["field"] == field
    assert api.get("/sites").get_json()["items"] == []


def test_nul_in_a_query_string_is_a_422(api):
    r = api.get("/alarms?state=active%00")
    assert r.status_code == 422 and r.mimetype == PROBLEM
    r = api.get("/sites/1/annotations?assignee=a%00b")
    assert r.status_code in (404, 422) and r.mimetype == PROBLEM


def test_a_nul_in_a_scada_tag_is_recorded_and_refused(api):
    r = api.post("/scada/states", json=[{"tag": "Q1\u0000", "state": "open"}], role="scada")
    assert r.status_code == 422 and r.mimetype == PROBLEM
    assert r.get_json()["errors"][0]["field"].startswith("[0].tag")


def test_an_admin_form_from_a_signed_out_browser_is_refused_unread(client):
    """CSRFProtect parses a form to find its token; a signed-out POST never gets that far."""
    stream = CountingStream(3 << 20, unit=b"a=b&")
    r = _post_stream(
        client, "/admin/sites", stream, content_type="application/x-www-form-urlencoded"
    )
    assert r.status_code in (302, 401)
    assert "/admin/login" in r.headers.get("Location", "/admin/login")
    assert stream.read_bytes == 0


def test_an_admin_form_over_the_cap_is_refused_by_its_length_unread(app, client):
    stream = CountingStream(app.config["ADMIN_FORM_MAX_BYTES"] + 1, unit=b"a=b&")
    r = _post_stream(
        client, "/admin/login", stream, content_type="application/x-www-form-urlencoded"
    )
    assert r.status_code == 413
    assert stream.read_bytes == 0
