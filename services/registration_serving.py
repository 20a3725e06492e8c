"""Serving the current registration to polling VR clients: a strong ETag and a cached
presentation, so a revalidation is one indexed read and a repeat is no geometry at all.

A presentation is a function of the registration row (never changed once written: a new
calibration writes a new row and moves the camera's pointer), the frame asked for, and the
site's axis mapping (DESIGN §4). The ETag hashes exactly those, plus `PRESENTATION_VERSION`,
which a change to the response's shape must bump so that no client keeps an old body.
"""

from __future__ import annotations

import hashlib
import json
import threading
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

from sqlalchemy import text
from sqlalchemy.orm import Session

from models import Registration
from services.errors import InvalidInput, NotFound
from services.geometry.frames import FRAMES

PRESENTATION_VERSION = "1"

# Polled by every VR client: one join as a plain statement (no ORM, no compilation per call).
_VERSION_SQL = text(
    "SELECT c.current_registration_id, s.axis_mapping FROM cameras c "
    "JOIN assets a ON a.id = c.asset_id JOIN sites s ON s.id = a.site_id WHERE c.id = :camera_id"
)


@dataclass(frozen=True)
class RegistrationVersion:
    camera_id: int
    registration_id: int
    frame: str
    etag: str  # unquoted; strong


def registration_etag(registration_id: int, frame: str, axis_mapping: Any) -> str:
    """Strong validator of one presentation: (registration id, frame, axis mapping)."""
    mapping = json.dumps(axis_mapping, sort_keys=True, separators=(",", ":"))
    text = f"registration/{PRESENTATION_VERSION}/{registration_id}/{frame}/{mapping}"
    return hashlib.sha256(text.encode()).hexdigest()[:40]


def current_version(session: Session, camera_id: int, frame: str) -> RegistrationVersion:
    """The camera's current registration as validator, in one read (no geometry)."""
    if frame not in FRAMES:
        raise InvalidInput(f"frame must be one of {', '.join(FRAMES)}", field="frame")
    row = (
        session.connection().execute(_VERSION_SQL, {"camera_id": camera_id}).first()
        if 0 < camera_id <= 2**31 - 1
        else None
    )
    if row is None:
        raise NotFound(f"camera {camera_id} does not exist")
    if row.current_registration_id is None:
        raise NotFound(
            f"camera {camera_id} has no registration yet: POST /cameras/{camera_id}/calibrate"
        )
    reg_id = int(row.current_registration_id)
    mapping = row.axis_mapping
    if isinstance(mapping, str):  # SQLite hands JSON back as text to a plain statement
        mapping = json.loads(mapping)
    return RegistrationVersion(camera_id, reg_id, frame, registration_etag(reg_id, frame, mapping))


def registration_of(session: Session, version: RegistrationVersion) -> Registration:
    """The row `version` names (even if a calibration made another current since)."""
    reg = session.get(Registration, version.registration_id)
    if reg is None:
        raise NotFound(f"registration {version.registration_id} does not exist")
    return reg


class PresentationCache:
    """Serialised presentations by ETag, least recently used evicted (per process)."""

    def __init__(self, max_entries: int = 1024) -> None:
        self.max_entries = max_entries
        self._items: OrderedDict[str, bytes] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, etag: str) -> bytes | None:
        with self._lock:
            body = self._items.get(etag)
            if body is not None:
                self._items.move_to_end(etag)
            return body

    def put(self, etag: str, body: bytes) -> None:
        if self.max_entries <= 0:
            return
        with self._lock:
            self._items[etag] = body
            self._items.move_to_end(etag)
            while len(self._items) > self.max_entries:
                self._items.popitem(last=False)

    def __len__(self) -> int:
        return len(self._items)
