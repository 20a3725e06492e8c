"""Tunnel clouds of any size in bounded memory, split into chainage tiles (issue 17).

Paper 000's tunnel cloud has 402 M points; the in-memory path (point_clouds._compute) holds
every point and its coordinates at once. This path never holds more than one chunk of the
cloud (point_io.CHUNK_POINTS) plus fixed-size state:

1. **sample pass** — read the cloud chunk by chunk, keep a uniform reservoir sample
   (Vitter's Algorithm R, vectorised per chunk) of the points that pass `min_confidence`;
2. **fit** — `tunnel.fit_tunnel` on the sample (PCA → MLESAC → Tukey IRLS → LM, or chained
   segments; it subsamples far below the sample size anyway), and the grid's cell size from
   the sample's share of lining points (`unroll.grid_geometry`);
3. **coordinate pass** — read again; per chunk: chainage, angle and deviation
   (`tunnel.coordinates`), the fit's per-segment inlier statistics (summed), the LAS/LAZ
   export (appended), and each lining point's cell, written to the file of its **chainage
   tile** (`cells_per_tile` grid columns; a cell never straddles two tiles);
4. **tiles** — each tile alone (a job of its own on the queue, or a process of a pool):
   the cells' medians, colours and counts, and for the cells beyond the tolerance the sums
   the defect regions need (`reduce_tile`);
5. **merge** — the tiles' grid blocks side by side, connected regions labelled on the whole
   grid (so a spall across a tile border is one defect), each region's description from its
   cells' sums (`merge_tiles`), the PNGs.

The cell medians, counts and colours equal the in-memory `unroll.build_grid` on the same
grid geometry; the defect descriptions equal `unroll.find_defects` up to float summation
order. Only the geometry's cell size comes from the sample (the share of points within
`max_deviation_mm`), so it can differ from the in-memory one by a fraction of a percent.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from services.errors import InvalidInput
from services.inspection import point_io, tunnel, unroll

SAMPLE_POINTS = 2_000_000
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


def _use_mask(chunk: point_io.Chunk, min_confidence: float | None) -> np.ndarray | None:
    if min_confidence is None or chunk.confidence is None:
        return None
    return chunk.confidence >= float(min_confidence)  # paper 000: threshold c


def sample_pass(
    source: point_io.ChunkSource, params: dict[str, Any], *, sample_points: int = SAMPLE_POINTS
) -> dict[str, Any]:
    """Pass 1: the offset, the counts, and the reservoir sample (local float32)."""
    rng = np.random.default_rng(int(params["seed"]))
    res = Reservoir(sample_points, rng)
    offset = source.header_offset
    n = n_use = 0
    for chunk in source.chunks():
        if offset is None:
            offset = point_io.local_offset(None, chunk.xyz)
        local = (chunk.xyz - offset).astype(np.float32)
        use = _use_mask(chunk, params["min_confidence"])
        res.add(local if use is None else local[use])
        n += len(chunk)
        n_use += len(chunk) if use is None else int(np.count_nonzero(use))
    if n == 0:
        raise InvalidInput("the file holds no valid points", field="file")
    return {"offset": offset, "n_points": n, "n_used": n_use, "sample": res.sample()}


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
    }


def coordinate_pass(
    source: point_io.ChunkSource,
    fit: tunnel.TunnelFit,
    offset: np.ndarray,
    plan: dict[str, Any],
    params: dict[str, Any],
    tile_dir: Path,
    export_path: Path | None,
    *,
    compress: bool = False,
) -> dict[str, Any]:
    """Pass 2: coordinates per chunk; the fit's statistics; the export; the tile files
    `tile_dir/<t>.bin` (TILE_DTYPE records)."""
    tile_dir.mkdir(parents=True, exist_ok=True)
    k = len(fit.segments)
    n_seg = np.zeros(k, np.int64)
    n_in = np.zeros(k, np.int64)
    sq = np.zeros(k)
    cell, cell_deg = plan["cell_m"], plan["cell_deg"]
    n_along, n_around, cpt = plan["n_along"], plan["n_around"], plan["cells_per_tile"]
    max_dev = plan["max_deviation_mm"]
    files = [open(tile_dir / f"{t}.bin", "wb") for t in range(plan["n_tiles"])]  # noqa: SIM115
    counts = np.zeros(plan["n_tiles"], np.int64)
    writer = None
    has_color = source.info.has_color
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
            )
        for chunk in source.chunks():
            local = (chunk.xyz - offset).astype(np.float32)
            coords = tunnel.coordinates(local, fit)
            use = _use_mask(chunk, params["min_confidence"])
            sub = coords if use is None else _subset(coords, use)
            a, b, c = tunnel.segment_stats(fit, sub)
            n_seg += a
            n_in += b
            sq += c
            if writer is not None:
                writer.write(
                    local,
                    colors=chunk.colors,
                    confidence=chunk.confidence,
                    intensity=chunk.intensity,
                    extra={
                        "deviation_mm": coords.deviation_mm,
                        "chainage_m": coords.chainage,
                        "angle_deg": coords.angle_deg,
                    },
                )
            # the same cells as unroll.build_grid
            keep = np.abs(coords.deviation_mm) < max_dev
            if use is not None:
                keep &= use
            ci = np.floor(coords.chainage / cell).astype(np.int64)
            ai = np.floor(coords.angle_deg / cell_deg).astype(np.int64) % n_around
            keep &= (ci >= 0) & (ci < n_along)
            rec = np.empty(int(np.count_nonzero(keep)), TILE_DTYPE)
            rec["ci"] = ci[keep]
            rec["ai"] = ai[keep]
            rec["ch"] = coords.chainage[keep]
            rec["ang"] = coords.angle_deg[keep]
            rec["dev"] = coords.deviation_mm[keep]
            if has_color and chunk.colors is not None:
                rec["rgb"] = chunk.colors[keep]
            else:
                rec["rgb"] = 0
            tile = rec["ci"] // cpt
            order = np.argsort(tile, kind="stable")
            rec, tile = rec[order], tile[order]
            bounds = np.searchsorted(tile, np.arange(plan["n_tiles"] + 1))
            for t in np.flatnonzero(np.diff(bounds)):
                files[t].write(rec[bounds[t] : bounds[t + 1]].tobytes())
                counts[t] += bounds[t + 1] - bounds[t]
    finally:
        for f in files:
            f.close()
        if writer is not None:
            writer.close()
    return {"stats": (n_seg, n_in, sq), "tile_points": counts.tolist()}


def _subset(coords: tunnel.Coordinates, use: np.ndarray) -> tunnel.Coordinates:
    return tunnel.Coordinates(
        coords.chainage[use], coords.angle_deg[use], coords.deviation_mm[use], coords.segment[use]
    )


def reduce_tile(path: Path, plan: dict[str, Any], tile: int, *, has_color: bool) -> dict:
    """One tile's grid block (medians, counts, colours) and, for its cells beyond the
    tolerance, the sums of their beyond-tolerance points (count, chainage sum/min/max, sin and
    cos sums and min/max of the angle), as `unroll.find_defects` describes a region."""
    n_along, n_around, cpt = plan["n_along"], plan["n_around"], plan["cells_per_tile"]
    c0 = tile * cpt
    width = min(cpt, n_along - c0)
    max_dev, tol = plan["max_deviation_mm"], plan["tolerance_mm"]
    rec = np.fromfile(path, dtype=TILE_DTYPE)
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
        from scipy import ndimage

        extreme = ndimage.maximum(sign * medz, labels, index=np.arange(1, n + 1))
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


def _reduce_job(args: tuple[str, dict, int, bool]) -> dict:
    path, plan, tile, has_color = args
    c0 = _cpu()
    r = reduce_tile(Path(path), plan, tile, has_color=has_color)
    r["cpu_s"] = _cpu() - c0
    r["rss_mb"] = peak_rss_mb()
    return r


def process_file(
    path: Path,
    params: dict[str, Any],
    work_dir: Path,
    *,
    export_path: Path | None = None,
    compress: bool = False,
    workers: int = 1,
    chunk_points: int = point_io.CHUNK_POINTS,
    sample_points: int = SAMPLE_POINTS,
    report: Callable[[float, str | None], None] | None = None,
    timer: Timer | None = None,
) -> dict[str, Any]:
    """The whole streamed pipeline in this process (tiles on `workers` processes): the
    fit summary, defects, grid, plan and per-stage timings. `params` as
    point_clouds.check_params answers them."""
    report = report or (lambda f, s=None: None)
    timer = timer or Timer()
    source = point_io.open_chunks(path, chunk_points=chunk_points)
    report(0.0, "sample")
    t, c = time.perf_counter(), _cpu()
    first = sample_pass(source, params, sample_points=sample_points)
    n = first["n_points"]
    timer.add("import + sample", time.perf_counter() - t, _cpu() - c, n)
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
    fit_s = time.perf_counter() - t
    timer.add("fit (sample)", fit_s, _cpu() - c, len(first["sample"]))
    del first["sample"]
    report(0.3, "deviation, tiles and export")
    t, c = time.perf_counter(), _cpu()
    tile_dir = work_dir / "tiles"
    second = coordinate_pass(
        source, fit, offset, plan, params, tile_dir, export_path, compress=compress
    )
    timer.add("deviation + chainage/angle + export", time.perf_counter() - t, _cpu() - c, n)
    summary = tunnel.fit_summary(fit, offset, stats=second["stats"])
    summary["elapsed_ms"] = fit_s * 1000
    report(0.7, "tiles")
    t, c = time.perf_counter(), _cpu()
    has_color = source.info.has_color
    jobs_args = [(str(tile_dir / f"{i}.bin"), plan, i, has_color) for i in range(plan["n_tiles"])]
    if workers > 1:
        import multiprocessing as mp

        # fresh interpreters: a worker's peak memory is its own (a forked one would count the
        # parent's pages too)
        with mp.get_context("spawn").Pool(workers) as pool:
            results = pool.map(_reduce_job, jobs_args, chunksize=1)
    else:
        results = [_reduce_job(a) for a in jobs_args]
    for a in jobs_args:
        os.unlink(a[0])
    tile_cpu = sum(r.pop("cpu_s") for r in results)
    worker_rss = max((r.pop("rss_mb") for r in results), default=0.0) if workers > 1 else None
    timer.add("unrolled grid (tiles)", time.perf_counter() - t, _cpu() - c + tile_cpu, n)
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
        "n_used": first["n_used"],
        "plan": plan,
        "grid": grid,
        "defects": defects,
        "pngs": pngs,
        "timings": timer.stages,
        "worker_rss_mb": worker_rss,  # the largest tile worker's peak (workers > 1)
        "info": source.info,
    }
