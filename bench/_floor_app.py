"""gunicorn's own floor for bench/photos.py nginx: a WSGI app that does nothing but answer
the photo (sendfile through `wsgi.file_wrapper`) or a constant 304, under the same gunicorn
settings as the server. What the server costs above this is ours; this much is gunicorn's.
BENCH_FLOOR_FILE names the photo's file."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from typing import Any

_FILE = os.environ.get("BENCH_FLOOR_FILE", "")
_SIZE = os.path.getsize(_FILE) if _FILE else 0
_200 = [("Content-Type", "image/jpeg"), ("Content-Length", str(_SIZE)), ("ETag", '"floor"')]
_304 = [("ETag", '"floor"'), ("Cache-Control", "private, no-cache")]


def app(environ: dict[str, Any], start_response: Callable[..., Any]) -> Iterable[bytes]:
    if "HTTP_IF_NONE_MATCH" in environ:
        start_response("304 Not Modified", list(_304))
        return [b""]
    start_response("200 OK", list(_200))
    return environ["wsgi.file_wrapper"](open(_FILE, "rb"), 65536)  # noqa: SIM115
