"""Tunnel clouds at the paper's scale (issue 17): the streamed pipeline, bounded memory.

Paper 000's Blue Mountain dam cloud: 402 M points over a 300 m, 7 m-diameter tunnel (no
processing times given). Here a synthetic cloud of the same size is written to LAZ chunk by
chunk (`synthetic.write_tunnel_las`, never held), then processed end to end by
`streaming.process_file` in a fresh process: import + reservoir sample, fit on the sample,
deviation/chainage/angle + the LAZ export, the unrolled grid in chainage tiles on 2 worker
processes, the merge (defects across tile borders, both PNGs). Peak RSS: the process's own
VmHWM and its largest tile worker's (ru_maxrss of the children).
Equality: on a cloud both hold (2 M points, larger than the 2 M... sample, so the fit runs on
a sample), the in-memory path (`point_clouds`' read_cloud → fit_tunnel → build_grid →
find_defects) against the streamed one.

Targets (issue 17): 402 M end to end ≤ 10 min on 2 cores with peak RSS ≤ 4 GB; 10 M ≤ 1 GB;
the results equal the in-memory path's.
Usage: `python bench/tunnel_stream.py` (BENCH_STREAM_SIZES="1e7,4.02e8", BENCH_STREAM_DIR=/tmp).
Writes the "Tunnel clouds streamed (issue 17)" section of bench/RESULTS.md.
"""

from __future__ import annotations

import json
import math
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench._results import machine_description, write_section  # noqa: E402

NOISE_MM = 5.0


def _cpu_all() -> float:
    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


def _vmhwm_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def generate(path: str, n: int) -> dict:
    from services.inspection.synthetic import write_tunnel_las

    t0, c0 = time.perf_counter(), _cpu_all()
    distinct = int(os.environ.get("BENCH_STREAM_DISTINCT", "0")) or None
    workers = int(os.environ.get("BENCH_STREAM_GEN_WORKERS", "2"))
    truth = write_tunnel_las(
        Path(path), n, seed=42, compress=True, distinct_chunks=distinct, workers=workers
    )
    return {
        "gen_wall_s": time.perf_counter() - t0,
        "gen_cpu_s": _cpu_all() - c0,
        "bytes": os.path.getsize(path),
        "truth": truth,
        "gen_rss_mb": _vmhwm_mb(),
    }


def _axis_errors(point, direction, truth_point, truth_dir, length):
    d, td = np.asarray(direction), np.asarray(truth_dir)
    ang = math.degrees(math.acos(min(1.0, abs(float(d @ td)))))
    offs = []
    for s in (0.0, length):
        p = np.asarray(truth_point) + s * td
        q = p - np.asarray(point)
        offs.append(float(np.linalg.norm(q - (q @ d) * d)))
    return ang, max(offs) * 1000


def _spall(defects: list[dict], truth: dict) -> tuple[float | None, float | None]:
    spall = next(d for d in truth["defects"] if d["depth_mm"] > 0)
    found = [d for d in defects if d["peak_mm"] > 0]
    if not found:
        return None, None
    best = min(found, key=lambda d: abs(d["chainage_m"] - spall["chainage_m"]))
    return (
        abs(best["chainage_m"] - spall["chainage_m"]),
        abs((best["angle_deg"] - spall["angle_deg"] + 180) % 360 - 180),
    )


def stream_case(path: str, truth_json: str, workers: int) -> dict:
    from services.inspection import point_clouds, streaming

    truth = json.loads(truth_json)
    params = point_clouds.check_params({"min_confidence": 2.0})
    with tempfile.TemporaryDirectory(prefix="stream-", dir=os.path.dirname(path)) as tmp:
        t0, c0 = time.perf_counter(), _cpu_all()

        def progress(fraction: float, stage: str | None = None) -> None:
            print(
                f"{time.strftime('%H:%M:%S')} {stage} wall {time.perf_counter() - t0:.0f} s "
                f"cpu {_cpu_all() - c0:.0f} s rss {_vmhwm_mb():.0f} MB",
                file=sys.stderr,
                flush=True,
            )

        load0 = os.getloadavg()[0]
        r = streaming.process_file(
            Path(path),
            params,
            Path(tmp),
            export_path=Path(tmp) / "export.laz",
            compress=True,
            workers=workers,
            report=progress,
        )
        wall, cpu = time.perf_counter() - t0, _cpu_all() - c0
        export_bytes = os.path.getsize(Path(tmp) / "export.laz")
        import laspy

        with laspy.open(Path(tmp) / "export.laz") as check:  # the joined export is whole
            export_points = int(check.header.point_count)
    s = r["summary"]
    ang, off = _axis_errors(
        s["axis_point"],
        s["axis_direction"],
        truth["axis_point"],
        truth["axis_direction"],
        truth["length_m"],
    )
    dch, dang = _spall(r["defects"], truth)
    return {
        "n": r["n_points"],
        "wall_s": wall,
        "cpu_s": cpu,
        "stages": r["timings"],
        "rss_mb": _vmhwm_mb(),
        # the workers' own VmHWM (ru_maxrss of a spawned child carries its parent's peak)
        "child_rss_mb": r["worker_rss_mb"]
        if r.get("worker_rss_mb") is not None
        else resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024,
        "workers": workers,
        "axis_deg": ang,
        "axis_offset_mm": off,
        "radius_err_mm": abs(s["radius"] - truth["radius_m"]) * 1000,
        "rms_mm": s["rms_mm"],
        "n_defects": len(r["defects"]),
        "spall_dch_m": dch,
        "spall_dang_deg": dang,
        "grid": list(r["grid"].shape),
        "n_tiles": r["plan"]["n_tiles"],
        "export_bytes": export_bytes,
        "export_points": export_points,
        "n_ranges": len(r["plan"]["ranges"]),
        "sample_stride": r["sample_stride"],
        "load_start": load0,
        "load": os.getloadavg()[0],
    }


def equality_case(n: int) -> dict:
    """Both paths on one cloud of n points (n > the reservoir: the fit runs on a sample)."""
    from services.inspection import point_clouds, point_io, streaming, tunnel, unroll

    with tempfile.TemporaryDirectory(prefix="streq-") as tmp:
        path = Path(tmp) / "c.laz"
        from services.inspection.synthetic import write_tunnel_las

        write_tunnel_las(path, n, seed=7, curve_radius_m=1500.0)
        params = point_clouds.check_params({"min_confidence": 2.0})
        r = streaming.process_file(path, params, Path(tmp), workers=2)
        cloud = point_io.read_cloud(path)
    use = cloud.confidence >= 2.0
    fit = tunnel.fit_tunnel(cloud.xyz[use], np.random.default_rng(0))
    co = tunnel.coordinates(cloud.xyz, fit)
    sub = tunnel.Coordinates(
        co.chainage[use], co.angle_deg[use], co.deviation_mm[use], co.segment[use]
    )
    m = tunnel.fit_summary(fit, cloud.offset, sub)
    grid, flat, keep = unroll.build_grid(
        co.chainage,
        co.angle_deg,
        co.deviation_mm,
        radius_m=m["radius"],
        length_m=m["length_m"],
        colors=cloud.colors,
        use=use,
    )
    dm = unroll.find_defects(
        grid, flat, keep, co.chainage, co.angle_deg, co.deviation_mm, tolerance_mm=15
    )
    s = r["summary"]
    ds = r["defects"]
    cell_m, cell_deg = grid.cell_m, grid.cell_deg
    worst = 0.0
    if len(dm) == len(ds):
        for a, b in zip(dm, ds, strict=True):
            worst = max(
                worst,
                abs(a["chainage_m"] - b["chainage_m"]) / cell_m,
                abs((a["angle_deg"] - b["angle_deg"] + 180) % 360 - 180) / cell_deg,
            )
    return {
        "n": n,
        "mode": (m["mode"], s["mode"]),
        "axis_deg": math.degrees(
            math.acos(min(1.0, abs(float(np.dot(m["axis_direction"], s["axis_direction"])))))
        ),
        "radius_mm": abs(m["radius"] - s["radius"]) * 1000,
        "rms_mm": abs(m["rms_mm"] - s["rms_mm"]),
        "noise_mm": m["noise_mm"],
        "defects": (len(dm), len(ds)),
        "centroid_cells": worst,
        "cell_m": (grid.cell_m, r["grid"].cell_m),
    }


def _run(args: list[str]) -> dict:
    # stderr passes through: the stages' progress lines reach the run's log as they happen
    proc = subprocess.run(
        [sys.executable, __file__, *args], stdout=subprocess.PIPE, text=True, cwd=ROOT
    )
    if proc.returncode != 0:
        raise RuntimeError(f"{args[0]} failed with exit code {proc.returncode}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    if len(sys.argv) >= 2 and sys.argv[1] == "--gen":
        print(json.dumps(generate(sys.argv[2], int(float(sys.argv[3])))))
        return
    if len(sys.argv) >= 2 and sys.argv[1] == "--stream":
        print(json.dumps(stream_case(sys.argv[2], sys.argv[3], int(sys.argv[4]))))
        return
    if len(sys.argv) >= 3 and sys.argv[1] == "--report":
        # the section again from a run's log (its printed rows), with an optional note file
        import ast

        dicts = [
            ast.literal_eval(line)
            for line in Path(sys.argv[2]).read_text().splitlines()
            if line.startswith("{")
        ]
        eq = next((d for d in dicts if "centroid_cells" in d), None)
        rows = [d for d in dicts if "stages" in d]
        text = report(eq, rows, os.environ.get("BENCH_STREAM_STARTED", "?"))
        if len(sys.argv) >= 4:
            text += "\n\n" + Path(sys.argv[3]).read_text().strip()
        write_section("Tunnel clouds streamed (issue 17)", text, machine_description())
        return
    if len(sys.argv) >= 2 and sys.argv[1] == "--equal":
        print(json.dumps(equality_case(int(float(sys.argv[2])))))
        return
    sizes = [int(float(s)) for s in os.environ.get("BENCH_STREAM_SIZES", "1e7,4.02e8").split(",")]
    base = Path(os.environ.get("BENCH_STREAM_DIR", "/tmp"))
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    n_equal = os.environ.get("BENCH_STREAM_EQUAL", "3e6")  # 0: no equality run
    eq = _run(["--equal", n_equal]) if float(n_equal) > 0 else None
    print(eq, flush=True)
    rows = []
    for n in sizes:
        # BENCH_STREAM_REUSE=1: a cloud generated before (`--gen DIR/cloud-N.laz N >
        # DIR/cloud-N.json`) is used and kept (generation is not part of the target)
        kept = base / f"cloud-{n}.laz"
        reuse = os.environ.get("BENCH_STREAM_REUSE") == "1" and kept.exists()
        work = base if reuse else Path(tempfile.mkdtemp(prefix="tunnel-stream-", dir=base))
        try:
            path = str(kept if reuse else work / "cloud.laz")
            if reuse:
                gen = json.loads(kept.with_suffix(".json").read_text())
            else:
                gen = _run(["--gen", path, str(n)])
            print({k: v for k, v in gen.items() if k != "truth"}, flush=True)
            res = _run(["--stream", path, json.dumps(gen["truth"]), "2"])
            res["gen"] = {k: v for k, v in gen.items() if k != "truth"}
            print(res, flush=True)
            rows.append(res)
        finally:
            if not reuse:
                shutil.rmtree(work, ignore_errors=True)
        # after every size, so a run cut short keeps the sizes it finished
        write_section(
            "Tunnel clouds streamed (issue 17)", report(eq, rows, started), machine_description()
        )


def _fmt(v, spec):
    return "—" if v is None else format(v, spec)


def report(eq: dict | None, rows: list[dict], started: str) -> str:
    lines = [
        "Synthetic 300 m × 7 m tunnel (5 mm noise, 20 % outliers, a 25 mm spall, a 35 mm bulge, "
        "colour and confidence) written to LAZ chunk by chunk, then `streaming.process_file` "
        "end to end in a fresh process with 2 worker processes (import + 2 M-point stratified "
        "reservoir sample per 8 M-point range, fit on the sample, deviation + chainage/angle + "
        "LAZ export parts + tile records per range, the unrolled grid per chainage tile, "
        "merge: export parts joined, defects across tile borders and both PNGs). "
        f"Run started {started}; the machine was shared with other sessions' work, so wall "
        "times are inflated: the load average is beside each row, CPU time (user + sys, this "
        "process and its workers) is the robust figure. Paper 000: 402 M points for the Blue "
        "Mountain tunnel, no processing time or memory reported.",
        "",
        "Targets (issue 17): 402 M end to end ≤ 10 min on 2 cores, peak RSS ≤ 4 GB; 10 M peak "
        "RSS ≤ 1 GB.",
        "",
        "| points | LAZ in (MB) | ranges | end to end wall (s) | CPU (s) | CPU µs/point | load avg start / end | peak RSS main (MB) | peak RSS largest worker (MB) | tiles | grid | axis error (°) | radius error (mm) | rms / noise | defects | spall Δchainage (m) | LAZ export (MB, points) | wall target | RSS target |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        n = r["n"]
        child = r.get("child_rss_mb")  # None: not measured (see the notes)
        rss_total = r["rss_mb"] + r["workers"] * (child or 0.0)
        if n >= 4e8:
            wall_t = "≤ 600 s: " + ("met" if r["wall_s"] <= 600 else "NOT met")
            lim = 4096
        else:
            wall_t = "—"
            lim = 1024 if n <= 1e7 else None
        if child is None:
            rss_t = f"main {r['rss_mb']:.0f} MB; the workers' own peaks not measured in this run"
        elif lim is None:
            rss_t = f"main + 2 workers = {rss_total:.0f} MB (no target at this size)"
        else:
            rss_t = f"≤ {lim} MB (main + 2 workers = {rss_total:.0f}): " + (
                "met" if rss_total <= lim else "NOT met"
            )
        lines.append(
            f"| {n:,} | {r['gen']['bytes'] / 1e6:.0f} | {r.get('n_ranges', '—')} | "
            f"{r['wall_s']:.0f} | {r['cpu_s']:.0f} | {r['cpu_s'] / n * 1e6:.2f} | "
            f"{r.get('load_start', float('nan')):.1f} / {r['load']:.1f} | {r['rss_mb']:.0f} | "
            f"{_fmt(child, '.0f')} | {r['n_tiles']} | "
            f"{r['grid'][0]}×{r['grid'][1]} | {r['axis_deg']:.6f} | {r['radius_err_mm']:.4f} | "
            f"{r['rms_mm'] / NOISE_MM:.3f} | {r['n_defects']} | {_fmt(r['spall_dch_m'], '.3f')} | "
            f"{r['export_bytes'] / 1e6:.0f}, {r.get('export_points', 0):,} | "
            f"{wall_t} | {rss_t} |"
        )
    lines += [
        "",
        "Per stage (points per second = points / wall; CPU includes the LAZ threads and, for "
        "the tiles, the workers):",
        "",
        "| points | stage | wall (s) | CPU (s) | points/s (wall) | CPU µs/point |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        for name, st in r["stages"].items():
            lines.append(
                f"| {r['n']:,} | {name} | {st['wall_s']:.1f} | {st['cpu_s']:.1f} | "
                f"{st['points'] / max(st['wall_s'], 1e-9):,.0f} | "
                f"{st['cpu_s'] / max(st['points'], 1) * 1e6:.3f} |"
            )
        g = r["gen"]
        lines.append(
            f"| {r['n']:,} | (generation, not in the target) | {g['gen_wall_s']:.1f} | "
            f"{g['gen_cpu_s']:.1f} | {r['n'] / max(g['gen_wall_s'], 1e-9):,.0f} | "
            f"{g['gen_cpu_s'] / r['n'] * 1e6:.3f} |"
        )
    if eq is None:
        return "\n".join(lines)
    lines += [
        "",
        f"Equality with the in-memory path on a curved {eq['n']:,}-point cloud (the stream fits "
        "on its 2 M-point reservoir sample, the in-memory path on every point): "
        f"mode {eq['mode'][0]} / {eq['mode'][1]}, axis direction {eq['axis_deg']:.6f}° apart, "
        f"radius {eq['radius_mm']:.4f} mm apart, rms {eq['rms_mm']:.4f} mm apart (noise "
        f"{eq['noise_mm']:.2f} mm), defects {eq['defects'][0]} / {eq['defects'][1]}, centroids at "
        f"most {eq['centroid_cells']:.3f} cells apart (cell {eq['cell_m'][0]:.4f} m / "
        f"{eq['cell_m'][1]:.4f} m).",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
