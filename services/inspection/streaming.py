"""Tunnel clouds of any size in bounded memory, split into point ranges and chainage tiles
(issue 17).

Paper 000's tunnel cloud has 402 M points; the in-memory path (point_clouds._compute) holds
every point and its coordinates at once. This path never holds more than one chunk of the
cloud (point_io.CHUNK_POINTS) per process plus fixed-size state, and its per-point work is
cut into **point ranges** (RANGE_POINTS consecutive points of the file; LAS/LAZ seek to them,
LAZ through its chunk table; an E57 file is one range) that separate processes or separate
jobs on the queue do side by side:

1. **sample** — per range, the points that pass `min_confidence` and a uniform reservoir
   sample of them (Vitter's Algorithm R, vectorised per chunk) with the range's share of
   SAMPLE_POINTS slots: together a proportionally stratified sample of the cloud. A LAZ file
   decompresses only its coordinates and extra bytes here (lazrs' selective decompression);
2. **fit** — `tunnel.fit_tunnel` on the sample (PCA → MLESAC → Tukey IRLS → LM, or chained
   segments), and the grid's cell size from the sample's share of lining points
   (`unroll.grid_geometry`);
3. **ranges** — per range: chainage, angle and deviation (`tunnel.coordinates`), the fit's
   per-segment inlier statistics (summed), the range's part of the LAS/LAZ export, and each
   lining point's cell, written to the file of its **chainage tile** (`cells_per_tile` grid
   columns; a cell never straddles two tiles), one file per (tile, range);
4. **tiles** — each tile alone: its ranges' files, the cells' medians, colours and counts,
   and for the cells beyond the tolerance the sums the defect regions need (`reduce_tile`);
5. **merge** — the tiles' grid blocks side by side, connected regions labelled on the whole
   grid (so a spall across a tile border is one defect), each region's description from its
   cells' sums (`merge_tiles`), the PNGs, and the export parts joined in range order
   (`point_io.join_las`: the same file one writer would have written).

The ranges, their seeds and the tiles depend on the cloud and the parameters only, never on
how many processes or workers share them, so one process, a pool and N queue workers give the
same numbers. The cell medians, counts and colours equal the in-memory `unroll.build_grid` on
the same grid geometry; the defect descriptions equal `unroll.find_defects` up to float
summation order. Only the geometry's cell size comes from the sample (the share of points
within `max_deviation_mm`), so it can differ from the in-memory one by a fraction of a
percent.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from services.errors import InvalidInput
from services.inspection import point_io, tunnel, unroll

SAMPLE_POINTS = 2_000_000
# points a process of the streamed pipeline holds at once (5 LAZ chunks): its chunk's arrays
# (~250 bytes a point with the LAZ records in and out) stay near 60 MB (issue 17: 10 M points
# in ≤ 1 GB for the main process and 2 workers together)
STREAM_CHUNK_POINTS = 250_000
# the sample pass reads every point of clouds up to SAMPLE_READ × the sample; of bigger LAS,
# LAZ and PLY clouds, every s-th block of LAZ_CHUNK_POINTS points (at least SAMPLE_READ × the
# sample), so its cost stops growing with the cloud; the counts are then estimates and the
# coordinate pass counts every point exactly
SAMPLE_READ = 10
RANGE_POINTS = 8_000_000  # points per range (a multiple of point_io.LAZ_CHUNK_POINTS)
TILE_LENGTH_M = 25.0
TILE_POINTS = 4_000_000  # at most this many points (about) per tile: its memory is bounded
TILE_DTYPE = np.dtype(
    [
        ("ci", "<i4"),  # grid column (chainage cell)
        ("ai", "<i2"),  # grid row (angle cell)
        ("ch", "<f4"),  # chainage, metres
        ("ang", "<f4"),  # angle, degrees
        ("dev", "<f4"),  # deviation, mm
        ("rgb", "u1", (3,)),
    ]
)
_EXTRA = {"deviation_mm": np.float32, "chainage_m": np.float64, "angle_deg": np.float32}


def _cpu() -> float:
    return time.process_time()


@dataclass
class Reservoir:
    """A uniform sample of `k` points of a stream (Algorithm R: the i-th point replaces a
    random slot with probability k/i), vectorised over a chunk."""

    k: int
    rng: np.random.Generator
    seen: int = 0
    data: np.ndarray = field(default_factory=lambda: np.empty((0, 3), np.float32))

    def __post_init__(self) -> None:
        self.data = np.empty((self.k, 3), np.float32)

    def add(self, x: np.ndarray) -> None:
        m = len(x)
        if m == 0:
            return
        fill = max(0, min(self.k - self.seen, m))
        if fill:
            self.data[self.seen : self.seen + fill] = x[:fill]
        rest = x[fill:]
        if len(rest):
            i = self.seen + fill + np.arange(len(rest), dtype=np.int64)  # 0-based positions
            j = (self.rng.random(len(rest)) * (i + 1)).astype(np.int64)
            hit = j < self.k
            self.data[j[hit]] = rest[hit]
        self.seen += m

    def sample(self) -> np.ndarray:
        return self.data[: min(self.k, self.seen)]


@dataclass
class Timer:
    """Wall and CPU seconds and points per stage (the bench's table)."""

    stages: dict[str, dict[str, float]] = field(default_factory=dict)

    def add(self, name: str, wall: float, cpu: float, points: int) -> None:
        self.stages[name] = {"wall_s": wall, "cpu_s": cpu, "points": points}


def _use_mask(
    chunk: point_io.Chunk | point_io.RawChunk, min_confidence: float | None
) -> np.ndarray | None:
    if min_confidence is None or chunk.confidence is None:
        return None
    return chunk.confidence >= float(min_confidence)  # paper 000: threshold c


def plan_ranges(source: point_io.ChunkSource, range_points: int = RANGE_POINTS) -> list:
    """The point ranges [start, stop) of a cloud: whole LAZ chunks each (so the export's
    parts join as they are); an E57 file is one range (its scans cannot seek)."""
    n = source.info.n_points
    if not source.seekable:
        return [[0, n]]
    z = point_io.LAZ_CHUNK_POINTS
    step = max(z, -(-int(range_points) // z) * z)
    return [[a, min(a + step, n)] for a in range(0, n, step)]


def cloud_offset(source: point_io.ChunkSource) -> np.ndarray:
    """The local frame's offset: the LAS header's, or the floor of the first chunk's minimum."""
    if source.header_offset is not None:
        return np.asarray(source.header_offset, np.float64)
    for chunk in source.chunks():
        if len(chunk):
            return point_io.local_offset(None, chunk.xyz)
    raise InvalidInput("the file holds no valid points", field="file")


def sample_slots(ranges: list, n_points: int, sample_points: int) -> list[int]:
    """Each range's share of the sample's slots (proportional; the remainder to the first)."""
    sizes = [b - a for a, b in ranges]
    if len(ranges) == 1:
        return [sample_points]
    slots = [sample_points * m // max(n_points, 1) for m in sizes]
    for i in range(sample_points - sum(slots)):
        slots[i % len(slots)] += 1
    return slots


def sample_range(
    source: point_io.ChunkSource,
    params: dict[str, Any],
    offset: np.ndarray,
    rng_range: list,
    index: int,
    slots: int,
    stride: int = 1,
) -> dict[str, Any]:
    """Pass 1 over one range (every `stride`-th block of LAZ_CHUNK_POINTS points of it): the
    points read, those that pass `min_confidence`, and a reservoir sample of `slots` of them
    (local float32), seeded by (seed, range)."""
    rng = np.random.default_rng([int(params["seed"]), index])
    res = Reservoir(slots, rng)
    n = n_use = 0
    start, stop = rng_range
    need_conf = params["min_confidence"] is not None
    blocks = [(start, stop)]
    if stride > 1:
        z = point_io.LAZ_CHUNK_POINTS
        blocks = [(a, min(a + z, stop)) for a in range(start, stop, z * stride)]
    if source.info.format in ("las", "laz"):
        # the stored records: no (m, 3) float64 array, the same float32 local values
        chunks: Any = source.raw_chunks(blocks, coordinates_only=True)
    elif stride > 1:
        chunks = source.blocks(blocks, coordinates_only=True)
    else:
        chunks = source.chunks(start, stop, coordinates_only=True)
    for chunk in chunks:
        if isinstance(chunk, point_io.RawChunk):
            local = chunk.local_float32(offset)
        else:
            local = (chunk.xyz - offset).astype(np.float32)
        use = _use_mask(chunk, params["min_confidence"]) if need_conf else None
        res.add(local if use is None else local[use])
        n += len(chunk)
        n_use += len(chunk) if use is None else int(np.count_nonzero(use))
    return {"n_points": n, "n_used": n_use, "sample": res.sample(), "rss_mb": peak_rss_mb()}


def sample_pass(
    source: point_io.ChunkSource,
    params: dict[str, Any],
    *,
    sample_points: int = SAMPLE_POINTS,
    range_points: int = RANGE_POINTS,
    map_fn: Callable[..., list] | None = None,
) -> dict[str, Any]:
    """Pass 1: the offset, the ranges, the counts and the stratified reservoir sample.
    `map_fn(function, argument tuples)` runs the ranges (a pool's starmap; default: here, in
    turn — the same result)."""
    offset = cloud_offset(source)
    ranges = plan_ranges(source, int(params.get("range_points") or range_points))
    total = source.info.n_points
    stride = max(1, total // (SAMPLE_READ * sample_points)) if source.seekable else 1
    slots = sample_slots(ranges, total, sample_points)
    args = [(source, params, offset, r, i, slots[i], stride) for i, r in enumerate(ranges)]
    parts = (map_fn or _starmap)(sample_range, args)
    n = sum(p["n_points"] for p in parts)
    if n == 0:
        raise InvalidInput("the file holds no valid points", field="file")
    n_used = sum(p["n_used"] for p in parts)
    if stride > 1:  # estimates from the blocks read (the header's count is exact)
        n_used = round(n_used * total / n)
        n = total
    return {
        "offset": offset,
        "ranges": ranges,
        "stride": stride,
        "n_points": n,
        "n_used": n_used,
        "sample": np.concatenate([p["sample"] for p in parts]),
        "rss_mb": max(p["rss_mb"] for p in parts),
    }


def _starmap(fn: Callable[..., Any], args: list[tuple]) -> list:
    return [fn(*a) for a in args]


def plan_grid(
    fit: tunnel.TunnelFit, sample: np.ndarray, n_used: int, offset: np.ndarray, params: dict
) -> dict[str, Any]:
    """The grid geometry and the tiling, from the fit and the sample (JSON-able)."""
    coords = tunnel.coordinates(sample, fit)
    summary = tunnel.fit_summary(fit, offset, coords)
    max_dev = float(params["max_deviation_mm"])
    share = float(np.count_nonzero(np.abs(coords.deviation_mm) < max_dev)) / max(len(sample), 1)
    n_grid = int(round(share * n_used))
    cell, cell_deg, n_along, n_around = unroll.grid_geometry(
        n_grid, summary["radius"], summary["length_m"], params["cell_m"]
    )
    tile_m = float(params.get("tile_length_m") or TILE_LENGTH_M)
    per_column = max(n_grid, 1) / n_along
    cells_per_tile = max(1, min(n_along, int(round(tile_m / cell)), int(TILE_POINTS / per_column)))
    n_tiles = math.ceil(n_along / cells_per_tile)
    return {
        "cell_m": cell,
        "cell_deg": cell_deg,
        "n_along": n_along,
        "n_around": n_around,
        "cells_per_tile": cells_per_tile,
        "n_tiles": n_tiles,
        "radius_m": summary["radius"],
        "length_m": summary["length_m"],
        "max_deviation_mm": max_dev,
        "tolerance_mm": float(params["tolerance_mm"]),
        "min_defect_area_m2": params.get("min_defect_area_m2"),
    }


def tile_file(tile_dir: Path, tile: int, rng_index: int) -> Path:
    return tile_dir / f"{tile}-{rng_index}.bin"


@dataclass
class _Block:
    """One chunk of a range as the range pass uses it: the local coordinates as float64
    columns (of the float32 local values, as every path computes them), the export's integer
    coordinates when the source's can be carried over, colour, confidence, intensity."""

    cols: list[np.ndarray]
    xyz_int: tuple[np.ndarray, np.ndarray, np.ndarray] | None
    colors: np.ndarray | None  # (m, 3) uint8
    rgb16: tuple[np.ndarray, np.ndarray, np.ndarray] | None  # the export's 16-bit channels
    confidence: np.ndarray | None
    intensity: np.ndarray | None


def _shift_units(
    source_scales: np.ndarray, source_offsets: np.ndarray, offset: np.ndarray, scale: float
) -> np.ndarray | None:
    """The export's X − the source's X, when that is one integer per axis (same scale, the
    offsets whole steps apart): the export then carries the source's integers over, exactly
    the numbers rint(local / scale) gives while |local| < 1 km (float32 keeps < 0.31 of a
    0.1 mm step there) and exact beyond; else None (rint of the local values)."""
    if not np.allclose(source_scales, scale, rtol=1e-12, atol=0):
        return None
    steps = (source_offsets - offset) / scale
    if not np.allclose(steps, np.rint(steps), rtol=0, atol=1e-6) or np.any(np.abs(steps) > 2**30):
        return None
    return np.rint(steps).astype(np.int64)


def _blocks(
    source: point_io.ChunkSource,
    start: int,
    stop: int,
    offset: np.ndarray,
    scale: float,
    chunk_points: int,
) -> Any:
    """The range's chunks as `_Block`s: LAS/LAZ straight from their stored records (no
    (m, 3) float64 array, the integers carried over), other formats from `Chunk`s."""
    if source.info.format in ("las", "laz"):
        raw_source = point_io.ChunkSource(
            source.path, source.info, source.header_offset, min(chunk_points, source.chunk_points)
        )
        shift = None
        for raw in raw_source.raw_chunks([(start, stop)]):
            if shift is None:
                shift = _shift_units(raw.scales, raw.offsets, offset, scale)
                shift = False if shift is None else shift
            cols = raw.local_columns(offset)
            if shift is not False:
                xyz_int = tuple(
                    (c + np.int32(d)) if d else c
                    for c, d in zip((raw.X, raw.Y, raw.Z), shift, strict=True)
                )
            else:
                xyz_int = tuple(np.rint(c / scale).astype(np.int32) for c in cols)
            colors = raw.colors()
            rgb16 = None
            if colors is not None:
                rgb16 = tuple(colors[:, j].astype(np.uint16) * np.uint16(257) for j in range(3))
            yield _Block(cols, xyz_int, colors, rgb16, raw.confidence, raw.intensity)
        return
    for chunk in source.chunks(start, stop):
        local = (chunk.xyz - offset).astype(np.float32)
        cols = [local[:, j].astype(np.float64) for j in range(3)]
        xyz_int = tuple(np.rint(c / scale).astype(np.int32) for c in cols)
        yield _Block(cols, xyz_int, chunk.colors, None, chunk.confidence, chunk.intensity)


def _range_stats(
    fit: tunnel.TunnelFit, coords: tunnel.Coordinates, use: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`tunnel.segment_stats` of the points in `use` (all when None), without copying them
    out first."""
    if use is None:
        return tunnel.segment_stats(fit, coords)
    k = len(fit.segments)
    if k > 1:
        return tunnel.segment_stats(fit, _subset(coords, use))
    thr = fit.segments[0].fit.inlier_threshold * 1000
    dev = coords.deviation_mm
    inl = (np.abs(dev) < thr) & use
    d = dev[inl].astype(np.float64)
    return (
        np.array([np.count_nonzero(use)], np.int64),
        np.array([np.count_nonzero(inl)], np.int64),
        np.array([float(np.dot(d, d))]),
    )


def coordinate_range(
    source: point_io.ChunkSource,
    fit: tunnel.TunnelFit,
    offset: np.ndarray,
    plan: dict[str, Any],
    params: dict[str, Any],
    rng_range: list,
    index: int,
    tile_dir: Path,
    export_path: Path | None,
    *,
    compress: bool = False,
    chunk_points: int = STREAM_CHUNK_POINTS,
) -> dict[str, Any]:
    """Pass 2 over one range, chunk by chunk (at most `chunk_points` points): coordinates;
    the fit's statistics; the range's export part; its lining points' records in
    `tile_file(tile_dir, t, index)` (TILE_DTYPE), for the tiles it has points in. Returns
    the statistics and the points per tile."""
    tile_dir.mkdir(parents=True, exist_ok=True)
    k = len(fit.segments)
    n_seg = np.zeros(k, np.int64)
    n_in = np.zeros(k, np.int64)
    sq = np.zeros(k)
    cell, cell_deg = plan["cell_m"], plan["cell_deg"]
    n_along, n_around, cpt = plan["n_along"], plan["n_around"], plan["cells_per_tile"]
    n_tiles = plan["n_tiles"]
    tile_type = np.int16 if n_tiles < 2**15 else np.int32  # int16 sorts by radix: O(n)
    max_dev = plan["max_deviation_mm"]
    min_conf = params["min_confidence"]
    files: dict[int, Any] = {}
    counts = np.zeros(n_tiles, np.int64)
    writer = None
    has_color = source.info.has_color
    scale = 0.0001
    start, stop = rng_range
    n = 0
    try:
        if export_path is not None:
            writer = point_io.LasWriter(
                export_path,
                offset,
                colors=has_color,
                confidence=source.info.has_confidence,
                intensity=source.info.has_intensity,
                extra=_EXTRA,
                compress=compress,
                scale=scale,
                parallel=False,  # the ranges keep the cores busy
            )
        for blk in _blocks(source, start, stop, offset, scale, chunk_points):
            m = len(blk.cols[0])
            n += m
            coords = tunnel.coordinates_of_columns(blk.cols, fit)
            blk.cols = []  # the columns are done with: free them before the record is built
            use = None
            if min_conf is not None and blk.confidence is not None:
                use = blk.confidence >= float(min_conf)  # paper 000: threshold c
            a, b, c = _range_stats(fit, coords, use)
            n_seg += a
            n_in += b
            sq += c
            if writer is not None:
                writer.write(
                    xyz_int=blk.xyz_int,
                    colors=blk.colors if blk.rgb16 is None else None,
                    rgb16=blk.rgb16,
                    confidence=blk.confidence,
                    intensity=blk.intensity,
                    extra={
                        "deviation_mm": coords.deviation_mm,
                        "chainage_m": coords.chainage,
                        "angle_deg": coords.angle_deg,
                    },
                )
            blk.xyz_int = blk.rgb16 = None
            # the same cells as unroll.build_grid
            keep = np.abs(coords.deviation_mm) < max_dev
            if use is not None:
                keep &= use
            ci = np.floor(coords.chainage / cell).astype(np.int64)
            keep &= (ci >= 0) & (ci < n_along)
            pick = np.flatnonzero(keep)
            ci = ci[pick]
            tile = (ci // cpt).astype(tile_type)
            order = np.argsort(tile, kind="stable")
            sel = pick[order]
            tile = tile[order]
            rec = np.empty(len(sel), TILE_DTYPE)
            rec["ci"] = ci[order]
            ang = coords.angle_deg[sel]
            rec["ai"] = np.floor(ang / cell_deg).astype(np.int64) % n_around
            rec["ch"] = coords.chainage[sel]
            rec["ang"] = ang
            rec["dev"] = coords.deviation_mm[sel]
            if has_color and blk.colors is not None:
                rec["rgb"] = blk.colors[sel]
            else:
                rec["rgb"] = 0
            bounds = np.searchsorted(tile, np.arange(n_tiles + 1))
            for t in np.flatnonzero(np.diff(bounds)):
                f = files.get(int(t))
                if f is None:
                    f = files[int(t)] = open(tile_file(tile_dir, int(t), index), "wb")  # noqa: SIM115
                f.write(rec[bounds[t] : bounds[t + 1]].tobytes())
                counts[t] += bounds[t + 1] - bounds[t]
    finally:
        for f in files.values():
            f.close()
        if writer is not None:
            writer.close()
    return {
        "range": index,
        "n_points": n,
        "stats": [n_seg.tolist(), n_in.tolist(), sq.tolist()],
        "tile_points": counts.tolist(),
        "rss_mb": peak_rss_mb(),
    }


def sum_stats(results: list[dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The fit's per-segment statistics of the whole cloud from its ranges' (in range order)."""
    ordered = sorted(results, key=lambda r: r["range"])
    n_seg = np.sum([np.asarray(r["stats"][0], np.int64) for r in ordered], axis=0)
    n_in = np.sum([np.asarray(r["stats"][1], np.int64) for r in ordered], axis=0)
    sq = np.zeros(len(ordered[0]["stats"][2]))
    for r in ordered:
        sq += np.asarray(r["stats"][2], np.float64)
    return n_seg, n_in, sq


def _subset(coords: tunnel.Coordinates, use: np.ndarray) -> tunnel.Coordinates:
    return tunnel.Coordinates(
        coords.chainage[use], coords.angle_deg[use], coords.deviation_mm[use], coords.segment[use]
    )


def reduce_tile(
    paths: Path | list[Path], plan: dict[str, Any], tile: int, *, has_color: bool
) -> dict:
    """One tile's grid block (medians, counts, colours) from its records (the files of its
    ranges, in range order) and, for its cells beyond the tolerance, the sums of their
    beyond-tolerance points (count, chainage sum/min/max, sin and cos sums and min/max of the
    angle), as `unroll.find_defects` describes a region."""
    n_along, n_around, cpt = plan["n_along"], plan["n_around"], plan["cells_per_tile"]
    c0 = tile * cpt
    width = min(cpt, n_along - c0)
    max_dev, tol = plan["max_deviation_mm"], plan["tolerance_mm"]
    files = [paths] if isinstance(paths, (str, Path)) else list(paths)
    parts = [np.fromfile(p, dtype=TILE_DTYPE) for p in files]
    rec = np.concatenate(parts) if len(parts) != 1 else parts[0]
    del parts
    key = rec["ai"].astype(np.int64) * width + (rec["ci"].astype(np.int64) - c0)
    n_cells = width * n_around
    dev = np.clip(rec["dev"].astype(np.float64), -max_dev, max_dev)
    count = np.bincount(key, minlength=n_cells)
    # the median per cell from one sort, exactly as unroll.build_grid
    to_mm = 2 * max_dev * (1 + 1e-9)
    composite = np.sort(key + (dev + max_dev) / to_mm)
    starts = np.concatenate([[0], np.cumsum(count)[:-1]])
    has = count > 0
    lo = starts + (count - 1) // 2
    hi = starts + count // 2
    med = np.full(n_cells, np.nan)
    frac = composite - np.floor(composite)
    med[has] = (0.5 * (frac[lo[has]] + frac[hi[has]])) * to_mm - max_dev
    del composite, frac
    rgb = None
    if has_color:
        rgb = np.zeros((n_cells, 3), np.uint8)
        for j in range(3):
            s = np.bincount(key, weights=rec["rgb"][:, j].astype(np.float64), minlength=n_cells)
            rgb[has, j] = np.clip(np.rint(s[has] / count[has]), 0, 255).astype(np.uint8)
        rgb = rgb.reshape(n_around, width, 3)
    med32 = med.astype(np.float32)
    sign_cell = np.where(med32 > tol, 1, np.where(med32 < -tol, -1, 0)).astype(np.int8)
    raw = rec["dev"]
    beyond = (sign_cell[key] * raw) > tol
    bkey = key[beyond]
    ch = rec["ch"][beyond].astype(np.float64)
    ang = np.radians(rec["ang"][beyond].astype(np.float64))
    cells, inv = np.unique(bkey, return_inverse=True)
    m = len(cells)
    ch_min = np.full(m, np.inf)
    ch_max = np.full(m, -np.inf)
    a_min = np.full(m, np.inf)
    a_max = np.full(m, -np.inf)
    np.minimum.at(ch_min, inv, ch)
    np.maximum.at(ch_max, inv, ch)
    np.minimum.at(a_min, inv, ang)
    np.maximum.at(a_max, inv, ang)
    ai_c, lc = np.divmod(cells, width)
    return {
        "tile": tile,
        "c0": c0,
        "median_mm": med32.reshape(n_around, width),
        "count": count.reshape(n_around, width).astype(np.int32),
        "rgb": rgb,
        "cells": ai_c * n_along + c0 + lc,  # flat index in the whole grid
        "n": np.bincount(inv, minlength=m).astype(np.int64),
        "ch_sum": np.bincount(inv, weights=ch, minlength=m),
        "ch_min": ch_min,
        "ch_max": ch_max,
        "sin_sum": np.bincount(inv, weights=np.sin(ang), minlength=m),
        "cos_sum": np.bincount(inv, weights=np.cos(ang), minlength=m),
        "ang_min": a_min,
        "ang_max": a_max,
        "n_points": len(rec),
    }


_SPARSE = ("cells", "n", "ch_sum", "ch_min", "ch_max", "sin_sum", "cos_sum", "ang_min", "ang_max")


def save_tile_result(result: dict, path: Path) -> None:
    arrays = {k: v for k, v in result.items() if isinstance(v, np.ndarray)}
    meta = {k: v for k, v in result.items() if not isinstance(v, np.ndarray) and v is not None}
    with open(path, "wb") as f:
        np.savez(f, meta=np.array(json.dumps(meta)), **arrays)


def load_tile_result(path: Path) -> dict:
    with np.load(path, allow_pickle=False) as z:
        out: dict[str, Any] = json.loads(str(z["meta"]))
        for k in z.files:
            if k != "meta":
                out[k] = z[k]
    out.setdefault("rgb", None)
    return out


def merge_tiles(
    plan: dict[str, Any],
    results: list[dict],
    *,
    has_color: bool,
    min_cells: int = 2,
    min_points: int = 5,
) -> tuple[unroll.Grid, list[dict]]:
    """The whole grid from the tiles' blocks and the defect regions across tile borders,
    described like `unroll.find_defects` (chainage/angle centre of the beyond-tolerance
    points, length, width, area, peak, kind, n_points)."""
    n_along, n_around = plan["n_along"], plan["n_around"]
    med = np.full((n_around, n_along), np.nan, np.float32)
    count = np.zeros((n_around, n_along), np.int32)
    rgb = np.zeros((n_around, n_along, 3), np.uint8) if has_color else None
    for r in sorted(results, key=lambda r: r["tile"]):
        c0 = int(r["c0"])
        w = r["median_mm"].shape[1]
        med[:, c0 : c0 + w] = r["median_mm"]
        count[:, c0 : c0 + w] = r["count"]
        if rgb is not None and r.get("rgb") is not None:
            rgb[:, c0 : c0 + w] = r["rgb"]
    grid = unroll.Grid(
        cell_m=plan["cell_m"],
        cell_deg=plan["cell_deg"],
        length_m=plan["length_m"],
        radius_m=plan["radius_m"],
        median_mm=med,
        count=count,
        rgb=rgb,
    )
    sparse = {
        k: np.concatenate([np.asarray(r[k]) for r in results]) if results else np.empty(0)
        for k in _SPARSE
    }
    cells = sparse["cells"].astype(np.int64)
    tol = plan["tolerance_mm"]
    medz = np.nan_to_num(med, nan=0.0)
    out: list[dict] = []
    for sign in (1.0, -1.0):
        labels, n = unroll._label_wrapped(sign * medz > tol)
        if n == 0:
            continue
        flat_labels = labels.ravel()
        sizes = np.bincount(flat_labels, minlength=n + 1)
        cells_pts = np.bincount(flat_labels, weights=count.ravel(), minlength=n + 1)
        lab = flat_labels[cells] if len(cells) else np.zeros(0, np.int64)
        mine = lab > 0  # cells of this sign's regions (a cell has one sign)
        lab = lab[mine]
        pick = {k: v[mine] for k, v in sparse.items()}
        npts = np.bincount(lab, weights=pick["n"], minlength=n + 1)
        chs = np.bincount(lab, weights=pick["ch_sum"], minlength=n + 1)
        sins = np.bincount(lab, weights=pick["sin_sum"], minlength=n + 1)
        coss = np.bincount(lab, weights=pick["cos_sum"], minlength=n + 1)
        chmin = np.full(n + 1, np.inf)
        chmax = np.full(n + 1, -np.inf)
        np.minimum.at(chmin, lab, pick["ch_min"])
        np.maximum.at(chmax, lab, pick["ch_max"])
        centre = np.arctan2(sins, coss)
        # the angles relative to the region's centre; a cell's points lie within one cell of
        # angle, so its extremes are its points' extremes
        rel_lo = np.degrees((pick["ang_min"] - centre[lab] + math.pi) % (2 * math.pi) - math.pi)
        rel_hi = np.degrees((pick["ang_max"] - centre[lab] + math.pi) % (2 * math.pi) - math.pi)
        wmin = np.full(n + 1, np.inf)
        wmax = np.full(n + 1, -np.inf)
        np.minimum.at(wmin, lab, np.minimum(rel_lo, rel_hi))
        np.maximum.at(wmax, lab, np.maximum(rel_lo, rel_hi))
        # peak: the 90th percentile of the region's cell medians (cells with ≥ 3 points)
        solid = (count >= 3) & (labels > 0)
        cell_lab, cell_val = labels[solid], (sign * medz)[solid]
        co = np.argsort(cell_lab, kind="stable")
        cell_lab, cell_val = cell_lab[co], cell_val[co]
        cb = np.searchsorted(cell_lab, np.arange(n + 2))
        # each region's largest cell median (the peak when no cell holds 3 points): over the
        # labelled cells only (ndimage.maximum sorts the labels of the whole grid)
        lab_at = np.flatnonzero(flat_labels)
        extreme_all = np.full(n + 1, -np.inf)
        np.maximum.at(extreme_all, flat_labels[lab_at], (sign * medz).ravel()[lab_at])
        extreme = extreme_all[1:]
        for r in range(1, n + 1):
            k = int(npts[r])
            if sizes[r] < min_cells or k < min_points:
                continue
            fraction = k / max(int(cells_pts[r]), 1)
            peak = (
                np.percentile(cell_val[cb[r] : cb[r + 1]], 90)
                if cb[r + 1] > cb[r]
                else extreme[r - 1]
            )
            out.append(
                {
                    "chainage_m": float(chs[r] / k),
                    "angle_deg": float(math.degrees(centre[r]) % 360.0),
                    "length_m": float(chmax[r] - chmin[r]),
                    "width_deg": float(wmax[r] - wmin[r]),
                    "area_m2": float(fraction * sizes[r] * grid.cell_area_m2),
                    "peak_mm": float(sign * peak),
                    "kind": "spall" if sign > 0 else "bulge",
                    "n_points": k,
                }
            )
    out.sort(key=lambda d: d["chainage_m"])
    return grid, out


def peak_rss_mb() -> float:
    """This process's peak resident memory (VmHWM; a spawned worker's is its own, where
    ru_maxrss would carry its parent's over the fork and exec)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _timed(fn: Callable[..., dict], *args: Any) -> dict:
    """`fn(*args)` with its CPU seconds (this process's, the LAZ thread included)."""
    c0 = _cpu()
    out = fn(*args)
    out["cpu_s"] = _cpu() - c0
    return out


def _timed_call(call: tuple) -> dict:
    return _timed(*call)


def _reduce_job(
    paths: list[str], plan: dict[str, Any], tile: int, has_color: bool
) -> dict[str, Any]:
    r = reduce_tile([Path(p) for p in paths], plan, tile, has_color=has_color)
    r["rss_mb"] = peak_rss_mb()
    return r


def tile_inputs(tile_dir: Path, ranges: list[dict], tile: int) -> list[Path]:
    """The files of one tile, in range order (ranges with no point in it wrote none)."""
    ordered = sorted(ranges, key=lambda r: r["range"])
    return [tile_file(tile_dir, tile, r["range"]) for r in ordered if r["tile_points"][tile]]


class _Runner:
    """Runs a stage's calls here in turn (`workers` ≤ 1) or on a pool of fresh interpreters
    (spawned: a worker's peak memory is its own; a forked one would count the parent's
    pages), in order, with each call's CPU seconds."""

    def __init__(self, workers: int) -> None:
        self.pool = None
        if workers > 1:
            import multiprocessing as mp

            self.pool = mp.get_context("spawn").Pool(workers)

    def starmap(self, fn: Callable[..., dict], args: list[tuple]) -> list[dict]:
        calls = [(fn, *a) for a in args]
        if self.pool is None:
            return [_timed(*c) for c in calls]
        return self.pool.starmap(_timed, calls, chunksize=1)

    def imap(self, fn: Callable[..., dict], args: list[tuple]) -> Any:
        """`starmap`, each result as soon as it and those before it are done."""
        calls = [(fn, *a) for a in args]
        if self.pool is None:
            return (_timed(*c) for c in calls)
        return self.pool.imap(_timed_call, calls, chunksize=1)

    def close(self) -> None:
        if self.pool is not None:
            self.pool.close()
            self.pool.join()

    def terminate(self) -> None:
        if self.pool is not None:
            self.pool.terminate()


EXPORT_FORMATS = ("las", "laz")


def process_file(
    path: Path,
    params: dict[str, Any],
    work_dir: Path,
    *,
    export_path: Path | None = None,
    compress: bool = False,
    workers: int = 1,
    chunk_points: int = STREAM_CHUNK_POINTS,
    sample_points: int = SAMPLE_POINTS,
    range_points: int = RANGE_POINTS,
    report: Callable[[float, str | None], None] | None = None,
    timer: Timer | None = None,
) -> dict[str, Any]:
    """The whole streamed pipeline in this process, every stage's ranges or tiles on
    `workers` processes: the fit summary, defects, grid, plan and per-stage timings (wall;
    CPU of this process and the workers' calls). `params` as point_clouds.check_params
    answers them; the export (LAS, or LAZ when `compress`) goes to `export_path`."""
    report = report or (lambda f, s=None: None)
    timer = timer or Timer()
    source = point_io.open_chunks(path, chunk_points=chunk_points)
    runner = _Runner(workers)
    rss = [0.0]

    def worker_rss(results: list[dict]) -> None:
        rss[0] = max([rss[0], *(r.pop("rss_mb", 0.0) for r in results)])

    def cpu_of(results: list[dict]) -> float:
        # a call run here is in this process's own CPU time already
        spent = sum(r.pop("cpu_s", 0.0) for r in results)
        return spent if workers > 1 else 0.0

    try:
        report(0.0, "sample")
        t, c = time.perf_counter(), _cpu()
        parts: list[dict] = []

        def sample_map(fn: Callable[..., dict], args: list[tuple]) -> list[dict]:
            parts.extend(runner.starmap(fn, args))
            return parts

        first = sample_pass(
            source,
            params,
            sample_points=sample_points,
            range_points=range_points,
            map_fn=sample_map,
        )
        worker_rss(parts)
        n = first["n_points"]
        timer.add("import + sample", time.perf_counter() - t, _cpu() - c + cpu_of(parts), n)
        if first["n_used"] < 50:
            raise InvalidInput(
                f"only {first['n_used']} points pass min_confidence={params['min_confidence']}",
                field="min_confidence",
            )
        report(0.2, "fit")
        t, c = time.perf_counter(), _cpu()
        rng = np.random.default_rng(int(params["seed"]))
        fit = tunnel.fit_tunnel(
            first["sample"],
            rng,
            axis=params["axis"],
            segment_length_m=float(params["segment_length_m"]),
        )
        offset = first["offset"]
        plan = plan_grid(fit, first["sample"], first["n_used"], offset, params)
        plan["ranges"] = first["ranges"]
        fit_s = time.perf_counter() - t
        timer.add("fit (sample)", fit_s, _cpu() - c, len(first["sample"]))
        del first["sample"]
        report(0.3, "deviation, export and tiles per range")
        t, c = time.perf_counter(), _cpu()
        tile_dir = work_dir / "tiles"
        part_dir = work_dir / "export-parts"
        ext = "laz" if compress else "las"
        if export_path is not None:
            part_dir.mkdir(parents=True, exist_ok=True)
        args = [
            (
                source,
                fit,
                offset,
                plan,
                params,
                r,
                i,
                tile_dir,
                part_dir / f"{i}.{ext}" if export_path is not None else None,
            )
            for i, r in enumerate(plan["ranges"])
        ]
        fn = _coordinate_range_compressed if compress else coordinate_range
        ranges = []
        # the export is joined range by range as they finish (in order), while the workers
        # go on with the later ones: only the last parts are left to join at the end
        with point_io.LasJoin(export_path) if export_path is not None else _nothing() as joined:
            for res, a in zip(runner.imap(fn, args), args, strict=True):
                ranges.append(res)
                if joined is not None:
                    joined.add(a[-1])
                    a[-1].unlink()
        worker_rss(ranges)
        range_cpu = cpu_of(ranges)
        timer.add(
            "deviation + chainage/angle + export (ranges)",
            time.perf_counter() - t,
            _cpu() - c + range_cpu,
            n,
        )
        summary = tunnel.fit_summary(fit, offset, stats=sum_stats(ranges))
        summary["elapsed_ms"] = fit_s * 1000
        report(0.7, "tiles")
        t, c = time.perf_counter(), _cpu()
        has_color = source.info.has_color
        targs = [
            ([str(p) for p in tile_inputs(tile_dir, ranges, i)], plan, i, has_color)
            for i in range(plan["n_tiles"])
        ]
        results = runner.starmap(_reduce_job, targs)
        worker_rss(results)
        for a in targs:
            for pp in a[0]:
                os.unlink(pp)
        timer.add("unrolled grid (tiles)", time.perf_counter() - t, _cpu() - c + cpu_of(results), n)
        runner.close()
    except BaseException:
        runner.terminate()
        raise
    report(0.85, "merge")
    t, c = time.perf_counter(), _cpu()
    grid, defects = merge_tiles(plan, results, has_color=has_color)
    del results
    pngs = {
        layer: unroll.render_png(grid, layer, tolerance_mm=plan["tolerance_mm"])
        for layer in ("deviation", "rgb")
        if layer == "deviation" or grid.rgb is not None
    }
    timer.add("defects + images (merge)", time.perf_counter() - t, _cpu() - c, n)
    return {
        "summary": summary,
        "offset": [float(v) for v in offset],
        "n_points": n,
        "n_used": int(summary["n_points"]),  # counted by the coordinate pass, every point
        "sample_stride": first["stride"],
        "plan": plan,
        "ranges": ranges,
        "grid": grid,
        "defects": defects,
        "pngs": pngs,
        "timings": timer.stages,
        "worker_rss_mb": rss[0] if workers > 1 else None,  # the largest worker's own peak
        "info": source.info,
    }


@contextmanager
def _nothing() -> Any:
    yield None


def _coordinate_range_compressed(*args: Any) -> dict[str, Any]:
    return coordinate_range(*args, compress=True)
