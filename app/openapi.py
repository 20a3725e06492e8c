"""Post-processing of the generated OpenAPI 3.1 document: every error is problem+json.
Also the docs page's Content-Security-Policy."""

from __future__ import annotations

import base64
import hashlib
import re
from collections.abc import Callable
from functools import wraps
from typing import Any

from flask import make_response
from flask.typing import ResponseReturnValue

_INLINE_SCRIPT = re.compile(r"<script>(.*?)</script>", re.DOTALL)


def docs_csp(view: Callable[..., ResponseReturnValue]) -> Callable[..., Any]:
    """Give APIFlask's Swagger UI page (DOCS_DECORATORS) a policy of its own: scripts, styles,
    images and fetches from this server only, so the page works, and is known to work, on an
    air-gapped network. Its one inline script (the page's set-up, rendered with the title) is
    allowed by its hash; Swagger UI's React components set inline styles."""

    @wraps(view)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        response = make_response(view(*args, **kwargs))
        hashes = " ".join(
            "'sha256-" + base64.b64encode(hashlib.sha256(script.encode()).digest()).decode() + "'"
            for script in _INLINE_SCRIPT.findall(response.get_data(as_text=True))
        )
        response.headers["Content-Security-Policy"] = (
            f"default-src 'none'; script-src 'self' {hashes}; style-src 'self' 'unsafe-inline'; "
            "img-src 'self' data:; font-src 'self' data:; connect-src 'self'; "
            "base-uri 'none'; form-action 'self'; frame-ancestors 'none'"
        )
        return response

    return wrapper


PROBLEM_SCHEMA: dict[str, Any] = {
    "type": "object",
    "description": "RFC 9457 problem details",
    "required": ["type", "title", "status", "detail"],
    "properties": {
        "type": {"type": "string"},
        "title": {"type": "string"},
        "status": {"type": "integer"},
        "detail": {"type": "string"},
        "instance": {"type": "string"},
        "errors": {
            "type": "array",
            "items": {
                "type": "object",
                "required": ["field", "message"],
                "properties": {"field": {"type": "string"}, "message": {"type": "string"}},
            },
        },
    },
}

_ERROR_DESCRIPTIONS = {
    "400": "Malformed request",
    "401": "Missing or invalid bearer token",
    "403": "The token's role may not do this",
    "404": "Not found",
    "409": "Conflicts with existing data",
    "413": "Content too large",
    "415": "Unsupported media type",
    "422": "Validation error; `errors` names each field",
    "503": "The database is unavailable; nothing was changed, retry after `Retry-After` s",
}

# What APIFlask writes when a route says nothing (its settings' *_DESCRIPTION defaults).
_APIFLASK_DEFAULTS = {"Not found", "Validation error", "Authentication error", "Error"}


def finish_spec(spec: dict[str, Any]) -> dict[str, Any]:
    schemas = spec.setdefault("components", {}).setdefault("schemas", {})
    for name in ("HTTPError", "ValidationError"):
        schemas.pop(name, None)
    schemas["Problem"] = PROBLEM_SCHEMA
    problem_content = {
        "application/problem+json": {"schema": {"$ref": "#/components/schemas/Problem"}}
    }
    for path, operations in spec.get("paths", {}).items():
        for method, op in operations.items():
            if not isinstance(op, dict) or "responses" not in op:
                continue
            _mark_required_body(op, schemas)
            responses = op["responses"]
            secured = bool(op.get("security"))
            has_body = method in ("post", "put", "patch")
            codes = {"404", "503"} if "{" in path else {"503"}
            if secured:
                codes |= {"401", "403"}
            if has_body:
                codes |= {"400", "409", "413", "415", "422"}
            if op.get("parameters"):
                codes.add("422")
            for code in codes | {c for c in responses if c.startswith(("4", "5"))}:
                # a route's own words (`@bp.doc(responses=...)`) win over the generic ones
                own = responses.get(code, {}).get("description")
                generic = own is None or own in _APIFLASK_DEFAULTS
                desc = _ERROR_DESCRIPTIONS.get(code, own or "Error") if generic else own
                responses[code] = {"description": desc, "content": problem_content}
    return spec


def _resolve(schema: dict[str, Any], schemas: dict[str, Any]) -> dict[str, Any]:
    ref = schema.get("$ref", "")
    if ref.startswith("#/components/schemas/"):
        return schemas.get(ref.rsplit("/", 1)[1], {})
    return schema


def _mark_required_body(op: dict[str, Any], schemas: dict[str, Any]) -> None:
    """A body is required unless every field has a default (then an empty body is `{}`)."""
    body = op.get("requestBody")
    if not body:
        return
    for media in body.get("content", {}).values():
        schema = _resolve(media.get("schema", {}), schemas)
        if schema.get("type") == "array" or schema.get("required"):
            body["required"] = True
