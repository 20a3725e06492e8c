"""Tunnel inspection geometry (issue 7, paper 000), beside pyransac3d's cylinder on the same data.

Synthetic Blue Mountain dam tunnels (300 m, 7 m diameter, survey coordinates around UTM
500 000 / 7 000 000) with 5 mm noise and 20 % outliers, a 25 mm spall and a 35 mm bulge:
- straight, 1M and 10M points: fit time, axis angle error, axis offset, radius error,
  rms/noise, deviation + unrolling time (coordinates, grid, defects, both PNGs), peak RSS;
- curved (radius 1500 m), 1M points: the chained axis's residual against the noise;
- the spall: distance of the reported defect from the placed one (chainage, angle);
- pyransac3d 0.7 `Cylinder.fit` on the same points with a small iteration budget (each of its
  iterations scores every point in Python-level numpy: ~1.5 s per iteration at 1M here);
- rigs: rig pose error of the joint registration (eq. 1) vs camera-by-camera PnP.

Each size runs in its own process, so peak memory (ru_maxrss) is that case's.
Targets (issue 7): 1M ≤ 2.5 s, 10M ≤ 10 s; axis ≤ 0.001°, radius ≤ 0.2 mm; curved residual
≤ 1.5× noise; spall within 0.25 m and 3°.
Writes the "Tunnel inspection" section of bench/RESULTS.md. BENCH_TUNNEL_SIZES (e.g. "1e6")
shortens the run; BENCH_PYRANSAC_ITER sets pyransac3d's iterations (default 10 at 1M, 2 at 10M).
"""

from __future__ import annotations

import json
import math
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench._results import machine_description, write_section  # noqa: E402

NOISE_MM = 5.0


def _axis_errors(point, direction, truth_point, truth_dir, length):
    d, td = np.asarray(direction), np.asarray(truth_dir)
    ang = math.degrees(math.acos(min(1.0, abs(float(d @ td)))))
    # the largest distance between the two axes over the tunnel's length
    offs = []
    for s in (0.0, length):
        p = np.asarray(truth_point) + s * td
        q = p - np.asarray(point)
        offs.append(float(np.linalg.norm(q - (q @ d) * d)))
    return ang, max(offs) * 1000


def run_case(kind: str, n: int) -> dict:
    from services.inspection import tunnel, unroll
    from services.inspection.synthetic import make_tunnel

    curve = 1500.0 if kind == "curved" else None
    t = make_tunnel(n, curve_radius_m=curve, seed=42)
    offset = np.floor(t.points.min(axis=0))
    X = (t.points - offset).astype(np.float32)
    truth = t.truth
    del t.points
    out: dict = {"kind": kind, "n": n}
    t0, c0 = time.perf_counter(), time.process_time()
    fit = tunnel.fit_tunnel(X, np.random.default_rng(0))
    out["fit_s"] = time.perf_counter() - t0
    out["fit_cpu_s"] = time.process_time() - c0
    t1 = time.perf_counter()
    coords = tunnel.coordinates(X, fit)
    summary = tunnel.fit_summary(fit, offset, coords)
    grid, flat, keep = unroll.build_grid(
        coords.chainage,
        coords.angle_deg,
        coords.deviation_mm,
        radius_m=summary["radius"],
        length_m=summary["length_m"],
        colors=t.colors,
    )
    defects = unroll.find_defects(
        grid, flat, keep, coords.chainage, coords.angle_deg, coords.deviation_mm, tolerance_mm=15
    )
    for layer in ("deviation", "rgb"):
        unroll.render_png(grid, layer, tolerance_mm=15)
    out["unroll_s"] = time.perf_counter() - t1
    out["mode"] = summary["mode"]
    out["rms_mm"] = summary["rms_mm"]
    out["inlier_ratio"] = summary["inlier_ratio"]
    out["n_defects"] = len(defects)
    if kind == "straight":
        ang, off = _axis_errors(
            np.asarray(summary["axis_point"]),
            summary["axis_direction"],
            truth["axis_point"],
            truth["axis_direction"],
            truth["length_m"],
        )
        out["axis_deg"], out["axis_offset_mm"] = ang, off
        out["radius_err_mm"] = abs(summary["radius"] - truth["radius_m"]) * 1000
    spall = next(d for d in truth["defects"] if d["depth_mm"] > 0)
    found = [d for d in defects if d["peak_mm"] > 0]
    if found:
        best = min(
            found,
            key=lambda d: (
                abs(d["chainage_m"] - spall["chainage_m"])
                + abs((d["angle_deg"] - spall["angle_deg"] + 180) % 360 - 180) / 10
            ),
        )
        out["spall_dch_m"] = abs(best["chainage_m"] - spall["chainage_m"])
        out["spall_dang_deg"] = abs((best["angle_deg"] - spall["angle_deg"] + 180) % 360 - 180)
        out["spall_peak_mm"] = best["peak_mm"]
    else:
        out["spall_dch_m"] = out["spall_dang_deg"] = None
    if kind == "straight":
        out.update(_pyransac(X, offset, truth))
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


def _pyransac(X: np.ndarray, offset: np.ndarray, truth: dict) -> dict:
    try:
        import pyransac3d
    except ImportError:
        return {"pyr_error": "pyransac3d not installed"}
    # ~1.5 s per iteration per million points: 10 iterations at 1M, 2 at 10M
    default = max(2, round(10 * 1_000_000 / len(X)))
    iterations = int(os.environ.get("BENCH_PYRANSAC_ITER", str(default)))
    pts = X.astype(np.float64)
    t0 = time.perf_counter()
    res = pyransac3d.Cylinder().fit(pts, thresh=3 * NOISE_MM / 1000, maxIteration=iterations)
    el = time.perf_counter() - t0
    centre, axis, radius = np.asarray(res[0]), np.asarray(res[1]), float(res[2])
    if not np.all(np.isfinite(axis)) or np.linalg.norm(axis) == 0:
        return {"pyr_s": el, "pyr_iter": iterations, "pyr_error": "no model"}
    axis = axis / np.linalg.norm(axis)
    ang, off = _axis_errors(
        centre + offset, axis, truth["axis_point"], truth["axis_direction"], truth["length_m"]
    )
    return {
        "pyr_s": el,
        "pyr_iter": iterations,
        "pyr_axis_deg": ang,
        "pyr_axis_offset_mm": off,
        "pyr_radius_err_mm": abs(radius - truth["radius_m"]) * 1000,
    }


def run_rigs(trials: int = 40) -> dict:
    from services.inspection import rigs
    from services.inspection.synthetic import make_rig_capture

    out = {}
    for label, counts in (
        ("12 keypoints per camera", 12),
        ("sparse: 8,8,8,3,2,8,8", (8, 8, 8, 3, 2, 8, 8)),
    ):
        joint_pos, joint_rot, single_pos, single_rot, t_joint = [], [], [], [], []
        for seed in range(trials):
            scene = make_rig_capture(seed=seed, points_per_camera=counts, noise_px=1.0)
            model = rigs.RigModel(scene.K, scene.sizes, scene.R_cam_from_rig, scene.t_cam_from_rig)
            truth = rigs.Pose(scene.R_rig_from_world, scene.t_rig_from_world)
            t0 = time.perf_counter()
            joint = rigs.register_joint(model, scene.uv, scene.X, scene.cam)
            t_joint.append(time.perf_counter() - t0)
            r, p = rigs.pose_difference(joint.rig_from_world, truth)
            joint_rot.append(r)
            joint_pos.append(p)
            for i, pose in rigs.register_single(model, scene.uv, scene.X, scene.cam).items():
                r, p = rigs.pose_difference(rigs.rig_from_camera_pose(model, i, pose), truth)
                single_rot.append(r)
                single_pos.append(p)
        out[label] = {
            "joint_pos_mm": 1000 * float(np.median(joint_pos)),
            "joint_rot_deg": float(np.median(joint_rot)),
            "single_pos_mm": 1000 * float(np.median(single_pos)),
            "single_rot_deg": float(np.median(single_rot)),
            "joint_ms": 1000 * float(np.median(t_joint)),
        }
    return out


def _fmt(v, spec):
    return "—" if v is None else format(v, spec)


def main() -> None:
    if len(sys.argv) == 4 and sys.argv[1] == "--case":
        print(json.dumps(run_case(sys.argv[2], int(float(sys.argv[3])))))
        return
    sizes = [int(float(s)) for s in os.environ.get("BENCH_TUNNEL_SIZES", "1e6,1e7").split(",")]
    cases = [("straight", n) for n in sizes] + [("curved", 1_000_000)]
    results = []
    for kind, n in cases:
        proc = subprocess.run(
            [sys.executable, __file__, "--case", kind, str(n)],
            capture_output=True,
            text=True,
            check=True,
            cwd=ROOT,
        )
        results.append(json.loads(proc.stdout.strip().splitlines()[-1]))
        print(results[-1], flush=True)
    rig = run_rigs()
    print(rig)
    load = os.getloadavg()
    lines = [
        "Synthetic 300 m × 7 m tunnels at UTM-scale coordinates, 5 mm noise, 20 % outliers "
        "(uniform inside the tunnel), a 25 mm spall and a 35 mm bulge; `fit_tunnel` in auto "
        "mode (PCA → MLESAC → Tukey IRLS → LM on the point-to-cylinder distance; chained 10 m "
        "segments when the cross-sections stray from one axis). Fit time excludes generation "
        "and I/O. Targets: 1M ≤ 2.5 s, 10M ≤ 10 s, axis ≤ 0.001°, radius ≤ 0.2 mm.",
        "",
        f"Load average at the end of the run: {load[0]:.1f} on 2 cores (other sessions' "
        "benchmarks ran at the same time, so wall times are inflated; CPU time is the process's "
        "own, all threads).",
        "",
        "| tunnel | points | fit wall (s) | fit CPU (s) | axis error (°) | axis offset (mm) | radius error (mm) | rms / noise | deviation + unrolling (s) | spall Δchainage (m) | spall Δangle (°) | peak RSS (MB) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        lines.append(
            f"| {r['kind']} ({r['mode']}) | {r['n']:,} | {r['fit_s']:.2f} | {r['fit_cpu_s']:.2f} | "
            f"{_fmt(r.get('axis_deg'), '.6f')} | {_fmt(r.get('axis_offset_mm'), '.3f')} | "
            f"{_fmt(r.get('radius_err_mm'), '.4f')} | {r['rms_mm'] / NOISE_MM:.3f} | "
            f"{r['unroll_s']:.2f} | {_fmt(r['spall_dch_m'], '.3f')} | "
            f"{_fmt(r['spall_dang_deg'], '.2f')} | {r['peak_rss_mb']:.0f} |"
        )
    lines += [
        "",
        "pyransac3d 0.7 `Cylinder.fit` on the same points (thresh 15 mm = 3σ). Its 3-point "
        "model takes the normal of the plane through 3 random points as the axis, which a long "
        "tunnel almost never offers, and every iteration scores all points, so only a few "
        "iterations fit in a run (its default of 10 000 would take hours):",
        "",
        "| points | iterations | time (s) | axis error (°) | axis offset (mm) | radius error (mm) |",
        "|---|---|---|---|---|---|",
    ]
    for r in results:
        if r["kind"] != "straight":
            continue
        if "pyr_error" in r:
            lines.append(
                f"| {r['n']:,} | {r.get('pyr_iter', '—')} | {_fmt(r.get('pyr_s'), '.1f')} | {r['pyr_error']} | | |"
            )
            continue
        lines.append(
            f"| {r['n']:,} | {r['pyr_iter']} | {r['pyr_s']:.1f} | {r['pyr_axis_deg']:.3f} | "
            f"{r['pyr_axis_offset_mm']:.0f} | {r['pyr_radius_err_mm']:.0f} |"
        )
    lines += [
        "",
        "A 100M-point streamed run was not made: the synthetic generator holds the whole cloud in "
        "float64 (~10 GB of temporaries at 100M) and generating, writing and re-reading it would "
        "take most of the ~10-minute budget on 2 shared cores; the fit itself subsamples (MLESAC "
        "200k, IRLS 60k, LM ≤ 600k inliers) and the per-point passes run in 2M-point chunks.",
        "",
        "Rigs: 7 cameras on a 0.25 m ring looking outward at a 3.5 m lining, 1 px noise, 40 "
        "seeded captures; rig pose error (medians) of the joint generalized absolute pose "
        "(pycolmap, eq. 1) vs the rig pose implied by each camera's own PnP (cameras with ≥ 6 "
        "keypoints):",
        "",
        "| keypoints | joint position (mm) | joint rotation (°) | single-camera position (mm) | single-camera rotation (°) | joint solve (ms) |",
        "|---|---|---|---|---|---|",
    ]
    for label, v in rig.items():
        lines.append(
            f"| {label} | {v['joint_pos_mm']:.1f} | {v['joint_rot_deg']:.3f} | "
            f"{v['single_pos_mm']:.1f} | {v['single_rot_deg']:.3f} | {v['joint_ms']:.1f} |"
        )
    write_section("Tunnel inspection", "\n".join(lines), machine_description())


if __name__ == "__main__":
    main()
