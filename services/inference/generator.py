"""Synthetic photos of a disconnector from a registered camera at any opening angle.

The 3D disconnector comes from the model keypoints (services/demo/substation.py, Fig. 12):
per phase a steel structure (legs from the foot X12, base beam at the drive lever X11), two
insulator columns X9→X7 and X10→X8 with sheds, hinge caps X7→X3 and X8→X4, terminal pads
X1→X3 and X2→X4, and the two half blades turning about their hinges (services/inference/
geometry.py) with their contacts. Every part is a segment with a physical thickness, projected
through the camera, drawn anti-aliased far to near over a sky/ground gradient cut at the
horizon; then optical blur, sensor noise and, for night, low light. Colour photos are 8-bit
RGB; thermal photos are 16-bit grey counts with a hot blade and hotter contacts on a cool sky.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from services.geometry.camera import project_points
from services.inference.geometry import BLADE_THICKNESS_M, Blade3D, blades_from_keypoints

FloatArray = NDArray[np.float64]

CLOSED_BELOW_DEG = 10.0
OPEN_ABOVE_DEG = 80.0

# Thermal counts (16-bit), roughly 10 mK per count above an offset.
_T_SKY, _T_GROUND, _T_STEEL, _T_INSULATOR, _T_BLADE, _T_CONTACT = (
    9000.0,
    15000.0,
    17500.0,
    19000.0,
    27000.0,
    33000.0,
)


def state_of(angle_deg: float) -> str:
    """The ground-truth state of an opening angle (the default thresholds of the method)."""
    if angle_deg < CLOSED_BELOW_DEG:
        return "closed"
    if angle_deg > OPEN_ABOVE_DEG:
        return "open"
    return "intermediate"


@dataclass(frozen=True)
class GeneratedPhoto:
    image: NDArray[Any]  # (h, w, 3) uint8 RGB for colour, (h, w) uint16 for thermal
    mode: str
    angle_deg: float
    state: str
    blades: dict[str, tuple[FloatArray, FloatArray]]  # name → (hinge px, tip px)

    def encode(self, *, jpeg_quality: int = 92) -> bytes:
        """PNG for thermal (16-bit), JPEG for colour."""
        if self.mode == "thermal":
            ok, buf = cv2.imencode(".png", self.image)
        else:
            ok, buf = cv2.imencode(
                ".jpg",
                cv2.cvtColor(self.image, cv2.COLOR_RGB2BGR),
                [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality],
            )
        if not ok:  # pragma: no cover  (OpenCV always encodes these)
            raise RuntimeError("OpenCV could not encode the photo")
        return bytes(buf.tobytes())


class _Canvas:
    """Float image (h, w, c) with anti-aliased thick segments blended in their bounding box."""

    def __init__(self, img: FloatArray) -> None:
        self.img = img
        self.h, self.w = img.shape[:2]

    def segment(self, p: FloatArray, q: FloatArray, width_px: float, value: Any) -> None:
        width_px = max(float(width_px), 0.7)
        lo = np.floor(np.minimum(p, q) - width_px - 2).astype(int)
        hi = np.ceil(np.maximum(p, q) + width_px + 2).astype(int)
        x0, y0 = max(lo[0], 0), max(lo[1], 0)
        x1, y1 = min(hi[0], self.w), min(hi[1], self.h)
        if x1 <= x0 or y1 <= y0:
            return
        mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
        s = 16  # 4 fractional bits
        # pixel centres sit at integer+0.5 in our convention, at integers in OpenCV's drawing
        a = np.round((p - [x0 + 0.5, y0 + 0.5]) * s).astype(int)
        b = np.round((q - [x0 + 0.5, y0 + 0.5]) * s).astype(int)
        if width_px < 1.5:
            cv2.line(mask, tuple(map(int, a)), tuple(map(int, b)), 255, 1, cv2.LINE_AA, 4)
            alpha = mask.astype(np.float64) / 255.0 * min(1.0, width_px)
        else:
            cv2.line(
                mask,
                tuple(map(int, a)),
                tuple(map(int, b)),
                255,
                int(round(width_px)),
                cv2.LINE_AA,
                4,
            )
            alpha = mask.astype(np.float64) / 255.0
        region = self.img[y0:y1, x0:x1]
        val = np.asarray(value, dtype=np.float64)
        region[...] = region * (1 - alpha[..., None]) + val * alpha[..., None]

    def disc(self, c: FloatArray, r_px: float, value: Any) -> None:
        self.segment(c, c + [1e-3, 0.0], 2 * r_px, value)


def _parts(
    points: Mapping[str, FloatArray], phase: str
) -> list[tuple[str, FloatArray, FloatArray, float]]:
    """Static parts of one phase: (kind, a, b, thickness in metres)."""
    P = {
        k: np.asarray(points[f"{phase}{k}"], float) for k in range(1, 13) if f"{phase}{k}" in points
    }
    parts: list[tuple[str, FloatArray, FloatArray, float]] = []
    if 11 in P and 12 in P:
        lever, foot = P[11], P[12]
        beam_z = lever[2]
        dx = abs(foot[0] - lever[0])
        dy = abs(foot[1] - lever[1])
        for sx in (-1, 1):
            for sy in (-1, 1):
                base = lever + [sx * dx, sy * dy, -beam_z]
                parts.append(("steel", base, base + [0, 0, beam_z], 0.12))
        for sy in (-1, 1):
            a = lever + [-dx - 0.1, sy * dy, 0.0]
            parts.append(("steel", a, a + [2 * dx + 0.2, 0, 0], 0.18))
        parts.append(("steel", lever + [-dx, 0.0, 0.15], lever + [dx, 0.0, 0.15], 0.3))
    for bottom, top, cap in ((9, 7, 3), (10, 8, 4)):
        if bottom in P and top in P:
            parts.append(("insulator", P[bottom], P[top], 0.2))
            n = 9
            for i in range(1, n):
                c = P[bottom] + (P[top] - P[bottom]) * i / n
                parts.append(("shed", c - [0.16, 0, 0], c + [0.16, 0, 0], 0.05))
            if cap in P:
                parts.append(("steel", P[top], P[cap], 0.14))
    for pad, hinge in ((1, 3), (2, 4)):
        if pad in P and hinge in P:
            parts.append(("steel", P[pad], P[hinge], 0.08))
    return parts


def render_photo(
    model_keypoints: Mapping[str, Any],
    K: Any,
    R_cam_from_world: Any,
    t_cam_from_world: Any,
    width: int,
    height: int,
    mode: str,
    angle_deg: float,
    *,
    blur_px: float = 0.6,
    noise: float | None = None,
    light: float = 1.0,
    seed: int = 0,
    with_blades: bool = True,
) -> GeneratedPhoto:
    """One photo of exactly `width`×`height` at opening angle `angle_deg` for every blade.

    `blur_px` is the Gaussian σ of the optics (px); `noise` the sensor noise σ (fraction of
    full scale, default 1.2 % colour, 0.6 % thermal); `light` scales the scene radiance of
    colour photos (1 = day, 0.03 = night, which also raises the relative noise).
    """
    rng = np.random.default_rng(seed)
    K = np.asarray(K, float)
    R = np.asarray(R_cam_from_world, float).reshape(3, 3)
    t = np.asarray(t_cam_from_world, float).reshape(3)
    points = {n: np.asarray(p, float).reshape(3) for n, p in model_keypoints.items()}
    thermal = mode == "thermal"

    # sky above, ground below the horizon: the sign of the ray's world z (l = K^-T R e_z).
    # Pixel centres by broadcasting a row of u against a column of v (no full meshgrid);
    # each pixel's value is the same arithmetic as on a full grid.
    horizon_line = np.linalg.inv(K).T @ (R @ np.array([0.0, 0.0, 1.0]))
    u = (np.arange(width) + 0.5)[None, :]
    v = (np.arange(height) + 0.5)[:, None]
    hl = horizon_line
    up = (hl[0] * u + hl[1] * v + hl[2]) / np.hypot(hl[0], hl[1])  # px above the horizon
    sky = up > 0
    if thermal:
        vy = v / height
        bg = np.where(sky, _T_SKY + 1500.0 * vy, _T_GROUND + 800.0 * np.tanh(-up / 200.0))
        img = bg[..., None].astype(np.float64)
        colours = {
            "steel": _T_STEEL,
            "insulator": _T_INSULATOR,
            "shed": _T_INSULATOR - 500,
            "blade": _T_BLADE,
            "contact": _T_CONTACT,
        }
    else:
        top, horizon = np.array([0.45, 0.62, 0.86]), np.array([0.82, 0.87, 0.92])
        g_near, g_far = np.array([0.30, 0.36, 0.24]), np.array([0.52, 0.55, 0.50])
        s = np.clip(up / (0.8 * height), 0, 1)
        g = np.clip(-up / (0.6 * height), 0, 1)
        # Channel by channel: horizon + (top - horizon)·s above, g_far + (g_near - g_far)·g
        # below, the same numbers as the (h, w, 3) expression without its temporaries.
        img = np.empty((height, width, 3))
        d_sky, d_ground = top - horizon, g_near - g_far
        for c in range(3):
            img[..., c] = np.where(sky, horizon[c] + d_sky[c] * s, g_far[c] + d_ground[c] * g)
        colours = {
            "steel": np.array([0.50, 0.51, 0.52]),
            "insulator": np.array([0.42, 0.26, 0.18]),
            "shed": np.array([0.36, 0.22, 0.15]),
            "blade": np.array([0.20, 0.21, 0.23]),
            "contact": np.array([0.72, 0.55, 0.30]),
        }
    canvas = _Canvas(np.ascontiguousarray(img))
    fx = float(K[0, 0])

    def depth(X: FloatArray) -> float:
        return float(X @ R[2] + t[2])

    def px(X: FloatArray) -> FloatArray:
        return project_points(X[None], K, R, t)[0]

    items: list[tuple[float, str, FloatArray, FloatArray, float]] = []
    phases = sorted({n[:-1] for n in points if n.endswith("3") and n[:-1]})
    for ph in phases:
        for kind, a, b, thick in _parts(points, ph):
            items.append(((depth(a) + depth(b)) / 2, kind, a, b, thick))
    blades: list[Blade3D] = blades_from_keypoints(points)
    truth: dict[str, tuple[FloatArray, FloatArray]] = {}
    if with_blades:
        for bl in blades:
            tip = bl.tip(angle_deg)
            items.append(
                (
                    (depth(bl.hinge) + depth(tip)) / 2 - 0.01,
                    "blade",
                    bl.hinge,
                    tip,
                    BLADE_THICKNESS_M,
                )
            )
            items.append((depth(tip) - 0.02, "contact", tip, tip, 0.09))
            truth[bl.name] = (px(bl.hinge), px(tip))
    for d, kind, a, b, thick in sorted(items, key=lambda it: -it[0]):
        if d <= 0.1:
            continue
        pa, pb = px(a), px(b)
        w_px = fx * thick / d
        value = colours[kind] * (1.0 + (0.04 * rng.standard_normal() if not thermal else 0.0))
        if kind == "contact":
            canvas.disc(pa, w_px / 2, value)
        else:
            canvas.segment(pa, pb, w_px, value)
            if kind == "blade" and not thermal and w_px > 2.5:  # a specular edge
                off = np.array([0.0, -0.3 * w_px])
                canvas.segment(pa + off, pb + off, 0.3 * w_px, colours["steel"] * 1.4)

    img = canvas.img
    if blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_px)
        if img.ndim == 2:
            img = img[..., None]
    if thermal:
        sigma = (noise if noise is not None else 0.006) * 65535.0
        img = img[..., 0] + rng.normal(0.0, sigma, size=img.shape[:2])
        out: NDArray[Any] = np.clip(img, 0, 65535).astype(np.uint16)
    else:
        sigma = noise if noise is not None else 0.012
        img = img * float(light)
        # shot + read noise: relatively worse in low light,
        # img + N(0, 1) · sqrt(σ² max(img, 0) + 0.004²), in place (the same numbers; the
        # standard normal draws are those of rng.normal(0, 1))
        spread = np.maximum(img, 0)
        spread *= sigma**2
        spread += (0.004) ** 2
        np.sqrt(spread, out=spread)
        spread *= rng.standard_normal(size=img.shape)
        img += spread
        img *= 255.0
        np.round(img, out=img)
        np.clip(img, 0, 255, out=img)
        out = img.astype(np.uint8)
    return GeneratedPhoto(out, mode, float(angle_deg), state_of(angle_deg), truth)


def render_for_scene_camera(
    scene: Any, camera_name: str, angle_deg: float, **kw: Any
) -> GeneratedPhoto:
    """A photo of the demo scene's camera (its true pose and intrinsics)."""
    cam = scene.camera(camera_name)
    asset = scene.asset(cam.asset_name)
    return render_photo(
        asset.model_keypoints,
        cam.K_true,
        cam.R_cam_from_world_true,
        cam.t_cam_from_world_true,
        cam.width,
        cam.height,
        cam.mode,
        angle_deg,
        **kw,
    )


DEMO_ANGLES = (0.0, 90.0, 45.0, 0.0)


def demo_photos(
    scene: Any,
    seed: int = 0,
    *,
    start: dt.datetime | None = None,
    end: dt.datetime | None = None,
) -> dict[str, list[tuple[bytes, float, dt.datetime]]]:
    """Photos for the demo: per camera name, (encoded bytes, true angle, captured_at), oldest
    first, ten minutes apart. Colour cameras begin with a night photo (too dark to judge, as
    the paper's 123 dropped photos); then every camera shows its disconnector closed, open,
    half way and closed again, so that the newest photo is a daylight one of a closed switch.

    `end` puts every camera's newest photo at that time (the demo loads with `end` = now, so
    its photos are fresh); else `start` is the time of the oldest colour photo."""
    n_max = len(DEMO_ANGLES) + 1  # the colour cameras' night photo, then the day sequence
    if end is None:
        start = start or dt.datetime(2018, 1, 1, 12, 0, tzinfo=dt.UTC)
        end = start + dt.timedelta(minutes=10 * (n_max - 1))
    out: dict[str, list[tuple[bytes, float, dt.datetime]]] = {}
    for i, cam in enumerate(scene.cameras):
        shots: list[tuple[GeneratedPhoto, float]] = []
        if cam.mode == "color":
            night = render_for_scene_camera(
                scene, cam.name, 0.0, light=0.03, seed=seed * 1000 + i * 10 + 9
            )
            shots.append((night, 0.0))
        for j, angle in enumerate(DEMO_ANGLES):
            photo = render_for_scene_camera(scene, cam.name, angle, seed=seed * 1000 + i * 10 + j)
            shots.append((photo, angle))
        n = len(shots)
        out[cam.name] = [
            (photo.encode(), angle, end - dt.timedelta(minutes=10 * (n - 1 - k)))
            for k, (photo, angle) in enumerate(shots)
        ]
    return out
