"""Drift correction (paper 002) on the project's synthetic indoor trajectory, against truth.

A 300-frame walk through corridor and rooms (services/localization/synthetic.py): the "real"
photo at the true pose, the flat-shaded model render + XYZ map at the drifted pose (1–90 px).
For each configuration: share of frames localised (≥ min_inliers), median RMSE before/after
(paper 002 §4.9, on the inliers), median true rotation and camera-centre error against the
ground truth (the paper could not measure these), median time per frame on one core
(`cv2.setNumThreads(1)`; two worker processes, one frame each at a time, on 2 cores).

The default configuration runs on every frame; a reduced grid (template variants, the descriptor
detectors with the gradient adapter) on an
evenly spaced subset. Env: LOCALIZE_BENCH_FRAMES (300), LOCALIZE_BENCH_GRID_FRAMES (24),
LOCALIZE_BENCH_WORKERS (2). Writes the "Localization" section of bench/RESULTS.md.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench._results import machine_description, write_section  # noqa: E402

FRAMES = int(os.environ.get("LOCALIZE_BENCH_FRAMES", "300"))
GRID_FRAMES = int(os.environ.get("LOCALIZE_BENCH_GRID_FRAMES", "24"))
WORKERS = int(os.environ.get("LOCALIZE_BENCH_WORKERS", "2"))
SEED = 0

_SCENE = None
# The previous default's full run (bench/RESULTS.md, 2026-12-13 12:23 UTC, same data and
# scoring; 35 min, so not re-run): the row this change is measured against.
PREVIOUS_DEFAULT = (
    "| previous default (kaze + gradient + p3p), all 300 frames, run of 2026-12-13 | "
    "209/300 (70 %) | not counted | 13.0 | 1.32 | 0.421 (p90 2.12) | 3.9 | 192 | 7024 |"
)


def _frame(index: int):  # noqa: ANN202
    from services.localization import synthetic as sy

    global _SCENE
    if _SCENE is None:
        _SCENE = sy.indoor_scene()
    traj = sy.drifting_trajectory(FRAMES, seed=SEED)
    return sy.make_frame(_SCENE, traj[index], sy.intrinsics(), seed=SEED)


def _run(job: tuple[int, dict]) -> dict:
    import cv2

    from services.geometry.camera import camera_center, rotation_angle_deg
    from services.localization import pipeline as pl

    cv2.setNumThreads(1)
    index, kw = job
    fp = _frame(index)
    f = fp.frame
    r = pl.localize(fp.photo, fp.render, fp.xyz, fp.K, f.R_drifted, f.t_drifted, pl.Params(**kw))
    out = {"ok": r.status == "ok", "ms": r.elapsed_ms, "before": r.rmse_before_px,
           "after": r.rmse_after_px, "inliers": r.inliers}  # fmt: skip
    if r.status == "ok":
        out["rot"] = rotation_angle_deg(r.R_cam_from_world, f.R_true)
        out["trans"] = float(np.linalg.norm(camera_center(r.R_cam_from_world, r.t_cam_from_world)
                                            - camera_center(f.R_true, f.t_true)))  # fmt: skip
    return out


def _med(rows: list[dict], key: str) -> float:
    vals = [r[key] for r in rows if r.get(key) is not None]
    return float(np.median(vals)) if vals else float("nan")


def evaluate(pool, indices: list[int], kw: dict) -> dict:  # noqa: ANN001
    rows = pool.map(_run, [(i, kw) for i in indices], chunksize=1)
    ok = [r for r in rows if r["ok"]]
    return {
        "n": len(rows), "ok": len(ok), "share": len(ok) / len(rows),
        "before": _med(ok, "before"), "after": _med(ok, "after"),
        "rot": _med(ok, "rot"), "trans_cm": 100 * _med(ok, "trans"),
        "p90_rot": float(np.percentile([r["rot"] for r in ok], 90)) if ok else float("nan"),
        "wrong": sum(r["rot"] > 1.0 for r in ok),
        "ms": _med(rows, "ms"), "inliers": _med(ok, "inliers"),
    }  # fmt: skip


def row(name: str, s: dict) -> str:
    return (f"| {name} | {s['ok']}/{s['n']} ({100 * s['share']:.0f} %) | {s['wrong']} | "
            f"{s['before']:.1f} | "
            f"{s['after']:.2f} | {s['rot']:.3f} (p90 {s['p90_rot']:.2f}) | {s['trans_cm']:.1f} | "
            f"{s['inliers']:.0f} | {s['ms']:.0f} |")  # fmt: skip


def main() -> None:
    from services.localization import pipeline as pl

    head = ("| configuration | localised | of those > 1° off | RMSE before (px, median) | "
            "RMSE after (px, median) | rotation error (°, median) | centre error (cm, median) | "
            "inliers (median) | ms / frame (median, 1 core) |\n"
            "|---|---|---|---|---|---|---|---|---|")  # fmt: skip
    default = f"{pl.DEFAULT_DETECTOR} + {pl.DEFAULT_ADAPTER}"
    lines = []
    t0 = time.perf_counter()
    with mp.get_context("fork").Pool(WORKERS) as pool:
        full = evaluate(pool, list(range(FRAMES)), {})
        lines.append(row(f"**default ({default}), all {FRAMES} frames**", full))
        print(lines[-1], flush=True)
        lines.append(PREVIOUS_DEFAULT)
        sub = list(np.linspace(0, FRAMES - 1, min(GRID_FRAMES, FRAMES)).astype(int))
        grid: list[dict] = [{}, {"shift_prior": False}, {"adapter": "clahe"},
                            {"max_rotation_std_deg": 1.0}]  # fmt: skip
        grid += [{"detector": d, "adapter": "gradient"} for d in ("kaze", "akaze", "sift", "orb")]
        for kw in grid:
            s = evaluate(pool, sub, kw)
            name = ", ".join(f"{k}={v}" for k, v in kw.items()) or "default"
            lines.append(row(f"{name} ({len(sub)} frames)", s))
            print(lines[-1], flush=True)
    wall = time.perf_counter() - t0
    body = f"""Paper 002 on its HoloLens data (MATLAB, offline, KAZE + CycleGAN, P3P + MSAC 2 px / 2000 / 99 %):
1,010 of 1,408 frames localised (72 %; 398 had < 10 inliers), RMSE before 1–90 px, after 1–2 px,
no ground truth for rotation/translation, no timing. Targets of issue 6: ≥ 95 % localised, median
RMSE after ≤ 1 px, median rotation error ≤ 0.2°, ≤ 300 ms per 760×428 frame on one core.

Ours: the project's synthetic 300-frame indoor walk (`services/localization/synthetic.py`,
seed {SEED}, 760×428, drift 1–90 px), `bench/localize.py`, wall time {wall / 60:.1f} min.
Default = `detector=template` (services/localization/dense.py): render edge points lifted
through the XYZ map, found in the photo by NCC of log-gradient patches in windows around their
predicted places (phase-correlation shift, half resolution ±20 px, then full resolution ±3 px
around the re-projection, twice), weighted robust Gauss–Newton pose fit (an edge point counts
only across its edge), and a frame is refused when the fit's rotation uncertainty for 1 px of
noise exceeds 0.25° (`max_rotation_std_deg`). The grid rows change one thing from it on an
evenly spaced subset; `detector=kaze, adapter=gradient` is the previous default (KAZE +
gradient adapter + P3P/MSAC with search window, shift prior and guided re-matching).
"Localised" is the pipeline's own verdict (status ok); "> 1° off" counts those whose true
rotation error exceeds 1°. RMSE after is over the inliers; for template edge points it is the
distance across the edge.

{head}
""" + "\n".join(lines)
    print(body)
    write_section("Localization", body, machine_description())


if __name__ == "__main__":
    main()
