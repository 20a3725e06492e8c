"""Benchmark: focal length autoset and pose (paper 001 §4, Table 2) — ternary vs auto.

Run: .venv/bin/python bench/registration.py [--quick]

Prints markdown tables and rewrites the "Registration (geometry)" section of bench/RESULTS.md:
(1) eight synthetic views shaped like paper 001 Table 1 (T1–T3 thermal 720×624, C1–C5 colour
1280×1024, the paper's keypoint counts and Table 2 focal scales, 0.5 px noise) beside the
paper's own Table 2 row; (2) the three OpenSfM berlin photos, clean and with 30 % of the 3D
points replaced; (3) the targets: auto ≤ 1.5 ms for 32 keypoints and ≥ 10× faster than
ternary, f within 0.3 % at 0.5 px noise, f within 2 % with 25 % gross outliers.
Times are `CalibrationResult.elapsed_ms` (the focal-and-pose solve alone), median of repeats.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import pycolmap  # noqa: E402

from bench._results import machine_description, write_section  # noqa: E402
from services.geometry.calibrated import colmap_camera  # noqa: E402
from services.geometry.camera import camera_center, rotation_angle_deg  # noqa: E402
from services.geometry.focal import calibrate  # noqa: E402
from services.geometry.pnp import solve_pnp  # noqa: E402
from tests.services.geometry.scenes import focal_crlb_pct, synthetic_scene  # noqa: E402
from tests.services.geometry.test_berlin import DATA, corrupt, load_berlin  # noqa: E402
from tests.services.geometry.test_calibrated import berlin_camera  # noqa: E402
from tests.services.geometry.test_principal import off_centre_scene  # noqa: E402

# Paper 001 Table 1 (camera, keypoints) and Table 2 (f, d_PNP px, ex %, ey %, Δt_calib s).
PAPER = {
    "T1": ("thermal", 32, 1.34, 6.83, 0.52, 0.80, 1.093),
    "T2": ("thermal", 32, 0.94, 6.97, 0.59, 0.72, 1.004),
    "T3": ("thermal", 30, 1.10, 10.45, 1.03, 1.01, 1.119),
    "C1": ("colour", 32, 1.30, 2.13, 0.11, 0.15, 1.079),
    "C2": ("colour", 32, 1.80, 0.95, 0.02, 0.08, 1.039),
    "C3": ("colour", 30, 2.00, 8.05, 0.60, 0.14, 1.057),
    "C4": ("colour", 32, 1.79, 0.24, 0.01, 0.02, 0.968),
    "C5": ("colour", 32, 2.13, 1.80, 0.07, 0.14, 1.030),
}
SIZES = {"thermal": (720, 624), "colour": (1280, 1024)}
NOISE_PX = 0.5
TARGET_MS, TARGET_SPEEDUP, TARGET_F_PCT, TARGET_OUTLIER_F_PCT = 1.5, 10.0, 0.3, 2.0


def experiment_scene(code: str, seed: int = 0, **overrides):
    """The synthetic view standing in for paper experiment `code` (T1…C5).

    The one place the bench builds scenes: swap this for `services/demo/substation.py` views
    once the demo's model exists. Seeded: the same code and seed give the same keypoints.
    """
    kind, n, f = PAPER[code][:3]
    w, h = SIZES[kind]
    kw = dict(seed=1000 * list(PAPER).index(code) + seed, n=n, width=w, height=h,
              focal_scale=f, noise_px=NOISE_PX)
    kw.update(overrides)
    return synthetic_scene(**kw)


def timed(X, uv, w, h, method: str, repeats: int, **kw):
    """(result, median elapsed_ms, median wall ms incl. validation and metrics)."""
    results, walls = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        results.append(calibrate(X, uv, w, h, method=method, **kw))
        walls.append((time.perf_counter() - t0) * 1e3)
    return results[0], float(np.median([r.elapsed_ms for r in results])), float(np.median(walls))


def colmap_peer(X, uv, w, h, seed: int = 0) -> tuple[float, float]:
    """pycolmap P4Pf LO-RANSAC + focal refinement (defaults): (f scale, ms)."""
    camera = pycolmap.Camera(model="SIMPLE_PINHOLE", width=w, height=h,
                             params=[float(h), w / 2.0, h / 2.0])
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.estimate_focal_length = True
    est.ransac.random_seed = seed
    ref = pycolmap.AbsolutePoseRefinementOptions()
    ref.refine_focal_length = True
    t0 = time.perf_counter()
    out = pycolmap.estimate_and_refine_absolute_pose(uv, X, camera, est, ref)
    ms = (time.perf_counter() - t0) * 1e3
    return (float(camera.params[0]) / h if out is not None else float("nan")), ms


def pct(found: float, true: float) -> float:
    return (found / true - 1.0) * 100.0


def table1(repeats: int) -> tuple[str, dict]:
    rows = ["| exp | n | f true | CRLB σ_f % | f ternary | f auto | f err % tern / auto | "
            "d_pnp tern / auto px | ex % / ey % (auto) | ms ternary | ms auto | speed-up | "
            "paper: f, d_PNP, ex %, ey %, Δt_calib |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    stats = {"auto_ms": [], "speedup": [], "dpnp_gap": []}
    for code, (_kind, n, f, p_d, p_ex, p_ey, p_t) in PAPER.items():
        s = experiment_scene(code)
        tern, t_ms, _ = timed(s.points_world, s.points_image, s.width, s.height, "ternary",
                              max(3, repeats // 4))
        auto, a_ms, _ = timed(s.points_world, s.points_image, s.width, s.height, "auto",
                              repeats)
        stats["auto_ms"].append(a_ms)
        stats["speedup"].append(t_ms / a_ms)
        stats["dpnp_gap"].append(auto.d_pnp - tern.d_pnp)
        rows.append(
            f"| {code} | {n} | {f:.2f} | {focal_crlb_pct(s, noise_px=NOISE_PX):.2f} | "
            f"{tern.focal_length_scale:.4f} | {auto.focal_length_scale:.4f} | "
            f"{pct(tern.focal_length_scale, f):+.2f} / {pct(auto.focal_length_scale, f):+.2f} | "
            f"{tern.d_pnp:.3f} / {auto.d_pnp:.3f} | {auto.ex_pct:.3f} / {auto.ey_pct:.3f} | "
            f"{t_ms:.2f} | {a_ms:.3f} | {t_ms / a_ms:.1f}× | "
            f"{f:.2f}, {p_d:.2f}, {p_ex:.2f}, {p_ey:.2f}, {p_t * 1e3:.0f} ms |")
    return "\n".join(rows), stats


def berlin_table(repeats: int) -> tuple[str, dict]:
    if not (DATA / "reconstruction_example.json").is_file():
        return f"(berlin data not found at {DATA}; skipped)", {}
    data = load_berlin()
    w, h, f_ref = data["width"], data["height"], data["f_scale"]
    rows = ["| photo | matches | corrupted | f ref | f ternary | f auto | f err % tern / auto / "
            "pycolmap | inliers auto | d_pnp tern / auto px | ms ternary | ms auto | "
            "ms pycolmap | speed-up vs ternary |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    stats = {"margin_vs_peer": []}
    for i, name in enumerate(sorted(data["shots"])):
        shot = data["shots"][name]
        for fraction in (0.0, 0.3):
            X, _bad = corrupt(shot["X"], fraction, seed=i)
            uv = shot["uv"]
            tern, t_ms, _ = timed(X, uv, w, h, "ternary", 2)
            auto, a_ms, _ = timed(X, uv, w, h, "auto", max(3, repeats // 4))
            f_peer, p_ms = colmap_peer(X, uv, w, h)
            e_auto, e_peer = pct(auto.focal_length_scale, f_ref), pct(f_peer, f_ref)
            stats["margin_vs_peer"].append(abs(e_auto) - abs(e_peer))
            rows.append(
                f"| {name} | {len(X)} | {fraction:.0%} | {f_ref:.4f} | "
                f"{tern.focal_length_scale:.4f} | {auto.focal_length_scale:.4f} | "
                f"{pct(tern.focal_length_scale, f_ref):+.2f} / {e_auto:+.2f} / {e_peer:+.2f} | "
                f"{auto.inliers.sum()} | {tern.d_pnp:.2f} / {auto.d_pnp:.2f} | {t_ms:.1f} | "
                f"{a_ms:.1f} | {p_ms:.1f} | {t_ms / a_ms:.1f}× |")
    return "\n".join(rows), stats


def noise_study(seeds: int) -> tuple[str, dict]:
    """f error at 0.5 px over many seeds: auto vs ternary vs the Cramér–Rao bound."""
    rows = ["| scene | seeds | CRLB σ_f % (RMS) | auto: median / p95 / RMS % | "
            "ternary: median / p95 / RMS % | share of auto ≤ 0.3 % |",
            "|---|---|---|---|---|---|"]
    out = {}
    cases = [("T-like 720×624 f 1.3, 32 kp", dict(n=32, width=720, height=624, focal_scale=1.3)),
             ("C-like 1280×1024 f 1.8, 32 kp",
              dict(n=32, width=1280, height=1024, focal_scale=1.8)),
             ("1280×1024 f 1.0, 400 kp at 10 m",
              dict(n=400, width=1280, height=1024, focal_scale=1.0, fill=0.9))]
    for label, kw in cases:
        ea, et, cr = [], [], []
        for seed in range(seeds):
            s = synthetic_scene(seed=seed, noise_px=NOISE_PX, **kw)
            a = calibrate(s.points_world, s.points_image, s.width, s.height)
            t = calibrate(s.points_world, s.points_image, s.width, s.height, method="ternary")
            ea.append(abs(pct(a.focal_length_scale, s.focal_scale)))
            et.append(abs(pct(t.focal_length_scale, s.focal_scale)))
            cr.append(focal_crlb_pct(s, noise_px=NOISE_PX))
        ea, et, cr = map(np.asarray, (ea, et, cr))
        rms = lambda v: float(np.sqrt(np.mean(v**2)))  # noqa: E731
        share = float(np.mean(ea <= TARGET_F_PCT))
        out[label] = (float(np.median(ea)), share, rms(ea), rms(cr), rms(et))
        rows.append(f"| {label} | {seeds} | {rms(cr):.3f} | {np.median(ea):.3f} / "
                    f"{np.percentile(ea, 95):.3f} / {rms(ea):.3f} | {np.median(et):.3f} / "
                    f"{np.percentile(et, 95):.3f} / {rms(et):.3f} | {share:.0%} |")
    return "\n".join(rows), out


def outlier_study(seeds: int) -> tuple[str, dict]:
    """25 % gross outliers (moved 5–40 % of the image side) among 12, 16, 32 keypoints."""
    rows = ["| keypoints | seeds | auto f within 2 % | oracle f within 2 % | "
            "outliers exactly rejected | "
            "median / max f err % | oracle (told the outliers) median / max f err % | "
            "ternary median f err % | median ms auto | median ms ternary |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    out = {}
    for n in (12, 16, 32):
        within, o_within, exact, errs, oracle, terr, ams, tms = 0, 0, 0, [], [], [], [], []
        for seed in range(seeds):
            w, h, f = ((720, 624, 1.3), (1280, 1024, 1.8))[seed % 2]
            s = synthetic_scene(seed=seed, n=n, width=w, height=h, focal_scale=f,
                                noise_px=NOISE_PX, outlier_fraction=0.25)
            a = calibrate(s.points_world, s.points_image, w, h, seed=seed)
            t = calibrate(s.points_world, s.points_image, w, h, method="ternary")
            o = calibrate(s.points_world[~s.outliers], s.points_image[~s.outliers], w, h)
            e = abs(pct(a.focal_length_scale, f))
            within += e <= TARGET_OUTLIER_F_PCT
            o_within += abs(pct(o.focal_length_scale, f)) <= TARGET_OUTLIER_F_PCT
            exact += bool(np.array_equal(~a.inliers, s.outliers))
            errs.append(e)
            oracle.append(abs(pct(o.focal_length_scale, f)))
            terr.append(abs(pct(t.focal_length_scale, f)))
            ams.append(a.elapsed_ms)
            tms.append(t.elapsed_ms)
        out[n] = (within / seeds, exact / seeds, float(np.median(errs)), float(np.median(ams)),
                  float(np.median(tms)), o_within / seeds)
        rows.append(f"| {n} | {seeds} | {within / seeds:.0%} | {o_within / seeds:.0%} | "
                    f"{exact / seeds:.0%} | "
                    f"{np.median(errs):.2f} / {np.max(errs):.2f} | {np.median(oracle):.2f} / "
                    f"{np.max(oracle):.2f} | {np.median(terr):.1f} | {np.median(ams):.2f} | "
                    f"{np.median(tms):.1f} |")
    return "\n".join(rows), out


def scale_study() -> str:
    s = synthetic_scene(seed=0, n=5000, noise_px=NOISE_PX)
    _, a_ms, a_wall = timed(s.points_world, s.points_image, s.width, s.height, "auto", 5)
    _, t_ms, _ = timed(s.points_world, s.points_image, s.width, s.height, "ternary", 2)
    return (f"5,000 keypoints (1280×1024, f 1.8): auto {a_ms:.1f} ms (wall incl. validation "
            f"and metrics {a_wall:.1f} ms), ternary {t_ms:.0f} ms.")


TARGET_ROT_MARGIN_DEG = 0.005  # calibrated: rotation error ≤ pycolmap's + this


def calibrated_table(repeats: int) -> tuple[str, dict]:
    """Berlin with the reconstruction's intrinsics (f, k1, k2): the previous fixed-K path
    (PnP on every point, pinhole), ours (LO-RANSAC P3P + refinement + re-scoring, with the
    lens), and pycolmap's absolute pose with the same fixed camera and default options."""
    if not (DATA / "reconstruction_example.json").is_file():
        return f"(berlin data not found at {DATA}; skipped)", {}
    data = load_berlin()
    K, dist = berlin_camera()
    lens = dict(zip(("k1", "k2", "p1", "p2", "k3"), dist, strict=True))
    w, h = data["width"], data["height"]
    rows = ["| photo | matches | corrupted | rot err ° before / ours / pycolmap | "
            "centre err m before / ours / pycolmap | ours − pycolmap: rot °, centre m | "
            "inliers ours / pycolmap | corrupted rejected (ours) | good rejected (ours) | "
            "cpu ms ours / pycolmap |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    stats = {"rot_margin": [], "caught": []}
    for i, name in enumerate(sorted(data["shots"])):
        shot = data["shots"][name]
        C_ref = camera_center(shot["R"], shot["t"])
        for fraction in (0.0, 0.3):
            X, bad = corrupt(shot["X"], fraction, seed=i)
            uv = shot["uv"]
            before = solve_pnp(X, uv, K)  # what calibrate did with known K until issue 14
            t0 = time.process_time()
            for _ in range(repeats):
                ours = calibrate(X, uv, w, h, K=K, distortion=lens)
            ours_ms = (time.process_time() - t0) / repeats * 1e3
            est = pycolmap.AbsolutePoseEstimationOptions()
            est.ransac.random_seed = 0
            t0 = time.process_time()
            for _ in range(repeats):
                out = pycolmap.estimate_and_refine_absolute_pose(
                    uv, X, colmap_camera(K, dist, w, h), est,
                    pycolmap.AbsolutePoseRefinementOptions())
            peer_ms = (time.process_time() - t0) / repeats * 1e3
            R_p = np.asarray(out["cam_from_world"].rotation.matrix())
            t_p = np.asarray(out["cam_from_world"].translation)
            rot = [rotation_angle_deg(R_, shot["R"]) for R_ in
                   (before.R_cam_from_world, ours.R_cam_from_world, R_p)]
            cen = [float(np.linalg.norm(camera_center(R_, t_) - C_ref)) for R_, t_ in
                   ((before.R_cam_from_world, before.t_cam_from_world),
                    (ours.R_cam_from_world, ours.t_cam_from_world), (R_p, t_p))]
            stats["rot_margin"].append(rot[1] - rot[2])
            caught = np.count_nonzero(~ours.inliers & bad)
            if bad.any():
                stats["caught"].append(caught / bad.sum())
            rows.append(
                f"| {name} | {len(X)} | {fraction:.0%} | {rot[0]:.3f} / {rot[1]:.4f} / "
                f"{rot[2]:.4f} | {cen[0]:.3f} / {cen[1]:.4f} / {cen[2]:.4f} | "
                f"{rot[1] - rot[2]:+.4f}, {cen[1] - cen[2]:+.4f} | {ours.inliers.sum()} / "
                f"{int(np.count_nonzero(out['inlier_mask']))} | {caught} of {bad.sum()} | "
                f"{np.count_nonzero(~ours.inliers & ~bad)} | {ours_ms:.1f} / {peer_ms:.1f} |")
    return "\n".join(rows), stats


def principal_point_table(seeds: int) -> tuple[str, dict]:
    """Views whose principal point is off centre by 1 % of the width in x and in y (400
    keypoints at 5–40 m, 1280×1024, f = h, 0.5 px noise): auto (principal point estimated)
    vs auto with the centred model vs pycolmap's single-focal P4Pf, same correspondences."""
    rows = ["| seed | f err % auto / centred / P4Pf | rot err ° auto / centred / P4Pf | "
            "cx, cy err px (σ) | kept | cpu ms auto / centred / P4Pf |",
            "|---|---|---|---|---|---|"]
    stats = {"f_win": 0, "rot_win": 0, "n": 0, "f": [], "f_peer": [], "rot": [], "rot_peer": []}
    for seed in range(seeds):
        X, uv, K, R, _ = off_centre_scene(seed)
        t0 = time.process_time()
        a = calibrate(X, uv, 1280, 1024)
        a_ms = (time.process_time() - t0) * 1e3
        t0 = time.process_time()
        c = calibrate(X, uv, 1280, 1024, principal_point="centred")
        c_ms = (time.process_time() - t0) * 1e3
        cam = pycolmap.Camera(model="SIMPLE_PINHOLE", width=1280, height=1024,
                              params=[1024.0, 640.0, 512.0])
        est = pycolmap.AbsolutePoseEstimationOptions()
        est.estimate_focal_length = True
        est.ransac.random_seed = seed
        ref = pycolmap.AbsolutePoseRefinementOptions()
        ref.refine_focal_length = True
        t0 = time.process_time()
        out = pycolmap.estimate_and_refine_absolute_pose(uv, X, cam, est, ref)
        p_ms = (time.process_time() - t0) * 1e3
        R_p = np.asarray(out["cam_from_world"].rotation.matrix())
        fe = [abs(v / K[0, 0] - 1) * 100 for v in (a.K[0, 0], c.K[0, 0], cam.params[0])]
        re_ = [rotation_angle_deg(R_, R) for R_ in (a.R_cam_from_world, c.R_cam_from_world, R_p)]
        fit = a.intrinsics_fit
        stats["n"] += 1
        stats["f_win"] += fe[0] < fe[2]
        stats["rot_win"] += re_[0] < re_[2]
        stats["f"].append(fe[0])
        stats["f_peer"].append(fe[2])
        stats["rot"].append(re_[0])
        stats["rot_peer"].append(re_[2])
        rows.append(
            f"| {seed} | {fe[0]:.3f} / {fe[1]:.3f} / {fe[2]:.3f} | {re_[0]:.4f} / {re_[1]:.3f} "
            f"/ {re_[2]:.3f} | {a.K[0, 2] - K[0, 2]:+.2f} ({fit.sigma.get('cx_px', 0):.2f}), "
            f"{a.K[1, 2] - K[1, 2]:+.2f} ({fit.sigma.get('cy_px', 0):.2f}) | "
            f"{'yes' if fit.estimated else 'no'} | {a_ms:.1f} / {c_ms:.1f} / {p_ms:.1f} |")
    return "\n".join(rows), stats


def no_regression_table(repeats: int) -> str:
    rows = ["| view | keypoints | f auto / centred | pp kept | cpu ms auto / centred |",
            "|---|---|---|---|---|"]
    cases = []
    if (DATA / "reconstruction_example.json").is_file():
        data = load_berlin()
        for i, name in enumerate(sorted(data["shots"])):
            shot = data["shots"][name]
            for fraction in (0.0, 0.3):
                X, _ = corrupt(shot["X"], fraction, seed=i)
                cases.append((f"berlin {name} {fraction:.0%}", X, shot["uv"], data["width"],
                              data["height"]))
    s = synthetic_scene(seed=0, n=5000, noise_px=NOISE_PX)
    cases.append(("synthetic 5,000 kp", s.points_world, s.points_image, s.width, s.height))
    s = experiment_scene("C2")
    cases.append(("C2 (32 kp)", s.points_world, s.points_image, s.width, s.height))
    for label, X, uv, w, h in cases:
        out = {}
        for mode in ("auto", "centred"):
            t0 = time.process_time()
            for _ in range(repeats):
                r = calibrate(X, uv, w, h, principal_point=mode)
            out[mode] = (r, (time.process_time() - t0) / repeats * 1e3)
        a, c = out["auto"][0], out["centred"][0]
        kept = "—" if a.intrinsics_fit is None else ("yes" if a.intrinsics_fit.estimated else "no")
        rows.append(f"| {label} | {len(X)} | {a.focal_length_scale:.5f} / "
                    f"{c.focal_length_scale:.5f} | {kept} | {out['auto'][1]:.1f} / "
                    f"{out['centred'][1]:.1f} |")
    return "\n".join(rows)


def issue14_section(repeats: int, seeds: int) -> None:
    load0 = os.getloadavg()
    tc, sc = calibrated_table(max(2, repeats // 8))
    tp, sp = principal_point_table(seeds)
    load1 = os.getloadavg()
    met = lambda ok: "**met**" if ok else "**not met**"  # noqa: E731
    targets = ["| target | measured | verdict |", "|---|---|---|"]
    if sc:
        worst = max(sc["rot_margin"])
        targets.append(
            f"| berlin, known intrinsics: rotation error ≤ pycolmap's + {TARGET_ROT_MARGIN_DEG}° "
            f"(clean and 30 % corrupted) | worst ours − pycolmap = {worst:+.4f}° | "
            f"{met(worst <= TARGET_ROT_MARGIN_DEG)} |")
        targets.append(
            f"| berlin 30 %: ≥ 97 % of the corrupted matches rejected | min "
            f"{min(sc['caught']):.1%} | {met(min(sc['caught']) >= 0.97)} |")
    rms = lambda v: float(np.sqrt(np.mean(np.square(v))))  # noqa: E731
    for key, label, unit, fmt in (("f", "f error", "%", ".3f"), ("rot", "rotation error", "°",
                                                                  ".4f")):
        ours, peer = sp[key], sp[f"{key}_peer"]
        ok = np.median(ours) < np.median(peer) and rms(ours) < rms(peer)
        targets.append(
            f"| principal point 1 % off: {label} below P4Pf's (median and RMS over "
            f"{sp['n']} views) | median {np.median(ours):{fmt}}{unit} vs "
            f"{np.median(peer):{fmt}}{unit}, RMS {rms(ours):{fmt}}{unit} vs "
            f"{rms(peer):{fmt}}{unit}; lower in {sp[key + '_win']} of {sp['n']} views | "
            f"{met(ok)} |")
    regression = no_regression_table(max(2, repeats // 8))
    body = "\n\n".join([
        f"Load average (1, 5, 15 min) at start {load0[0]:.1f}, {load0[1]:.1f}, {load0[2]:.1f}; "
        f"at end {load1[0]:.1f}, {load1[1]:.1f}, {load1[2]:.1f}. Times are CPU time "
        "(`time.process_time`), robust to the load. pycolmap "
        f"{pycolmap.__version__}, OpenCV {cv2.__version__}.",
        "### Targets\n\n" + "\n".join(targets),
        "### OpenSfM berlin with the reconstruction's intrinsics (f, k1, k2)\n\n"
        "Errors against the reconstruction's pose. *before*: the fixed-K path until issue 14 "
        "(PnP on every correspondence, pinhole, every point an inlier); *ours*: "
        "`calibrate(K=…, distortion=…)`; *pycolmap*: `estimate_and_refine_absolute_pose` with "
        "the same OPENCV camera held fixed, default options (12 px threshold).\n\n" + tc,
        "### Principal point 1 % of the width off centre (x and y), 400 keypoints\n\n" + tp,
        "### What the principal-point step costs where it is not kept (CPU time)\n\n"
        "`auto` now tries the principal point from 100 inlier keypoints up; below that (the "
        "paper's 30–32) nothing runs. *centred* = `principal_point=\"centred\"`, i.e. `auto` "
        "as it was before issue 14.\n\n" + regression,
    ])
    print(body)
    write_section("Registration: calibrated cameras and principal point (issue 14 §2)", body,
                  machine_description())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer seeds and repeats")
    parser.add_argument("--issue14-only", action="store_true",
                        help="only the calibrated-camera and principal-point tables")
    args = parser.parse_args()
    repeats, seeds = (8, 10) if args.quick else (40, 40)
    issue14_section(repeats, 10 if args.quick else 20)
    if args.issue14_only:
        return

    t1, s1 = table1(repeats)
    tb, sb = berlin_table(repeats)
    tn, sn = noise_study(seeds)
    to, so = outlier_study(seeds)
    ts = scale_study()

    med_ms, max_ms = float(np.median(s1["auto_ms"])), float(np.max(s1["auto_ms"]))
    min_speedup = float(np.min(s1["speedup"]))
    paper_like = [v for k, v in sn.items() if "32 kp" in k]
    many = [v for k, v in sn.items() if "400 kp" in k][0]
    met = lambda ok: "**met**" if ok else "**not met**"  # noqa: E731
    targets = [
        "| target | measured | verdict |", "|---|---|---|",
        f"| auto ≤ {TARGET_MS} ms per calibration, 32 keypoints | median {med_ms:.3f} ms, "
        f"max {max_ms:.3f} ms over T1–C5 | {met(max_ms <= TARGET_MS)} |",
        f"| auto ≥ {TARGET_SPEEDUP:.0f}× faster than ternary (same input, outlier-free) | "
        f"min {min_speedup:.1f}×, median {np.median(s1['speedup']):.1f}× | "
        f"{met(min_speedup >= TARGET_SPEEDUP)} |",
        f"| auto d_pnp ≤ ternary d_pnp | max(auto − ternary) = {max(s1['dpnp_gap']):+.4f} px "
        f"over T1–C5 | {met(max(s1['dpnp_gap']) <= 0.0)} (f is least squares, ternary's f is "
        "the d_pnp argmin; within 0.01 px is asserted in tests) |",
        f"| f within {TARGET_F_PCT} % at 0.5 px, paper-like views (32 keypoints) | median "
        f"{', '.join(f'{v[0]:.2f}' for v in paper_like)} %, "
        f"{', '.join(f'{v[1]:.0%}' for v in paper_like)} of seeds ≤ 0.3 %; CRLB RMS "
        f"{', '.join(f'{v[3]:.2f}' for v in paper_like)} % | "
        f"{met(all(v[1] == 1.0 for v in paper_like))} (the bound itself exceeds 0.3 %) |",
        f"| f within {TARGET_F_PCT} % at 0.5 px where the geometry allows (400 keypoints, "
        f"CRLB {many[3]:.2f} %) | median {many[0]:.3f} %, {many[1]:.0%} of seeds | "
        f"{met(many[1] == 1.0)} |",
        "| auto RMS f error vs CRLB and ternary (32 keypoints) | "
        + ", ".join(f"{v[2]:.3f} vs CRLB {v[3]:.3f} vs ternary {v[4]:.3f} %" for v in paper_like)
        + f" | {met(all(v[2] <= v[4] for v in paper_like))} (auto ≤ ternary) |",
        f"| 25 % gross outliers, ≥ 12 keypoints: f within {TARGET_OUTLIER_F_PCT} % | "
        + ", ".join(f"n={n}: {v[0]:.0%} of seeds (oracle {v[5]:.0%}), exact rejection "
                    f"{v[1]:.0%}" for n, v in so.items())
        + f" | {met(all(v[0] == 1.0 for v in so.values()))} (mostly the views: a least-squares "
          "fit told which keypoints are bad reaches only the oracle share: with 9–12 good "
          "keypoints the bound on f is 0.4–4 %) |",
    ]
    if sb:
        worst = max(sb["margin_vs_peer"])
        targets.append(f"| berlin: auto f error ≤ pycolmap's + 0.5 % | worst |auto| − |peer| "
                       f"= {worst:+.2f} % | {met(worst <= 0.5)} |")

    body = "\n\n".join([
        f"Versions: numpy {np.__version__}, OpenCV {cv2.__version__}, pycolmap "
        f"{pycolmap.__version__}. Times: `elapsed_ms` of the solve alone, median of repeats "
        f"({repeats} for auto, fewer for ternary). Noise 0.5 px per axis.",
        "### Targets\n\n" + "\n".join(targets),
        "### Synthetic views shaped like paper 001 Table 1 (one seeded view each)\n\n" + t1
        + "\n\nThe paper's d_PNP comes from hand-placed keypoints on real photos against a CAD "
          "model; ours from 0.5 px synthetic noise, so only the order of magnitude compares. "
          "The paper's Δt_calib was measured on a Core i5-7400 under Windows.",
        "### OpenSfM berlin (real photos, reference = the reconstruction's focal)\n\n" + tb,
        "### f error at 0.5 px noise over seeds\n\n" + tn,
        "### 25 % gross outliers\n\n" + to,
        "### Scale\n\n" + ts,
    ])
    print(body)
    write_section("Registration (geometry)", body, machine_description())


if __name__ == "__main__":
    main()
