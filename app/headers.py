"""Security headers (issue 12 §15). Every answer: `X-Content-Type-Options: nosniff`,
`X-Frame-Options: DENY` and `Referrer-Policy: same-origin`. HTML pages (the admin UI and its
error pages) also get a Content-Security-Policy that allows only this origin's scripts,
styles and connections: the pages have no inline script, event handler or style attribute
(static/admin/*.js sets what they need through the DOM), and the one inline block, the
3D view's import map, carries the request's nonce (`csp_nonce()` in a template).

`img-src` allows `blob:`: three.js's GLTFLoader hands a GLB's embedded textures to the
browser as blob URLs. Nothing else needs more than `'self'` (no workers, no data: URLs, no
eval: base.html turns htmx's eval and inline indicator style off). The interactive API
docs (the vendored Swagger UI) carry their own, stricter policy (app/openapi.py `docs_csp`:
its one inline script allowed by hash), so this one is not added there.
"""

from __future__ import annotations

import secrets

from flask import Flask, Response, g, request

ALWAYS = {
    "X-Content-Type-Options": "nosniff",
    "X-Frame-Options": "DENY",
    "Referrer-Policy": "same-origin",
}

_CSP = {
    "default-src": "'self'",
    "script-src": "'self'",
    "style-src": "'self'",
    "img-src": "'self' blob:",
    "connect-src": "'self'",
    "font-src": "'self'",
    "object-src": "'none'",
    "base-uri": "'self'",
    "form-action": "'self'",
    "frame-ancestors": "'none'",
}


def csp_nonce() -> str:
    """The request's script nonce, made on first use (only pages that use it send it)."""
    if "csp_nonce" not in g:
        g.csp_nonce = secrets.token_urlsafe(16)
    nonce: str = g.csp_nonce
    return nonce


def content_security_policy(nonce: str | None = None) -> str:
    directives = dict(_CSP)
    if nonce:
        directives["script-src"] += f" 'nonce-{nonce}'"
    return "; ".join(f"{name} {value}" for name, value in directives.items())


def configure_security_headers(app: Flask) -> None:
    docs_path = str(getattr(app, "docs_path", None) or "")
    app.jinja_env.globals["csp_nonce"] = csp_nonce

    @app.after_request
    def _security_headers(response: Response) -> Response:
        for name, value in ALWAYS.items():
            response.headers.setdefault(name, value)
        # A 304 has no body (and Flask labels it text/html whatever was cached).
        html = response.mimetype == "text/html" and response.status_code != 304
        if html and not (docs_path and request.path.startswith(docs_path)):
            response.headers.setdefault(
                "Content-Security-Policy", content_security_policy(g.get("csp_nonce"))
            )
        return response
