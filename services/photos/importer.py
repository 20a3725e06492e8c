"""Importers for camera servers that drop files instead of posting them: a one-shot import
of a folder, a watcher that picks up files once their size is stable, and a replay that feeds
a timestamped folder at N× speed (paper 001 §6 emulated real time that way)."""

from __future__ import annotations

import datetime as dt
import logging
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from sqlalchemy.orm import Session

from services.errors import DomainError
from services.photos.ingest import IngestResult, exif_capture_time
from services.photos.storage import Storage

log = logging.getLogger(__name__)

SUFFIXES = {".jpg", ".jpeg", ".png", ".tif", ".tiff"}


@dataclass
class ImportReport:
    created: int = 0
    duplicates: int = 0
    rejected: list[tuple[str, str]] = field(default_factory=list)

    def lines(self) -> list[str]:
        out = [
            f"{self.created} created, {self.duplicates} already there, "
            f"{len(self.rejected)} rejected"
        ]
        out += [f"  rejected {name}: {reason}" for name, reason in self.rejected]
        return out


# One ingest in its own transaction: (path, bytes, captured_at) → result. The caller (CLI)
# supplies it so each file commits or rolls back on its own.
IngestOne = Callable[[bytes, dt.datetime | None], IngestResult]


def image_files(folder: Path, *, recursive: bool = False) -> list[Path]:
    if not folder.is_dir():
        raise DomainError(f"{folder} is not a folder", field="dir")
    pattern = "**/*" if recursive else "*"
    return sorted(
        p
        for p in folder.glob(pattern)
        if p.is_file() and p.suffix.lower() in SUFFIXES and not p.name.startswith(".")
    )


def import_files(paths: Iterable[Path], ingest_one: IngestOne) -> ImportReport:
    report = ImportReport()
    for path in paths:
        try:
            result = ingest_one(path.read_bytes(), None)
        except DomainError as exc:
            report.rejected.append((path.name, exc.detail))
            continue
        except OSError as exc:
            report.rejected.append((path.name, f"cannot read: {exc.strerror}"))
            continue
        if result.created:
            report.created += 1
        else:
            report.duplicates += 1
    return report


def watch(
    folder: Path,
    ingest_one: IngestOne,
    *,
    interval_s: float = 1.0,
    after: Callable[[Path, str], None] | None = None,
    stop: Callable[[], bool] = lambda: False,
) -> Iterator[tuple[Path, str]]:
    """Poll `folder`; a file is taken once its size and mtime stayed the same over one
    interval (a camera server may still be writing it). Yields (path, outcome)."""
    seen: dict[Path, tuple[int, int]] = {}
    done: set[Path] = set()
    while not stop():
        current: dict[Path, tuple[int, int]] = {}
        for path in image_files(folder):
            try:
                st = path.stat()
            except FileNotFoundError:
                continue
            current[path] = (st.st_size, st.st_mtime_ns)
        for path, sig in current.items():
            if path in done or seen.get(path) != sig or sig[0] == 0:
                continue
            try:
                result = ingest_one(path.read_bytes(), None)
                outcome = "created" if result.created else "duplicate"
            except DomainError as exc:
                outcome = f"rejected: {exc.detail}"
            done.add(path)
            if after is not None:
                after(path, outcome)
            yield path, outcome
        seen = current
        done &= set(current)
        if stop():
            break
        time.sleep(interval_s)


def file_time(path: Path) -> dt.datetime:
    """A file's capture time: its EXIF time if it has one, else its modification time."""
    # the header is enough: sorting a folder by time must not decode every photo in it
    exif = exif_capture_time(path.read_bytes())
    if exif is not None:
        return exif if exif.tzinfo else exif.replace(tzinfo=dt.UTC)
    return dt.datetime.fromtimestamp(path.stat().st_mtime, dt.UTC)


def replay(
    paths: Iterable[Path],
    ingest_one: IngestOne,
    *,
    speed: float,
    keep_times: bool = False,
    sleep: Callable[[float], None] = time.sleep,
    clock: Callable[[], dt.datetime] | None = None,
) -> Iterator[tuple[Path, dt.datetime, str]]:
    """Feed photos in capture-time order, waiting (gap / speed) between them. With
    `keep_times` each keeps its original capture time; otherwise capture times are shifted so
    the first photo is "now" and the rest follow at the replay's pace (a live emulation)."""
    if speed <= 0:
        raise DomainError("speed must be positive", field="speed")
    clock = clock or (lambda: dt.datetime.now(dt.UTC))
    timed = sorted(((file_time(p), p) for p in paths), key=lambda tp: (tp[0], tp[1].name))
    if not timed:
        return
    t0 = timed[0][0]
    start = clock()
    for i, (when, path) in enumerate(timed):
        if i:
            gap = (when - timed[i - 1][0]).total_seconds() / speed
            if gap > 0:
                sleep(gap)
        stamp = when if keep_times else start + (when - t0) / speed
        try:
            result = ingest_one(path.read_bytes(), stamp)
            outcome = "created" if result.created else "duplicate"
        except DomainError as exc:
            outcome = f"rejected: {exc.detail}"
        yield path, stamp, outcome


__all__ = ["ImportReport", "Session", "Storage", "image_files", "import_files", "replay", "watch"]
