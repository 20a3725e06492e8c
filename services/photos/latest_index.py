"""The latest photo of each camera, held in memory per process and kept current by the event
log (issue 19), so that the hottest request of the product reads no database on a hit.

An entry is what the fast path needs to answer: the photo's id, strong ETag (its SHA-256),
size, storage key, content type and received time, with the header lists precomputed.

Freshness. `LatestIndex` follows the process's event notifier (services/events.py) from a
thread of its own: every `photo.created` event drops its camera's entry, and the next
request reads the database once (a miss) and keeps the answer. A request that finds the
notifier ahead of the index (an event this process knows of and the index has not yet
applied) does not trust the index: it reads the database. Since this process's SSE and
long-poll subscribers are woken by that same notifier, no client of this process hears of a
new photo before the index answers with it. Across processes the bound is that of the
notifier: a photo committed by another process is served here once this process's notifier
hears of the commit (Redis pub/sub: milliseconds; the table follower:
EVENTS_POLL_INTERVAL_S, 50 ms by default). Changes that publish no event (the storage sweep
re-pointing a camera whose file went missing) are picked up when the entry expires,
`max_age_s` after it was read.
"""

from __future__ import annotations

import logging
import os
import threading
import time
import weakref
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from sqlalchemy import Engine
from sqlalchemy.orm import Session

from services import events
from services.photos.serving import Blob, latest_blob
from services.photos.storage import StorageKeyNotFound

log = logging.getLogger(__name__)

# Events that may move a camera's latest photo.
TYPES = {"photo.created"}
_BATCH = 500
_WAIT_S = 0.1


@dataclass(frozen=True)
class LatestEntry:
    blob: Blob
    etag: str  # quoted, as sent
    # Precomputed answer headers (without per-request ones): a 304 and a 200.
    headers_304: tuple[tuple[str, str], ...] = field(repr=False)
    headers_200: tuple[tuple[str, str], ...] = field(repr=False)
    loaded_at: float = 0.0
    path: Path | None = None  # the file, for file storage (sendfile)


def make_entry(blob: Blob, cache_control: str, now: float, path: Path | None = None) -> LatestEntry:
    from werkzeug.http import http_date

    etag = f'"{blob.sha256}"'
    base = (
        ("ETag", etag),
        ("Cache-Control", cache_control),
        ("X-Photo-Id", str(blob.photo_id)),
        ("Content-Location", f"/api/v1/photos/{blob.photo_id}"),
    )
    full = (
        *base,
        ("Last-Modified", http_date(blob.last_modified)),
        ("Content-Type", blob.content_type),
        ("Accept-Ranges", "bytes"),
    )
    return LatestEntry(blob, etag, base, full, now, path)


class LatestIndex:
    """camera id → `LatestEntry`, per process; see the module docstring for freshness."""

    def __init__(
        self,
        engine: Engine,
        notifier: events.Notifier,
        *,
        cache_control: str,
        local_path: Callable[[str], Path | None] = lambda key: None,
        max_age_s: float = 60.0,
        max_entries: int = 100_000,
        idle_s: float = 60.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._engine = engine
        self._notifier = notifier
        self._cache_control = cache_control
        self._local_path = local_path
        self.max_age_s = max_age_s
        self.max_entries = max_entries
        self.idle_s = idle_s
        self._last_use = 0.0
        self._clock = clock
        self._entries: dict[int, LatestEntry] = {}
        self._lock = threading.Lock()
        self._epoch = 0  # grows on every invalidation: a load that raced one is not kept
        self._position: int | None = None  # events applied up to this id (None: not started)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        # A forked worker (gunicorn --preload) starts afresh: no parent thread, no entries.
        # Done at fork time, so that no request pays a getpid() to check.
        ref = weakref.ref(self)
        os.register_at_fork(after_in_child=lambda: (index := ref()) is not None and index._forked())

    def _forked(self) -> None:
        self._lock = threading.Lock()
        self._thread = None
        self._position = None
        self._entries = {}
        self._stop = threading.Event()
        self._notifier._after_fork()  # so that reading its `_latest` below is this process's

    # ---- the request side ----------------------------------------------------------------

    def current(self) -> bool:
        """True when every event this process knows of has been applied."""
        self._ensure_following()
        position = self._position
        # `_latest`, not `latest`: the property checks getpid() on every call (see _forked)
        return position is not None and self._notifier._latest <= position

    def get(self, camera_id: int) -> LatestEntry | None:
        """The cached entry, or None (not cached, expired, or the index is behind)."""
        entry = self._entries.get(camera_id)
        if entry is None or not self.current():
            return None
        if self._clock() - entry.loaded_at > self.max_age_s:
            return None
        return entry

    def load(self, session: Session, camera_id: int) -> LatestEntry:
        """Read the database (a miss) and keep the answer unless an event raced the read.
        Raises NotFound like `latest_blob`."""
        with self._lock:
            epoch = self._epoch
        trusted = self.current()
        blob = latest_blob(session, camera_id)
        try:
            path = self._local_path(blob.storage_key)
        except StorageKeyNotFound:
            path = None  # the full route reports the missing file
        entry = make_entry(blob, self._cache_control, self._clock(), path)
        with self._lock:
            if trusted and epoch == self._epoch:
                if len(self._entries) >= self.max_entries:
                    self._entries.clear()
                self._entries[camera_id] = entry
        return entry

    def invalidate(self, camera_id: int | None = None) -> None:
        with self._lock:
            self._epoch += 1
            if camera_id is None:
                self._entries.clear()
            else:
                self._entries.pop(camera_id, None)

    def __len__(self) -> int:
        return len(self._entries)

    # ---- the event side ------------------------------------------------------------------

    def _ensure_following(self) -> None:
        self._last_use = self._clock()
        if self._thread is not None:
            return
        with self._lock:
            if self._thread is None or not self._thread.is_alive():
                self._position = None  # a restarted follower starts afresh
                self._stop = threading.Event()
                self._thread = threading.Thread(
                    target=self._follow, name="avreg-latest-index", daemon=True
                )
                self._thread.start()

    def _follow(self) -> None:
        stop = self._stop
        while not stop.is_set():
            try:
                if self._position is None or self._notifier.latest > self._position:
                    self.catch_up()
                if self._clock() - self._last_use > self.idle_s:
                    with self._lock:  # nobody asks: end; the next request starts a new one
                        if self._clock() - self._last_use > self.idle_s:
                            self._position = None
                            self._thread = None
                            return
                # Waiting also keeps the notifier's own follower (table poll, Redis) running;
                # short waits so that `stop` takes effect at once.
                self._notifier.wait_for(self._position or 0, _WAIT_S)
            except Exception:  # the database may be restarting: drop everything, retry
                log.exception("latest-photo index could not follow events")
                self._position = None
                self.invalidate()
                stop.wait(1.0)

    def catch_up(self) -> int:
        """Apply the events committed since the last call; returns how many were read."""
        if self._position is None:
            # Start from now: entries are read from the database on demand, so older
            # events have nothing to invalidate.
            seen = self._notifier.latest
            with Session(self._engine) as session:
                latest = events.latest_event_id(session)
            self.invalidate()
            self._position = max(seen, latest)
            return 0
        applied = 0
        while True:
            position = self._position
            seen = self._notifier.latest  # every id ≤ seen is committed: the read sees it
            with Session(self._engine) as session:
                rows = [
                    (e.id, (e.data or {}).get("camera_id"))
                    for e in events.events_after(session, position, _BATCH, TYPES)
                ]
            for _, camera_id in rows:
                self.invalidate(camera_id if isinstance(camera_id, int) else None)
            applied += len(rows)
            if len(rows) == _BATCH:
                self._position = rows[-1][0]
                continue
            # Nothing more ≤ seen can be a photo event (as events.follow reasons).
            self._position = max(rows[-1][0] if rows else position, seen)
            return applied

    def stop(self, timeout_s: float = 2.0) -> None:
        """End the follower (before the engine is disposed); a later request starts a new
        one."""
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout_s)
