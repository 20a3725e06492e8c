"""Point clouds of a site: upload (validated header, streamed to storage), processing in a
job (cylinder fit, deviation, unrolled images, defects, LAS export) and what the API serves.

Storage keys: `pointclouds/<id>/source.<ply|las|laz>`, `.../unrolled-deviation.png`,
`.../unrolled-rgb.png`, `.../export.las` or `.../export.laz` (`export_format`); a streamed
cloud also `.../ranges/<r>.json`, `.../export-parts/<r>.<las|laz>`, `.../tiles/<t>/<r>.bin`
and `.../tiles/<t>.npz` until its merge is done.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import logging
import os
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from sqlalchemy import select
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
    "pipeline": "auto",
    "tile_length_m": None,
    "export_format": "las",
    "range_points": None,
    # defects smaller than this (m²) are dropped (None: none are); the dense job sets it
    "min_defect_area_m2": None,
}
LAYERS = ("deviation", "rgb")
PIPELINES = ("auto", "memory", "tiles")
TILES_ABOVE_POINTS = 5_000_000  # pipeline=auto streams clouds larger than this
EXPORT_FORMATS = ("las", "laz")
RANGE_KIND = "point_cloud.range"
TILE_KIND = "point_cloud.tile"
MERGE_KIND = "point_cloud.merge"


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
    if out["pipeline"] not in PIPELINES:
        raise InvalidInput(f"pipeline must be one of {', '.join(PIPELINES)}", field="pipeline")
    if out["tile_length_m"] is not None and not float(out["tile_length_m"]) > 0:
        raise InvalidInput("tile_length_m must be positive", field="tile_length_m")
    if out["range_points"] is not None and not 50_000 <= int(out["range_points"]) <= 10**9:
        raise InvalidInput("range_points must lie in [50000, 1e9]", field="range_points")
    area = out["min_defect_area_m2"]
    if area is not None and (
        isinstance(area, bool) or not isinstance(area, int | float) or not 0 <= area <= 100
    ):
        raise InvalidInput("min_defect_area_m2 must lie in [0, 100] m²", field="min_defect_area_m2")
    if out["export_format"] not in EXPORT_FORMATS:
        raise InvalidInput("export_format must be las or laz", field="export_format")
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
        scans=[dict(s) for s in info.scans] or None,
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
    ctx = jobs.JobContext(storage, {})
    return _store_job(session, _compute(inputs, storage, ctx.report), ctx)


def _prepare(session: Session, point_cloud_id: int) -> dict[str, Any]:
    pc = get_point_cloud(session, point_cloud_id)
    return {
        "id": pc.id,
        "source_key": pc.source_key,
        "params": check_params(pc.params or {}),
        "n_points": pc.n_points,
    }


def pipeline_of(params: dict[str, Any], n_points: int) -> str:
    if params["pipeline"] == "auto":
        return "tiles" if n_points > TILES_ABOVE_POINTS else "memory"
    return str(params["pipeline"])


def _compute(
    inputs: dict[str, Any], storage: Any, report: Callable[[float, str | None], None]
) -> dict[str, Any]:
    """The work, reporting progress per stage; no session. Files go to fixed keys that a
    retried run overwrites."""
    params = inputs["params"]
    if pipeline_of(params, int(inputs.get("n_points") or 0)) == "tiles":
        return _compute_streamed(inputs, storage, report)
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
    defects = unroll.drop_small(defects, params["min_defect_area_m2"])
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
    ext = params["export_format"]
    with tempfile.TemporaryDirectory(prefix="export-") as tmp:
        out = Path(tmp) / f"export.{ext}"
        point_io.write_las(
            out,
            cloud.xyz,
            cloud.offset,
            colors=cloud.colors,
            confidence=cloud.confidence,
            intensity=cloud.intensity,
            extra={
                "deviation_mm": coords.deviation_mm,
                "chainage_m": coords.chainage,
                "angle_deg": coords.angle_deg,
            },
            compress=ext == "laz",
        )
        storage.put_file(f"{prefix}/export.{ext}", out)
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
        "export_key": f"{prefix}/export.{ext}",
        "timings": timings,
    }


def _compute_streamed(
    inputs: dict[str, Any], storage: Any, report: Callable[[float, str | None], None]
) -> dict[str, Any]:
    """Issue 17, bounded memory: the sample pass (its point ranges in turn), the fit on the
    sample and the plan. The per-point work is done by one job per point range, the grid by
    one job per chainage tile, and a last job merges (streaming's module doc)."""
    from services.inspection import streaming

    params = inputs["params"]
    with _local_copy(storage, inputs["source_key"]) as path:
        source = point_io.open_chunks(path, chunk_points=streaming.STREAM_CHUNK_POINTS)
        report(0.0, "sample")
        t0 = time.perf_counter()
        first = streaming.sample_pass(source, params)
        sample_s = time.perf_counter() - t0
        if first["n_used"] < 50:
            raise InvalidInput(
                f"only {first['n_used']} points pass min_confidence={params['min_confidence']}",
                field="min_confidence",
            )
        report(0.2, "fit")
        t1 = time.perf_counter()
        fit = tunnel.fit_tunnel(
            first["sample"],
            np.random.default_rng(int(params["seed"])),
            axis=params["axis"],
            segment_length_m=float(params["segment_length_m"]),
        )
        offset = first["offset"]
        plan = streaming.plan_grid(fit, first["sample"], first["n_used"], offset, params)
        fit_s = time.perf_counter() - t1
        info = source.info
    return {
        "id": inputs["id"],
        "fit": tunnel.fit_to_dict(fit),
        "offset": [float(v) for v in offset],
        "plan": {
            **plan,
            "ranges": first["ranges"],
            "has_color": info.has_color,
            "has_confidence": info.has_confidence,
            "has_intensity": info.has_intensity,
            "export_format": params["export_format"],
            "fit_s": fit_s,
        },
        "timings": {"sample_s": sample_s, "fit_s": fit_s},
    }


def _store_job(session: Session, outputs: dict[str, Any], ctx: jobs.JobContext) -> dict[str, Any]:
    if "plan" not in outputs:
        return _store(session, outputs)
    return _store_tiled(session, outputs, getattr(ctx, "queue", None), ctx)


def _add_fit(session: Session, pc: PointCloud, outputs: dict[str, Any]) -> CylinderFit:
    """The fit row of a processed cloud, and the cloud's offset and used count (both the
    in-memory and the tiled pipeline store them alike)."""
    summary = outputs["summary"]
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
    return row


def _store_tiled(
    session: Session, outputs: dict[str, Any], queue: Any | None, ctx: jobs.JobContext
) -> dict[str, Any]:
    """The plan and the fit; one job per point range (any worker takes them; the last one
    done queues the tiles, the last tile the merge). Without a queue (scripts, tests that run
    one job) the ranges, the tiles and the merge run here, in turn."""
    pc = get_point_cloud(session, outputs["id"])
    plan = outputs["plan"]
    pc.timings = outputs["timings"]
    pc.ranges_total = len(plan["ranges"])
    pc.ranges_done = 0
    pc.tiles_total = plan["n_tiles"]
    pc.tiles_done = 0
    pc.status = "tiling"
    pc.error = None
    pc.defects = None
    pc.unrolled = None
    pc.export_key = None
    pc.offset_x, pc.offset_y, pc.offset_z = outputs["offset"]
    session.flush()
    range_jobs: list[int] = []
    if queue is not None:
        for r in range(len(plan["ranges"])):
            job = jobs.submit(session, queue, RANGE_KIND, {"point_cloud_id": pc.id, "range": r})
            range_jobs.append(job.id)
    pc.tiling = {
        "plan": plan,
        "fit": outputs["fit"],
        "offset": outputs["offset"],
        "range_jobs": range_jobs,
        "tile_jobs": [],
        "merge_job": None,
    }
    session.flush()
    if queue is None:
        for r in range(len(plan["ranges"])):
            _range_store(
                session, _range_compute(_range_prepare(session, pc.id, r), ctx.storage), None
            )
        for t in range(plan["n_tiles"]):
            tile_out = _tile_compute(_tile_prepare(session, pc.id, t), ctx.storage)
            _tile_store(session, tile_out, None)
        _merge_store(session, _merge_compute(_merge_prepare(session, pc.id), ctx.storage), ctx)
    return {"point_cloud_id": pc.id, "ranges": len(plan["ranges"]), "tiles": plan["n_tiles"]}


def _tiling(session: Session, point_cloud_id: int) -> tuple[PointCloud, dict[str, Any]]:
    pc = get_point_cloud(session, point_cloud_id)
    if not pc.tiling:
        raise NotFound(f"point cloud {pc.id} has no tiles")
    return pc, pc.tiling


def _range_prepare(session: Session, point_cloud_id: int, index: int) -> dict[str, Any]:
    pc, tiling = _tiling(session, point_cloud_id)
    if not 0 <= index < len(tiling["plan"]["ranges"]):
        raise NotFound(f"point cloud {pc.id} has no range {index}")
    return {
        "id": pc.id,
        "range": int(index),
        "source_key": pc.source_key,
        "params": check_params(pc.params or {}),
        "plan": tiling["plan"],
        "fit": tiling["fit"],
        "offset": tiling["offset"],
    }


def _range_compute(inputs: dict[str, Any], storage: Any) -> dict[str, Any]:
    """One point range's per-point work (chainage, angle, deviation, the fit's statistics, its
    part of the export and its lining points' tile records), stored under `ranges/`,
    `export-parts/` and `tiles/<tile>/<range>.bin`; a retried range overwrites them."""
    from services.inspection import streaming

    plan, r = inputs["plan"], inputs["range"]
    prefix = f"pointclouds/{inputs['id']}"
    ext = plan["export_format"]
    fit = tunnel.fit_from_dict(inputs["fit"])
    with (
        tempfile.TemporaryDirectory(prefix="range-") as tmp,
        _local_copy(storage, inputs["source_key"]) as path,
    ):
        part = Path(tmp) / f"export.{ext}"
        result = streaming.coordinate_range(
            point_io.open_chunks(path),
            fit,
            np.asarray(inputs["offset"], np.float64),
            plan,
            inputs["params"],
            plan["ranges"][r],
            r,
            Path(tmp) / "tiles",
            part,
            compress=ext == "laz",
        )
        for t, count in enumerate(result["tile_points"]):
            if count:
                tile_path = streaming.tile_file(Path(tmp) / "tiles", t, r)
                storage.put_file(f"{prefix}/tiles/{t}/{r}.bin", tile_path)
                tile_path.unlink()
        storage.put_file(f"{prefix}/export-parts/{r}.{ext}", part)
    result.pop("rss_mb", None)
    storage.put(f"{prefix}/ranges/{r}.json", json.dumps(result).encode())
    return {
        "id": inputs["id"],
        "range": r,
        "n_points": result["n_points"],
        "worker_pid": os.getpid(),  # which worker took the range (the scale-out test reads it)
    }


def _range_store(session: Session, outputs: dict[str, Any], queue: Any | None) -> dict[str, Any]:
    """One more range done: an atomic increment (two workers finishing at once both count);
    the one that completes the set queues the tiles."""
    from sqlalchemy import update

    session.execute(
        update(PointCloud)
        .where(PointCloud.id == outputs["id"])
        .values(ranges_done=PointCloud.ranges_done + 1)
        .execution_options(synchronize_session=False)
    )
    pc = get_point_cloud(session, outputs["id"])
    session.refresh(pc, ["ranges_done", "ranges_total", "tiling"])
    if queue is not None and pc.ranges_done == pc.ranges_total:
        tiling = pc.tiling or {}
        ids = [
            jobs.submit(session, queue, TILE_KIND, {"point_cloud_id": pc.id, "tile": t}).id
            for t in range(int(tiling["plan"]["n_tiles"]))
        ]
        pc.tiling = {**tiling, "tile_jobs": ids}
        session.flush()
    return {**outputs, "ranges_done": pc.ranges_done, "ranges_total": pc.ranges_total}


def _range_results(storage: Any, point_cloud_id: int, n_ranges: int) -> list[dict[str, Any]]:
    prefix = f"pointclouds/{point_cloud_id}/ranges"
    return [json.loads(storage.get(f"{prefix}/{r}.json")) for r in range(n_ranges)]


def _tile_prepare(session: Session, point_cloud_id: int, tile: int) -> dict[str, Any]:
    pc, tiling = _tiling(session, point_cloud_id)
    if pc.ranges_done != pc.ranges_total:
        raise InvalidInput(f"point cloud {pc.id} has ranges left to do", field="ranges")
    return {"id": pc.id, "tile": int(tile), "plan": tiling["plan"]}


def _tile_compute(inputs: dict[str, Any], storage: Any) -> dict[str, Any]:
    """One chainage tile's grid block from the records its ranges wrote (in range order)."""
    from contextlib import ExitStack

    from services.inspection import streaming

    plan, t = inputs["plan"], inputs["tile"]
    prefix = f"pointclouds/{inputs['id']}"
    ranges = _range_results(storage, inputs["id"], len(plan["ranges"]))
    with ExitStack() as stack:
        paths = [
            stack.enter_context(_local_copy(storage, f"{prefix}/tiles/{t}/{r['range']}.bin"))
            for r in sorted(ranges, key=lambda r: r["range"])
            if r["tile_points"][t]
        ]
        result = streaming.reduce_tile(paths, plan, t, has_color=bool(plan["has_color"]))
    with tempfile.TemporaryDirectory(prefix="tile-") as tmp:
        out = Path(tmp) / "result.npz"
        streaming.save_tile_result(result, out)
        storage.put_file(f"{prefix}/tiles/{t}.npz", out)
    return {
        "id": inputs["id"],
        "tile": t,
        "n_points": result["n_points"],
        "worker_pid": os.getpid(),  # which worker took the tile (the scale-out test reads it)
    }


def _tile_store(session: Session, outputs: dict[str, Any], queue: Any | None) -> dict[str, Any]:
    """One more tile done: an atomic increment (two workers finishing at once both count);
    the one that completes the set queues the merge."""
    from sqlalchemy import update

    session.execute(
        update(PointCloud)
        .where(PointCloud.id == outputs["id"])
        .values(tiles_done=PointCloud.tiles_done + 1)
        .execution_options(synchronize_session=False)
    )
    pc = get_point_cloud(session, outputs["id"])
    session.refresh(pc, ["tiles_done", "tiles_total", "tiling"])
    if queue is not None and pc.tiles_done == pc.tiles_total:
        job = jobs.submit(session, queue, MERGE_KIND, {"point_cloud_id": pc.id})
        pc.tiling = {**(pc.tiling or {}), "merge_job": job.id}
        session.flush()
    return {**outputs, "tiles_done": pc.tiles_done, "tiles_total": pc.tiles_total}


def _merge_prepare(session: Session, point_cloud_id: int) -> dict[str, Any]:
    pc, tiling = _tiling(session, point_cloud_id)
    if pc.tiles_done != pc.tiles_total or pc.ranges_done != pc.ranges_total:
        raise InvalidInput(f"point cloud {pc.id} has tiles left to do", field="tiles")
    return {"id": pc.id, "plan": tiling["plan"], "fit": tiling["fit"], "offset": tiling["offset"]}


def _merge_compute(inputs: dict[str, Any], storage: Any) -> dict[str, Any]:
    """The grid and the defects from the tiles, the fit's statistics from the ranges, the
    export parts joined into one file."""
    from contextlib import ExitStack

    from services.inspection import streaming

    plan = inputs["plan"]
    prefix = f"pointclouds/{inputs['id']}"
    t0 = time.perf_counter()
    ranges = _range_results(storage, inputs["id"], len(plan["ranges"]))
    fit = tunnel.fit_from_dict(inputs["fit"])
    summary = tunnel.fit_summary(
        fit, np.asarray(inputs["offset"]), stats=streaming.sum_stats(ranges)
    )
    summary["elapsed_ms"] = float(plan.get("fit_s", 0.0)) * 1000
    results = []
    for t in range(plan["n_tiles"]):
        with _local_copy(storage, f"{prefix}/tiles/{t}.npz") as path:
            results.append(streaming.load_tile_result(path))
    grid, defects = streaming.merge_tiles(plan, results, has_color=bool(plan["has_color"]))
    defects = unroll.drop_small(defects, plan.get("min_defect_area_m2"))
    del results
    tolerance = float(plan["tolerance_mm"])
    layers = {}
    for layer in LAYERS:
        if layer == "rgb" and grid.rgb is None:
            continue
        key = f"{prefix}/unrolled-{layer}.png"
        storage.put(key, unroll.render_png(grid, layer, tolerance_mm=tolerance))
        layers[layer] = key
    ext = plan["export_format"]
    with ExitStack() as stack, tempfile.TemporaryDirectory(prefix="export-") as tmp:
        parts = [
            stack.enter_context(_local_copy(storage, f"{prefix}/export-parts/{r}.{ext}"))
            for r in range(len(plan["ranges"]))
        ]
        out = Path(tmp) / f"export.{ext}"
        point_io.join_las([Path(q) for q in parts], out)
        storage.put_file(f"{prefix}/export.{ext}", out)
    return {
        "id": inputs["id"],
        "summary": summary,
        "offset": inputs["offset"],
        "n_used": int(summary["n_points"]),
        "defects": defects,
        "unrolled": {**grid.meta(), "layers": layers, "tolerance_mm": tolerance},
        "export_key": f"{prefix}/export.{ext}",
        "merge_s": time.perf_counter() - t0,
    }


def _merge_store(session: Session, outputs: dict[str, Any], ctx: Any) -> dict[str, Any]:
    pc = get_point_cloud(session, outputs["id"])
    row = _add_fit(session, pc, outputs)
    pc.defects = outputs["defects"]
    pc.unrolled = outputs["unrolled"]
    pc.export_key = outputs["export_key"]
    pc.timings = {**(pc.timings or {}), "merge_s": outputs["merge_s"]}
    pc.status = "done"
    pc.error = None
    pc.processed_at = dt.datetime.now(dt.UTC)
    session.flush()
    storage = ctx.storage
    plan = (pc.tiling or {}).get("plan") or {}
    n_tiles, n_ranges = int(pc.tiles_total or 0), int(pc.ranges_total or 0)
    ext = plan.get("export_format", "las")
    prefix = f"pointclouds/{pc.id}"

    def cleanup() -> None:
        for t in range(n_tiles):
            storage.delete(f"{prefix}/tiles/{t}.npz")
            for r in range(n_ranges):
                storage.delete(f"{prefix}/tiles/{t}/{r}.bin")
        for r in range(n_ranges):
            storage.delete(f"{prefix}/ranges/{r}.json")
            storage.delete(f"{prefix}/export-parts/{r}.{ext}")

    uow.after_commit(session, cleanup)
    return {"point_cloud_id": pc.id, "fit_id": row.id, "n_defects": len(outputs["defects"])}


def _store(session: Session, outputs: dict[str, Any]) -> dict[str, Any]:
    """The fit row and the cloud's results in one short transaction."""
    pc = get_point_cloud(session, outputs["id"])
    timings = outputs["timings"]
    row = _add_fit(session, pc, outputs)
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
        store=_store_job,
    ),
)
jobs.staged(
    RANGE_KIND,
    jobs.Stages(
        prepare=lambda session, payload, ctx: _range_prepare(
            session, int(payload["point_cloud_id"]), int(payload["range"])
        ),
        compute=lambda inputs, ctx: _range_compute(inputs, ctx.storage),
        store=lambda session, outputs, ctx: _range_store(session, outputs, ctx.queue),
    ),
)
jobs.staged(
    TILE_KIND,
    jobs.Stages(
        prepare=lambda session, payload, ctx: _tile_prepare(
            session, int(payload["point_cloud_id"]), int(payload["tile"])
        ),
        compute=lambda inputs, ctx: _tile_compute(inputs, ctx.storage),
        store=lambda session, outputs, ctx: _tile_store(session, outputs, ctx.queue),
    ),
)
jobs.staged(
    MERGE_KIND,
    jobs.Stages(
        prepare=lambda session, payload, ctx: _merge_prepare(
            session, int(payload["point_cloud_id"])
        ),
        compute=lambda inputs, ctx: _merge_compute(inputs, ctx.storage),
        store=_merge_store,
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
    if pc.status == "tiling":
        ids = list((pc.tiling or {}).get("range_jobs") or [])
        ids += list((pc.tiling or {}).get("tile_jobs") or [])
        if (pc.tiling or {}).get("merge_job"):
            ids.append(pc.tiling["merge_job"])
        for job in session.scalars(select(Job).where(Job.id.in_(ids))) if ids else []:
            if job.status == "failed":
                return "failed", job.error
        return "processing", None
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
        "export_url": (
            f"{base}/export.{(pc.export_key or 'export.las').rsplit('.', 1)[-1]}"
            if status == "done"
            else None
        ),
        "timings": pc.timings,
        "scans": pc.scans,
        "tiles": (
            {"total": pc.tiles_total, "done": pc.tiles_done} if pc.tiles_total is not None else None
        ),
        "ranges": (
            {"total": pc.ranges_total, "done": pc.ranges_done}
            if pc.ranges_total is not None
            else None
        ),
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


def export_key(session: Session, point_cloud_id: int, fmt: str | None = None) -> str:
    """The export's storage key; `fmt` (las|laz) must be the format it was written in."""
    pc = _done(session, point_cloud_id)
    if not pc.export_key:
        raise NotFound(f"point cloud {pc.id} has no export")
    have = pc.export_key.rsplit(".", 1)[-1]
    if fmt is not None and fmt != have:
        raise NotFound(
            f"point cloud {pc.id}'s export is {have.upper()}: "
            f"/api/v1/point-clouds/{pc.id}/export.{have}"
        )
    return pc.export_key
