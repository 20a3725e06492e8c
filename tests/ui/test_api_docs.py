"""The interactive API docs work air-gapped (issue 13 §3): /api/v1/docs renders the operations
from the vendored Swagger UI, every request the page makes goes to our server, and the page's
own Content-Security-Policy blocks nothing it needs."""

from __future__ import annotations

from urllib.parse import urlsplit

# Violations are recorded from the first script on, before Swagger UI runs.
_RECORD_CSP_VIOLATIONS = """
window.__cspViolations = [];
document.addEventListener("securitypolicyviolation", (e) => {
  window.__cspViolations.push(e.violatedDirective + " " + e.blockedURI);
});
"""


def test_docs_render_the_operations_with_every_request_to_the_server(live_server, new_page):
    page = new_page()
    requests: list[str] = []
    failed: list[str] = []
    page.on("request", lambda r: requests.append(r.url))
    page.on("requestfailed", lambda r: failed.append(r.url))
    console_errors: list[str] = []
    page.on("console", lambda m: console_errors.append(m.text) if m.type == "error" else None)
    page.add_init_script(_RECORD_CSP_VIOLATIONS)

    response = page.goto(live_server.url + "/api/v1/docs")
    assert response is not None and response.status == 200
    assert "default-src 'none'" in response.headers["content-security-policy"]

    # Operations rendered from our spec: their summaries (the view docstrings) and paths.
    summary = page.locator(".opblock-summary-description", has_text="Liveness and readiness")
    summary.first.wait_for()
    assert page.locator(".opblock-summary-description", has_text="API index").count() == 1
    paths = page.locator(".opblock-summary-path").all_inner_texts()
    assert "/api/v1/cameras/{camera_id}/calibrate" in [p.replace("\u200b", "") for p in paths]
    assert page.locator(".opblock").count() > 50

    page.wait_for_load_state("networkidle")
    server = urlsplit(live_server.url).netloc
    fetched = [u for u in requests if not u.startswith("data:")]
    assert {urlsplit(u).netloc for u in fetched} == {server}, fetched
    paths_fetched = {urlsplit(u).path for u in fetched}
    assert {
        "/api/v1/docs",
        "/api/v1/openapi.json",
        "/static/vendor/swagger-ui/swagger-ui-bundle.js",
        "/static/vendor/swagger-ui/swagger-ui-standalone-preset.js",
        "/static/vendor/swagger-ui/swagger-ui.css",
    } <= paths_fetched
    assert failed == []
    assert page.evaluate("window.__cspViolations") == []
    assert console_errors == [] and page.console_errors == []  # type: ignore[attr-defined]
