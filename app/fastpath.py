"""The fast paths: the latest photo and the current registration.

The latest-photo fast path: the hottest request of the product — every VR client asking
for each camera's newest photo many times a second — answered beneath Flask's request
machinery, with the same answers and headers as the full route in app/api/photos.py. On a
hit it reads nothing: the token comes from the per-process principal cache (services/auth,
AUTH_CACHE_TTL_S) and the photo from the per-process latest-photo index kept current by the
event log (services/photos/latest_index.py); the header lists are precomputed. A 200 of a
photo in file storage goes out by sendfile (`wsgi.file_wrapper`), or, behind nginx with
PHOTO_ACCEL_REDIRECT set, as an empty answer with `X-Accel-Redirect` for nginx to serve the
file itself (Range included).

Only the plain case is taken: `GET|HEAD /api/v1/cameras/<id>/photos/latest` with a bearer
token that may view, no query string (any query parameter → Flask), no If-Modified-Since,
no If-Range, at most one satisfiable byte range (a 206 as werkzeug's make_conditional
answers it; nginx applies it itself behind X-Accel-Redirect), a camera that has a photo.
Anything else — a bad token, a missing photo, a thumbnail, several or unsatisfiable ranges
— goes to Flask, which answers it (and its errors) the usual way.

`respond()` is the whole decision and answer; `__call__` wraps it as WSGI middleware, and
app/gunicorn_worker.py calls it from its event loop (`memory_only`), so both serve the same
bytes under the same checks.

The registration fast path takes `GET|HEAD /api/v1/cameras/<id>/registration` with no query
or `?frame=unity|gltf|wcs`, a viewer token, and answers a 304 when If-None-Match names the
current version, or the body when this process has it cached (app/api/cameras.py caches it
on the first Flask answer). Everything else goes to Flask.
"""

from __future__ import annotations

import bisect
import itertools
import logging
import os
import re
import time
import uuid
from collections.abc import Callable, Iterable
from typing import Any, NamedTuple

from werkzeug.http import parse_etags, parse_range_header

from app.headers import ALWAYS as SECURITY_HEADERS
from app.logging import log_access
from services import metrics, registration_serving
from services.auth import authenticate_token, cached_principal
from services.errors import NotFound
from services.photos import serving
from services.photos.latest_index import LatestEntry, LatestIndex
from services.photos.storage import LocalStorage

log = logging.getLogger(__name__)
_PATH = re.compile(r"/api/v1/cameras/([1-9][0-9]{0,9})/photos/latest\Z")
_REGISTRATION = re.compile(r"/api/v1/cameras/([1-9][0-9]{0,9})/registration\Z")
_FRAME_QUERY = {"": "unity", "frame=unity": "unity", "frame=gltf": "gltf", "frame=wcs": "wcs"}
REGISTRATION_RULE = "/api/v1/cameras/<int:camera_id>/registration"
LATEST_CACHE = "private, no-cache"
REGISTRATION_CACHE = "private, no-cache"
# the route template Flask would name: one metrics series whichever path answers
LATEST_RULE = "/api/v1/cameras/<int:camera_id>/photos/latest"

_O_FLAGS = os.O_RDONLY | getattr(os, "O_CLOEXEC", 0)


class FileSpan(NamedTuple):
    """A body for app/gunicorn_worker.py: an open file descriptor (the worker closes it)
    and the offset to send Content-Length bytes from."""

    fd: int
    offset: int


WSGIApp = Callable[[dict[str, Any], Callable[..., Any]], Iterable[bytes]]


class LatestPhotoFastPath:
    def __init__(self, flask_app: Any, wsgi_app: WSGIApp) -> None:
        from app.extensions import db

        self.next = wsgi_app
        self.factory = db.session_factory(flask_app)
        self.cache = flask_app.extensions["principal_cache"]
        self.storage = flask_app.extensions["storage"]
        self.photo_cache = flask_app.extensions["photo_cache"]
        self.registration_cache = flask_app.extensions["registration_cache"]
        self.photos = bool(flask_app.config["LATEST_PHOTO_FAST_PATH"])
        self.index: LatestIndex = flask_app.extensions["latest_index"]
        self._series: dict[tuple[str, str, int], tuple[Any, Any]] = {}
        # the event loop's observations, summed until flush_metrics (see _defer)
        self._pending: dict[tuple[str, str, int], list[Any]] = {}
        # nginx serves the bytes (X-Accel-Redirect) when configured and the files are local
        self.accel: str | None = flask_app.config.get("PHOTO_ACCEL_REDIRECT") or None
        if not isinstance(self.storage, LocalStorage):
            self.accel = None  # S3: the bytes are not on nginx's disk
        self.registrations = bool(flask_app.config["REGISTRATION_FAST_PATH"])

    def __call__(
        self, environ: dict[str, Any], start_response: Callable[..., Any]
    ) -> Iterable[bytes]:
        answer = self.respond(environ)
        if answer is None:
            return self.next(environ, start_response)
        status, headers, body = answer
        start_response(status, headers)
        if environ["REQUEST_METHOD"] == "HEAD" or not body:
            return [b""]
        if isinstance(body, bytes):
            return [body]
        # an open file: gunicorn sends a wsgi.file_wrapper with sendfile(2)
        return environ["wsgi.file_wrapper"](body, 65536)  # type: ignore[no-any-return]

    def respond(
        self, environ: dict[str, Any], *, memory_only: bool = False
    ) -> tuple[str, list[tuple[str, str]], Any] | None:
        """The fast path's answer — status, headers (per-request and security headers
        included), body (bytes, or an open file when `wsgi.file_wrapper` is in `environ`) —
        logged and counted; or None: the full route answers (nothing logged or counted).

        `memory_only` (the event loop of app/gunicorn_worker.py, which must never wait on
        the database or object storage): answer only from memory — a cached token and a
        cached photo whose bytes are a local file or nginx's — and None for anything that
        would read the database (a miss) or fetch bytes; the worker's thread pool then
        runs the whole app, this path included, as any other worker would."""
        method = environ.get("REQUEST_METHOD")
        auth = environ.get("HTTP_AUTHORIZATION", "")
        if (
            method not in ("GET", "HEAD")
            or not auth.startswith("Bearer ")
            or "HTTP_IF_MODIFIED_SINCE" in environ
        ):
            return None
        path = environ.get("PATH_INFO", "")
        started = time.perf_counter()
        query = environ.get("QUERY_STRING", "")
        if "undistorted" in query:  # issue 14: Flask's route makes and keeps that image
            return None
        ranged = "HTTP_RANGE" in environ
        try:
            if (
                self.photos
                and not query  # any query parameter (?max_side=…) → the full route
                and (match := _PATH.match(path)) is not None
            ):
                rule = LATEST_RULE
                answer = self._answer(
                    int(match.group(1)), auth[7:].strip(), environ, memory_only=memory_only
                )
            elif (
                not ranged
                and not memory_only
                and self.registrations
                and query in _FRAME_QUERY
                and (match := _REGISTRATION.match(path)) is not None
            ):
                rule = REGISTRATION_RULE
                answer = self._registration(
                    int(match.group(1)), _FRAME_QUERY[query], auth[7:].strip(), environ
                )
            else:
                return None
        except Exception as exc:  # noqa: BLE001  (e.g. the database is down: Flask answers it)
            # Anything unexpected goes to the full route, whose error handlers answer with
            # problem+json (503 during a database outage), never the server's HTML 500.
            log.warning("fast path failed (%s); answering through Flask", exc)
            answer = None
        if answer is None:
            return None
        status, headers, body = answer
        request_id = (environ.get("HTTP_X_REQUEST_ID") or _request_id())[:64]
        headers.append(("X-Request-ID", request_id))
        headers += SECURITY_HEADERS.items()  # as app/headers.py adds to every Flask answer
        elapsed = time.perf_counter() - started
        code = int(status[:3])
        log_access(method, path, code, elapsed * 1000, request_id)
        if memory_only:
            self._defer(rule, method, code, elapsed)
        else:
            self._observe(rule, method, code, elapsed)
        return status, headers, body

    def memory_key(self, environ: dict[str, Any]) -> tuple[str, str] | None:
        """(Authorization, path) of a request `respond` takes as a latest-photo request, for
        which memory (the token and the camera's photo) decides whether `memory_only`
        answers; None for any other request. The event loop lets one request with a key
        fill memory while the others with the same key wait (app/gunicorn_worker.py)."""
        auth = environ.get("HTTP_AUTHORIZATION", "")
        if (
            not self.photos
            or environ.get("REQUEST_METHOD") not in ("GET", "HEAD")
            or not auth.startswith("Bearer ")
            or "HTTP_IF_MODIFIED_SINCE" in environ
            or environ.get("QUERY_STRING")
        ):
            return None
        path = environ.get("PATH_INFO", "")
        return (auth, path) if _PATH.match(path) is not None else None

    def _labelled(self, key: tuple[str, str, int]) -> tuple[Any, Any]:
        series = self._series.get(key)
        if series is None:
            rule, method, status = key
            m = metrics.instruments()
            series = (
                m.requests.labels(rule, method, str(status)),
                m.request_seconds.labels(rule, method),
            )
            self._series[key] = series
        return series

    def _observe(self, rule: str, method: str, status: int, seconds: float) -> None:
        """metrics.observe_request, with the labelled series looked up once per process."""
        series = self._labelled((rule, method, status))
        series[0].inc()
        series[1].observe(seconds)

    def _defer(self, rule: str, method: str, status: int, seconds: float) -> None:
        """`_observe`, summed in memory — a count, a sum and the histogram's bucket counts
        per series — until `flush_metrics` writes them (prometheus_client's three locked,
        pid-checked mmap writes per request were a fifth of the event loop's Python time
        per latest-photo answer). Only app/gunicorn_worker.py's loop calls `respond` with
        `memory_only`, from its one thread; it flushes every 0.25 s while busy, at least
        once a second when idle, and on exit: /metrics may lag its inline answers by that."""
        key = (rule, method, status)
        pending = self._pending.get(key)
        if pending is None:
            bounds = self._labelled(key)[1]._upper_bounds  # ends with +Inf
            pending = self._pending[key] = [0, 0.0, [0] * len(bounds), bounds]
        pending[0] += 1
        pending[1] += seconds
        pending[2][bisect.bisect_left(pending[3], seconds)] += 1  # the first bound ≥ seconds

    def flush_metrics(self) -> None:
        """Write what `_defer` summed into the Prometheus series (the event loop's thread)."""
        if not self._pending:
            return
        pending, self._pending = self._pending, {}
        for key, (count, total, buckets, _bounds) in pending.items():
            counter, histogram = self._labelled(key)
            counter.inc(count)
            # Histogram.observe's writes, n observations at once (prometheus_client's
            # child: _sum, and _buckets per upper bound, non-cumulative)
            histogram._sum.inc(total)
            for i, n in enumerate(buckets):
                if n:
                    histogram._buckets[i].inc(n)

    def _for_viewer(self, token: str, lookup: Callable[[Any], Any]) -> Any:
        """`lookup(session)` for a token that may view, in one short session; None (Flask
        answers) for any other token or a missing row."""
        with self.factory() as session:
            principal = authenticate_token(session, token, self.cache)
            if principal is None or "viewer" not in principal.roles:
                return None
            try:
                return lookup(session)
            except NotFound:
                return None

    def _registration(
        self, camera_id: int, frame: str, token: str, environ: dict[str, Any]
    ) -> tuple[str, list[tuple[str, str]], bytes] | None:
        version = self._for_viewer(
            token, lambda session: registration_serving.current_version(session, camera_id, frame)
        )
        if version is None:
            return None
        headers = [
            ("ETag", f'"{version.etag}"'),
            ("Cache-Control", REGISTRATION_CACHE),
            ("X-Registration-Id", str(version.registration_id)),
        ]
        inm = environ.get("HTTP_IF_NONE_MATCH")
        if inm is not None:
            etags = parse_etags(inm)
            if etags.contains(version.etag) or etags.star_tag:
                return "304 NOT MODIFIED", headers, b""
        body = self.registration_cache.get(version.etag)
        if body is None:
            return None  # Flask builds it (and caches it for the next time)
        headers += [("Content-Type", "application/json"), ("Content-Length", str(len(body)))]
        return "200 OK", headers, body

    def _entry(self, camera_id: int, token: str, memory_only: bool = False) -> LatestEntry | None:
        """The camera's latest photo for a token that may view: from memory on a hit (token
        and photo both cached), else one short session (never with `memory_only`)."""
        principal = cached_principal(token, self.cache)
        if principal is not None:
            if "viewer" not in principal.roles:
                return None
            entry = self.index.get(camera_id)
            if entry is not None:
                return entry
        if memory_only:
            return None
        return self._for_viewer(token, lambda session: self.index.load(session, camera_id))  # type: ignore[no-any-return]

    def _answer(
        self, camera_id: int, token: str, environ: dict[str, Any], *, memory_only: bool = False
    ) -> tuple[str, list[tuple[str, str]], Any] | None:
        ranged = "HTTP_RANGE" in environ
        if ranged and "HTTP_IF_RANGE" in environ:
            return None  # Flask weighs If-Range
        entry = self._entry(camera_id, token, memory_only)
        if entry is None:
            return None
        inm = environ.get("HTTP_IF_NONE_MATCH")
        if inm is not None and (inm == entry.etag or _etag_matches(inm, entry.blob.sha256)):
            # like werkzeug's 304s: the validators and cache fields, no Last-Modified
            return "304 NOT MODIFIED", list(entry.headers_304), b""
        blob = entry.blob
        if self.accel:
            # nginx serves the file (ETag, Range and Last-Modified as set here: deploy/nginx)
            headers = [
                *(h for h in entry.headers_200 if h[0] != "Accept-Ranges"),  # nginx adds it
                ("X-Accel-Redirect", self.accel + blob.storage_key),
                ("Content-Length", "0"),
            ]
            return "200 OK", headers, b""
        status, start, length = "200 OK", 0, blob.size
        headers = [*entry.headers_200]
        if ranged:
            # RFC 9110 §14.2 as werkzeug's make_conditional answers it: one satisfiable
            # range → 206 with Content-Range; several, or none satisfiable (416) → Flask.
            span = _single_range(environ["HTTP_RANGE"], blob.size)
            if span is None:
                return None
            start, stop = span
            length = stop - start
            status = "206 PARTIAL CONTENT"
            headers.append(("Content-Range", f"bytes {start}-{stop - 1}/{blob.size}"))
        headers.append(("Content-Length", str(length)))
        if environ["REQUEST_METHOD"] == "HEAD":
            return status, headers, b""
        if entry.path is not None and "wsgi.file_wrapper" in environ:
            try:
                if environ.get("avreg.file_span"):  # app/gunicorn_worker.py: os.sendfile
                    return status, headers, FileSpan(os.open(entry.path, _O_FLAGS), start)
                file = open(entry.path, "rb")  # noqa: SIM115  (closed by the server)
            except FileNotFoundError:
                self.index.invalidate(camera_id)
                return None  # Flask answers (the sweep may have removed it)
            if start:
                file.seek(start)  # the server sends Content-Length bytes from here
            return status, headers, file
        if memory_only:
            return None  # the bytes would be fetched from storage: not in an event loop
        try:
            data = serving.read_bytes(self.storage, self.photo_cache, blob.storage_key)
        except NotFound:
            return None
        if len(data) != blob.size:
            return None
        return status, headers, data[start : start + length] if ranged else data


def _single_range(header: str, size: int) -> tuple[int, int] | None:
    """[start, stop) of a single satisfiable byte range, else None."""
    parsed = parse_range_header(header)
    if parsed is None or size == 0:
        return None
    return parsed.range_for_length(size)  # None for several ranges or an unsatisfiable one


_ID_PREFIX = uuid.uuid4().hex[:8]
_ID_COUNTER = itertools.count()


def _request_id() -> str:
    """16 hex digits like the Flask side's, without a getrandom() per request: random per
    process (re-drawn in a forked child), then a counter."""
    return f"{_ID_PREFIX}{next(_ID_COUNTER) & 0xFFFFFFFF:08x}"


def _new_prefix() -> None:
    global _ID_PREFIX
    _ID_PREFIX = uuid.uuid4().hex[:8]


os.register_at_fork(after_in_child=_new_prefix)


def _etag_matches(header: str, etag: str) -> bool:
    etags = parse_etags(header)
    return etags.contains(etag) or etags.star_tag
