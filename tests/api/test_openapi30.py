"""The OpenAPI 3.0.3 rendering (issue 18 §3) validates as 3.0, has exactly the 3.1 spec's
operations and component schemas, and its schema rewrites are the 3.0 forms."""

from __future__ import annotations

import pytest
from openapi_spec_validator import OpenAPIV30SpecValidator, validate

from app.openapi30 import schema_30, to_openapi30

METHODS = {"get", "put", "post", "delete", "options", "head", "patch", "trace"}


def operations(spec):
    return {
        (path, method)
        for path, item in spec["paths"].items()
        for method in item
        if method in METHODS
    }


def walk(node):
    if isinstance(node, dict):
        yield node
        for value in node.values():
            yield from walk(value)
    elif isinstance(node, list):
        for value in node:
            yield from walk(value)


def test_the_30_rendering_validates_and_keeps_in_step_with_31(api):
    spec31 = api.get("/api/v1/openapi.json", role=None).get_json()
    response = api.get("/api/v1/openapi-3.0.json", role=None)  # no token, like the 3.1 one
    assert response.status_code == 200
    assert response.mimetype == "application/json"
    spec30 = response.get_json()
    assert spec30["openapi"] == "3.0.3"
    validate(spec30, cls=OpenAPIV30SpecValidator)
    assert operations(spec30) == operations(spec31)
    assert len(operations(spec30)) > 50
    assert set(spec30["components"]["schemas"]) == set(spec31["components"]["schemas"])
    for path, method in operations(spec31):
        a, b = spec31["paths"][path][method], spec30["paths"][path][method]
        assert set(a["responses"]) == set(b["responses"]), (path, method)
        assert a.get("operationId") == b.get("operationId"), (path, method)
        assert bool(a.get("requestBody")) == bool(b.get("requestBody")), (path, method)
        assert [p["name"] for p in a.get("parameters", [])] == [
            p["name"] for p in b.get("parameters", [])
        ], (path, method)
    # No 3.1-only form is left anywhere in the document.
    for node in walk(spec30):
        assert not isinstance(node.get("type"), list), node
        assert node.get("type") != "null", node
        assert "const" not in node and "prefixItems" not in node, node
        assert "contentMediaType" not in node and "$schema" not in node, node
        for bound in ("exclusiveMinimum", "exclusiveMaximum"):
            assert isinstance(node.get(bound, True), bool), node
    for key in ("jsonSchemaDialect", "webhooks"):
        assert key not in spec30
    # The 3.1 document is served unchanged.
    assert api.get("/api/v1/openapi.json", role=None).get_json() == spec31


def test_the_rewrites_are_the_30_forms():
    assert schema_30({"type": ["string", "null"], "maxLength": 3}) == {
        "type": "string",
        "maxLength": 3,
        "nullable": True,
    }
    assert schema_30({"type": ["integer", "string"]}) == {
        "anyOf": [{"type": "integer"}, {"type": "string"}]
    }
    assert schema_30({"anyOf": [{"type": "integer", "minimum": 1}, {"type": "null"}]}) == {
        "type": "integer",
        "minimum": 1,
        "nullable": True,
    }
    ref = {"$ref": "#/components/schemas/X"}
    assert schema_30({"anyOf": [ref, {"type": "null"}], "default": None}) == {
        "anyOf": [ref],
        "nullable": True,
        "default": None,
    }
    assert schema_30({"$ref": "#/components/schemas/X", "description": "d"}) == {
        "allOf": [ref],
        "description": "d",
    }
    assert schema_30({"const": "a"}) == {"enum": ["a"]}
    assert schema_30({"type": "number", "exclusiveMinimum": 0}) == {
        "type": "number",
        "minimum": 0,
        "exclusiveMinimum": True,
    }
    assert schema_30({"type": "string", "examples": ["x", "y"]}) == {
        "type": "string",
        "example": "x",
    }
    assert schema_30({"type": "string", "contentMediaType": "image/jpeg"}) == {
        "type": "string",
        "format": "binary",
    }
    assert schema_30({"type": "array", "prefixItems": [{"type": "number"}] * 2}) == {
        "type": "array",
        "items": {"anyOf": [{"type": "number"}, {"type": "number"}]},
    }
    nested = schema_30(
        {"type": "object", "properties": {"a": {"type": ["array", "null"], "items": {"const": 1}}}}
    )
    assert nested["properties"]["a"] == {"type": "array", "nullable": True, "items": {"enum": [1]}}


def test_a_31_only_document_renders_valid_30():
    spec31 = {
        "openapi": "3.1.0",
        "jsonSchemaDialect": "https://json-schema.org/draft/2020-12/schema",
        "info": {
            "title": "t",
            "version": "1",
            "summary": "s",
            "license": {"name": "MIT", "identifier": "MIT"},
        },
        "webhooks": {"ping": {"post": {"responses": {"200": {"description": "ok"}}}}},
        "paths": {
            "/x/{n}": {
                "get": {
                    "parameters": [
                        {
                            "name": "n",
                            "in": "path",
                            "required": True,
                            "schema": {"type": ["integer", "null"], "exclusiveMaximum": 9},
                        }
                    ],
                    "responses": {
                        "200": {
                            "description": "ok",
                            "content": {
                                "application/json": {"schema": {"$schema": "x", "type": "null"}}
                            },
                        }
                    },
                }
            }
        },
    }
    with pytest.raises(Exception):  # noqa: B017  (a 3.1 document is not 3.0)
        validate({**spec31, "openapi": "3.0.3"}, cls=OpenAPIV30SpecValidator)
    spec30 = to_openapi30(spec31)
    validate(spec30, cls=OpenAPIV30SpecValidator)
    assert spec31["openapi"] == "3.1.0" and "webhooks" in spec31  # the input is untouched
    assert "webhooks" not in spec30 and "summary" not in spec30["info"]
