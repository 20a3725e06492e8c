"""Dense reconstruction (issue 16 §1, paper 000 §3.3): ours (SGBM + LR check, uniqueness,
speckle, score filter, sub-pixel refinement) beside OpenCV's plain StereoBM and the
unfiltered SGBM, in the same run, on the same rectified pairs.

1. Synthetic rig: `render_rig_capture` (7-camera ring, exact depth) at stations 0.5 m apart
   around the 25 mm spall at chainage 87 m; sequential pairs (each camera with the previous
   capture: the paper's pairs). Per method: median |depth error| / depth over the points it
   keeps, the share of "lining pixels" reconstructed (reference-image pixels whose lining
   point the other camera sees, whose rectified pixel got a depth), the share of points off
   by > 5 %; for ours, the stage that lost each lining pixel; an oracle matcher (every
   rectified pixel valid) gives the ceiling of each coverage measure.
2. Ours fused over every capture (1 cm voxels, best confidence kept) and put through the
   point-cloud job's own compute (fit, deviation, defects) with the dense job's settings,
   for each pair mode (sequential with the previous capture, and also the one before;
   neighbours; both): radius error against the true 3.5 m, the fused points' distance to
   the true lining, and whether a defect lands on the placed spall (and how many elsewhere).
3. Middlebury's motorcycle pair (`skimage.data.stereo_motorcycle`, ships in the wheel):
   bad-pixel rate at 2 px over the pixels with finite ground truth (scikit-image's copy has
   no separate non-occlusion mask; inf marks the unknown/occluded pixels): invalid estimates
   count as bad ("all") and, separately, over the pixels each method kept ("kept").
4. Throughput: points per CPU second (time.process_time, this process) of ours.

Targets: median depth error ≤ 0.5 %, ≥ 90 % of lining pixels reconstructed, radius within
2 mm, the spall found. Writes the "Dense reconstruction (issue 16 §1)" section of
bench/RESULTS.md, with paper 000's own figures beside ours. BENCH_DENSE_SIZE (default
"320x256"; "640x512" costs about 5× the CPU), BENCH_DENSE_CAPTURES (default 21).
"""

from __future__ import annotations

import dataclasses
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench._results import machine_description, write_section  # noqa: E402
from services.geometry import stereo  # noqa: E402
from services.inspection import dense, point_clouds  # noqa: E402
from services.inspection.rig_render import cast_rays, render_rig_capture  # noqa: E402

SPALL = (87.0, 60.0)  # chainage, angle of synthetic.BLUE_MOUNTAIN_DEFECTS[0]


def bm_matcher(left, right, params):
    """OpenCV's StereoBM, plain (its own defaults), on the same rectified pair and range."""
    gl = cv2.cvtColor(left, cv2.COLOR_BGR2GRAY) if left.ndim == 3 else left
    gr = cv2.cvtColor(right, cv2.COLOR_BGR2GRAY) if right.ndim == 3 else right
    bm = cv2.StereoBM_create(numDisparities=params.num_disparities, blockSize=15)
    bm.setMinDisparity(params.min_disparity)
    raw = bm.compute(gl, gr).astype(np.float32) / 16.0
    ok = raw > params.min_disparity - 0.5
    disp = np.where(ok, raw, stereo.INVALID).astype(np.float32)
    conf = np.where(ok, 5.0, 0.0).astype(np.float32)
    return stereo.Disparity(disp, conf, raw, {"valid": int(ok.sum())})


METHODS = {
    "StereoBM (OpenCV, plain)": (stereo.StereoParams(), bm_matcher),
    "SGBM unfiltered": (stereo.StereoParams.unfiltered(), None),
    "ours (SGBM + filters + refinement)": (stereo.StereoParams(), None),
}


LOSS_STAGES = {  # why a lining pixel got no depth (the stage that dropped it)
    "outside": "outside the rectified window",
    "sgbm": "SGBM: no match / uniqueness / image border",
    "lr_check": "left-right check",
    "refine": "sub-pixel refinement left the search range",
    "score": "ZNCC score",
    "speckle": "speckle filter",
    "range": "resampled border, depth range",
}


def _rectified_position(rect, K):
    """(u, v) in the rectified reference view of every source pixel centre (OpenCV pixel
    centres: the house K shifted by −½ px), through R₁ and the new camera P₁."""
    w, h = rect.source_size
    cols, rows = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([cols, rows, np.ones_like(cols)], -1) @ np.linalg.inv(stereo.opencv_K(K)).T
    rr = rays @ rect.R1.T
    P = rect.P1
    return P[0, 0] * rr[..., 0] / rr[..., 2] + P[0, 2], P[1, 1] * rr[..., 1] / rr[..., 2] + P[1, 2]


def evaluate_pair(ca, i, cb, j, params, matcher):
    R1, t1 = ca.cam_from_world(i)
    R2, t2 = cb.cam_from_world(j)
    R = R2 @ R1.T
    t = t2 - R @ t1
    c0 = time.process_time()
    pc = stereo.reconstruct_pair(
        ca.images[i], cb.images[j], ca.K[i], cb.K[j], R, t, params, matcher=matcher
    )
    cpu = time.process_time() - c0
    rect = pc.rect
    (ref, rcam, Rr, tr), (oth, ocam, Ro, to) = (
        ((cb, j, R2, t2), (ca, i, R1, t1)) if rect.swapped else ((ca, i, R1, t1), (cb, j, R2, t2))
    )
    rays = stereo.rectified_rays(rect) @ Rr  # world directions, z = 1 in the rectified frame
    C = -Rr.T @ tr
    lam = cast_rays(ref.tunnel, ref.station, C, rays)
    ok = np.isfinite(pc.depth)
    err = np.abs(pc.depth[ok] - lam[ok]) / lam[ok]
    # lining pixels: reference pixels whose lining point the other camera sees
    X = ref.world_points(rcam).reshape(-1, 3)
    xo = X @ Ro.T + to
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (xo @ oth.K[ocam].T)[:, :2] / xo[:, 2:3]
    w, h = ref.sizes[rcam]
    seen = (xo[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    # reconstructed: the rectified pixel a lining pixel lands on has a depth
    u, v = _rectified_position(rect, ref.K[rcam])
    ui, vi = np.round(u).astype(int).ravel(), np.round(v).astype(int).ravel()
    rw, rh = rect.size
    inside = (ui >= 0) & (ui < rw) & (vi >= 0) & (vi < rh)
    uc, vc = np.clip(ui, 0, rw - 1), np.clip(vi, 0, rh - 1)
    got = inside & ok[vc, uc]
    stage = pc.disparity.stage
    losses = {}
    if stage is not None:
        st = (stage.T if rect.vertical else stage)[vc, uc]
        lost = seen & ~got
        losses["outside"] = int((lost & ~inside).sum())
        for code, name in stereo.STAGE_NAMES.items():
            losses[name] = int((lost & inside & (st == code)).sum())
        losses["range"] = int((lost & inside & (st == stereo.STAGE_KEPT)).sum())
    # the earlier measure: source pixels hit by a valid rectified pixel's rounded map
    # position; a rotated or rescaled rectification leaves source pixels unhit even with
    # every rectified pixel valid (its ceiling, ORACLE below, is under 90 %)
    covered = np.zeros(w * h, dtype=bool)
    sx = np.round(rect.maps1[0][ok]).astype(int)
    sy = np.round(rect.maps1[1][ok]).astype(int)
    hit = (sx >= 0) & (sx < w) & (sy >= 0) & (sy < h)
    covered[sy[hit] * w + sx[hit]] = True
    return {
        "err": err,
        "lining": int(seen.sum()),
        "reconstructed": int((got & seen).sum()),
        "covered": int((covered & seen).sum()),
        "losses": losses,
        "n_points": int(ok.sum()),
        "cpu": cpu,
    }


def oracle_matcher(left, right, params):
    """Every rectified pixel valid (a constant disparity): the ceiling of a coverage measure."""
    d = np.full(left.shape[:2], float(params.min_disparity + 1), np.float32)
    return stereo.Disparity(d, np.full_like(d, 5.0), d, {})


def synthetic(width: int, height: int, n_captures: int, spacing: float) -> tuple[list, dict]:
    stations = [SPALL[0] - spacing * (n_captures - 1) / 2 + spacing * k for k in range(n_captures)]
    t0 = time.process_time()
    caps = [
        render_rig_capture(station=s, seed=k, width=width, height=height)
        for k, s in enumerate(stations)
    ]
    render_cpu = time.process_time() - t0
    rows = []
    eval_caps = caps[n_captures // 2 - 1 : n_captures // 2 + 2]  # 3 captures at the spall
    methods = {**METHODS, "oracle (every rectified pixel valid)": (stereo.StereoParams(),
                                                                  oracle_matcher)}  # fmt: skip
    for name, (params, matcher) in methods.items():
        errs, lining, got, covered, npts, cpu, losses = [], 0, 0, 0, 0, 0.0, {}
        for ca, cb in zip(eval_caps, eval_caps[1:], strict=False):
            for i in range(7):
                r = evaluate_pair(ca, i, cb, i, params, matcher)
                errs.append(r["err"])
                lining += r["lining"]
                got += r["reconstructed"]
                covered += r["covered"]
                npts += r["n_points"]
                cpu += r["cpu"]
                for k, v in r["losses"].items():
                    losses[k] = losses.get(k, 0) + v
        e = np.concatenate(errs)
        rows.append(
            {
                "method": name,
                "oracle": matcher is oracle_matcher,
                "median_err_pct": 100 * float(np.median(e)),
                "p90_err_pct": 100 * float(np.percentile(e, 90)),
                "gross_pct": 100 * float((e > 0.05).mean()),
                "lining_pct": 100 * got / max(lining, 1),
                "covered_pct": 100 * covered / max(lining, 1),
                "losses_pct": {k: 100 * v / max(lining, 1) for k, v in losses.items()},
                "points": npts,
                "pts_per_cpu_s": npts / cpu if cpu else math.nan,
            }
        )
    # ours over the whole series, fused, through the point-cloud job's compute, per pair mode
    series = [
        [dense.View(k, i, c.K[i], *c.cam_from_world(i), c.sizes[i]) for i in range(7)]
        for k, c in enumerate(caps)
    ]
    fits = []
    for mode, steps, fusion, cells in PAIR_MODES:
        params = dataclasses.replace(
            dense.DenseParams(), pairs=mode, sequential_steps=steps, fusion=fusion
        )
        if fusion != "consistent":  # the earlier fusion, as the t16 rows ran it
            params = dataclasses.replace(params, min_defect_area_m2=None)
        c0 = time.process_time()
        result = dense.reconstruct_series(series, [c.images for c in caps], params)
        fuse_cpu = time.process_time() - c0
        min_area = dense.min_defect_area(params, result.counts)
        for cell in cells:
            fit = _fit(result, cell, min_area)
            fit.update(
                pairs=mode
                + (f" (steps {', '.join(map(str, steps))})" if mode != "neighbours" else "")
                + f", {fusion}"
                + (
                    f", min area {min_area:.3g} m²"
                    + (" (auto)" if params.min_defect_area_m2 == "auto" else "")
                    if min_area
                    else ""
                )
                + (", automatic cell" if cell is None else ""),
                n_captures=n_captures,
                series_cpu_s=fuse_cpu,
                counts=result.counts,
                stations=(stations[0], stations[-1]),
                cell_m=cell,
                point_err_mm=_point_errors(result.points),
                mode=mode,
                steps=steps,
                fusion=fusion,
            )
            fits.append(fit)
    return rows, {"render_cpu_s": render_cpu, "fits": fits}


# (pairs, steps, fusion, cells): the default (consistent fusion) with the dense job's cell and
# the automatic one; the earlier fusion (one observation per voxel by confidence) beside it
# in the same run; the paper's pairs alone with the consistent fusion. The neighbours and
# both rows of the t16 run are kept in the notes (neighbour pairs were 2-3x noisier).
PAIR_MODES = (
    ("sequential", (1, 2), "consistent", (0.05, None)),
    ("sequential", (1, 2), "confidence", (0.05,)),
    ("sequential", (1,), "consistent", (0.05,)),
)


def _point_errors(points: np.ndarray) -> tuple[float, float, float]:
    """Median, p90, p99 |distance to the true lining| (mm) of the fused points."""
    from services.inspection.rig_render import TunnelModel

    model = TunnelModel()
    s, theta, rho = model.surface_coords(SPALL[0], points)
    e = np.abs((rho - model.radius_m) * 1000.0 - model.deviation_mm(s, theta))
    return tuple(float(np.percentile(e, q)) for q in (50, 90, 99))


def _fit(result, cell_m=None, min_area_m2=None) -> dict:
    from services.photos.storage import LocalStorage

    with tempfile.TemporaryDirectory(prefix="bench-dense-") as tmp:
        store = LocalStorage(Path(tmp) / "store")
        path = Path(tmp) / "dense.las"
        dense.write_fused_las(path, result)
        store.put_file("dense.las", path)
        inputs = {
            "id": 0,
            "source_key": "dense.las",
            "params": point_clouds.check_params(
                {
                    "min_confidence": 2.0,
                    "pipeline": "memory",
                    "cell_m": cell_m,
                    "min_defect_area_m2": min_area_m2,
                }
            ),
            "n_points": len(result.points),
        }
        out = point_clouds._compute(inputs, store, lambda f, s=None: None)
    summary = out["summary"]
    axis_point = np.asarray(summary["axis_point"])
    direction = np.asarray(summary["axis_direction"])
    from services.inspection.rig_render import TunnelModel

    model = TunnelModel()
    truth = model.defects[0]
    half_deg = math.degrees(truth.width_m / 2 / model.radius_m)
    found, n_false, largest = None, 0, None
    for d in out["defects"]:
        X = axis_point + d["chainage_m"] * direction
        s, _, _ = model.surface_coords(SPALL[0], X[None, :])
        # the fit's angle is from the crown too; its axis may run backwards (mirrored angle)
        da = min(
            abs((d["angle_deg"] - SPALL[1] + 180) % 360 - 180),
            abs((360 - d["angle_deg"] - SPALL[1] + 180) % 360 - 180),
        )
        cand = {"d_chainage_m": float(s[0] - SPALL[0]), "d_angle_deg": da, **d}
        # found: a spall (outward) centred inside the placed one's footprint
        on = d["kind"] == "spall" and abs(cand["d_chainage_m"]) <= truth.length_m / 2
        on &= da <= half_deg
        if not on:
            n_false += 1
            largest = max(largest or 0.0, float(d["area_m2"]))
        elif found is None or d["area_m2"] > found["area_m2"]:
            found = cand
    return {
        "radius_m": summary["radius"],
        "radius_err_mm": 1000 * (summary["radius"] - 3.5),
        "n_used": out["n_used"],
        "defects": len(out["defects"]),
        "false_defects": n_false,
        "largest_false_m2": largest,
        "spall": found,
    }


def middlebury() -> list[dict]:
    from skimage.data import stereo_motorcycle

    left, right, gt = stereo_motorcycle()
    gl = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY)
    gr = cv2.cvtColor(right, cv2.COLOR_RGB2GRAY)
    known = np.isfinite(gt)
    rows = []
    params = stereo.StereoParams(num_disparities=64)
    for name, (p, matcher) in METHODS.items():
        p = dataclasses.replace(p, num_disparities=64, min_disparity=0)
        c0 = time.process_time()
        d = (matcher or stereo.match)(gl, gr, p).disparity
        cpu = time.process_time() - c0
        ok = d > stereo.INVALID
        bad = np.abs(d - np.where(known, gt, 0)) > 2.0
        rows.append(
            {
                "method": name,
                "bad2_all_pct": 100 * float(((bad | ~ok) & known).sum() / known.sum()),
                "bad2_kept_pct": 100 * float((bad & ok & known).sum() / max((ok & known).sum(), 1)),
                "density_pct": 100 * float((ok & known).sum() / known.sum()),
                "cpu_s": cpu,
            }
        )
    del params
    return rows


def main() -> None:
    size = os.environ.get("BENCH_DENSE_SIZE", "320x256")
    width, height = (int(v) for v in size.lower().split("x"))
    n_captures = int(os.environ.get("BENCH_DENSE_CAPTURES", "21"))
    spacing = float(os.environ.get("BENCH_DENSE_SPACING_M", "0.5"))
    load = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    rows, syn = synthetic(width, height, n_captures, spacing)
    mb = middlebury()
    load_after = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    ours = next(r for r in rows if r["method"].startswith("ours"))
    oracle = next(r for r in rows if r["oracle"])
    lines = [
        f"`nice -n 10 .venv/bin/python bench/dense.py` (BENCH_DENSE_SIZE={size}, "
        f"BENCH_DENSE_CAPTURES={n_captures}, spacing {spacing} m); load before: `{load}`; "
        f"after: `{load_after}`. Times are CPU seconds of this process (time.process_time).",
        "",
        f"### Synthetic rig, {width}×{height}, 14 sequential pairs at the spall "
        "(targets: median ≤ 0.5 %, lining ≥ 90 %)",
        "",
        "| method | median depth err % | p90 % | points off > 5 % | lining px reconstructed % "
        "| (earlier measure %) | points | points / CPU s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if r["oracle"]:
            continue
        lines.append(
            f"| {r['method']} | {r['median_err_pct']:.3f} | {r['p90_err_pct']:.2f} | "
            f"{r['gross_pct']:.2f} | {r['lining_pct']:.1f} | {r['covered_pct']:.1f} | "
            f"{r['points']:,} | {r['pts_per_cpu_s']:,.0f} |"
        )
    lines += [
        "",
        "Lining pixels: reference-image pixels whose lining point the other camera sees "
        "(exact depth). Reconstructed: the rectified pixel such a pixel lands on (through "
        "R₁ and P₁) has a depth. The earlier measure counted instead the source pixels that "
        "a valid rectified pixel's *rounded* map position hits; a rotated or rescaled "
        "rectification leaves some source pixels unhit even when every rectified pixel is "
        f"valid: with an oracle matcher (every rectified pixel valid) it reaches only "
        f"{oracle['covered_pct']:.1f} % (the new measure: {oracle['lining_pct']:.1f} %), so "
        "it could not reach the 90 % target whatever the matcher.",
        "",
        "Where ours loses lining pixels (share of all lining pixels, the first stage that "
        "dropped each):",
        "",
        "| stage | lost % |",
        "|---|---|",
    ]
    for k, label in LOSS_STAGES.items():
        lines.append(f"| {label} | {ours['losses_pct'].get(k, 0.0):.2f} |")
    lines += [
        f"| **reconstructed** | **{ours['lining_pct']:.2f}** |",
        "",
        f"### Fused site cloud: {n_captures} captures, chainage "
        f"{syn['fits'][0]['stations'][0]:.1f}–{syn['fits'][0]['stations'][1]:.1f} m, 1 cm "
        "voxels, through the point-cloud job's own compute (targets: radius within 2 mm, "
        "the spall found)",
        "",
        "| pairs, fusion | pairs used | points before fusion | consistent | after | stereo CPU s "
        "| fusion CPU s | points / CPU s "
        "| point error median / p90 / p99 mm | fitted radius m | radius error mm | defects "
        "(false) | spall: Δchainage m, Δangle °, peak mm (truth 25), area m² (truth 1.38) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for fit in syn["fits"]:
        sp, c, pe = fit["spall"], fit["counts"], fit["point_err_mm"]
        lines.append(
            f"| {fit['pairs']} | {c['n_pairs']} | {c['n_points_raw']:,} | "
            + (f"{c['n_points_consistent']:,}" if "n_points_consistent" in c else "—")
            + f" | {c['n_points']:,} | {c['stereo_cpu_s']:.1f} | {c['fusion_cpu_s']:.1f} | "
            f"{c['points_per_cpu_s']:,.0f} | "
            f"{pe[0]:.1f} / {pe[1]:.1f} / {pe[2]:.1f} | {fit['radius_m']:.4f} | "
            f"{fit['radius_err_mm']:+.2f} | {fit['defects']} ({fit['false_defects']}) | "
            + (
                f"found: {sp['d_chainage_m']:+.2f}, {sp['d_angle_deg']:.1f}, "
                f"{sp['peak_mm']:.1f}, {sp['area_m2']:.2f}"
                if sp
                else "**not found**"
            )
            + " |"
        )
    cell = syn["fits"][0]["cell_m"]
    dp = dense.DenseParams()
    default = next(
        f for f in syn["fits"]
        if (f["mode"], tuple(f["steps"]), f["fusion"], f["cell_m"])
        == (dp.pairs, dp.sequential_steps, dp.fusion, dp.cell_m)
    )  # fmt: skip

    def verdict(ok: bool) -> str:
        return "**met**" if ok else "**NOT met**"

    lines += [
        "",
        f"Targets, ours (default pairs: {default['pairs']}): median depth error ≤ 0.5 %: "
        f"{verdict(ours['median_err_pct'] <= 0.5)} ({ours['median_err_pct']:.3f} %); ≥ 90 % "
        f"of lining pixels: {verdict(ours['lining_pct'] >= 90)} ({ours['lining_pct']:.1f} %); "
        f"radius within 2 mm: {verdict(abs(default['radius_err_mm']) <= 2)} "
        f"({default['radius_err_mm']:+.2f} mm); the spall found: "
        f"{verdict(default['spall'] is not None)}"
        + (f", with {default['false_defects']} other defects" if default["spall"] else "")
        + ".",
    ]
    lines += [
        "",
        f"The cloud job ran with the dense job's own settings: min_confidence 2, cell_m "
        f"{cell} (`DenseParams.cell_m`), min_defect_area_m2 {dp.min_defect_area_m2} (auto: "
        f"{dense.AUTO_DEFECT_BLOCKS:g} matcher blocks at the pairs' ground sample) for the "
        "consistent fusion (none for the earlier fusion's row, as t16 ran it). Consistent: "
        "a point is kept where at least "
        f"{dp.min_consistent} other pairs' depth maps (the same camera, references at most "
        f"{dp.consistency_captures} captures apart) agree within "
        f"{100 * dp.consistency_tolerance:g} % of the depth, and moved to the "
        "precision-weighted mean (1/σ_z², σ_z = z²σ_d/(f·b)) of the agreeing depths. Found: a spall-kind defect centred inside the placed "
        "spall's footprint (±0.8 m along, ±9° around); false: every other defect. True "
        "spall: 1.6 m × 1.1 m (an ellipse, 1.38 m²), 25 mm deep.",
        "",
        f"Rendering the {n_captures} captures took {syn['render_cpu_s']:.1f} CPU s.",
        "",
        "Notes from the h16 session (2026-12-17; kept by every run):",
        "",
        NOTES_H16,
        "",
        "Notes from the t16 session (2026-12-17; the runs they name, kept by every run):",
        "",
        NOTES_T16,
        "",
        "### Middlebury motorcycle (scikit-image copy, 741×500, 64 disparities), bad pixels > 2 px",
        "",
        "| method | bad2 all % (invalid = bad) | bad2 kept % | density % | CPU s |",
        "|---|---|---|---|---|",
    ]
    for r in mb:
        lines.append(
            f"| {r['method']} | {r['bad2_all_pct']:.2f} | {r['bad2_kept_pct']:.2f} | "
            f"{r['density_pct']:.1f} | {r['cpu_s']:.2f} |"
        )
    f_px = (width / 2) / math.tan(math.radians(45.0))  # render_rig_capture's 90° HFoV
    lines += [
        "",
        PAPER_000.format(
            w=width, h=height, mp=7 * width * height / 1e6, n=n_captures,
            length=spacing * (n_captures - 1), mm_px=3250.0 / f_px, f=f_px,
        ),
    ]  # fmt: skip
    body = "\n".join(lines)
    print(body)
    write_section("Dense reconstruction (issue 16 §1)", body, machine_description())


NOTES_H16 = "Before h16 (t16's 13:11 UTC run, same bench, fusion keeping one observation per 1 cm voxel by confidence, no minimum area), the fused-cloud rows were: sequential (steps 1) 9,707,022 → 7,602,155 points, error 15.2 / 51.9 / 159.7 mm, radius +0.85 mm, 1250 defects (1248 false), spall found (peak 31.9 mm, 0.92 m²); sequential (steps 1, 2) 16,853,619 → 10,462,327, 13.9 / 47.8 / 147.3 mm, +0.80 mm, 780 (779 false), spall found (29.7 mm, 0.96 m²); neighbours 147 pairs, 39.1 / 134.0 / 423.8 mm, +2.87 mm, 4997 (4979 false); both 19.2 / 80.1 / 275.5 mm, +1.24 mm, 1275 (1272 false). With the automatic cell: 25,170 defects, the spall not found.\n\nWhere the false defects were (h16, the cached 273 pairs of that configuration, /tmp scripts, 15:10–15:45 UTC, load 2–10): of the 775 defects of the earlier fusion, 722 lay in the captured stretch's last 2 m at either end (chainage < 82 or > 92 m: lining that the first and last captures see alone and obliquely), half were at most 2 cells (median 0.0046 m²) and 90 % under 0.023 m². Ablations on those same pairs (5 cm cells): the earlier fusion with a minimum area of 0.02 / 0.05 / 0.1 m² alone still gives 98 / 35 / 12 false defects (regions up to 0.34 m²); the consistency check with averaging alone (min 2 agreeing pairs, 1 %) 367 false, mostly 1–2 cells (the largest 0.025 m²); both together (the default) 0 false with 0.05 m² (3 with 0.02 m²). (These ablations ran with a stricter rule, 2 agreeing pairs for every point; the final rule asks, where fewer than 2 other pairs have a depth at a point, all of those and at least one: on the same cached pairs 475 false defects without the minimum area, 7 with 0.02 m², 0 with 0.05 m², the spall 1.16 m², 29.7 mm. It keeps sparse captures usable: the demo's 5 captures 1.5 m apart at 96×72 px kept 1,225 of 79,473 points under the stricter rule, too few to fit, and keep 13,337.) Smaller renders keep more false defects: the same defaults on 7 captures 0.5 m apart around the spall (15:35–15:43 UTC, load 5–9) give at 320×256 1 defect (0 false; the earlier fusion 805, 804 false), at 256×200 3 (2 false), at 160×128 173 (172 false; the earlier fusion 1794, 1781 false) with the spall found in each: at 4 cm/px a 7 px block is 28 cm and the 0.05 m² minimum is under one block, so the minimum area is not resolution-aware (the demo's 192×144 rig is in that range). Cost: the consistency check projects every point into ~6–8 other depth maps; on the default run it took 74.7 CPU s against the stereo's 32.5 s (15:53 UTC run, the stricter rule) and 83.2 against 41.4 s (16:08–16:20 UTC, load 8.1–8.3, the final rule) (the `fusion CPU s` column; numpy, one core). The 15:53 UTC run of this bench (the stricter rule; load 8.8→5.4) gave for the default 14,511,281 consistent points → 5,979,093, error 6.4 / 21.2 / 46.2 mm, radius +0.58 mm, 1 defect (0 false), the spall at −0.01 m, 0.4°, 29.9 mm, 1.17 m² (automatic cell: 0 false, 32.6 mm, 1.17 m²); steps 1 alone 0 false, 33.7 mm, 1.14 m². Keeping the one best observation per voxel (the earlier fusion) makes the cloud worse than its own points: the pairs' points had a median error of 10.4 mm before fusion and 13.9 mm after, because off-surface points each occupy a voxel of their own while points on the lining share theirs."

NOTES_T16 = "`pairs` default, by the fused-cloud table of the 13:11 UTC run at 320×256: `sequential` with steps 1 and 2 has the lowest point error (13.9 / 47.8 / 147.3 mm), the fewest false defects (779) and a +0.80 mm radius, for 36.5 stereo CPU s; `sequential` alone (the paper's) 15.2 mm and 1,248 false defects for 21.7 s; `both` 19.2 mm and 1,272 (its neighbour pairs add noise: `neighbours` alone is 39.1 mm and +2.87 mm, NOT within 2 mm). The default is now `sequential`, `sequential_steps` [1, 2] (it was `both`).\n\n640×512 (a separate run, `/tmp` script over the same 21 stations, 12:25–12:45 UTC, load 12–18; not part of this bench): rendering 62.2 CPU s (16.3 at 320×256), stereo 136.3 CPU s for sequential steps 1 (21.7), 39.8 M points before fusion, 13.0 M after; the fused points' error 11.3 / 34.9 / 86.4 mm (median / p90 / p99, against 15.2 / 51.9 / 159.7 at 320×256), radius +0.52 mm, and with the automatic cell 23,964 defects, the spall not found. Its run with `cell_m` 0.05 was stopped unfinished to free the machine for this bench. So 4× the pixels cost 4–6× the CPU and cut the point noise by a quarter only: the noise is mostly the matcher's (≈ 0.1 px of disparity), not the sampling.\n\nWhat did not help (320×256, the 14 pairs at the spall, same measure): `uniqueness_ratio` 5 (86.3 % before the normalisation), `mode` hh (86.5 %), `min_score` 0.3 (87.5 %, gross errors 0.70 → 0.98 %), `lr_max_diff_px` 1.5 (85.7 %); more sub-pixel refinement made it worse (10 iterations: median error 1.98 %; a ZNCC parabola instead of Lucas–Kanade: median 0.404 %, p90 1.65 % against 1.44 %); no refinement biases the radius (−2.45 mm fused). Normalised images were the one large gain (85.7 → 91.7 %, the LR check's losses 4.25 → 1.06 %), block 7 a small one (→ 92.1 %)."

PAPER_000 = """### Paper 000's figures beside ours

What paper 000 (TunnelCAM, `../shared/seeds/000_*.txt`) reports, quoted, and ours:

| | paper 000 (Blue Mountain Dam outflow tunnel) | ours (synthetic rig above) |
|---|---|---|
| data | "A total of 7504 images were captured across the 7 cameras during the imaging of the 300m Blue Mountain Dam tunnel"; 7 × 42.2 MP, "a total resolution of 294 Megapixels" | 7 cameras × {w}×{h} ({mp:.2f} MP a capture), {n} captures over {length:.0f} m |
| pairs | "For every camera we combine the frame with the frame from the previous capture to form a stereo pair" | `sequential` steps 1 (the same), steps 1, 2 (also the capture before: the default), `neighbours`, `both`; table above |
| points | "a total dense point cloud point count of 402 million points" (for the 300 m tunnel: 1.34 M a metre) | the fused cloud's "after" column ({length:.0f} m of tunnel) |
| resolution | "3.77 millimeters per pixel at a focal distance of 10 meters"; "a spatial resolution of 10mm/px at 3m" | {mm_px:.0f} mm/px at 3.25 m (f = {f:.0f} px) |
| alignment | "an average re-projection error of 2.31 pix"; against LiDAR "on the order of 0.17m" (its table's total 0.176784 m, 2.691 px) | exact poses (synthetic): no alignment error |
| deviation | "Deviation is in the range of 0-5cm" (its Fig. 9) | radius error and spall above |
| depth error, density, timings | not given | tables above |
"""


if __name__ == "__main__":
    main()
