"""Issue 12 §15 in a real browser: every admin page, with the demo loaded (photos, the 3D
view's model and three.js, an annotation, alarms), loads with no Content-Security-Policy
violation, reported either as a `securitypolicyviolation` event or on the console."""

from __future__ import annotations

from typing import Any

from sqlalchemy import select

from models import Annotation, Asset, Camera, Site
from tests.support.inspection_pages import inspection_ids

# Registered before any page script runs, so a violation during parsing is caught too.
LISTEN = """
window.__csp = [];
document.addEventListener("securitypolicyviolation", (e) => {
  window.__csp.push(`${e.violatedDirective} ${e.blockedURI} ${e.sourceFile}:${e.lineNumber}`);
});
"""


def _watch(page: Any) -> list[str]:
    """Console errors and CSP reports from now on (the browser's own favicon probe, which
    the app answers 404, aside)."""
    console: list[str] = []

    def note(m: Any) -> None:
        if "favicon.ico" in (m.location or {}).get("url", ""):
            return
        if m.type == "error" or "Content Security Policy" in m.text:
            console.append(f"{m.text} ({(m.location or {}).get('url')})")

    page.on("console", note)
    page.context.add_init_script(LISTEN)
    return console


def _settle(page: Any, path: str) -> None:
    if path.endswith("/scene"):
        page.wait_for_selector("#scene-root[data-ready=true]", state="attached")
        page.evaluate("() => window.avregScene.settle()")
    for root in ("#cloud-root", "#tunnel-root", "#jobs-root", "#drift-root", "#trajectory-root"):
        if page.locator(root).count():
            page.wait_for_selector(f"{root}[data-ready=true]", state="attached")
    page.wait_for_timeout(400)  # late fetches and module imports


def test_every_admin_page_loads_with_no_csp_violation(live_server, new_page, signed_in):
    from services.demo.load import load_demo

    with live_server.work() as session:
        load_demo(session, storage=live_server.app.extensions["storage"], tunnel=False)
        site = session.scalars(select(Site)).first()
        ids = {
            "site_id": site.id,
            "asset_id": session.scalars(select(Asset.id)).first(),
            "camera_id": session.scalars(select(Camera.id).order_by(Camera.id)).first(),
            "annotation_id": session.scalars(select(Annotation.id)).first(),
            **inspection_ids(session, live_server.app.extensions["storage"], site.id),
        }
    assert all(ids.values()), ids
    pages = sorted(
        rule.build({a: ids[a] for a in rule.arguments})[1]
        for rule in live_server.app.url_map.iter_rules()
        if rule.endpoint.startswith("admin.")
        and "GET" in (rule.methods or ())
        and rule.endpoint not in ("admin.alarm_count", "admin.overview_data", "admin.login")
    )
    assert len(pages) >= 12, pages

    signed_out = new_page()
    console = _watch(signed_out)
    response = signed_out.goto(live_server.url + "/admin/login")
    assert "frame-ancestors 'none'" in response.headers["content-security-policy"]
    _settle(signed_out, "/admin/login")
    assert signed_out.evaluate("() => window.__csp") == [] and console == []

    page = signed_in("admin")
    console = _watch(page)
    seen = {}
    for path in pages:
        response = page.goto(live_server.url + path)
        assert response.status == 200, path
        assert "script-src 'self'" in response.headers["content-security-policy"], path
        _settle(page, path)
        seen[path] = (page.evaluate("() => window.__csp"), list(console))
        console.clear()
    assert {p: v for p, v in seen.items() if v != ([], [])} == {}
    assert page.console_errors == []
