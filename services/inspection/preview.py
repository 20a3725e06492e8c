"""What the tunnel pages draw, computed from a processed cloud (issue 15 §2):

- `preview`: a decimated sample of the cloud's lining points with their deviation, chainage
  and angle, read back from the LAS export that the job wrote (its extra dimensions carry
  `deviation_mm`, `chainage_m` and `angle_deg`, tunnel.py's conventions), so the page's 3D
  view and unrolled map show the numbers the fit produced, not a second computation;
- `surface_point`: the inverse of tunnel.coordinates for a point on the fitted surface: the
  world point at (chainage, angle) on the segment that holds that chainage,
  `X = a_i + (c − c_i)·d_i + r_i·(cos θ·crown_i + sin θ·right_i)` with the crown and its
  clockwise right `d × crown` as in tunnel.crown_and_right (paper 000 §Primitive Fitting:
  the unrolled image is the cylinder in cylindrical coordinates, so a pixel of it is a
  point of the cylinder).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from services.errors import InvalidInput, NotFound
from services.inspection import point_clouds
from services.inspection.tunnel import crown_and_right

DEFAULT_PREVIEW_POINTS = 20_000
MAX_PREVIEW_POINTS = 200_000
PREVIEW_CHUNK_POINTS = 1_000_000  # points of the export held at once
_EXTRA = ("deviation_mm", "chainage_m", "angle_deg")


def _done(session: Session, point_cloud_id: int) -> Any:
    pc = point_clouds.get_point_cloud(session, point_cloud_id)
    status, _ = point_clouds.status_of(session, pc)
    if status != "done" or not pc.fits:
        raise NotFound(f"point cloud {pc.id} is {status}; nothing to preview yet")
    return pc


def preview(
    session: Session, storage: Any, point_cloud_id: int, *, max_points: int
) -> dict[str, Any]:
    """Every k-th lining point (|deviation| ≤ the cloud's max_deviation_mm, confidence ≥
    its min_confidence when it has one), at most
    `max_points`, positions relative to `origin` (WCS metres) to keep them float32-exact in
    the browser. Deterministic: the same cloud and limit give the same sample. The export is
    read twice in chunks of PREVIEW_CHUNK_POINTS (bounded memory, whatever its size)."""
    if not 1 <= max_points <= MAX_PREVIEW_POINTS:
        raise InvalidInput(f"max_points must lie in [1, {MAX_PREVIEW_POINTS}]", field="max_points")
    import laspy

    pc = _done(session, point_cloud_id)
    key = point_clouds.export_key(session, pc.id)
    params = pc.params or {}
    limit = float(params.get("max_deviation_mm") or 150.0)
    min_conf = params.get("min_confidence")
    with point_clouds._local_copy(storage, key) as path, laspy.open(str(path)) as reader:
        fmt = reader.header.point_format
        names = {d.name for d in fmt.extra_dimensions}
        missing = [n for n in _EXTRA if n not in names]
        if missing:
            raise NotFound(f"point cloud {pc.id}'s export has no {missing[0]}: process it again")
        use_conf = min_conf is not None and "confidence" in names
        with_rgb = bool(pc.has_color) and "red" in fmt.dimension_names

        def lining(points: Any) -> np.ndarray:
            dev = np.asarray(points["deviation_mm"], dtype=np.float64)
            keep = np.isfinite(dev) & (np.abs(dev) <= limit)
            if use_conf:
                # the points the fit used (paper 000's confidence threshold), as the job did
                conf = np.asarray(points["confidence"], dtype=np.float64)
                keep &= conf >= float(min_conf)
            return keep

        # two passes chunk by chunk (issue 17: an export of 402 M points is never held):
        # the lining points' count gives the step, the second pass takes every step-th
        n_lining = 0
        for points in reader.chunk_iterator(PREVIEW_CHUNK_POINTS):
            n_lining += int(np.count_nonzero(lining(points)))
        step = max(1, math.ceil(n_lining / max_points))
        parts: dict[str, list[np.ndarray]] = {k: [] for k in ("xyz", "rgb", *_EXTRA)}
        seen = 0  # lining points before this chunk
        reader.seek(0)
        for points in reader.chunk_iterator(PREVIEW_CHUNK_POINTS):
            idx = np.flatnonzero(lining(points))
            # the lining points whose running number is a multiple of step
            first = (-seen) % step
            pick = idx[first::step]
            seen += len(idx)
            if not len(pick):
                continue
            parts["xyz"].append(
                np.stack([np.asarray(points[c], dtype=np.float64)[pick] for c in "xyz"], axis=1)
            )
            for name in _EXTRA:
                parts[name].append(np.asarray(points[name], dtype=np.float64)[pick])
            if with_rgb:
                parts["rgb"].append(
                    np.stack([np.asarray(points[c])[pick] for c in ("red", "green", "blue")], 1)
                )
    got = {k: np.concatenate(v) if v else None for k, v in parts.items()}
    xyz = got["xyz"][:max_points] if got["xyz"] is not None else np.zeros((0, 3))
    m = len(xyz)
    origin = np.floor(xyz.min(axis=0)) if m else np.zeros(3)
    local = xyz - origin

    def col(name: str) -> np.ndarray:
        v = got[name]
        return v[:m] if v is not None else np.zeros(0)

    out: dict[str, Any] = {
        "point_cloud_id": pc.id,
        "n_points": int(pc.n_points),
        "n_lining": n_lining,
        "n_returned": m,
        "step": int(step),
        "origin": [float(v) for v in origin],
        "positions": np.round(local, 4).ravel().tolist(),
        "deviation_mm": np.round(col("deviation_mm"), 2).tolist(),
        "chainage_m": np.round(col("chainage_m"), 4).tolist(),
        "angle_deg": np.round(col("angle_deg"), 3).tolist(),
        "colors": None,
    }
    if with_rgb:
        rgb = got["rgb"][:m] if got["rgb"] is not None else np.zeros((0, 3), np.uint16)
        if rgb.size and rgb.max() > 255:
            rgb = rgb // 257
        out["colors"] = rgb.astype(np.uint8).ravel().tolist()
    return out


def surface_point(
    session: Session, point_cloud_id: int, chainage_m: float, angle_deg: float
) -> dict[str, Any]:
    """The world point (WCS metres) on the fitted surface at (chainage, angle), with the
    outward normal and the segment it lies on."""
    if not (math.isfinite(chainage_m) and math.isfinite(angle_deg)):
        raise InvalidInput("chainage_m and angle_deg must be finite", field="chainage_m")
    pc = _done(session, point_cloud_id)
    fit = pc.fits[-1].summary
    length = float(fit["length_m"])
    if not -1e-6 <= chainage_m <= length + 1e-6:
        raise InvalidInput(
            f"chainage_m must lie in [0, {length:.3f}] m (the fitted length)", field="chainage_m"
        )
    segments = fit.get("segments") or []
    if not segments:
        raise NotFound(f"point cloud {pc.id}'s fit has no segments")
    seg = segments[-1]
    for s in segments:
        if chainage_m <= float(s["chainage_end_m"]):
            seg = s
            break
    d = np.asarray(seg["axis_direction"], dtype=np.float64)
    d /= np.linalg.norm(d)
    crown, right = crown_and_right(d)
    theta = math.radians(angle_deg % 360.0)
    radial = math.cos(theta) * crown + math.sin(theta) * right
    along = chainage_m - float(seg["chainage_start_m"])
    axis = np.asarray(seg["axis_point"], dtype=np.float64) + along * d
    world = axis + float(seg["radius"]) * radial
    return {
        "point_cloud_id": pc.id,
        "site_id": pc.site_id,
        "chainage_m": chainage_m,
        "angle_deg": angle_deg % 360.0,
        "segment": int(seg["index"]),
        "radius": float(seg["radius"]),
        "world": [float(v) for v in world],
        "axis_point": [float(v) for v in axis],
        "normal": [float(v) for v in radial],
    }


def list_point_clouds(session: Session, site_id: int, *, limit: int, cursor: str | None) -> Any:
    """A site's clouds, newest first (keyset pages)."""
    from sqlalchemy import select

    from models import PointCloud
    from services.catalog import get_site
    from services.pagination import paginate

    get_site(session, site_id)
    stmt = select(PointCloud).where(PointCloud.site_id == site_id)
    return paginate(session, stmt, PointCloud.id, limit=limit, cursor=cursor, descending=True)
