"""Per-frame pictures of a trajectory for the drift-correction page (issue 15 §2): the
photo, the model render at the drifted pose ("before"), and the render moved to the corrected
pose ("after"), so the page can lay the render's edges over the photo before and after the
correction.

"After" needs no renderer: the render carries each pixel's world point (its XYZ map, paper
002 §3), so the corrected view is that map projected through the corrected pose,
`x ~ K (R X + t)` (pinhole, OpenCV axes), each pixel splatted with a z-buffer (nearest point
wins) and one-pixel holes filled from their neighbours (3×3 dilation). Points the drifted
render never saw stay empty (black): a display, not a re-render.
"""

from __future__ import annotations

import posixpath
import zipfile
from io import BytesIO
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from models import TrajectoryFrame
from services.errors import InvalidInput, NotFound
from services.localization import pipeline
from services.localization.trajectories import get_trajectory, read_manifest

VIEWS = ("image", "render", "render_corrected")


def _png(rgb: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 image
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def reproject(
    render: np.ndarray,
    xyz: np.ndarray,
    K: np.ndarray,
    R_cam_from_world: np.ndarray,
    t_cam_from_world: np.ndarray,
) -> np.ndarray:
    """The render (H×W×3 uint8) as seen from another pose, by projecting its XYZ map
    (H×W×3 world metres, NaN where empty). Same size; unseen pixels are black."""
    h, w = render.shape[:2]
    X = xyz.reshape(-1, 3).astype(np.float64)
    colours = render.reshape(-1, 3)
    ok = np.all(np.isfinite(X), axis=1)
    X, colours = X[ok], colours[ok]
    cam = X @ np.asarray(R_cam_from_world, float).T + np.asarray(t_cam_from_world, float)
    front = cam[:, 2] > 1e-6
    cam, colours = cam[front], colours[front]
    uvw = cam @ np.asarray(K, float).T
    u = np.floor(uvw[:, 0] / uvw[:, 2]).astype(np.int64)
    v = np.floor(uvw[:, 1] / uvw[:, 2]).astype(np.int64)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    u, v, z, colours = u[inside], v[inside], cam[inside, 2], colours[inside]
    out = np.zeros((h, w, 3), np.uint8)
    if not len(z):
        return out
    # a z-buffer: near to far, the first point of each pixel (the nearest) is kept
    order = np.argsort(z, kind="stable")
    flat, first = np.unique((v * w + u)[order], return_index=True)
    out.reshape(-1, 3)[flat] = colours[order][first]
    filled = np.zeros(h * w, bool)
    filled[flat] = True
    filled = filled.reshape(h, w)
    if not filled.all():
        import cv2

        grown = cv2.dilate(out, np.ones((3, 3), np.uint8))
        out[~filled] = grown[~filled]
    return out


def frame_view(session: Session, storage: Any, trajectory_id: int, index: int, view: str) -> bytes:
    """PNG of frame `index`'s photo, render, or render at the corrected pose."""
    if view not in VIEWS:
        raise InvalidInput(f"view must be one of {', '.join(VIEWS)}", field="view")
    traj = get_trajectory(session, trajectory_id)
    if not 0 <= index < traj.n_frames:
        raise NotFound(f"trajectory {traj.id} has frames 0..{traj.n_frames - 1}, not {index}")
    data = storage.get(traj.storage_key)
    manifest, members = read_manifest(data, max_bytes=len(data) + 1, max_uncompressed=2**62)
    fr = manifest["frames"][index]
    with zipfile.ZipFile(BytesIO(data)) as zf:

        def read(key: str) -> bytes:
            return zf.read(members[posixpath.normpath(fr[key])])

        if view == "image":
            return _png(pipeline.decode_image(read("image"), "image"))
        render = pipeline.decode_image(read("render"), "render")
        if view == "render":
            return _png(render)
        row = session.scalar(
            select(TrajectoryFrame).where(
                TrajectoryFrame.trajectory_id == traj.id, TrajectoryFrame.index == index
            )
        )
        pose = (row.result or {}).get("cam_from_world") if row is not None else None
        if row is None or row.status != "ok" or pose is None:
            raise NotFound(
                f"frame {index} of trajectory {traj.id} has no corrected pose"
                + (f" ({row.status})" if row is not None else " yet")
            )
        h, w = render.shape[:2]
        xyz = pipeline.load_xyz(read("xyz"), (h, w))
        K = pipeline.check_intrinsics(fr.get("K", manifest.get("K")), w, h)
        return _png(reproject(render, xyz, K, np.asarray(pose["R"]), np.asarray(pose["t"])))


def list_trajectories(session: Session, *, limit: int, cursor: str | None) -> Any:
    """Trajectories, newest first (keyset pages)."""
    from models import Trajectory
    from services.pagination import paginate

    return paginate(
        session, select(Trajectory), Trajectory.id, limit=limit, cursor=cursor, descending=True
    )
