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

Real photos (issue 14): the four Sceaux castle photos (../shared/data/sceaux-mesh, read in
place) × LOCALIZE_REAL_DRIFTS seeded drifts each (0.5–2°, 1–3 % of the distance), against grey
Lambertian renders + XYZ maps of the untextured mesh at the drifted pose
(tests/support/sceaux.py), scored by the true reprojection RMSE of the mesh vertices the true
pose sees; the previous default (template) and KAZE + gradient on LOCALIZE_REAL_BASELINE of
those frames. Writes the "Localization on real photos (issue 14)" section.
LOCALIZE_BENCH_PART: all (default), real or synthetic.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

# one core means one thread: OpenBLAS would otherwise thread numpy's larger products, and
# process_time counts every thread (set before numpy loads it)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench._results import machine_description, write_section  # noqa: E402

FRAMES = int(os.environ.get("LOCALIZE_BENCH_FRAMES", "300"))
GRID_FRAMES = int(os.environ.get("LOCALIZE_BENCH_GRID_FRAMES", "24"))
WORKERS = int(os.environ.get("LOCALIZE_BENCH_WORKERS", "2"))
SEED = 0
REAL_DRIFTS = int(os.environ.get("LOCALIZE_REAL_DRIFTS", "12"))
REAL_BASELINE = int(os.environ.get("LOCALIZE_REAL_BASELINE", "12"))
PART = os.environ.get("LOCALIZE_BENCH_PART", "all")
REAL_SEED = 1014
REAL_SYNTH = int(os.environ.get("LOCALIZE_REAL_SYNTH", "48"))

_SCENE = None
# Earlier defaults' full runs (bench/RESULTS.md, same data and scoring; not re-run): the rows
# this one is measured against.
PREVIOUS_RUNS = (
    "| default (auto + none), all 300 frames, run of 2026-12-17 13:29 UTC (another machine: AMD "
    "EPYC; load 3.0–6.8), not re-run | 253/300 (84 %) | 3 | 9.4 | 0.45 | 0.074 (p90 0.22) | 0.6 | "
    "300 | 464 |",
    "| template before multi-prior search and inlier-share test, all 300 frames, run of "
    "2026-12-13 13:52 UTC | 250/300 (83 %) | 11 | 9.4 | 0.46 | 0.078 (p90 0.32) | 0.6 | 297 | 155 |",
    "| kaze + gradient + p3p (default before template), all 300 frames, run of 2026-12-13 "
    "12:23 UTC | 209/300 (70 %) | not counted | 13.0 | 1.32 | 0.421 (p90 2.12) | 3.9 | 192 | 7024 |",
)


def _frame(index: int):  # noqa: ANN202
    from services.localization import synthetic as sy

    global _SCENE
    if _SCENE is None:
        _SCENE = sy.indoor_scene()
    traj = sy.drifting_trajectory(FRAMES, seed=SEED)
    return sy.make_frame(_SCENE, traj[index], sy.intrinsics(), seed=SEED)


def true_pose_std_deg(fp) -> float:  # noqa: ANN001
    """The template matcher's rotation uncertainty (° for 1 px of matching noise) at the TRUE
    pose: the render's edge points matched in the photo ±3 px around their true projections,
    fitted from the truth (dense.fit_pose). Above `max_rotation_std_deg` the scene's edges do
    not fix the pose even with the answer known: refusing that frame is right."""
    from services.geometry.camera import camera_center, project_points
    from services.localization import adapters, dense

    f = fp.frame
    g_photo, g_render = adapters.adapt("none", fp.photo, fp.render)
    s = dense.edge_samples(g_render, fp.xyz, camera_center(f.R_drifted, f.t_drifted))
    if len(s.xy) < 6:
        return float("inf")
    predicted = project_points(s.points_world, fp.K, f.R_true, f.t_true)
    m, score = dense.match_templates(
        dense.log_gradient(g_photo), dense.log_gradient(g_render), s.xy, predicted,
        half=dense.FINE_HALF, search=dense.FINE_SEARCH,
    )  # fmt: skip
    ok = np.isfinite(m[:, 0]) & (score > dense.MIN_SCORE) & (s.weights.sum(1) > 0)
    if ok.sum() < 6:
        return float("inf")
    fit = dense.fit_pose(s.points_world[ok], m[ok], s.weights[ok], s.axes[ok], fp.K, f.R_true,
                         f.t_true, scales=(3.0, 2.0, 1.5, 1.5), kernel="tukey")  # fmt: skip
    return dense.rotation_std_deg(fit.hessian)


def _run(job: tuple[int, dict, bool]) -> dict:
    import cv2

    from services.geometry.camera import camera_center, rotation_angle_deg
    from services.localization import pipeline as pl

    cv2.setNumThreads(1)
    index, kw, truth = job
    fp = _frame(index)
    f = fp.frame
    c0 = time.process_time()
    r = pl.localize(fp.photo, fp.render, fp.xyz, fp.K, f.R_drifted, f.t_drifted, pl.Params(**kw))
    cpu_ms = (time.process_time() - c0) * 1000.0
    out = {"index": index, "ok": r.status == "ok", "ms": r.elapsed_ms, "cpu_ms": cpu_ms,
           "before": r.rmse_before_px, "after": r.rmse_after_px, "inliers": r.inliers,
           "drift_deg": rotation_angle_deg(f.R_drifted, f.R_true), "drift_px": f.drift_px}  # fmt: skip
    if truth:
        out["true_std"] = true_pose_std_deg(fp)
    if r.status == "ok":
        out["rot"] = rotation_angle_deg(r.R_cam_from_world, f.R_true)
        out["trans"] = float(np.linalg.norm(camera_center(r.R_cam_from_world, r.t_cam_from_world)
                                            - camera_center(f.R_true, f.t_true)))  # fmt: skip
    return out


def _med(rows: list[dict], key: str) -> float:
    vals = [r[key] for r in rows if r.get(key) is not None]
    return float(np.median(vals)) if vals else float("nan")


def evaluate(pool, indices: list[int], kw: dict, truth: bool = False) -> dict:  # noqa: ANN001
    rows = pool.map(_run, [(i, kw, truth) for i in indices], chunksize=1)
    ok = [r for r in rows if r["ok"]]
    return {"rows": rows,
        "n": len(rows), "ok": len(ok), "share": len(ok) / len(rows),
        "before": _med(ok, "before"), "after": _med(ok, "after"),
        "rot": _med(ok, "rot"), "trans_cm": 100 * _med(ok, "trans"),
        "p90_rot": float(np.percentile([r["rot"] for r in ok], 90)) if ok else float("nan"),
        "wrong": sum(r["rot"] > 1.0 for r in ok),
        "ms": _med(rows, "ms"), "cpu_ms": _med(rows, "cpu_ms"), "inliers": _med(ok, "inliers"),
        "p90_ms": float(np.percentile([r["ms"] for r in rows], 90)),
    }  # fmt: skip


def row(name: str, s: dict) -> str:
    return (f"| {name} | {s['ok']}/{s['n']} ({100 * s['share']:.0f} %) | {s['wrong']} | "
            f"{s['before']:.1f} | "
            f"{s['after']:.2f} | {s['rot']:.3f} (p90 {s['p90_rot']:.2f}) | {s['trans_cm']:.1f} | "
            f"{s['inliers']:.0f} | {s['ms']:.0f} |")  # fmt: skip


def ranges(indices: list[int]) -> str:
    """[3, 4, 5, 9] → "3–5, 9"."""
    out, run = [], []
    for i in sorted(indices):
        if run and i == run[-1] + 1:
            run.append(i)
            continue
        if run:
            out.append(f"{run[0]}–{run[-1]}" if len(run) > 1 else f"{run[0]}")
        run = [i]
    if run:
        out.append(f"{run[0]}–{run[-1]}" if len(run) > 1 else f"{run[0]}")
    return ", ".join(out) or "none"


def analysis(full: dict, gate_deg: float) -> str:
    """Targets, what the refused and the wrongly accepted frames are, and what share is
    achievable at all: numbers from this run's rows."""
    rows = full["rows"]
    n = len(rows)
    und = [r for r in rows if not r["true_std"] <= gate_deg]
    det = [r for r in rows if r["true_std"] <= gate_deg]
    correct = [r for r in rows if r["ok"] and r["rot"] <= 1.0]
    wrong = [r for r in rows if r["ok"] and r["rot"] > 1.0]
    refused_det = [r for r in det if not r["ok"]]
    und_ok = [r for r in und if r["ok"] and r["rot"] <= 1.0]
    no_edge = [r for r in und if not np.isfinite(r["true_std"])]

    def met(ok: bool) -> str:
        return "met" if ok else "not met"

    def idx(rs: list[dict]) -> str:
        return ranges([r["index"] for r in rs])

    def big(rs: list[dict]) -> str:
        d = [r["drift_px"] for r in rs]
        return f"{min(d):.0f}–{max(d):.0f} px" if d else "–"

    share = full["share"]
    reach = (
        "; the 95 % target is out of reach on this trajectory without accepting poses the "
        "scene does not determine"
        if len(det) < 0.95 * n
        else ""
    )
    return f"""Targets (default, all {n} frames): ≥ 95 % localised — {met(share >= 0.95)} \
({full["ok"]}/{n}, {100 * share:.1f} %; {len(correct)} within 1° of the truth); median RMSE after \
≤ 1 px — {met(full["after"] <= 1.0)} ({full["after"]:.2f} px); median rotation error ≤ 0.2° — \
{met(full["rot"] <= 0.2)} ({full["rot"]:.3f}°, p90 {full["p90_rot"]:.2f}°); ≤ 300 ms per frame on \
one core — {met(full["ms"] <= 300)} ({full["ms"]:.0f} ms median, p90 {full["p90_ms"]:.0f} ms).

What is achievable: at the TRUE pose (the render's edge points matched ±3 px around their true
projections, fitted from the truth; `true_pose_std_deg` in this script), {len(und)} of {n} frames \
have a rotation uncertainty above `max_rotation_std_deg` = {gate_deg}° ({
        sum(r["true_std"] > 1.0 for r in und)
    } of them above 1°, {len(no_edge)} with fewer than 6 usable edge points): frames \
{idx(und)}. Their edges do not fix the pose even when the answer is known — views of a doorway, \
a pilaster or a wall corner on plain walls, whose edges are all nearly parallel — so refusing \
them is right, and at most {len(det)}/{n} ({100 * len(det) / n:.1f} %) frames can be localised \
at this gate{reach}. Of the {len(det)} determined frames, {
        sum(r["ok"] and r["rot"] <= 1.0 for r in det)
    } are localised within 1°; {len(refused_det)} are refused (frames \
{idx(refused_det)}; drift {big(refused_det)}); {sum(r["ok"] and r["rot"] > 1.0 for r in det)} are \
accepted more than 1° off. Of the undetermined ones, {len(und_ok)} are still localised within 1° \
(their fit at the found pose happened to be certain enough) and \
{sum(r["ok"] and r["rot"] > 1.0 for r in und)} accepted more than 1° off.

Wrongly accepted (> 1° off): {len(wrong)} frame(s): {idx(wrong)} (true rotation errors \
{", ".join(f"{r['rot']:.1f}°" for r in wrong) or "–"}; drift {big(wrong)}): the coarse search \
settled on a pose whose edges line up with other edges (repeated bays, parallel walls) \
consistently enough that neither the rotation uncertainty nor the inlier share refuses it.
"""


def load_note(loads: list[float]) -> str:
    cores = os.cpu_count() or 1
    hi = max(loads)
    note = (f"Load: 1-minute load average {min(loads):.1f}–{hi:.1f} during the run on {cores} "
            f"cores, {WORKERS} of them taken by this benchmark's workers.")  # fmt: skip
    if hi > cores + 0.5:
        note += (" Other work shared the cores, so every ms column is an upper bound (a frame "
                 "waited for a core part of the time).")  # fmt: skip
    return note


def main() -> None:
    from services.localization import pipeline as pl

    head = ("| configuration | localised | of those > 1° off | RMSE before (px, median) | "
            "RMSE after (px, median) | rotation error (°, median) | centre error (cm, median) | "
            "inliers (median) | ms / frame (median, 1 core) |\n"
            "|---|---|---|---|---|---|---|---|---|")  # fmt: skip
    default = f"{pl.DEFAULT_DETECTOR} + {pl.DEFAULT_ADAPTER}"
    lines = []
    loads = [os.getloadavg()[0]]
    t0 = time.perf_counter()
    with mp.get_context("fork").Pool(WORKERS) as pool:
        full = evaluate(pool, list(range(FRAMES)), {}, truth=True)
        loads.append(os.getloadavg()[0])
        lines.append(row(f"**default ({default}), all {FRAMES} frames**", full))
        print(lines[-1], flush=True)
        lines.extend(PREVIOUS_RUNS if FRAMES == 300 else ())
        sub = list(np.linspace(0, FRAMES - 1, min(GRID_FRAMES, FRAMES)).astype(int))
        grid: list[dict] = [{}, {"shift_prior": False}, {"adapter": "clahe"},
                            {"max_rotation_std_deg": 1.0}, {"min_inlier_share": 0.0}]  # fmt: skip
        grid += [{"detector": d, "adapter": "gradient"} for d in ("kaze", "akaze", "sift", "orb")]
        for kw in grid:
            s = evaluate(pool, sub, kw)
            loads.append(os.getloadavg()[0])
            name = ", ".join(f"{k}={v}" for k, v in kw.items()) or "default"
            lines.append(row(f"{name} ({len(sub)} frames)", s))
            print(lines[-1], flush=True)
    wall = time.perf_counter() - t0
    gate = pl.Params().max_rotation_std_deg
    body = (
        f"""Paper 002 on its HoloLens data (MATLAB, offline, KAZE + CycleGAN, P3P + MSAC 2 px / 2000 / 99 %):
1,010 of 1,408 frames localised (72 %; 398 had < 10 inliers), RMSE before 1–90 px, after 1–2 px,
no ground truth for rotation/translation, no timing. Targets of issue 6: ≥ 95 % localised, median
RMSE after ≤ 1 px, median rotation error ≤ 0.2°, ≤ 300 ms per 760×428 frame on one core.

Ours: the project's synthetic {FRAMES}-frame indoor walk (`services/localization/synthetic.py`,
seed {SEED}, 760×428, drift 1–90 px), `bench/localize.py`, wall time {wall / 60:.1f} min.
Default = `detector=template` (services/localization/dense.py): render edge points lifted
through the XYZ map, found in the photo by NCC of log-gradient patches in windows around their
predicted places, coarse to fine. Coarse, at half resolution: one pose per prior — the
phase-correlation shift (±20 px), the two best peaks of a global log-gradient NCC at quarter
resolution (±20 px) and no shift (±40 px) — each scored by `dense.alignment_score` (mean NCC of
the render's edge patches with the photo's where the pose puts them); the best two matched again
±8 px around their re-projection and the better kept. Fine: full resolution ±3 px around the
re-projection, twice. Each fit is a weighted robust Gauss–Newton fit (an edge point counts only
across its edge). A frame is refused when the fit's rotation uncertainty for 1 px of noise
exceeds {gate}° (`max_rotation_std_deg`) or fewer than {pl.Params().min_inlier_share:.0%} of the
fine matches are inliers (`min_inlier_share`). The grid rows change one thing from it on an
evenly spaced subset; `detector=kaze, adapter=gradient` is the default before the template
matcher (KAZE + gradient adapter + P3P/MSAC with search window, shift prior and guided
re-matching). "Localised" is the pipeline's own verdict (status ok); "> 1° off" counts those
whose true rotation error exceeds 1°. RMSE after is over the inliers; for template edge points
it is the distance across the edge.

{head}
"""
        + "\n".join(lines)
        + "\n\n"
        + analysis(full, gate)
        + f"\nCPU time of the default (the worker's `time.process_time`, one thread; the ms "
        f"column is wall time): median {full['cpu_ms']:.0f} ms per frame, p90 "
        f"{np.percentile([r['cpu_ms'] for r in full['rows']], 90):.0f} ms.\n\n" + load_note(loads)
    )
    print(body)
    write_section("Localization", body, machine_description())


# ----------------------------------------------------------------------------- real photos

_REAL = None


def _real_frame(index: int):  # noqa: ANN202
    """Frame `index`: photo index % 4, drift number index // 4, seeded by both."""
    sys.path.insert(0, str(ROOT))
    from tests.support import sceaux

    global _REAL
    if _REAL is None:
        _REAL = sceaux.scene()
    view = _REAL.views[index % 4]
    rng = np.random.default_rng([REAL_SEED, index])
    return _REAL, view, _REAL.drift(view, rng)


# The defaults before this change, same 48 frames and scoring (bench/RESULTS.md; their code is
# gone, not re-run): auto with nearest-edge ICP edges (06:41 UTC), then auto with moving edges
# and the share gate at 0.25 (10:23 UTC, load 12–26).
REAL_PREVIOUS = (
    "| auto with nearest-edge ICP edges, all 48 frames, run of 2026-12-17 "
    "06:41 UTC, not re-run | 48 | 25 (52 %) | 15 (31 %) | 0 (0.0 %) | 18.7 | 1.73 | "
    "1.09 (p90 1.44) |",
    "| auto with moving edges, no coherence climb, share ≥ 0.25, all 48 frames, run of "
    "2026-12-17 10:23 UTC, not re-run | 48 | 24 (50 %) | 17 (35 %) | 1 (2.1 %) | 18.7 | 1.79 | "
    "1.67 (p90 1.88) |",
    "| auto with a camera-centre search before the coherence climb, share ≥ 0.22, all 48 "
    "frames, run of 2026-12-17 13:14 UTC, not re-run (it started while the mesh-border fix "
    "1dae336 was committed; the next row is that code measured again) | 48 | 45 (94 %) | "
    "38 (79 %) | 0 (0.0 %) | 18.7 | 1.39 | 1.47 (p90 1.64) |",
    "| the same, at commit b40e969 (before the CPU work), all 48 frames, 2026-12-17 15:05 UTC, "
    "one frame at a time in one process with the same frames and scoring (not this script), "
    "load 4.4–5.1 | 48 | 46 (96 %) | 37 (77 %) | 1 (2.1 %) | 18.7 | 1.50 | 1.20 (p90 1.54) |",
    "| default before the sub-pixel edges (commit 6def27d: pixel-lifted model edges, the "
    "log-gradient's peak, one coherence ratio), all 48 frames, run of 2026-12-17 15:52 UTC, "
    "not re-run | 48 | 43 (90 %) | 35 (73 %) | 0 (0.0 %) | 18.7 | 1.54 | 0.94 (p90 1.04) |",
    "| edges, refusals off, the same code and run (15:52 UTC), not re-run | 48 | 48 (100 %) | "
    "36 (75 %) | 4 (8.3 %) | 18.7 | 1.66 | 0.71 (p90 0.83) |",
)
# the synthetic rows of the run of 2026-12-17 13:14 UTC (wall ms under load 6.8-15.5)
REAL_SYN_PREVIOUS = (
    "| detector=auto, run of 2026-12-17 13:14 UTC, not re-run | 41/48 (85 %) | 1 | 9.8 | 0.46 | "
    "0.084 (p90 0.27) | 0.7 | 286 | 1045 |",
    "| detector=template, run of 2026-12-17 13:14 UTC, not re-run | 41/48 (85 %) | 1 | 9.8 | "
    "0.46 | 0.084 (p90 0.27) | 0.7 | 286 | 518 |",
    "| detector=edges, run of 2026-12-17 13:14 UTC, not re-run | 42/48 (88 %) | 4 | 8.7 | 0.97 | "
    "0.384 (p90 0.96) | 3.6 | 1032 | 1856 |",
    "| detector=edges before the sub-pixel edges (commit 6def27d), run of 2026-12-17 15:52 UTC, "
    "not re-run | 41/48 (85 %) | 4 | 8.8 | 0.97 | 0.348 (p90 0.82) | 2.9 | 1035 | 1502 |",
)
# refusals off: the answer every frame gets, so the bench can apply any thresholds to it
_OPEN = {"min_edge_share": 0.0, "min_share_margin": -1.0, "max_rotation_std_deg": 180.0,
         "min_inlier_share": 0.0}  # fmt: skip


# The template default of 2026-12-13 13:52 UTC (the 155 ms row of "Localization"): its code,
# taken from git, run on the same synthetic frames in the same session beside today's
OLD_TEMPLATE_COMMIT = "f9d1a23"


def _old_services(commit: str) -> str | None:
    """A temporary directory holding `services/` as of `commit` (git archive), or None when
    there is no git history to take it from."""
    out = tempfile.mkdtemp(prefix="localize-old-")
    try:
        tar = subprocess.run(["git", "-C", str(ROOT), "archive", commit, "services"],
                             check=True, capture_output=True).stdout  # fmt: skip
        subprocess.run(["tar", "-x", "-C", out], input=tar, check=True, capture_output=True)
    except (OSError, subprocess.CalledProcessError):
        return None
    return out


def _use_root(path: str) -> None:
    """Pool initializer: import `services` from `path` (a fresh, spawned interpreter)."""
    sys.path.insert(0, path)


def _real_run(job: tuple[int, dict]) -> dict:
    import cv2

    from services.localization import pipeline as pl

    cv2.setNumThreads(1)
    index, kw = job
    sc, view, d = _real_frame(index)
    params = pl.Params(**kw)
    c0 = time.process_time()
    r = pl.localize(view.photo, d.render, d.xyz, view.K, d.R, d.t, params)
    cpu = time.process_time() - c0
    out = {"index": index, "photo": view.name, "cpu_s": cpu, "before": d.rmse_before_px,
           "status": r.status, "share": r.edge_share, "margin": r.edge_margin,
           "std": r.rotation_std_deg, "inliers": r.inliers, "method": r.method}  # fmt: skip
    out["after"] = sc.true_rmse_px(view, r.R_cam_from_world, r.t_cam_from_world)
    out["ok"] = r.status == "ok"
    return out


def _real_stats(rows: list[dict], accept: Any = None) -> dict:  # noqa: ANN401
    ok = [r for r in rows if (accept(r) if accept else r["ok"])]
    good = [r for r in ok if r["after"] <= 2.0]
    wrong = [r for r in ok if r["after"] > 5.0 or r["after"] > r["before"]]
    return {"n": len(rows), "ok": len(ok), "good": len(good), "wrong": len(wrong),
            "after": float(np.median([r["after"] for r in ok])) if ok else float("nan"),
            "before": float(np.median([r["before"] for r in rows])),
            "cpu": float(np.median([r["cpu_s"] for r in rows])),
            "p90_cpu": float(np.percentile([r["cpu_s"] for r in rows], 90))}  # fmt: skip


def _real_row(name: str, s: dict) -> str:
    n = s["n"]
    return (f"| {name} | {n} | {s['ok']} ({100 * s['ok'] / n:.0f} %) | {s['good']} "
            f"({100 * s['good'] / n:.0f} %) | {s['wrong']} ({100 * s['wrong'] / n:.1f} %) | "
            f"{s['before']:.1f} | {s['after']:.2f} | {s['cpu']:.2f} (p90 {s['p90_cpu']:.2f}) |")  # fmt: skip


def real_section() -> None:
    from services.localization import pipeline as pl
    from tests.support import sceaux

    if not sceaux.available():
        print("real-photo section skipped: ../shared/data/sceaux-mesh is absent")
        return
    n = 4 * REAL_DRIFTS
    frames = list(range(n))
    base = frames[: min(REAL_BASELINE, n)]
    loads = [os.getloadavg()[0]]
    t0 = time.perf_counter()
    with mp.get_context("fork").Pool(WORKERS) as pool:
        rows = pool.map(_real_run, [(i, {}) for i in frames], chunksize=1)
        loads.append(os.getloadavg()[0])
        opened = pool.map(_real_run, [(i, {"detector": "edges", **_OPEN}) for i in frames],
                          chunksize=1)  # fmt: skip
        loads.append(os.getloadavg()[0])
        tpl = pool.map(_real_run, [(i, {"detector": "template"}) for i in base], chunksize=1)
        loads.append(os.getloadavg()[0])
        kaze = pool.map(_real_run, [(i, {"detector": "kaze", "adapter": "gradient"})
                                    for i in base], chunksize=1)  # fmt: skip
        loads.append(os.getloadavg()[0])
        sub = list(np.linspace(0, FRAMES - 1, min(REAL_SYNTH, FRAMES)).astype(int))
        syn = [(kw, evaluate(pool, sub, {"detector": kw}))
               for kw in (pl.DEFAULT_DETECTOR, "template", "edges")]  # fmt: skip
        loads.append(os.getloadavg()[0])
    # the 2026-12-13 template default on the same frames, its own code (fresh interpreters)
    old_root = _old_services(OLD_TEMPLATE_COMMIT)
    old = None
    if old_root is not None:
        ctx = mp.get_context("spawn")
        with ctx.Pool(WORKERS, initializer=_use_root, initargs=(old_root,)) as opool:
            old = evaluate(opool, sub, {})
        loads.append(os.getloadavg()[0])
        shutil.rmtree(old_root, ignore_errors=True)
    wall = time.perf_counter() - t0
    p = pl.Params()
    syn_head = ("| configuration | localised | of those > 1° off | RMSE before (px, median) | "
                "RMSE after (px, median) | rotation error (°, median) | centre error (cm, "
                "median) | inliers (median) | ms / frame (median, 1 core) |\n"
                "|---|---|---|---|---|---|---|---|---|")  # fmt: skip
    syn_lines = "\n".join(row(f"detector={kw} ({len(sub)} of the {FRAMES} synthetic frames)", st)
                          for kw, st in syn)  # fmt: skip
    syn_lines += "\n" + "\n".join(REAL_SYN_PREVIOUS)
    cpu_rows = [(f"detector={kw} (today's code)", st) for kw, st in syn[:2]]
    if old is not None:
        cpu_rows.append((f"template default of 2026-12-13 (commit {OLD_TEMPLATE_COMMIT}, its own "
                         "code)", old))  # fmt: skip
    cpu_lines = "\n".join(
        f"| {name} | {st['ok']}/{st['n']} | {st['wrong']} | {st['rot']:.3f} | {st['ms']:.0f} | "
        f"{st['cpu_ms']:.0f} |" for name, st in cpu_rows)  # fmt: skip
    s_def = _real_stats(rows)
    lines = [
        _real_row(f"**default (auto: template, then edges), all {n} frames**", s_def),
        *REAL_PREVIOUS,
        _real_row(f"edges, refusals off, all {n} frames", _real_stats(opened)),
        _real_row(f"default, first {len(base)} frames", _real_stats(rows[: len(base)])),
        _real_row(f"template (previous default), first {len(base)} frames", _real_stats(tpl)),
        _real_row(
            f"kaze + gradient (paper 002 without CycleGAN), first {len(base)} frames",
            _real_stats(kaze),
        ),  # fmt: skip
    ]
    # the refusal thresholds' effect on the same answers
    calib = ["| min_edge_share | min_share_margin | accepted | within 2 px | accepted wrongly |",
             "|---|---|---|---|---|"]  # fmt: skip
    for share in (0.0, 0.20, 0.21, 0.22, 0.225, 0.23, 0.24, 0.25):
        for margin in (-1.0, 0.0, 0.01, 0.02):
            kw = {"min_edge_share": share, "min_share_margin": margin}
            q = pl.Params(**kw)
            st = _real_stats(opened, lambda r, q=q: pl.edges_refused(
                True, r["inliers"], r["share"] or 0.0,
                r["std"] if r["std"] is not None else float("inf"),
                r["margin"] if r["margin"] is not None else -1.0, q) is False)  # fmt: skip
            calib.append(f"| {share:.3f} | {margin:.2f} | {st['ok']}/{n} | {st['good']} | "
                         f"{st['wrong']} |")  # fmt: skip
    per_photo = []
    for name in sorted({r["photo"] for r in rows}):
        st = _real_stats([r for r in rows if r["photo"] == name])
        per_photo.append(f"{name}: {st['good']}/{st['n']} within 2 px, {st['wrong']} wrong, "
                         f"median after {st['after']:.2f} px")  # fmt: skip

    def met(ok: bool) -> str:
        return "met" if ok else "NOT met"

    head = ("| configuration | frames | accepted | within 2 px true RMSE (of all frames) | "
            "accepted wrongly (> 5 px or worse than before; of all) | true RMSE before "
            "(px, median) | true RMSE after (px, median of accepted) | CPU s / frame "
            "(median, 1 core) |\n|---|---|---|---|---|---|---|---|")  # fmt: skip
    share_good = s_def["good"] / n
    share_wrong = s_def["wrong"] / n
    body = (
        f"""Issue 14 §1. Real photos of Sceaux castle (../shared/data/sceaux-mesh: four 708×532
photos, calibrated poses, untextured 175 k-face mesh) × {REAL_DRIFTS} seeded drifts each
(rotation 0.5–2° about a random axis, camera centre moved 1–3 % of the distance to the scene in a
random direction; seed {REAL_SEED}), against a grey Lambertian render + XYZ map of the mesh at the
drifted pose (`tests/support/sceaux.py`, Embree ray casting). Scored by the TRUE reprojection RMSE
(px) of up to 6,000 mesh vertices the true pose sees. "Accepted" is the pipeline's own verdict;
"accepted wrongly" an accepted answer > 5 px off or worse than the drift. CPU time is the
localising process's `time.process_time` (cv2.setNumThreads(1)), render not counted.
The default is `detector=auto` (template, then edges when template refuses a frame its fit
determined, or stops after its coarse stage because its best coarse pose scores under
`min_coarse_alignment` = {p.min_coarse_alignment} — the render does not look like the photo:
`pipeline.template_hands_over`); `method` says which answered. Edges: coarse oriented-chamfer
hypotheses and nearest-edge ICP, then moving edges along the normals, then a climb of the
gradient-orientation agreement along the model edges (`edges.coherence`, blur 3 then 2 px,
rotation and camera centre) and moving edges again (services/localization/edges.py);
silhouettes where the mesh just ends are dropped. The refusal thresholds (share ≥
{p.min_edge_share}, margin ≥ {p.min_share_margin}) were calibrated on separate seed sets (2014
and 3014, 96 frames), not on these; the threshold table applies `pipeline.edges_refused` to the
answers of the run of `detector=edges` with its refusals off (a refusal does not change the
answer), to show how they fall on this seed set.
`bench/localize.py` (LOCALIZE_BENCH_PART=real), wall time {wall / 60:.1f} min.

Paper 002 on its own data: 72 % of frames localised at 1–2 px RMSE (on its inliers; no truth).

{head}
"""
        + "\n".join(lines)
        + f"""

Targets (default, all {n} frames): ≥ 72 % within 2 px — {met(share_good >= 0.72)} \
({100 * share_good:.0f} %); ≤ 2 % accepted wrongly — {met(share_wrong <= 0.02)} \
({100 * share_wrong:.1f} %); median true RMSE after ≤ 1.5 px — {met(s_def["after"] <= 1.5)} \
({s_def["after"]:.2f} px); ≤ 1 s per frame on one core — {met(s_def["cpu"] <= 1.0)} \
({s_def["cpu"]:.2f} s median, p90 {s_def["p90_cpu"]:.2f} s).

Per photo (default): {"; ".join(per_photo)}.

The synthetic walk (section "Localization"; scored as there, > 1° off = wrong), on {len(sub)} \
evenly spaced frames of its {FRAMES}, in this run:

{syn_head}
{syn_lines}

The same {len(sub)} synthetic frames, wall time (the `elapsed_ms` above) against CPU time (the
worker's `time.process_time`, one thread), today's code beside the template default the 155 ms
row of "Localization" measured (its code taken from git, run in this session):

| configuration | localised | of those > 1° off | rotation error (°, median) | ms / frame (wall, median) | CPU ms / frame (median) |
|---|---|---|---|---|---|
{cpu_lines}

Refusal thresholds on the same answers (max_rotation_std_deg = {p.max_rotation_std_deg}° \
throughout; the default is min_edge_share = {p.min_edge_share}, min_share_margin = \
{p.min_share_margin}):

"""
        + "\n".join(calib)
        + "\n\n"
        + load_note(loads)
    )
    print(body)
    write_section("Localization on real photos (issue 14)", body, machine_description())


if __name__ == "__main__":
    if PART in ("all", "real"):
        real_section()
    if PART in ("all", "synthetic"):
        main()
