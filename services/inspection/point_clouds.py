"""Point clouds of a site: upload (validated header, streamed to storage), processing in a
job (cylinder fit, deviation, unrolled images, defects, LAS export) and what the API serves.

Storage keys: `pointclouds/<id>/source.<ply|las|laz>`, `.../unrolled-deviation.png`,
`.../unrolled-rgb.png`, `.../export.las`.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import logging
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from sqlalchemy.orm import Session

from models import CylinderFit, Job, PointCloud
from services import jobs, uow
from services.catalog import get_row, get_site
from services.errors import InvalidInput, NotFound, PayloadTooLarge
from services.inspection import point_io, tunnel, unroll

log = logging.getLogger(__name__)

JOB_KIND = "point_cloud.process"
COPY_CHUNK = 1 << 20
DEFAULT_PARAMS: dict[str, Any] = {
    "tolerance_mm": 15.0,
    "min_confidence": None,
    "axis": "auto",
    "segment_length_m": 10.0,
    "cell_m": None,
    "max_deviation_mm": 150.0,
    "seed": 0,
}
LAYERS = ("deviation", "rgb")


def save_stream(stream: BinaryIO, directory: Path, *, max_bytes: int) -> tuple[Path, int, str]:
    """Copy an upload to a temporary file in chunks, refusing more than `max_bytes` (413).
    Returns (path, size, sha256)."""
    directory.mkdir(parents=True, exist_ok=True)
    digest = hashlib.sha256()
    size = 0
    fd, name = tempfile.mkstemp(prefix="upload-", suffix=".bin", dir=directory)
    path = Path(name)
    try:
        with open(fd, "wb") as out:
            while True:
                block = stream.read(COPY_CHUNK)
                if not block:
                    break
                size += len(block)
                if size > max_bytes:
                    raise PayloadTooLarge(
                        f"the point cloud exceeds the limit of {max_bytes:,} bytes", field="file"
                    )
                digest.update(block)
                out.write(block)
    except BaseException:
        path.unlink(missing_ok=True)
        raise
    return path, size, digest.hexdigest()


def check_params(params: dict[str, Any]) -> dict[str, Any]:
    out = {**DEFAULT_PARAMS, **{k: v for k, v in params.items() if v is not None}}
    unknown = set(out) - set(DEFAULT_PARAMS)
    if unknown:
        raise InvalidInput(f"unknown parameter {sorted(unknown)[0]!r}", field=sorted(unknown)[0])
    if out["axis"] not in tunnel.AXIS_MODES:
        raise InvalidInput(f"axis must be one of {', '.join(tunnel.AXIS_MODES)}", field="axis")
    for key in ("tolerance_mm", "segment_length_m", "max_deviation_mm"):
        if not float(out[key]) > 0:
            raise InvalidInput(f"{key} must be positive", field=key)
    if out["cell_m"] is not None and not 0.001 <= float(out["cell_m"]) <= 10:
        raise InvalidInput("cell_m must lie in [0.001, 10] metres", field="cell_m")
    return out


def create_point_cloud(
    session: Session,
    storage: Any,
    queue: Any | None,
    site_id: int,
    upload: Path,
    *,
    size: int,
    sha256: str,
    name: str | None = None,
    params: dict[str, Any] | None = None,
    created_by: str | None = None,
) -> tuple[PointCloud, Job | None]:
    """Record a cloud from a file on disk (validated from its header), store it and queue its
    processing (`queue=None`: the caller processes it, e.g. the demo)."""
    site = get_site(session, site_id)
    options = check_params(params or {})
    info = point_io.inspect_cloud(upload)
    pc = PointCloud(
        site_id=site.id,
        name=name or f"{info.format.upper()} cloud of {info.n_points:,} points",
        status="queued",
        format=info.format,
        source_key="pending",
        bytes=size,
        sha256=sha256,
        n_points=info.n_points,
        has_color=info.has_color,
        has_confidence=info.has_confidence,
        params=options,
        created_by=created_by,
    )
    session.add(pc)
    session.flush()
    key = f"pointclouds/{pc.id}/source.{info.format}"
    storage.put_file(key, upload)
    uow.on_rollback(session, lambda: _delete_prefix(storage, f"pointclouds/{pc.id}/"))
    pc.source_key = key
    job = None
    if queue is not None:
        job = jobs.submit(
            session, queue, JOB_KIND, {"point_cloud_id": pc.id}, created_by=created_by
        )
        pc.job_id = job.id
    session.flush()
    return pc, job


def accept_upload(
    session: Session,
    storage: Any,
    queue: Any,
    site_id: int,
    stream: BinaryIO,
    tmp_dir: Path,
    *,
    max_bytes: int,
    name: str | None = None,
    params: dict[str, Any] | None = None,
    created_by: str | None = None,
) -> tuple[PointCloud, Job]:
    """An upload from the web: the site must exist, the stream is copied in chunks (413 past
    `max_bytes`), validated, stored and queued."""
    get_site(session, site_id)
    check_params(params or {})
    path, size, sha = save_stream(stream, tmp_dir, max_bytes=max_bytes)
    try:
        pc, job = create_point_cloud(
            session,
            storage,
            queue,
            site_id,
            path,
            size=size,
            sha256=sha,
            name=name,
            params=params,
            created_by=created_by,
        )
    finally:
        path.unlink(missing_ok=True)
    if job is None:  # cannot happen: a queue was given
        raise RuntimeError("the point cloud was not queued")
    return pc, job


def _delete_prefix(storage: Any, prefix: str) -> None:
    for key in list(storage.keys(prefix)):
        storage.delete(key)


@contextmanager
def _local_copy(storage: Any, key: str) -> Iterator[Path]:
    path = storage.local_path(key) if hasattr(storage, "local_path") else None
    if path is not None:
        yield Path(path)
        return
    with tempfile.TemporaryDirectory(prefix="pointcloud-") as tmp:
        local = Path(tmp) / Path(key).name
        local.write_bytes(storage.get(key))
        yield local


def process_point_cloud(session: Session, storage: Any, point_cloud_id: int) -> dict[str, Any]:
    """Fit, deviation, unrolled images, defects and the LAS export of one cloud (flushes).
    In one go, for scripts (the demo); the job runs the same three stages with no
    transaction open during the compute."""
    inputs = _prepare(session, point_cloud_id)
    return _store(session, _compute(inputs, storage, jobs.JobContext(storage, {}).report))


def _prepare(session: Session, point_cloud_id: int) -> dict[str, Any]:
    pc = get_point_cloud(session, point_cloud_id)
    return {"id": pc.id, "source_key": pc.source_key, "params": check_params(pc.params or {})}


def _compute(
    inputs: dict[str, Any], storage: Any, report: Callable[[float, str | None], None]
) -> dict[str, Any]:
    """The work, reporting progress per stage; no session. Files go to fixed keys that a
    retried run overwrites."""
    params = inputs["params"]
    timings: dict[str, float] = {}
    report(0.0, "read")
    t0 = time.perf_counter()
    with _local_copy(storage, inputs["source_key"]) as path:
        cloud = point_io.read_cloud(path)
    timings["read_s"] = time.perf_counter() - t0
    report(0.15, "fit")
    use = np.ones(cloud.n_points, dtype=bool)
    if params["min_confidence"] is not None and cloud.confidence is not None:
        use = cloud.confidence >= float(params["min_confidence"])  # paper 000: threshold c
    n_used = int(np.count_nonzero(use))
    if n_used < 50:
        raise InvalidInput(
            f"only {n_used} points pass min_confidence={params['min_confidence']}",
            field="min_confidence",
        )
    rng = np.random.default_rng(int(params["seed"]))
    t1 = time.perf_counter()
    X = cloud.xyz if n_used == cloud.n_points else cloud.xyz[use]
    fit = tunnel.fit_tunnel(
        X, rng, axis=params["axis"], segment_length_m=float(params["segment_length_m"])
    )
    timings["fit_s"] = time.perf_counter() - t1
    report(0.5, "deviation and unrolling")
    t2 = time.perf_counter()
    coords = tunnel.coordinates(cloud.xyz, fit)
    summary = tunnel.fit_summary(fit, cloud.offset, _subset(coords, use))
    grid, flat, keep = unroll.build_grid(
        coords.chainage,
        coords.angle_deg,
        coords.deviation_mm,
        radius_m=summary["radius"],
        length_m=summary["length_m"],
        colors=cloud.colors,
        use=use,
        cell_m=params["cell_m"],
        max_deviation_mm=float(params["max_deviation_mm"]),
    )
    tolerance = float(params["tolerance_mm"])
    defects = unroll.find_defects(
        grid,
        flat,
        keep,
        coords.chainage,
        coords.angle_deg,
        coords.deviation_mm,
        tolerance_mm=tolerance,
    )
    timings["deviation_unroll_s"] = time.perf_counter() - t2
    report(0.7, "images")
    prefix = f"pointclouds/{inputs['id']}"
    layers = {}
    for layer in LAYERS:
        if layer == "rgb" and grid.rgb is None:
            continue
        key = f"{prefix}/unrolled-{layer}.png"
        storage.put(key, unroll.render_png(grid, layer, tolerance_mm=tolerance))
        layers[layer] = key
    report(0.8, "LAS export")
    t3 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="export-") as tmp:
        out = Path(tmp) / "export.las"
        point_io.write_las(
            out,
            cloud.xyz,
            cloud.offset,
            colors=cloud.colors,
            confidence=cloud.confidence,
            extra={
                "deviation_mm": coords.deviation_mm,
                "chainage_m": coords.chainage,
                "angle_deg": coords.angle_deg,
            },
        )
        storage.put_file(f"{prefix}/export.las", out)
    timings["export_s"] = time.perf_counter() - t3
    report(0.95, "saving")
    summary["elapsed_ms"] = timings["fit_s"] * 1000
    return {
        "id": inputs["id"],
        "summary": summary,
        "offset": [float(v) for v in cloud.offset],
        "n_used": n_used,
        "defects": defects,
        "unrolled": {**grid.meta(), "layers": layers, "tolerance_mm": tolerance},
        "export_key": f"{prefix}/export.las",
        "timings": timings,
    }


def _store(session: Session, outputs: dict[str, Any]) -> dict[str, Any]:
    """The fit row and the cloud's results in one short transaction."""
    pc = get_point_cloud(session, outputs["id"])
    summary, timings = outputs["summary"], outputs["timings"]
    row = CylinderFit(
        point_cloud_id=pc.id,
        mode=summary["mode"],
        axis_point=summary["axis_point"],
        axis_direction=summary["axis_direction"],
        radius=summary["radius"],
        rms_mm=summary["rms_mm"],
        inlier_ratio=summary["inlier_ratio"],
        summary=summary,
        elapsed_ms=summary["elapsed_ms"],
    )
    session.add(row)
    pc.offset_x, pc.offset_y, pc.offset_z = outputs["offset"]
    pc.n_used = outputs["n_used"]
    pc.defects = outputs["defects"]
    pc.unrolled = outputs["unrolled"]
    pc.export_key = outputs["export_key"]
    pc.timings = timings
    pc.status = "done"
    pc.error = None
    pc.processed_at = dt.datetime.now(dt.UTC)
    session.flush()
    defects = outputs["defects"]
    return {"point_cloud_id": pc.id, "fit_id": row.id, "n_defects": len(defects), **timings}


def _subset(coords: tunnel.Coordinates, use: np.ndarray) -> tunnel.Coordinates:
    if bool(use.all()):
        return coords
    return tunnel.Coordinates(
        coords.chainage[use], coords.angle_deg[use], coords.deviation_mm[use], coords.segment[use]
    )


jobs.staged(
    JOB_KIND,
    jobs.Stages(
        prepare=lambda session, payload, ctx: _prepare(session, int(payload["point_cloud_id"])),
        compute=lambda inputs, ctx: _compute(inputs, ctx.storage, ctx.report),
        store=lambda session, outputs, ctx: _store(session, outputs),
    ),
)


def get_point_cloud(session: Session, point_cloud_id: int) -> PointCloud:
    pc = get_row(session, PointCloud, point_cloud_id)
    if pc is None:
        raise NotFound(f"point cloud {point_cloud_id} does not exist")
    return pc


def status_of(session: Session, pc: PointCloud) -> tuple[str, str | None]:
    """done, or the state of its job: queued, processing (running) or failed (with why)."""
    if pc.status == "done":
        return "done", None
    job = session.get(Job, pc.job_id) if pc.job_id else None
    if job is None:
        return pc.status, pc.error
    return {"queued": "queued", "running": "processing", "failed": "failed"}.get(
        job.status, pc.status
    ), job.error


def point_cloud_dict(session: Session, pc: PointCloud) -> dict[str, Any]:
    status, error = status_of(session, pc)
    fit = pc.fits[-1].summary if pc.fits and status == "done" else None
    base = f"/api/v1/point-clouds/{pc.id}"
    layers = (pc.unrolled or {}).get("layers", {}) if status == "done" else {}
    return {
        "id": pc.id,
        "site_id": pc.site_id,
        "name": pc.name,
        "status": status,
        "error": error,
        "format": pc.format,
        "bytes": pc.bytes,
        "sha256": pc.sha256,
        "n_points": pc.n_points,
        "n_used": pc.n_used,
        "has_color": pc.has_color,
        "has_confidence": pc.has_confidence,
        "offset": [pc.offset_x, pc.offset_y, pc.offset_z] if pc.offset_x is not None else None,
        "params": pc.params,
        "job_id": pc.job_id,
        "fit": fit,
        "defects": pc.defects if status == "done" else None,
        "unrolled": (
            {
                **{k: v for k, v in (pc.unrolled or {}).items() if k != "layers"},
                "urls": {layer: f"{base}/unrolled.png?layer={layer}" for layer in layers},
            }
            if status == "done"
            else None
        ),
        "export_url": f"{base}/export.las" if status == "done" else None,
        "timings": pc.timings,
        "created_by": pc.created_by,
        "created_at": pc.created_at,
        "processed_at": pc.processed_at,
        "url": base,
    }


def _done(session: Session, point_cloud_id: int) -> PointCloud:
    pc = get_point_cloud(session, point_cloud_id)
    status, _ = status_of(session, pc)
    if status != "done":
        raise NotFound(f"point cloud {pc.id} is {status}; nothing to serve yet")
    return pc


def unrolled_key(session: Session, point_cloud_id: int, layer: str) -> str:
    if layer not in LAYERS:
        raise InvalidInput(f"layer must be one of {', '.join(LAYERS)}", field="layer")
    pc = _done(session, point_cloud_id)
    key = (pc.unrolled or {}).get("layers", {}).get(layer)
    if key is None:
        raise InvalidInput("the cloud has no colours: only layer=deviation", field="layer")
    return str(key)


def export_key(session: Session, point_cloud_id: int) -> str:
    pc = _done(session, point_cloud_id)
    if not pc.export_key:
        raise NotFound(f"point cloud {pc.id} has no export")
    return pc.export_key
