"""An OpenAPI 3.0.3 rendering of the generated 3.1 document (issue 18 §3), for client
generators that do not read 3.1 (NSwag, older openapi-generator). Served at
`/api/v1/openapi-3.0.json` beside `/api/v1/openapi.json`; the operations and component
schemas are the same, only the schema dialect is rewritten:

- `type: [T, "null"]` → `type: T, nullable: true`; several non-null types → `anyOf`;
- `anyOf`/`oneOf` with a `{"type": "null"}` member → that member dropped, `nullable: true`;
- `const: v` → `enum: [v]`; numeric `exclusiveMinimum`/`exclusiveMaximum` → `minimum` /
  `maximum` with the boolean flag;
- `examples: [...]` (in a schema) → `example` (the first);
- `contentMediaType`/`contentEncoding` → `format: binary` / `byte`; `prefixItems` → `items`
  (`anyOf` of the members); a `$ref` with siblings → `allOf: [{$ref}]` plus the siblings;
- 3.1-only keywords (`$schema`, `$id`, `$defs`, `$comment`, `unevaluated*`, `dependent*`,
  `if`/`then`/`else`, `propertyNames`, `patternProperties`, `contentSchema`) are dropped,
  and so are `jsonSchemaDialect`, `webhooks`, `components.pathItems`, `info.summary` and
  `license.identifier`.

Every schema is reached by walking the document; the 3.1 dict is never modified.
"""

from __future__ import annotations

import copy
from typing import Any

_DROP = frozenset(
    {
        "$schema",
        "$id",
        "$anchor",
        "$dynamicRef",
        "$dynamicAnchor",
        "$defs",
        "$comment",
        "$vocabulary",
        "unevaluatedItems",
        "unevaluatedProperties",
        "dependentSchemas",
        "dependentRequired",
        "if",
        "then",
        "else",
        "propertyNames",
        "patternProperties",
        "contentSchema",
        "contains",
        "minContains",
        "maxContains",
    }
)
# Keywords whose value is one schema / a list of schemas / a map of schemas.
_ONE = ("items", "not", "additionalProperties")
_LIST = ("allOf", "anyOf", "oneOf")
_MAP = ("properties",)


def to_openapi30(spec31: dict[str, Any]) -> dict[str, Any]:
    spec = copy.deepcopy(spec31)
    spec["openapi"] = "3.0.3"
    for key in ("jsonSchemaDialect", "webhooks"):
        spec.pop(key, None)
    info = spec.get("info", {})
    info.pop("summary", None)
    if isinstance(info.get("license"), dict):
        info["license"].pop("identifier", None)
    components = spec.get("components", {})
    components.pop("pathItems", None)
    for name, scheme in list(components.get("securitySchemes", {}).items()):
        if scheme.get("type") == "mutualTLS":  # 3.1 only
            del components["securitySchemes"][name]
    for name, schema in list(components.get("schemas", {}).items()):
        components["schemas"][name] = schema_30(schema)
    for kind in ("parameters", "headers"):
        for obj in components.get(kind, {}).values():
            _params(obj)
    for obj in components.get("responses", {}).values():
        _response(obj)
    for obj in components.get("requestBodies", {}).values():
        _content(obj)
    for item in spec.get("paths", {}).values():
        for param in item.get("parameters", []):
            _params(param)
        for method, op in item.items():
            if method == "parameters" or not isinstance(op, dict):
                continue
            op.pop("webhooks", None)
            for param in op.get("parameters", []):
                _params(param)
            if isinstance(op.get("requestBody"), dict):
                _content(op["requestBody"])
            for response in op.get("responses", {}).values():
                _response(response)
            op.pop("callbacks", None)  # would hold 3.1 path items
    return spec


def _params(obj: dict[str, Any]) -> None:
    if isinstance(obj.get("schema"), dict):
        obj["schema"] = schema_30(obj["schema"])
    _content(obj)


def _response(obj: dict[str, Any]) -> None:
    _content(obj)
    for header in obj.get("headers", {}).values():
        _params(header)


def _content(obj: dict[str, Any]) -> None:
    for media in obj.get("content", {}).values():
        if isinstance(media.get("schema"), dict):
            media["schema"] = schema_30(media["schema"])
        for encoding in media.get("encoding", {}).values():
            for header in encoding.get("headers", {}).values():
                _params(header)


def _is_null(schema: Any) -> bool:
    return isinstance(schema, dict) and schema.get("type") == "null" and len(schema) == 1


def schema_30(schema: Any) -> Any:
    """One JSON Schema 2020-12 schema (as OpenAPI 3.1 writes it) → an OpenAPI 3.0 Schema."""
    if not isinstance(schema, dict):
        return schema  # `true`/`false` schemas only occur under additionalProperties
    out: dict[str, Any] = {}
    for key, value in schema.items():
        if key in _DROP:
            continue
        if key in _ONE:
            out[key] = schema_30(value) if isinstance(value, dict) else value
        elif key in _LIST:  # `{"type": "null"}` members stay as they are, for below
            out[key] = [v if _is_null(v) else schema_30(v) for v in value]
        elif key in _MAP:
            out[key] = {k: schema_30(v) for k, v in value.items()}
        else:
            out[key] = value
    _types(out)
    for key in ("anyOf", "oneOf"):
        members = out.get(key)
        if isinstance(members, list) and any(_is_null(m) for m in members):
            kept = [m for m in members if not _is_null(m)]
            out["nullable"] = True
            if not kept:
                del out[key]
            elif len(kept) == 1 and key == "anyOf" and set(out) <= {key, "nullable"}:
                only = kept[0]
                if "$ref" in only:
                    out[key] = kept  # a `$ref` cannot carry `nullable`; keep the wrapper
                else:
                    del out[key]
                    out = {**only, **out}
            else:
                out[key] = kept
    if "const" in out:
        out["enum"] = [out.pop("const")]
    for bound, flag in (("exclusiveMinimum", "minimum"), ("exclusiveMaximum", "maximum")):
        value = out.get(bound)
        if isinstance(value, int | float) and not isinstance(value, bool):
            out[flag] = value
            out[bound] = True
    if "examples" in out:
        examples = out.pop("examples")
        if isinstance(examples, list) and examples:
            out.setdefault("example", examples[0])
    media_type = out.pop("contentMediaType", None)
    encoding = out.pop("contentEncoding", None)
    if (media_type or encoding) and out.get("type") == "string" and "format" not in out:
        out["format"] = "byte" if encoding == "base64" else "binary"
    if "prefixItems" in out:
        members = [schema_30(m) for m in out.pop("prefixItems")]
        if "items" not in out or out["items"] is False:
            out["items"] = members[0] if len(members) == 1 else {"anyOf": members}
    if out.get("items") is True:
        out["items"] = {}
    if "$ref" in out and len(out) > 1:
        ref = out.pop("$ref")
        out = {"allOf": [{"$ref": ref}], **out}
    bare = "nullable" in out and "type" not in out and not any(k in out for k in _LIST)
    if bare and "enum" in out and None not in out["enum"]:
        out["enum"] = [*out["enum"], None]
    return out


def _types(out: dict[str, Any]) -> None:
    """`type` as a list (3.1) → one type plus `nullable`, or `anyOf` of the types."""
    types = out.get("type")
    if not isinstance(types, list):
        if types == "null":
            del out["type"]
            out["nullable"] = True
            out.setdefault("enum", [None])
        return
    nullable = "null" in types
    rest = [t for t in types if t != "null"]
    del out["type"]
    if nullable:
        out["nullable"] = True
    if len(rest) == 1:
        out["type"] = rest[0]
    elif rest:
        out["anyOf"] = [*out.get("anyOf", []), *({"type": t} for t in rest)]
