"""The fast paths: the latest photo and the current registration.

The latest-photo fast path: the hottest request of the product — every VR client asking
for each camera's newest photo many times a second — answered beneath Flask's request
machinery, with the same services (token check, roles, latest lookup, byte cache) and the
same headers as the full route in app/api/photos.py.

Only the plain case is taken: `GET|HEAD /api/v1/cameras/<id>/photos/latest` with a bearer
token that may view, no query string, no Range and no If-Modified-Since, a camera that has
a photo. Anything else — a bad token, a missing photo, a thumbnail, a range — goes to Flask,
which answers it (and its errors) the usual way.

The registration fast path takes `GET|HEAD /api/v1/cameras/<id>/registration` with no query
or `?frame=unity|gltf|wcs`, a viewer token, and answers a 304 when If-None-Match names the
current version, or the body when this process has it cached (app/api/cameras.py caches it
on the first Flask answer). Everything else goes to Flask.
"""

from __future__ import annotations

import logging
import re
import time
import uuid
from collections.abc import Callable, Iterable
from typing import Any

from werkzeug.http import http_date, parse_etags

from app.headers import ALWAYS as SECURITY_HEADERS
from app.logging import log_access
from services import metrics, registration_serving
from services.auth import authenticate_token
from services.errors import NotFound
from services.photos import serving

log = logging.getLogger(__name__)
_PATH = re.compile(r"/api/v1/cameras/([1-9][0-9]{0,9})/photos/latest\Z")
_REGISTRATION = re.compile(r"/api/v1/cameras/([1-9][0-9]{0,9})/registration\Z")
_FRAME_QUERY = {"": "unity", "frame=unity": "unity", "frame=gltf": "gltf", "frame=wcs": "wcs"}
REGISTRATION_RULE = "/api/v1/cameras/<int:camera_id>/registration"
LATEST_CACHE = "private, no-cache"
REGISTRATION_CACHE = "private, no-cache"
# the route template Flask would name: one metrics series whichever path answers
LATEST_RULE = "/api/v1/cameras/<int:camera_id>/photos/latest"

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
        self.registrations = bool(flask_app.config["REGISTRATION_FAST_PATH"])

    def __call__(
        self, environ: dict[str, Any], start_response: Callable[..., Any]
    ) -> Iterable[bytes]:
        method = environ.get("REQUEST_METHOD")
        auth = environ.get("HTTP_AUTHORIZATION", "")
        if (
            method not in ("GET", "HEAD")
            or not auth.startswith("Bearer ")
            or "HTTP_RANGE" in environ
            or "HTTP_IF_MODIFIED_SINCE" in environ
        ):
            return self.next(environ, start_response)
        path = environ.get("PATH_INFO", "")
        started = time.perf_counter()
        query = environ.get("QUERY_STRING", "")
        if "undistorted" in query:  # issue 14: Flask's route makes and keeps that image
            return self.next(environ, start_response)
        try:
            if self.photos and not query and (match := _PATH.match(path)) is not None:
                rule = LATEST_RULE
                answer = self._answer(int(match.group(1)), auth[7:].strip(), environ)
            elif (
                self.registrations
                and query in _FRAME_QUERY
                and (match := _REGISTRATION.match(path)) is not None
            ):
                rule = REGISTRATION_RULE
                answer = self._registration(
                    int(match.group(1)), _FRAME_QUERY[query], auth[7:].strip(), environ
                )
            else:
                return self.next(environ, start_response)
        except Exception as exc:  # noqa: BLE001  (e.g. the database is down: Flask answers it)
            # Anything unexpected goes to the full route, whose error handlers answer with
            # problem+json (503 during a database outage), never the server's HTML 500.
            log.warning("fast path failed (%s); answering through Flask", exc)
            answer = None
        if answer is None:
            return self.next(environ, start_response)
        status, headers, body = answer
        request_id = (environ.get("HTTP_X_REQUEST_ID") or uuid.uuid4().hex[:16])[:64]
        headers.append(("X-Request-ID", request_id))
        headers += SECURITY_HEADERS.items()  # as app/headers.py adds to every Flask answer
        start_response(status, headers)
        elapsed = time.perf_counter() - started
        log_access(method, environ["PATH_INFO"], int(status[:3]), elapsed * 1000, request_id)
        metrics.observe_request(rule, method, int(status[:3]), elapsed)
        return [b""] if method == "HEAD" else [body]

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

    def _answer(
        self, camera_id: int, token: str, environ: dict[str, Any]
    ) -> tuple[str, list[tuple[str, str]], bytes] | None:
        blob = self._for_viewer(token, lambda session: serving.latest_blob(session, camera_id))
        if blob is None:
            return None
        headers = [
            ("ETag", f'"{blob.sha256}"'),
            ("Last-Modified", http_date(blob.last_modified)),
            ("Cache-Control", LATEST_CACHE),
            ("X-Photo-Id", str(blob.photo_id)),
            ("Content-Location", f"/api/v1/photos/{blob.photo_id}"),
        ]
        inm = environ.get("HTTP_IF_NONE_MATCH")
        if inm is not None:
            etags = parse_etags(inm)
            if etags.contains(blob.sha256) or etags.star_tag:
                # like werkzeug's 304s: the validators and cache fields, no Last-Modified
                return "304 NOT MODIFIED", [h for h in headers if h[0] != "Last-Modified"], b""
        try:
            data = serving.read_bytes(self.storage, self.photo_cache, blob.storage_key)
        except NotFound:
            return None
        headers += [
            ("Content-Type", blob.content_type),
            ("Content-Length", str(len(data))),
            ("Accept-Ranges", "bytes"),
        ]
        return "200 OK", headers, data
