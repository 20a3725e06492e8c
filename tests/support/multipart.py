"""Multipart bodies encoded in memory: Werkzeug's test client spools big bodies to a temporary
file it never closes (a ResourceWarning, an error under warnings-as-errors)."""

from __future__ import annotations

import io

from werkzeug.datastructures import FileStorage, MultiDict
from werkzeug.test import encode_multipart


def multipart(fields: list[tuple[str, object]]) -> tuple[bytes, str]:
    """[(name, str | (bytes, filename))] → (body, content type)."""
    items = [
        (k, FileStorage(io.BytesIO(v[0]), v[1]) if isinstance(v, tuple) else v) for k, v in fields
    ]
    boundary, body = encode_multipart(MultiDict(items))
    return body, f"multipart/form-data; boundary={boundary}"
