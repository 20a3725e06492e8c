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
    the browser. Deterministic: the same cloud and limit give the same sample."""
    if not 1 <= max_points <= MAX_PREVIEW_POINTS:
        raise InvalidInput(f"max_points must lie in [1, {MAX_PREVIEW_POINTS}]", field="max_points")
    import laspy

    pc = _done(session, point_cloud_id)
    key = point_clouds.export_key(session, pc.id)
    with point_clouds._local_copy(storage, key) as path:
        las = laspy.read(str(path))
    names = {d.name for d in las.point_format.extra_dimensions}
    missing = [n for n in _EXTRA if n not in names]
    if missing:
        raise NotFound(f"point cloud {pc.id}'s export has no {missing[0]}: process it again")
    dev = np.asarray(las["deviation_mm"], dtype=np.float64)
    params = pc.params or {}
    limit = float(params.get("max_deviation_mm") or 150.0)
    keep = np.isfinite(dev) & (np.abs(dev) <= limit)
    if params.get("min_confidence") is not None and "confidence" in names:
        # the points the fit used (paper 000's confidence threshold), as the job chose them
        keep &= np.asarray(las["confidence"], dtype=np.float64) >= float(params["min_confidence"])
    lining = np.flatnonzero(keep)
    step = max(1, math.ceil(len(lining) / max_points))
    idx = lining[::step][:max_points]
    xyz = np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1)[idx]
    origin = np.floor(xyz.min(axis=0)) if len(idx) else np.zeros(3)
    local = xyz - origin
    out: dict[str, Any] = {
        "point_cloud_id": pc.id,
        "n_points": int(pc.n_points),
        "n_lining": int(len(lining)),
        "n_returned": int(len(idx)),
        "step": int(step),
        "origin": [float(v) for v in origin],
        "positions": np.round(local, 4).ravel().tolist(),
        "deviation_mm": np.round(dev[idx], 2).tolist(),
        "chainage_m": np.round(np.asarray(las["chainage_m"], dtype=np.float64)[idx], 4).tolist(),
        "angle_deg": np.round(np.asarray(las["angle_deg"], dtype=np.float64)[idx], 3).tolist(),
        "colors": None,
    }
    if pc.has_color and "red" in las.point_format.dimension_names:
        rgb = np.stack([np.asarray(las.red), np.asarray(las.green), np.asarray(las.blue)], axis=1)
        rgb = rgb[idx]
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
