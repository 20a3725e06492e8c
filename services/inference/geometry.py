"""Where to look and what to expect: blade geometry of a disconnector in the model frame and
its image through a camera's registration (paper 001 §2: the ROI "comprising the mobile parts
of the device and the axes supporting them").

Model (Fig. 12 convention, per phase X): the left half blade turns about its hinge X3 with its
tip (male contact) at X5 when closed; the right half blade turns about X4 with the jaw contact
X6. Opening by θ rotates the blade about the horizontal axis through the hinge perpendicular to
the closed blade, so θ = 0° is closed and θ = 90° stands the blade up (the swing Pereira et al.
measure as the deflection from the base plane; paper 001 Fig. 1). The base line is the hinge
line X3→X4.

Image geometry: pixels with the origin at the top-left pixel's corner (DESIGN §4). The tip's
image track over θ is exact through a registration; for an operator's override (hinge, closed
and open tip in pixels) it is the affine image of the circle, h + (c − h)·cos θ + (o − h)·sin θ.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from services.geometry.camera import project_points

FloatArray = NDArray[np.float64]

# θ from slight over-travel below closed to past open: the search grid of the method.
THETA_GRID_DEG = np.arange(-15.0, 105.0 + 1e-9, 0.25)
BLADE_THICKNESS_M = 0.06  # the generator draws blades this thick
ROI_PAD_PX = 12.0


@dataclass(frozen=True)
class Blade3D:
    """One half blade in the world frame (metres)."""

    name: str  # e.g. "A-left"
    hinge: FloatArray  # (3,)
    tip_closed: FloatArray  # (3,)
    axis: FloatArray  # (3,) unit: rotation axis, +θ raises the tip
    base_a: FloatArray  # (3,) base line (hinge line of the phase)
    base_b: FloatArray

    def tip(self, theta_deg: float | FloatArray) -> FloatArray:
        """Tip (…, 3) at opening angle θ (deg) by Rodrigues about `axis` through the hinge."""
        th = np.radians(np.asarray(theta_deg, dtype=float))[..., None]
        v = self.tip_closed - self.hinge
        k = self.axis
        return self.hinge + v * np.cos(th) + np.cross(k, v) * np.sin(th)


def blades_from_keypoints(points: Mapping[str, Any]) -> list[Blade3D]:
    """Both half blades of every phase whose keypoints 3, 4, 5, 6 are all present."""
    phases = sorted({n[:-1] for n in points if n[:-1] and n[-1:].isdigit() and n.endswith("3")})
    up = np.array([0.0, 0.0, 1.0])
    out = []
    for ph in phases:
        names = [f"{ph}{k}" for k in (3, 4, 5, 6)]
        if not all(n in points for n in names):
            continue
        h_l, h_r, t_l, t_r = (np.asarray(points[n], dtype=float).reshape(3) for n in names)
        for side, hinge, tip in (("left", h_l, t_l), ("right", h_r, t_r)):
            v = tip - hinge
            k = np.cross(v, up)
            if np.linalg.norm(k) < 1e-9 or np.linalg.norm(v) < 1e-6:
                continue
            out.append(Blade3D(f"{ph}-{side}", hinge, tip, k / np.linalg.norm(k), h_l, h_r))
    return out


@dataclass(frozen=True)
class BladeView:
    """One blade's image: hinge, tip track over `thetas`, base line, thickness (px)."""

    name: str
    hinge: FloatArray  # (2,)
    thetas: FloatArray  # (n,) deg
    tips: FloatArray  # (n, 2)
    base: FloatArray  # (2, 2)
    thickness_px: float

    def tip_at(self, theta_deg: float) -> FloatArray:
        return np.array(
            [np.interp(theta_deg, self.thetas, self.tips[:, i]) for i in range(2)], dtype=float
        )

    def as_dict(self) -> dict[str, Any]:
        def pt(p: FloatArray) -> dict[str, float]:
            return {"x": round(float(p[0]), 2), "y": round(float(p[1]), 2)}

        return {
            "name": self.name,
            "hinge": pt(self.hinge),
            "tip_closed": pt(self.tip_at(0.0)),
            "tip_open": pt(self.tip_at(90.0)),
            "base": [pt(self.base[0]), pt(self.base[1])],
            "thickness_px": round(self.thickness_px, 2),
        }


@dataclass(frozen=True)
class ImageGeometry:
    width: int
    height: int
    roi: dict[str, int]  # {x, y, width, height}
    blades: list[BladeView] = field(default_factory=list)
    source: str = "registration"  # or "override"

    def as_dict(self) -> dict[str, Any]:
        return {
            "source": self.source,
            "roi": dict(self.roi),
            "blades": [b.as_dict() for b in self.blades],
        }


def K_from_intrinsics(intr: Mapping[str, Any]) -> FloatArray:
    return np.array(
        [
            [float(intr["fx"]), 0.0, float(intr["cx"])],
            [0.0, float(intr["fy"]), float(intr["cy"])],
            [0.0, 0.0, 1.0],
        ]
    )


def _box(points: FloatArray, pad: float, width: int, height: int) -> dict[str, int] | None:
    lo = np.floor(points.min(axis=0) - pad)
    hi = np.ceil(points.max(axis=0) + pad)
    x0, y0 = max(0, int(lo[0])), max(0, int(lo[1]))
    x1, y1 = min(width, int(hi[0])), min(height, int(hi[1]))
    if x1 - x0 < 2 or y1 - y0 < 2:
        return None
    return {"x": x0, "y": y0, "width": x1 - x0, "height": y1 - y0}


def project_blades(
    blades: list[Blade3D],
    K: FloatArray,
    R_cam_from_world: FloatArray,
    t_cam_from_world: FloatArray,
    width: int,
    height: int,
    *,
    margin_px: float = 2.0,
) -> ImageGeometry:
    """The image of every blade that stays in front of the camera and inside the image over
    its whole swing; the ROI is the bounding box of their swept points, padded."""
    R = np.asarray(R_cam_from_world, dtype=float)
    t = np.asarray(t_cam_from_world, dtype=float).reshape(3)
    views, swept = [], []
    for b in blades:
        tips3 = b.tip(THETA_GRID_DEG)
        X = np.vstack([b.hinge, b.base_a, b.base_b, tips3])
        depth = X @ R[2] + t[2]
        if np.any(depth <= 0.1):
            continue
        q = project_points(X, K, R, t)
        inside = (
            (q[:, 0] >= margin_px)
            & (q[:, 0] <= width - margin_px)
            & (q[:, 1] >= margin_px)
            & (q[:, 1] <= height - margin_px)
        )
        if not np.all(inside[3:]) or not inside[0]:
            continue
        thick = float(K[0, 0]) * BLADE_THICKNESS_M / float(depth[0])
        views.append(BladeView(b.name, q[0], THETA_GRID_DEG.copy(), q[3:], q[1:3], thick))
        swept.append(np.vstack([q[0:1], q[3:]]))
    roi = _box(np.vstack(swept), ROI_PAD_PX, width, height) if swept else None
    return ImageGeometry(width, height, roi or {"x": 0, "y": 0, "width": 0, "height": 0}, views)


def geometry_from_registration(
    model_keypoints: Mapping[str, Any],
    intrinsics: Mapping[str, Any],
    R_cam_from_world: Any,
    t_cam_from_world: Any,
    width: int,
    height: int,
) -> ImageGeometry:
    """Project the asset's model keypoints (world, metres) through a registration."""
    return project_blades(
        blades_from_keypoints(model_keypoints),
        K_from_intrinsics(intrinsics),
        np.asarray(R_cam_from_world, dtype=float).reshape(3, 3),
        np.asarray(t_cam_from_world, dtype=float).reshape(3),
        width,
        height,
    )


def override_blade(
    hinge: tuple[float, float],
    tip_closed: tuple[float, float],
    tip_open: tuple[float, float],
    *,
    base: tuple[tuple[float, float], tuple[float, float]] | None = None,
    thickness_px: float = 4.0,
) -> BladeView:
    """An operator's blade: the affine image of the tip's circle."""
    h, c, o = (np.asarray(p, dtype=float) for p in (hinge, tip_closed, tip_open))
    th = np.radians(THETA_GRID_DEG)[:, None]
    tips = h + (c - h) * np.cos(th) + (o - h) * np.sin(th)
    base_line = np.asarray(base, dtype=float) if base is not None else np.vstack([h, c])
    return BladeView("override", h, THETA_GRID_DEG.copy(), tips, base_line, float(thickness_px))


def apply_override(geometry: ImageGeometry, config: Mapping[str, Any]) -> ImageGeometry:
    """Operator overrides: `hinge` + `tip_closed` + `tip_open` replace the blades; `roi`
    replaces the region (blades whose hinge falls outside it are dropped)."""
    blades = list(geometry.blades)
    source = geometry.source
    if all(config.get(k) for k in ("hinge", "tip_closed", "tip_open")):
        thick = float(np.median([b.thickness_px for b in blades])) if blades else 4.0
        blade = override_blade(
            (config["hinge"]["x"], config["hinge"]["y"]),
            (config["tip_closed"]["x"], config["tip_closed"]["y"]),
            (config["tip_open"]["x"], config["tip_open"]["y"]),
            thickness_px=float(config.get("thickness_px") or thick),
        )
        blades, source = [blade], "override"
        swept = np.vstack([blade.hinge[None], blade.tips])
        roi = _box(swept, ROI_PAD_PX, geometry.width, geometry.height) or geometry.roi
    else:
        roi = geometry.roi
    if config.get("roi"):
        roi = {k: int(config["roi"][k]) for k in ("x", "y", "width", "height")}
        source = "override"
        blades = [
            b
            for b in blades
            if roi["x"] <= b.hinge[0] <= roi["x"] + roi["width"]
            and roi["y"] <= b.hinge[1] <= roi["y"] + roi["height"]
        ]
    return ImageGeometry(geometry.width, geometry.height, roi, blades, source)
