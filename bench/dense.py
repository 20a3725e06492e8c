"""Dense reconstruction (issue 16 §1, paper 000 §3.3): ours (SGBM + LR check, uniqueness,
speckle, score filter, sub-pixel refinement) beside OpenCV's plain StereoBM and the
unfiltered SGBM, in the same run, on the same rectified pairs.

1. Synthetic rig: `render_rig_capture` (7-camera ring, exact depth) at stations 0.5 m apart
   around the 25 mm spall at chainage 87 m; sequential pairs (each camera with the previous
   capture: the paper's pairs). Per method: median |depth error| / depth over the points it
   keeps, the share of "lining pixels" reconstructed (reference-image pixels whose lining
   point the other camera sees, that got a depth), the share of points off by > 5 %.
2. Ours fused over every capture (1 cm voxels, best confidence kept) and put through the
   point-cloud job's own compute (fit, deviation, defects): radius error against the true
   3.5 m, and the defect found nearest the placed spall.
3. Middlebury's motorcycle pair (`skimage.data.stereo_motorcycle`, ships in the wheel):
   bad-pixel rate at 2 px over the pixels with finite ground truth (scikit-image's copy has
   no separate non-occlusion mask; inf marks the unknown/occluded pixels): invalid estimates
   count as bad ("all") and, separately, over the pixels each method kept ("kept").
4. Throughput: points per CPU second (time.process_time, this process) of ours.

Targets: median depth error ≤ 0.5 %, ≥ 90 % of lining pixels reconstructed, radius within
2 mm, the spall found. Writes the "Dense reconstruction (t16a)" section of bench/RESULTS.md.
BENCH_DENSE_SIZE (e.g. "640x512"), BENCH_DENSE_CAPTURES (default 21) shorten the run.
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
from services.inspection import dense, point_clouds, point_io  # noqa: E402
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
    covered = np.zeros(w * h, dtype=bool)
    sx = np.round(rect.maps1[0][ok]).astype(int)
    sy = np.round(rect.maps1[1][ok]).astype(int)
    inside = (sx >= 0) & (sx < w) & (sy >= 0) & (sy < h)
    covered[sy[inside] * w + sx[inside]] = True
    return {
        "err": err,
        "lining": int(seen.sum()),
        "covered": int((covered & seen).sum()),
        "n_points": int(ok.sum()),
        "cpu": cpu,
    }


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
    for name, (params, matcher) in METHODS.items():
        errs, lining, covered, npts, cpu = [], 0, 0, 0, 0.0
        for ca, cb in zip(eval_caps, eval_caps[1:], strict=False):
            for i in range(7):
                r = evaluate_pair(ca, i, cb, i, params, matcher)
                errs.append(r["err"])
                lining += r["lining"]
                covered += r["covered"]
                npts += r["n_points"]
                cpu += r["cpu"]
        e = np.concatenate(errs)
        rows.append(
            {
                "method": name,
                "median_err_pct": 100 * float(np.median(e)),
                "p90_err_pct": 100 * float(np.percentile(e, 90)),
                "gross_pct": 100 * float((e > 0.05).mean()),
                "lining_pct": 100 * covered / max(lining, 1),
                "points": npts,
                "pts_per_cpu_s": npts / cpu if cpu else math.nan,
            }
        )
    # ours over the whole series, fused, through the point-cloud job's compute
    series = [
        [dense.View(k, i, c.K[i], *c.cam_from_world(i), c.sizes[i]) for i in range(7)]
        for k, c in enumerate(caps)
    ]
    c0 = time.process_time()
    result = dense.reconstruct_series(
        series, [c.images for c in caps], dense.DenseParams(pairs="sequential")
    )
    fuse_cpu = time.process_time() - c0
    fit = _fit(result)
    fit.update(
        n_captures=n_captures,
        render_cpu_s=render_cpu,
        series_cpu_s=fuse_cpu,
        counts=result.counts,
        stations=(stations[0], stations[-1]),
    )
    return rows, fit


def _fit(result) -> dict:
    from services.photos.storage import LocalStorage

    with tempfile.TemporaryDirectory(prefix="bench-dense-") as tmp:
        store = LocalStorage(Path(tmp) / "store")
        offset = np.floor(result.points.min(axis=0))
        path = Path(tmp) / "dense.las"
        point_io.write_las(
            path,
            (result.points - offset).astype(np.float32),
            offset,
            colors=result.colors,
            confidence=result.confidence.astype(np.float32),
        )
        store.put_file("dense.las", path)
        inputs = {
            "id": 0,
            "source_key": "dense.las",
            "params": point_clouds.check_params({"min_confidence": 2.0, "pipeline": "memory"}),
            "n_points": len(result.points),
        }
        out = point_clouds._compute(inputs, store, lambda f, s=None: None)
    summary = out["summary"]
    axis_point = np.asarray(summary["axis_point"])
    direction = np.asarray(summary["axis_direction"])
    from services.inspection.rig_render import TunnelModel

    model = TunnelModel()
    found = None
    for d in out["defects"]:
        X = axis_point + d["chainage_m"] * direction
        s, _, _ = model.surface_coords(SPALL[0], X[None, :])
        # the fit's angle is from the crown too; its axis may run backwards (mirrored angle)
        da = min(
            abs((d["angle_deg"] - SPALL[1] + 180) % 360 - 180),
            abs((360 - d["angle_deg"] - SPALL[1] + 180) % 360 - 180),
        )
        cand = {"d_chainage_m": float(s[0] - SPALL[0]), "d_angle_deg": da, **d}
        if found is None or abs(cand["d_chainage_m"]) < abs(found["d_chainage_m"]):
            found = cand
    return {
        "radius_m": summary["radius"],
        "radius_err_mm": 1000 * (summary["radius"] - 3.5),
        "n_used": out["n_used"],
        "defects": len(out["defects"]),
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
    size = os.environ.get("BENCH_DENSE_SIZE", "640x512")
    width, height = (int(v) for v in size.lower().split("x"))
    n_captures = int(os.environ.get("BENCH_DENSE_CAPTURES", "21"))
    spacing = float(os.environ.get("BENCH_DENSE_SPACING_M", "0.5"))
    load = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    rows, fit = synthetic(width, height, n_captures, spacing)
    mb = middlebury()
    load_after = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    lines = [
        f"`.venv/bin/python bench/dense.py` (BENCH_DENSE_SIZE={size}, "
        f"BENCH_DENSE_CAPTURES={n_captures}, spacing {spacing} m); load before: `{load}`; "
        f"after: `{load_after}`. Times are CPU seconds of this process (time.process_time).",
        "",
        f"### Synthetic rig, {width}×{height}, 14 sequential pairs at the spall "
        "(targets: median ≤ 0.5 %, lining ≥ 90 %)",
        "",
        "| method | median depth err % | p90 % | points off > 5 % | lining px reconstructed % "
        "| points | points / CPU s |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['method']} | {r['median_err_pct']:.3f} | {r['p90_err_pct']:.2f} | "
            f"{r['gross_pct']:.2f} | {r['lining_pct']:.1f} | {r['points']:,} | "
            f"{r['pts_per_cpu_s']:,.0f} |"
        )
    sp = fit["spall"]
    c = fit["counts"]
    lines += [
        "",
        f"### Fused site cloud: {fit['n_captures']} captures, chainage "
        f"{fit['stations'][0]:.1f}–{fit['stations'][1]:.1f} m, sequential pairs, 1 cm voxels "
        "(targets: radius within 2 mm, the spall found)",
        "",
        "| pairs | points before fusion | after | stereo CPU s | points / CPU s | fitted radius m "
        "| radius error mm | defects | spall: Δchainage m, Δangle °, peak mm (truth 25) |",
        "|---|---|---|---|---|---|---|---|---|",
        f"| {c['n_pairs']} | {c['n_points_raw']:,} | {c['n_points']:,} | {c['stereo_cpu_s']:.1f} | "
        f"{c['points_per_cpu_s']:,.0f} | {fit['radius_m']:.4f} | {fit['radius_err_mm']:+.2f} | "
        f"{fit['defects']} | "
        + (
            f"{sp['d_chainage_m']:+.2f}, {sp['d_angle_deg']:.1f}, {sp['peak_mm']:.1f} ({sp['kind']})"
            if sp
            else "not found"
        )
        + " |",
        "",
        f"Rendering the {fit['n_captures']} captures took {fit['render_cpu_s']:.1f} CPU s.",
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
    lines += [
        "",
        "Paper 000's figures for comparison: 402 M points for the Blue Mountain tunnel, "
        "10 mm/px at 3 m, 2.31 px mean reprojection error; it gives no depth error or "
        "density for its SGM.",
    ]
    body = "\n".join(lines)
    print(body)
    write_section("Dense reconstruction (t16a)", body, machine_description())


if __name__ == "__main__":
    main()
