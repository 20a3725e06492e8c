"""Find and remove what a crash can leave behind: files without a photo row (written, then
the process died before the commit), stale temporary files, and report rows whose file is
missing."""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass, field

from sqlalchemy import delete, select
from sqlalchemy.orm import Session

from models import Photo, Thumbnail
from services.photos.ingest import recompute_latest
from services.photos.storage import Storage

PREFIXES = ("cameras/", "thumbnails/")


@dataclass
class SweepReport:
    orphan_files: list[str] = field(default_factory=list)
    young_orphans: list[str] = field(default_factory=list)
    missing_files: list[int] = field(default_factory=list)
    temp_files: list[str] = field(default_factory=list)
    removed_rows: int = 0

    def lines(self, *, dry_run: bool) -> list[str]:
        verb = "would remove" if dry_run else "removed"
        out = [
            f"{verb} {len(self.orphan_files)} file(s) without a photo row",
            f"{verb} {len(self.temp_files)} stale temporary file(s)",
            f"kept {len(self.young_orphans)} recent file(s) without a row (uploads in flight?)",
            f"{len(self.missing_files)} photo row(s) whose file is missing"
            + (
                f" ({'would remove' if dry_run else 'removed'} {self.removed_rows})"
                if self.removed_rows
                else ""
            ),
        ]
        out += [f"  orphan {k}" for k in self.orphan_files[:50]]
        out += [f"  missing file for photo {i}" for i in self.missing_files[:50]]
        return out


def sweep(
    session: Session,
    storage: Storage,
    *,
    grace_s: float,
    dry_run: bool = False,
    delete_missing: bool = False,
    now: dt.datetime | None = None,
) -> SweepReport:
    now = now or dt.datetime.now(dt.UTC)
    report = SweepReport()
    used = set(session.scalars(select(Photo.storage_key)))
    used |= set(session.scalars(select(Thumbnail.storage_key)))
    for prefix in PREFIXES:
        for key in storage.keys(prefix):
            if key in used:
                continue
            age = (now - storage.modified_at(key)).total_seconds()
            if age < grace_s:
                report.young_orphans.append(key)
                continue
            report.orphan_files.append(key)
            if not dry_run:
                storage.delete(key)
    stale = getattr(storage, "stale_temp_files", None)
    if stale is not None:
        for path in stale(grace_s):
            report.temp_files.append(str(path))
            if not dry_run:
                path.unlink(missing_ok=True)
    for pid, key in session.execute(select(Photo.id, Photo.storage_key)):
        if not storage.exists(key):
            report.missing_files.append(pid)
    if delete_missing and report.missing_files:
        report.removed_rows = len(report.missing_files)
        if not dry_run:
            cameras = set(
                session.scalars(select(Photo.camera_id).where(Photo.id.in_(report.missing_files)))
            )
            session.execute(delete(Photo).where(Photo.id.in_(report.missing_files)))
            session.flush()
            for camera_id in cameras:
                recompute_latest(session, camera_id)
    return report
