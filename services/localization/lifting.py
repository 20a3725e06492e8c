"""2D → 3D through the render's XYZ map (paper 002 §3.2, §4.7: "3D spatial coordinates were
retrieved from a pre-generated dataset of BIM exported during Unity rendering").

A render keypoint sits at sub-pixel `(x, y)` (origin at the top-left pixel's corner, so pixel
`(i, j)`'s centre is `(j + 0.5, i + 0.5)`); its world point is the bilinear interpolation of
the four surrounding pixel centres' XYZ. Interpolating across a depth discontinuity (a door
frame in front of a wall, a pilaster's silhouette) invents a point floating in the air, so a
keypoint is rejected when its 4×4 neighbourhood is not locally smooth in depth along the render
camera's rays, or holds any NaN (empty pixels, the model's edge).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Relative second difference of depth along a pixel row or column above which the
# neighbourhood straddles a discontinuity. On one plane the second difference of depth is of
# second order in the pixel step (well under 1e-3 of the depth at indoor ranges); at a
# silhouette it is the whole depth step.
DISCONTINUITY = 0.01


@dataclass(frozen=True)
class Lifted:
    """World points (n, 3) of the kept keypoints and their indices into the input."""

    points_world: np.ndarray
    keep: np.ndarray  # (n,) indices of the input keypoints that were lifted


def lift(
    xy: np.ndarray,
    xyz: np.ndarray,
    camera_center_world: np.ndarray,
    *,
    discontinuity: float = DISCONTINUITY,
) -> Lifted:
    """Sub-pixel world points of keypoints `xy` (n, 2) in pixels on an XYZ map (H, W, 3).

    `camera_center_world` (3,) is the render camera's centre (from the drifted pose): depths
    are distances from it.
    """
    h, w = xyz.shape[:2]
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    fx, fy = xy[:, 0] - 0.5, xy[:, 1] - 0.5  # pixel-centre coordinates
    j0, i0 = np.floor(fx).astype(int), np.floor(fy).astype(int)
    inside = (j0 >= 1) & (i0 >= 1) & (j0 + 2 < w) & (i0 + 2 < h)
    idx = np.flatnonzero(inside)
    if idx.size == 0:
        return Lifted(np.zeros((0, 3)), idx)
    jj = j0[idx, None] + np.arange(-1, 3)[None, :]  # (m, 4)
    ii = i0[idx, None] + np.arange(-1, 3)[None, :]
    block = xyz[ii[:, :, None], jj[:, None, :]].astype(np.float64)  # (m, 4, 4, 3)
    finite = np.all(np.isfinite(block), axis=(1, 2, 3))
    depth = np.linalg.norm(np.nan_to_num(block) - camera_center_world, axis=-1)  # (m, 4, 4)
    d2_rows = np.abs(depth[:, :, :-2] - 2 * depth[:, :, 1:-1] + depth[:, :, 2:])
    d2_cols = np.abs(depth[:, :-2, :] - 2 * depth[:, 1:-1, :] + depth[:, 2:, :])
    scale = np.maximum(depth[:, 1:3, 1:3].mean(axis=(1, 2)), 1e-6)
    rough = np.maximum(d2_rows.max(axis=(1, 2)), d2_cols.max(axis=(1, 2))) / scale
    smooth = finite & (rough <= discontinuity)
    ax = (fx[idx] - j0[idx])[:, None]
    ay = (fy[idx] - i0[idx])[:, None]
    c = block[:, 1:3, 1:3]  # the four surrounding pixel centres
    p = (c[:, 0, 0] * (1 - ax) + c[:, 0, 1] * ax) * (1 - ay) + (
        c[:, 1, 0] * (1 - ax) + c[:, 1, 1] * ax
    ) * ay
    return Lifted(p[smooth], idx[smooth])
