"""Dense reconstruction from registered rig captures (issue 16 §1, paper 000 §3.3).

Pairs: for every camera, its frame and the frame of the previous capture (the paper's pairs:
"For every camera we combine the frame with the frame from the previous capture to form a
stereo pair"), and within a capture the neighbouring cameras of the ring; a candidate is kept
when its frustums overlap (`overlap`: the share of the reference view's pixel grid that,
put at `depth_guess_m`, lands in the other view) and its baseline is long enough. Each pair is
rectified from the rig's calibration and the capture poses (`cv2.stereoRectify`), matched by
SGBM, filtered, triangulated and coloured (services/geometry/stereo.py).

Fusion (`fusion: "consistent"`, the default): multi-view geometric consistency as in
COLMAP's fusion (Schönberger et al. 2016, §4.4: a depth is kept where other views' depths
agree) with the agreeing depths averaged. Every point of a pair is projected into the
rectified reference view of each other pair whose reference is the same camera at most
`consistency_captures` captures away; where that pair's depth map has a depth z_q within
`consistency_tolerance` · z of the point's own depth z there, it agrees. A point is kept when
at least `min_consistent` other pairs agree (where fewer other pairs have a depth there:
all of those, and at least one; a pair with no candidate at all is kept unchecked), and
moved to the
precision-weighted mean of its own and the agreeing depths (each along its own pair's ray):
with a disparity error σ_d a pair's depth error is σ_z = z²·σ_d / (f·b) (z = f·b/d), so its
weight is 1/σ_z² and the mean's precision is (Σ 1/σ_z²)^−½ (carried per point in the LAS
file as `precision_mm`). The points are then thinned in `voxel_m` voxels keeping the most
precise. Points seen by one pair alone
(the ends of a series, single wrong matches) go: one observation cannot be told from an
error. `fusion: "confidence"` / `"precision"` keep the earlier fusion (every point, one per
voxel by confidence or confidence × disparity).

The cloud (colour, confidence) is written as LAS of the rig's site and processed by the
ordinary point-cloud job (fit, deviation, defects: services/inspection/point_clouds.py) with
`min_defect_area_m2`: a stereo cloud's errors are correlated over the matcher's block, so
regions smaller than a few blocks are not reported (an uploaded cloud keeps every region). Its
default `"auto"` is `AUTO_DEFECT_BLOCKS` = 4 blocks on the lining: 4 × (block_size × g)², with
g the ground sample (m per px) the pairs saw, the median over pairs of their median depth ÷
rectified focal (`counts.ground_sample_mm`). On the synthetic rig at 320×256 (18 mm/px) that is
0.065 m²; at the demo's 192×144 (31 mm/px) 0.18 m², where the fixed 0.05 m² it replaces was
about one block and let block-sized errors through (bench/dense_sizes.py).

The job is staged (services/jobs.py): `prepare` reads the captures, `compute` runs with no
transaction open (reporting progress per pair) and writes the PNGs and the LAS file to fixed
storage keys, `store` records the cloud (and queues its processing) and the counts.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import math
import tempfile
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from models import DenseReconstruction, Job, PointCloud, RigCapture
from services import jobs
from services.catalog import get_row
from services.errors import InvalidInput, NotFound
from services.geometry.errors import GeometryError
from services.geometry.stereo import StereoParams, reconstruct_pair, voxel_fuse
from services.inspection import capture_photos, point_clouds, point_io
from services.inspection.rigs import get_rig, model_of

JOB_KIND = "dense.reconstruct"
PAIR_MODES = ("sequential", "neighbours", "both")
FUSION_MODES = ("consistent", "confidence", "precision")
MAX_SEQUENTIAL_STEPS = 4
# `min_defect_area_m2: "auto"`: this many matcher blocks (block_size² px) on the lining
AUTO_DEFECT_BLOCKS = 4.0
DEPTH_PNG_MM = 1.0  # the depth PNG's unit: one 16-bit step per millimetre


@dataclass(frozen=True)
class DenseParams:
    """The job's settings: which pairs, the SGBM and filter settings, the fusion."""

    # bench/dense.py, fused cloud per pair mode: sequential with the previous capture and the
    # one before gives the smallest point error and the fewest false defects (both: 1.4×
    # the median point error; neighbours: 2.8×, and the radius 2.9 mm off)
    pairs: str = "sequential"
    sequential_steps: tuple[int, ...] = (1, 2)  # pair each view with the captures this far back
    # consistent: multi-view consistency and precision-weighted means (module docstring);
    # confidence | precision: every point, one per voxel by confidence (× disparity)
    fusion: str = "consistent"
    consistency_tolerance: float = 0.01  # relative depth: 3 cm at 3 m (~2 σ of a 0.5 m pair)
    min_consistent: int = 2  # other pairs that must agree with a point
    consistency_captures: int = 2  # how many captures apart two pairs' references may be
    # px: the matcher's disparity error, for the points' precision only (the weights' ratio
    # does not depend on it); bench/dense.py: the 0.5 m pairs' median depth error of 13 mm
    # at 3.25 m is σ_z ≈ 19 mm, σ_d = σ_z·f·b/z² ≈ 0.15 px
    disparity_sigma_px: float = 0.15
    # the cloud job's minimum defect area (m²); "auto": AUTO_DEFECT_BLOCKS matcher blocks at
    # the pairs' ground sample (module docstring); None: every region
    min_defect_area_m2: float | str | None = "auto"
    min_overlap: float = 0.3
    min_baseline_m: float = 0.05
    max_angle_deg: float = 60.0
    depth_guess_m: float = 3.0
    voxel_m: float = 0.01
    min_confidence: float = 2.0
    # the unrolled grid's cell (m) when the cloud is processed: the defect job's automatic
    # cell holds ~6 points, whose median keeps too much of a stereo cloud's depth noise
    # (about 1 % of the depth per point) beside a 15 mm tolerance; None: the automatic one
    cell_m: float | None = 0.05
    stereo: StereoParams = StereoParams()

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> DenseParams:
        data = dict(data or {})
        sgbm = dict(data.pop("sgbm", None) or {})
        known = {f.name for f in fields(StereoParams)}
        unknown = sorted(set(sgbm) - known)
        if unknown:
            raise InvalidInput(f"unknown SGBM parameter {unknown[0]!r}", field="params.sgbm")
        try:
            stereo = StereoParams(**sgbm).check()
        except GeometryError as exc:
            raise InvalidInput(str(exc), field="params.sgbm") from exc
        top = {f.name for f in fields(cls)} - {"stereo"}
        unknown = sorted(set(data) - top)
        if unknown:
            raise InvalidInput(f"unknown parameter {unknown[0]!r}", field="params")
        if data.get("cell_m") == "auto":  # the API's name for the cloud job's own cell
            data["cell_m"] = None
        steps = data.pop("sequential_steps", cls.sequential_steps)
        if (
            not isinstance(steps, list | tuple)
            or not steps
            or len(steps) > MAX_SEQUENTIAL_STEPS
            or any(isinstance(k, bool) or not isinstance(k, int) for k in steps)
            or any(not 1 <= k <= MAX_SEQUENTIAL_STEPS for k in steps)
            or len(set(steps)) != len(steps)
        ):
            raise InvalidInput(
                f"sequential_steps must be distinct integers in 1…{MAX_SEQUENTIAL_STEPS}",
                field="params.sequential_steps",
            )
        out = cls(stereo=stereo, sequential_steps=tuple(sorted(steps)), **data)
        if out.fusion not in FUSION_MODES:
            raise InvalidInput(
                "fusion must be consistent, confidence or precision", field="params.fusion"
            )
        if not _number(out.consistency_tolerance) or not 0 < out.consistency_tolerance <= 0.5:
            raise InvalidInput(
                "consistency_tolerance must be in (0, 0.5]", field="params.consistency_tolerance"
            )
        for name, hi in (("min_consistent", 20), ("consistency_captures", MAX_SEQUENTIAL_STEPS)):
            v = getattr(out, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= hi:
                raise InvalidInput(f"{name} must be an integer in 0…{hi}", field=f"params.{name}")
        if not _number(out.disparity_sigma_px) or not 0 < out.disparity_sigma_px <= 10:
            raise InvalidInput(
                "disparity_sigma_px must be in (0, 10]", field="params.disparity_sigma_px"
            )
        area = out.min_defect_area_m2
        if area is not None and area != "auto" and (not _number(area) or not 0 <= area <= 100):
            raise InvalidInput(
                'min_defect_area_m2 must be "auto", null or 0…100 m²',
                field="params.min_defect_area_m2",
            )
        if out.pairs not in PAIR_MODES:
            raise InvalidInput("pairs must be sequential, neighbours or both", field="params.pairs")
        if out.cell_m is not None and (
            isinstance(out.cell_m, bool)
            or not isinstance(out.cell_m, int | float)
            or not (math.isfinite(out.cell_m) and 0.005 <= out.cell_m <= 1.0)
        ):
            raise InvalidInput("cell_m must be null or 0.005…1 m", field="params.cell_m")
        for name in ("min_baseline_m", "depth_guess_m", "voxel_m"):
            v = getattr(out, name)
            if not (_number(v) and v > 0):
                raise InvalidInput(f"{name} must be a positive number", field=f"params.{name}")
        if not _number(out.min_overlap) or not 0.0 <= out.min_overlap <= 1.0:
            raise InvalidInput("min_overlap must be in [0, 1]", field="params.min_overlap")
        if not _number(out.max_angle_deg) or not 0.0 < out.max_angle_deg <= 120.0:
            raise InvalidInput("max_angle_deg must be in (0, 120]", field="params.max_angle_deg")
        return out

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["sgbm"] = d.pop("stereo")
        d["sequential_steps"] = list(self.sequential_steps)
        return d


def min_defect_area(params: DenseParams, counts: dict[str, Any]) -> float | None:
    """The cloud job's minimum defect area (m²) for these settings and this reconstruction:
    the number given, None (every region), or for `"auto"` AUTO_DEFECT_BLOCKS matcher blocks
    at the pairs' ground sample (`counts["ground_sample_mm"]`; None without one)."""
    if params.min_defect_area_m2 != "auto":
        return params.min_defect_area_m2
    g = counts.get("ground_sample_mm")
    if g is None or not math.isfinite(g) or g <= 0:
        return None
    block_m = params.stereo.block_size * g / 1000.0
    return round(min(AUTO_DEFECT_BLOCKS * block_m * block_m, 100.0), 5)


def _number(v: Any) -> bool:
    return not isinstance(v, bool) and isinstance(v, int | float) and math.isfinite(v)


@dataclass(frozen=True)
class View:
    capture: int  # position in the series
    camera: int
    K: np.ndarray
    R: np.ndarray  # cam_from_world
    t: np.ndarray
    size: tuple[int, int]

    @property
    def centre(self) -> np.ndarray:
        return -self.R.T @ self.t


def overlap(a: View, b: View, depth_m: float, grid: int = 16) -> float:
    """Share of a's pixel grid that, at `depth_m` along a's z, projects inside b's image."""
    w, h = a.size
    u, v = np.meshgrid((np.arange(grid) + 0.5) * w / grid, (np.arange(grid) + 0.5) * h / grid)
    rays = np.linalg.solve(a.K, np.stack([u.ravel(), v.ravel(), np.ones(u.size)]))
    X = (rays * depth_m).T @ a.R + a.centre  # world points (x_cam = R·X + t)
    xb = X @ b.R.T + b.t
    z = xb[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        p = (xb @ b.K.T)[:, :2] / z[:, None]
    inside = (z > 0) & (p[:, 0] >= 0) & (p[:, 0] < b.size[0]) & (p[:, 1] >= 0)
    inside &= p[:, 1] < b.size[1]
    return float(inside.mean())


def choose_pairs(series: list[list[View]], params: DenseParams) -> list[tuple[View, View, float]]:
    """Candidate pairs (sequential: same camera, consecutive captures; neighbours: cameras
    of one capture) kept by overlap, baseline and the angle between the optical axes."""
    cands: list[tuple[View, View]] = []
    if params.pairs in ("sequential", "both"):
        for step in params.sequential_steps:
            for prev, cur in zip(series, series[step:], strict=False):
                for a, b in zip(prev, cur, strict=True):
                    cands.append((a, b))
    if params.pairs in ("neighbours", "both"):
        for views in series:
            for i, a in enumerate(views):
                for b in views[i + 1 :]:
                    cands.append((a, b))
    out = []
    for a, b in cands:
        base = float(np.linalg.norm(a.centre - b.centre))
        cos = float(np.clip(a.R[2] @ b.R[2], -1.0, 1.0))
        if base < params.min_baseline_m or math.degrees(math.acos(cos)) > params.max_angle_deg:
            continue
        ov = min(overlap(a, b, params.depth_guess_m), overlap(b, a, params.depth_guess_m))
        if ov >= params.min_overlap:
            out.append((a, b, ov))
    return out


def depth_png(depth: np.ndarray) -> bytes:
    """16-bit PNG of a depth map in millimetres (0: none)."""
    mm = np.where(np.isfinite(depth), np.round(depth * 1000.0 / DEPTH_PNG_MM), 0)
    ok, buf = cv2.imencode(".png", np.clip(mm, 0, 65535).astype(np.uint16))
    if not ok:
        raise RuntimeError("cannot encode the depth PNG")
    return buf.tobytes()


def confidence_png(conf: np.ndarray) -> bytes:
    """8-bit PNG of the confidence (0…10 → 0…250)."""
    ok, buf = cv2.imencode(".png", np.clip(np.round(conf * 25.0), 0, 255).astype(np.uint8))
    if not ok:
        raise RuntimeError("cannot encode the confidence PNG")
    return buf.tobytes()


@dataclass
class DenseResult:
    points: np.ndarray  # (n, 3) world
    colors: np.ndarray  # (n, 3) uint8 RGB
    confidence: np.ndarray  # (n,)
    pairs: list[dict]
    counts: dict
    precision_m: np.ndarray | None = None  # (n,) the depth's 1-σ (consistent fusion)


@dataclass
class PairDepth:
    """One pair's points and what the consistency check needs of it: its reference view (the
    capture and camera), the map world → rectified reference frame (x_rect = M·(X − origin)
    + m), the rectified camera (fx, fy, cx, cy), the depth map (rectified z, NaN: none) and
    f·b (z = f·b / disparity)."""

    ref: tuple[int, int]
    M: np.ndarray
    m: np.ndarray
    cam: tuple[float, float, float, float]
    depth: np.ndarray
    fb: float
    points: np.ndarray  # (n, 3) world, minus the series origin
    colors: np.ndarray
    confidence: np.ndarray


def _sigma(z: np.ndarray, fb: float, sigma_d: float) -> np.ndarray:
    """Depth error of a disparity error σ_d: z = f·b/d, so σ_z = z²·σ_d / (f·b)."""
    return z * z * (sigma_d / fb)


def consistent_fusion(
    pairs: list[PairDepth], params: DenseParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
    """Geometric consistency across pairs and precision-weighted means (module docstring):
    (points minus the origin, colours, confidence, precision σ (m), counts)."""
    tol = params.consistency_tolerance
    sd = params.disparity_sigma_px
    out_x, out_c, out_f, out_s = [], [], [], []
    n_in = n_seen_any = n_short = 0
    for ip, p in enumerate(pairs):
        X = p.points
        n_in += len(X)
        z_own = X @ p.M[2] + p.m[2]
        sw = 1.0 / _sigma(z_own, p.fb, sd) ** 2
        shift = np.zeros_like(X)
        agree = np.zeros(len(X), np.int32)
        seen = np.zeros(len(X), np.int32)
        n_cand = 0
        for iq, q in enumerate(pairs):
            if iq == ip or q.ref[1] != p.ref[1]:
                continue
            if abs(q.ref[0] - p.ref[0]) > params.consistency_captures:
                continue
            n_cand += 1
            xr = X @ q.M.T + q.m
            z = xr[:, 2]
            fx, fy, cx, cy = q.cam
            h, w = q.depth.shape
            with np.errstate(divide="ignore", invalid="ignore"):
                u = np.rint(fx * xr[:, 0] / z + cx)
                v = np.rint(fy * xr[:, 1] / z + cy)
            idx = np.flatnonzero((z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h))
            dq = q.depth[v[idx].astype(np.intp), u[idx].astype(np.intp)]
            zi = z[idx]
            has = np.isfinite(dq)
            seen[idx[has]] += 1
            delta = dq - zi
            ok = has & (np.abs(np.where(has, delta, 0.0)) <= tol * zi)
            idx, delta, zi = idx[ok], delta[ok], zi[ok]
            agree[idx] += 1
            wq = 1.0 / _sigma(zi, q.fb, sd) ** 2
            # q's depth of this point moves it along q's ray: rectified z by delta is
            # (x_rect / z) · delta in q's rectified frame, Mᵀ of that in the world
            ray = (xr[idx] / zi[:, None]) @ q.M
            shift[idx] += (wq * delta)[:, None] * ray
            sw[idx] += wq
        n_seen_any += int((seen > 0).sum())
        # where fewer other pairs have a depth there than min_consistent (sparse captures,
        # a single capture's neighbour pairs), all of those must agree, and at least one;
        # a pair with no candidate at all cannot be checked and is kept as it is
        need = np.maximum(np.minimum(seen, params.min_consistent), min(1, params.min_consistent))
        good = agree >= need if n_cand else np.ones(len(X), bool)
        n_short += int(((seen < params.min_consistent) & good).sum()) if n_cand else len(X)
        out_x.append(X[good] + shift[good] / sw[good, None])
        out_c.append(p.colors[good])
        out_f.append(p.confidence[good])
        out_s.append(1.0 / np.sqrt(sw[good]))
    cat = lambda xs, shape, dt: np.concatenate(xs) if xs else np.zeros(shape, dt)  # noqa: E731
    X = cat(out_x, (0, 3), np.float64)
    counts = {
        "n_points_checked": n_in,
        "n_points_seen_by_another_pair": n_seen_any,
        "n_points_consistent": int(len(X)),
        "n_points_kept_on_fewer_views": n_short,
    }
    return (
        X,
        cat(out_c, (0, 3), np.uint8),
        cat(out_f, (0,), np.float32),
        cat(out_s, (0,), np.float64),
        counts,
    )


def reconstruct_series(
    series: list[list[View]],
    images: list[list[np.ndarray]],
    params: DenseParams,
    *,
    report: Any = None,
    on_pair: Any = None,
) -> DenseResult:
    """Every chosen pair matched and triangulated into world points, fused (module
    docstring). `on_pair(k, pair_cloud, row)` sees each pair (the job stores its PNGs)."""
    chosen = choose_pairs(series, params)
    if not chosen:
        raise InvalidInput(
            "no two views overlap enough for stereo: upload more captures or lower "
            "params.min_overlap",
            field="params",
        )
    origin = np.floor(series[0][0].centre)  # world coordinates are UTM-sized
    depths: list[PairDepth] = []
    ranks, pair_rows = [], []
    cpu0 = time.process_time()
    for k, (a, b, ov) in enumerate(chosen):
        if report:
            report(k / (len(chosen) + 2), f"pair {k + 1}/{len(chosen)}")
        R = b.R @ a.R.T
        t = b.t - R @ a.t
        img_a, img_b = images[a.capture][a.camera], images[b.capture][b.camera]
        try:
            pc = reconstruct_pair(img_a, img_b, a.K, b.K, R, t, params.stereo)
        except GeometryError as exc:
            pair_rows.append(_pair_row(k, a, b, ov, error=str(exc)))
            continue
        ref = b if pc.rect.swapped else a
        X = pc.points_cam @ ref.R + (ref.centre - origin)  # world (x_cam = R·X + t)
        keep = pc.confidence >= params.min_confidence
        P1 = pc.rect.P1
        M = pc.rect.R1 @ ref.R
        depths.append(
            PairDepth(
                ref=(ref.capture, ref.camera),
                M=M,
                m=pc.rect.R1 @ (ref.t + ref.R @ origin),
                cam=(float(P1[0, 0]), float(P1[1, 1]), float(P1[0, 2]), float(P1[1, 2])),
                depth=np.where(pc.confidence_map >= params.min_confidence, pc.depth, np.nan),
                fb=float(P1[0, 0] * pc.rect.baseline_m),
                points=X[keep],
                colors=pc.colors[keep][:, ::-1],  # BGR → RGB
                confidence=pc.confidence[keep],
            )
        )
        if params.fusion == "precision":
            # a depth's relative error is σ_d / d for a disparity error σ_d (z = f·b/d): of
            # two equally confident observations the one of larger disparity is the better
            xs, ys = pc.pixels[keep].T.astype(int)
            disp_px = P1[0, 0] * pc.rect.baseline_m / pc.depth[ys, xs]
            ranks.append(pc.confidence[keep] * disp_px)
        else:
            ranks.append(pc.confidence[keep])
        row = _pair_row(k, a, b, ov, baseline=pc.rect.baseline_m)
        valid = pc.depth[np.isfinite(pc.depth)]
        if len(valid):  # the lining's metres per rectified pixel, at the pair's median depth
            row["ground_sample_mm"] = round(float(np.median(valid)) / float(P1[0, 0]) * 1000, 3)
        row.update(
            reference=f"{ref.capture}:{ref.camera}",
            vertical=bool(pc.rect.vertical),
            rectified_size=list(pc.rect.size),
            n_valid=int(np.isfinite(pc.depth).sum()),
            n_points=int(keep.sum()),
            filters=pc.disparity.counts,
        )
        pair_rows.append(row)
        if on_pair:
            on_pair(k, pc, row)
    cpu = time.process_time() - cpu0
    n_raw = sum(len(d.points) for d in depths)
    extra: dict[str, Any] = {}
    precision = None
    if report:
        report((len(chosen) + 0.5) / (len(chosen) + 2), "consistency")
    c1 = time.process_time()
    if params.fusion == "consistent":
        points, colors, conf, precision, extra = consistent_fusion(depths, params)
        rank = 1.0 / precision if len(precision) else np.zeros(0)
    else:
        points = np.concatenate([d.points for d in depths]) if depths else np.zeros((0, 3))
        colors = (
            np.concatenate([d.colors for d in depths]) if depths else np.zeros((0, 3), np.uint8)
        )
        conf = np.concatenate([d.confidence for d in depths]) if depths else np.zeros(0, np.float32)
        rank = np.concatenate(ranks) if ranks else np.zeros(0, np.float32)
    del depths
    if report:
        report((len(chosen) + 1) / (len(chosen) + 2), "fusion")
    keep = voxel_fuse(points, rank, params.voxel_m) if len(points) else np.zeros(0, int)
    fusion_cpu = time.process_time() - c1
    counts = {
        "n_pairs": len(chosen),
        "n_pairs_failed": sum(1 for r in pair_rows if r.get("error")),
        "n_points_raw": int(n_raw),
        **extra,
        "n_points": int(len(keep)),
        "stereo_cpu_s": round(cpu, 3),
        "fusion_cpu_s": round(fusion_cpu, 3),
        "points_per_cpu_s": round(n_raw / cpu, 1) if cpu > 0 else None,
    }
    samples = [r["ground_sample_mm"] for r in pair_rows if "ground_sample_mm" in r]
    if samples:
        counts["ground_sample_mm"] = round(float(np.median(samples)), 3)
    return DenseResult(
        points[keep] + origin,
        colors[keep],
        conf[keep],
        pair_rows,
        counts,
        precision[keep] if precision is not None else None,
    )


def _pair_row(k: int, a: View, b: View, ov: float, **extra: Any) -> dict:
    return {
        "index": k,
        "a": {"capture": a.capture, "camera_index": a.camera},
        "b": {"capture": b.capture, "camera_index": b.camera},
        "overlap": round(ov, 4),
        **extra,
    }


# ------------------------------------------------------------------------------ persistence


def start(
    session: Session,
    queue: Any,
    rig_id: int,
    *,
    capture_ids: list[int] | None,
    params: dict[str, Any] | None,
    created_by: str | None = None,
) -> DenseReconstruction:
    """Record a dense reconstruction of a rig's captures (default: every capture with all
    its photos, in order of registration) and queue its job (`queue=None`: the caller runs
    it, see `run_now`)."""
    rig = get_rig(session, rig_id)
    options = DenseParams.from_dict(params)
    n = len(rig.cameras)
    if capture_ids is None:
        rows = session.scalars(
            select(RigCapture).where(RigCapture.rig_id == rig.id).order_by(RigCapture.id)
        ).all()
        rows = [c for c in rows if len(c.photos) == n]
    else:
        if len(set(capture_ids)) != len(capture_ids):
            raise InvalidInput("capture_ids must not repeat", field="capture_ids")
        rows = []
        for i, cid in enumerate(capture_ids):
            c = get_row(session, RigCapture, cid)
            if c is None or c.rig_id != rig.id:
                raise InvalidInput(f"rig {rig.id} has no capture {cid}", field=f"capture_ids.{i}")
            missing = sorted(set(range(n)) - {p.camera_index for p in c.photos})
            if missing:
                raise InvalidInput(
                    f"capture {cid} has no photo from camera(s) {missing}",
                    field=f"capture_ids.{i}",
                )
            rows.append(c)
    if not rows:
        raise InvalidInput("no capture of this rig has all its photos yet", field="capture_ids")
    if options.pairs == "sequential" and len(rows) < 2:
        raise InvalidInput(
            "sequential pairs need at least two captures (pairs: neighbours for one)",
            field="params.pairs",
        )
    recon = DenseReconstruction(
        rig_id=rig.id,
        capture_ids=[c.id for c in rows],
        params=options.to_dict(),
        status="queued",
        created_by=created_by,
    )
    session.add(recon)
    session.flush()
    if queue is not None:
        job = jobs.submit(session, queue, JOB_KIND, {"dense_id": recon.id}, created_by=created_by)
        recon.job_id = job.id
        session.flush()
    return recon


def run_now(session: Session, storage: Any, dense_id: int) -> DenseReconstruction:
    """The job's three stages in this transaction, and the cloud processed at once (for
    scripts: the demo; `start(queue=None)` first). Flushes."""
    STAGES.run_now(session, storage, {"dense_id": dense_id})
    recon = get_dense(session, dense_id)
    if recon.point_cloud_id is not None:
        point_clouds.process_point_cloud(session, storage, recon.point_cloud_id)
    return recon


def _prepare(session: Session, payload: dict[str, Any], ctx: jobs.JobContext) -> dict[str, Any]:
    recon = get_dense(session, int(payload["dense_id"]))
    rig = get_rig(session, recon.rig_id)
    model = model_of(rig)
    captures = []
    for cid in recon.capture_ids:
        c = capture_photos.get_capture(session, int(cid))
        captures.append(
            {
                "id": c.id,
                "R": c.R_rig_from_world,
                "t": c.t_rig_from_world,
                "keys": {p.camera_index: p.storage_key for p in c.photos},
            }
        )
    return {
        "id": recon.id,
        "site_id": rig.site_id,
        "rig_name": rig.name,
        "params": recon.params,
        "K": [k.tolist() for k in model.K],
        "sizes": model.sizes,
        "R_cam_from_rig": [r.tolist() for r in model.R_cam_from_rig],
        "t_cam_from_rig": [t.tolist() for t in model.t_cam_from_rig],
        "captures": captures,
    }


def _views(inputs: dict[str, Any]) -> list[list[View]]:
    series = []
    for k, c in enumerate(inputs["captures"]):
        R_rw, t_rw = np.asarray(c["R"], float), np.asarray(c["t"], float)
        views = []
        for i, K in enumerate(inputs["K"]):
            Rc = np.asarray(inputs["R_cam_from_rig"][i], float)
            tc = np.asarray(inputs["t_cam_from_rig"][i], float)
            size = tuple(inputs["sizes"][i])
            views.append(View(k, i, np.asarray(K, float), Rc @ R_rw, Rc @ t_rw + tc, size))
        series.append(views)
    return series


def _key(dense_id: int, name: str) -> str:
    return f"dense/{dense_id}/{name}"


def _compute(inputs: dict[str, Any], ctx: jobs.JobContext) -> dict[str, Any]:
    storage = ctx.storage
    params = DenseParams.from_dict(inputs["params"])
    images = []
    for c in inputs["captures"]:
        row = []
        for i in range(len(inputs["K"])):
            img = capture_photos._decode(storage.get(c["keys"][i]))
            if img is None:
                raise InvalidInput(f"the photo of capture {c['id']} camera {i} cannot be read")
            row.append(img)
        images.append(row)
    dense_id = inputs["id"]

    def on_pair(k: int, pc: Any, row: dict) -> None:
        storage.put(_key(dense_id, f"pair-{k}-depth.png"), depth_png(pc.depth))
        storage.put(_key(dense_id, f"pair-{k}-confidence.png"), confidence_png(pc.confidence_map))

    result = reconstruct_series(_views(inputs), images, params, report=ctx.report, on_pair=on_pair)
    for row in result.pairs:
        row["a"]["capture_id"] = inputs["captures"][row["a"]["capture"]]["id"]
        row["b"]["capture_id"] = inputs["captures"][row["b"]["capture"]]["id"]
    if len(result.points) < 10:
        raise InvalidInput("stereo found fewer than 10 points: nothing to fuse", field="params")
    result.counts["min_defect_area_m2"] = min_defect_area(params, result.counts)
    with tempfile.TemporaryDirectory(prefix="dense-") as tmp:
        path = Path(tmp) / "dense.las"
        write_fused_las(path, result)
        storage.put_file(_key(dense_id, "dense.las"), path)
    return {
        "id": dense_id,
        "site_id": inputs["site_id"],
        "rig_name": inputs["rig_name"],
        "min_confidence": params.min_confidence,
        "cell_m": params.cell_m,
        "min_defect_area_m2": result.counts["min_defect_area_m2"],
        "pairs": result.pairs,
        "counts": result.counts,
    }


def write_fused_las(path: Path, result: DenseResult, compress: bool = False) -> None:
    """The fused cloud as the point-cloud job reads it: LAS, offset to the whole metre below
    its lowest point, colour, confidence, and `precision_mm` where the fusion gave one."""
    offset = np.floor(result.points.min(axis=0))
    point_io.write_las(
        path,
        (result.points - offset).astype(np.float32),
        offset,
        colors=result.colors,
        confidence=result.confidence.astype(np.float32),
        extra=(
            {"precision_mm": (result.precision_m * 1000.0).astype(np.float32)}
            if result.precision_m is not None
            else None
        ),
        compress=compress,
    )


def _store(session: Session, outputs: dict[str, Any], ctx: jobs.JobContext) -> dict[str, Any]:
    recon = get_dense(session, outputs["id"])
    if recon.point_cloud_id is None:  # idempotent: a retried store keeps the first cloud
        key = _key(recon.id, "dense.las")
        data = ctx.storage.get(key)
        with tempfile.TemporaryDirectory(prefix="dense-") as tmp:
            path = Path(tmp) / "dense.las"
            path.write_bytes(data)
            pc, _ = point_clouds.create_point_cloud(
                session,
                ctx.storage,
                ctx.queue,
                outputs["site_id"],
                path,
                size=len(data),
                sha256=hashlib.sha256(data).hexdigest(),
                name=f"Dense reconstruction {recon.id} ({outputs['rig_name']})",
                params={
                    "min_confidence": outputs["min_confidence"],
                    "cell_m": outputs.get("cell_m"),
                    "min_defect_area_m2": outputs.get("min_defect_area_m2"),
                },
                created_by=recon.created_by,
            )
        recon.point_cloud_id = pc.id
    recon.pairs = outputs["pairs"]
    recon.counts = outputs["counts"]
    recon.status = "done"
    recon.finished_at = dt.datetime.now(dt.UTC)
    session.flush()
    return {"dense_id": recon.id, "point_cloud_id": recon.point_cloud_id, **outputs["counts"]}


STAGES = jobs.staged(JOB_KIND, jobs.Stages(prepare=_prepare, compute=_compute, store=_store))


def get_dense(session: Session, dense_id: int) -> DenseReconstruction:
    recon = get_row(session, DenseReconstruction, dense_id)
    if recon is None:
        raise NotFound(f"dense reconstruction {dense_id} does not exist")
    return recon


def pair_png_key(session: Session, dense_id: int, index: int, layer: str) -> str:
    recon = get_dense(session, dense_id)
    if layer not in ("depth", "confidence"):
        raise NotFound(f"no layer {layer!r}: depth or confidence")
    rows = recon.pairs or []
    if not any(r["index"] == index and not r.get("error") for r in rows):
        raise NotFound(f"dense reconstruction {recon.id} has no pair {index} (yet)")
    return _key(recon.id, f"pair-{index}-{layer}.png")


def dense_dict(session: Session, recon: DenseReconstruction) -> dict[str, Any]:
    job = session.get(Job, recon.job_id) if recon.job_id else None
    status, error = recon.status, recon.error
    if job is not None and status != "done":  # prepare only reads: the job tells the rest
        if job.status == "failed":
            status, error = "failed", job.error
        elif job.status == "running":
            status = "processing"
    base = f"/api/v1/dense-reconstructions/{recon.id}"
    pairs = []
    for r in recon.pairs or []:
        row = dict(r)
        if not r.get("error"):
            row["depth_url"] = f"{base}/pairs/{r['index']}/depth.png"
            row["confidence_url"] = f"{base}/pairs/{r['index']}/confidence.png"
        pairs.append(row)
    pc = session.get(PointCloud, recon.point_cloud_id) if recon.point_cloud_id else None
    return {
        "id": recon.id,
        "rig_id": recon.rig_id,
        "capture_ids": recon.capture_ids,
        "params": recon.params,
        "status": status,
        "error": error,
        "job": jobs.job_dict(job) if job is not None else None,
        "point_cloud_id": recon.point_cloud_id,
        "point_cloud_url": f"/api/v1/point-clouds/{pc.id}" if pc is not None else None,
        "point_cloud_status": pc.status if pc is not None else None,
        "pairs": pairs,
        "counts": recon.counts,
        "depth_png_unit_mm": DEPTH_PNG_MM,
        "confidence_png_scale": 25.0,
        "created_by": recon.created_by,
        "created_at": recon.created_at,
        "finished_at": recon.finished_at,
    }
