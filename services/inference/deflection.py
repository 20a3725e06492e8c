"""Switch state by the deflection angle of the blade (Pereira et al., cited in paper 001 §2).

Their method: (i) a region of interest comprising the mobile parts and the axes supporting
them; (ii) a threshold that removes the background; (iii) line equations by linear regression;
(iv) the deflection angle against the base plane decides open or closed (paper 001 Fig. 1).
Ours, per blade of the region (services/inference/geometry.py gives the expected image of
the blade from the registration):

1. image quality first: colour photos too dark (mean luminance or dynamic range of the region
   below thresholds, the paper's 123 night photos) or too blurred (variance of the Laplacian
   of the region, relative to its contrast²) are not judged;
2. the background: a median filter wider than the blade estimates it; the residual
   (colour distance; for thermal, only warmer than the background) is thresholded by Otsu
   inside the swept sector of the blade;
3. a coarse sweep of the expected blade over θ picks the band the blade lies in, and a total
   least-squares line (RANSAC-style: refit on the inliers) through the blade pixels of that band
   gives its image direction;
4. the image angle against the base line (Pereira's deflection angle) and, through the tip's
   image track, the opening angle θ in the model frame (0° closed, 90° open);
5. θ against the thresholds: closed below `closed_below_deg`, open above `open_above_deg`.

Pure numpy/OpenCV; no Flask, no database.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from services.inference.geometry import BladeView, ImageGeometry

METHOD = "deflection-v1"


@dataclass(frozen=True)
class Thresholds:
    closed_below_deg: float = 10.0
    open_above_deg: float = 80.0
    min_luminance: float = 0.10  # mean luminance of the region, 0..1 (colour only)
    min_dynamic_range: float = 0.08  # p99 − p1 of the region, 0..1 of full scale
    min_thermal_range: float = 0.01  # p99 − p1 of a thermal region (a flat or dead frame)
    min_sharpness: float = 0.15  # steepest gradient / contrast, 1/px
    min_coverage: float = 0.45  # fraction of the expected blade found in the foreground
    # (beyond the sector's foreground rate)
    min_blade_contrast: float = 0.05  # blade against its background, fraction of full scale

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> Thresholds:
        base = asdict(cls())
        base.update({k: float(v) for k, v in (d or {}).items() if k in base and v is not None})
        return cls(**base)


@dataclass
class Inference:
    usable: bool
    reason: str | None
    state: str | None = None
    angle_deg: float | None = None
    confidence: float = 0.0
    details: dict[str, Any] = field(default_factory=dict)


def decode(data: bytes) -> NDArray[Any]:
    """Bytes → (h, w, 3) RGB uint8 or (h, w) uint8/uint16 grey."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError("the photo cannot be decoded")
    if img.ndim == 3:
        img = cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2RGB)
    return img


def _normalised(image: NDArray[Any]) -> NDArray[np.float32]:
    scale = 65535.0 if image.dtype == np.uint16 else 255.0
    out = image.astype(np.float32) / np.float32(scale)
    return out if out.ndim == 3 else out[..., None]


def _luminance(img: NDArray[np.float32]) -> NDArray[np.float32]:
    if img.shape[2] == 3:
        return (0.299 * img[..., 0] + 0.587 * img[..., 1] + 0.114 * img[..., 2]).astype(np.float32)
    return img[..., 0]


def state_from_angle(angle_deg: float, th: Thresholds) -> str:
    if angle_deg < th.closed_below_deg:
        return "closed"
    if angle_deg > th.open_above_deg:
        return "open"
    return "intermediate"


def _sector_mask(
    blade: BladeView, shape: tuple[int, int], off: tuple[int, int], pad: int
) -> NDArray[np.uint8]:
    mask = np.zeros(shape, np.uint8)
    pts = np.vstack([blade.hinge[None], blade.tips]) - np.array(off) - 0.5
    cv2.fillPoly(mask, [np.round(pts).astype(np.int32)], 255)
    if pad > 0:
        mask = cv2.dilate(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * pad + 1,) * 2))
    return mask


def _sample(
    fg: NDArray[np.uint8], p: NDArray[np.float64], qs: NDArray[np.float64], n: int = 48
) -> NDArray[np.float64]:
    """Mean of `fg` at `n` points from 20 % to 100 % of the way from `p` to each of `qs`
    (k, 2): one score per row, all rows at once."""
    s = np.linspace(0.2, 1.0, n)[None, :, None]
    pts = p + (qs[:, None, :] - p) * s  # (k, n, 2)
    x = np.clip(np.round(pts[..., 0] - 0.5).astype(int), 0, fg.shape[1] - 1)
    y = np.clip(np.round(pts[..., 1] - 0.5).astype(int), 0, fg.shape[0] - 1)
    return np.asarray(fg[y, x].mean(axis=1), dtype=np.float64)


def _tls(
    xy: NDArray[np.float64], w: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
    """Weighted total least squares line: (centroid, unit direction, rms perpendicular)."""
    c = (xy * w[:, None]).sum(0) / w.sum()
    d = xy - c
    cov = (d * w[:, None]).T @ d / w.sum()
    vals, vecs = np.linalg.eigh(cov)
    direction = vecs[:, 1]
    rms = float(np.sqrt(max(vals[0], 0.0)))
    return c, direction, rms


def _angle_between(u: NDArray[np.float64], v: NDArray[np.float64]) -> NDArray[np.float64] | float:
    """Signed angle (deg) from u to v (…, 2)."""
    cross = u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]
    dot = (u * v).sum(-1)
    return np.degrees(np.arctan2(cross, dot))


def _measure_blade(
    blade: BladeView,
    fg: NDArray[np.uint8],
    weight: NDArray[np.float32],
    sector: NDArray[np.uint8],
    off: tuple[int, int],
    th: Thresholds,
) -> dict[str, Any]:
    h = blade.hinge - off
    tips = blade.tips - off
    # 3. coarse sweep over θ (1° steps) of the expected blade
    step = max(1, int(round(1.0 / float(blade.thetas[1] - blade.thetas[0]))))
    idx = np.arange(0, len(blade.thetas), step)
    fg_d = cv2.dilate(fg, np.ones((3, 3), np.uint8))
    scores = _sample(fg_d, h, tips[idx])
    rate = float(fg_d[sector > 0].mean())  # how much of the sector is foreground anyway
    scores = (scores - rate) / max(1.0 - rate, 1e-6)
    coverage = float(scores.max())
    plateau = idx[scores >= coverage - 0.02]  # a thick blade fills several steps: the middle
    best = int(plateau[np.argmin(np.abs(plateau - np.median(plateau)))])
    out: dict[str, Any] = {"name": blade.name, "coverage": round(coverage, 3)}
    if coverage < th.min_coverage:
        out["found"] = False
        return out
    # pixels of the band around the coarse blade
    length = float(np.linalg.norm(tips[best] - h))
    band = max(3.0, 0.8 * blade.thickness_px + 2.0)
    ys, xs = np.nonzero(fg)
    xy = np.column_stack([xs + 0.5, ys + 0.5]).astype(np.float64)
    w = weight[ys, xs].astype(np.float64)
    u = (tips[best] - h) / max(length, 1e-9)
    rel = xy - h
    along = rel @ u
    perp = np.abs(rel[:, 0] * u[1] - rel[:, 1] * u[0])
    sel = (along > 0.15 * length) & (along < 1.05 * length) & (perp < band)
    if sel.sum() < 8:
        out["found"] = False
        return out
    pts, ws = xy[sel], w[sel]
    c, d, rms = _tls(pts, ws)
    for _ in range(2):  # RANSAC-style refit on the inliers of the current line
        res = np.abs((pts - c)[:, 0] * d[1] - (pts - c)[:, 1] * d[0])
        keep = res < max(1.0, 0.5 * blade.thickness_px + 1.0, 2.0 * rms)
        if keep.sum() < 8:
            break
        c, d, rms = _tls(pts[keep], ws[keep])
        pts, ws = pts[keep], ws[keep]
    if d @ u < 0:
        d = -d
    # 4. θ: where the expected image direction of the blade matches the fitted direction
    dirs = tips - h
    dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    diff = np.asarray(_angle_between(dirs, np.broadcast_to(d, dirs.shape)))
    near = np.abs(blade.thetas - blade.thetas[best]) <= 12.0
    cand = np.where(near)[0]
    k = int(cand[np.argmin(np.abs(diff[cand]))])
    theta = float(blade.thetas[k])
    # sub-grid: linear interpolation of the signed difference to its zero
    for j in (k - 1, k):
        if (
            0 <= j < len(diff) - 1
            and np.sign(diff[j]) != np.sign(diff[j + 1])
            and diff[j] != diff[j + 1]
        ):
            f = diff[j] / (diff[j] - diff[j + 1])
            theta = float(blade.thetas[j] + f * (blade.thetas[j + 1] - blade.thetas[j]))
            break
    # sensitivity of the image direction to θ (deg per deg): low when seen edge-on
    sens = float(np.abs(np.gradient(diff, blade.thetas)[k]))
    base = blade.base[1] - blade.base[0]
    image_angle = float(abs(_angle_between(base / np.linalg.norm(base), d)))
    image_angle = min(image_angle, 180.0 - image_angle)
    expected_px = max(1.0, 0.85 * length * max(blade.thickness_px, 1.0))
    c_fit = float(np.exp(-0.5 * (rms / (0.5 * blade.thickness_px + 1.0)) ** 2))
    c_count = float(min(1.0, len(pts) / expected_px))
    c_cov = float(min(1.0, coverage / 0.9))
    c_sens = float(min(1.0, sens / 0.4))
    conf = float((c_fit * c_count * c_cov * c_sens) ** 0.25)
    out.update(
        found=True,
        theta_deg=round(theta, 2),
        image_angle_deg=round(image_angle, 2),
        line={
            "x": round(float(c[0] + off[0]), 2),
            "y": round(float(c[1] + off[1]), 2),
            "dx": round(float(d[0]), 4),
            "dy": round(float(d[1]), 4),
        },
        pixels=int(len(pts)),
        rms_px=round(rms, 3),
        sensitivity=round(sens, 3),
        confidence=round(conf, 3),
    )
    return out


def infer(
    image: NDArray[Any], mode: str, geometry: ImageGeometry, th: Thresholds | None = None
) -> Inference:
    """Run the method on one decoded photo with the camera's image geometry."""
    th = th or Thresholds()
    roi = geometry.roi
    details: dict[str, Any] = {"roi": dict(roi), "geometry_source": geometry.source}
    if not geometry.blades or roi["width"] < 4 or roi["height"] < 4:
        return Inference(False, "blade_not_in_view", details=details)
    if image.shape[0] != geometry.height or image.shape[1] != geometry.width:
        return Inference(False, "size_mismatch", details=details)
    x0, y0 = roi["x"], roi["y"]
    x1, y1 = min(x0 + roi["width"], image.shape[1]), min(y0 + roi["height"], image.shape[0])
    crop = _normalised(image[y0:y1, x0:x1])
    lum = _luminance(crop)
    thermal = mode == "thermal" or crop.shape[2] == 1
    p1, p99 = (float(v) for v in np.percentile(lum, [1, 99]))
    dyn = p99 - p1
    # edge steepness: the steepest gradients against the region's contrast, ~1/(2.5 σ) for
    # optics blurring by σ px (a variance of the Laplacian alone follows the sensor noise)
    smooth = cv2.GaussianBlur(lum, (0, 0), 1.0)
    gx, gy = cv2.Sobel(smooth, cv2.CV_32F, 1, 0) / 8.0, cv2.Sobel(smooth, cv2.CV_32F, 0, 1) / 8.0
    sharp = float(np.percentile(np.hypot(gx, gy), 99.7)) / max(dyn, 1e-6)
    quality = {
        "mean_luminance": round(float(lum.mean()), 4),
        "dynamic_range": round(dyn, 4),
        "sharpness": round(sharp, 5),
    }
    details["quality"] = quality
    if thermal:
        raw = image[y0:y1, x0:x1]
        raw = raw if raw.ndim == 2 else raw[..., 0]
        iy, ix = np.unravel_index(int(np.argmax(raw)), raw.shape)
        details["hottest"] = {"x": int(ix + x0), "y": int(iy + y0), "value": int(raw[iy, ix])}
    # 1. quality gates (night applies to colour; a flat thermal region is as useless)
    if not thermal and float(lum.mean()) < th.min_luminance:
        return Inference(False, "too_dark", details=details)
    if dyn < (th.min_thermal_range if thermal else th.min_dynamic_range):
        return Inference(False, "low_contrast" if thermal else "too_dark", details=details)
    if sharp < th.min_sharpness:
        return Inference(False, "too_blurred", details=details)
    # 2. background and threshold
    thick = float(np.median([b.thickness_px for b in geometry.blades]))
    k = int(min(61, max(9, 2 * int(3 * thick) + 1)))
    u8 = np.clip(np.round((crop - p1) / max(dyn, 1e-6) * 255.0), 0, 255).astype(np.uint8)
    bg = np.stack(
        [cv2.medianBlur(np.ascontiguousarray(u8[..., i]), k) for i in range(u8.shape[2])], -1
    )
    diff = u8.astype(np.float32) - bg.astype(np.float32)
    resid = np.maximum(diff[..., 0], 0.0) if thermal else np.sqrt((diff**2).sum(-1))
    details["blades"] = []
    results = []
    for blade in geometry.blades:
        mask = _sector_mask(blade, resid.shape, (x0, y0), int(round(2 * blade.thickness_px + 4)))
        vals = resid[mask > 0]
        if vals.size < 16:
            continue
        r8 = np.clip(vals, 0, 255).astype(np.uint8)
        otsu, _ = cv2.threshold(r8, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
        noise = 1.4826 * float(np.median(np.abs(vals - np.median(vals))))
        floor = th.min_blade_contrast * 255.0 / max(dyn, 1e-6)
        level = max(float(otsu), float(np.median(vals)) + 4.0 * noise, 12.0, floor)
        fg = ((resid > level) & (mask > 0)).astype(np.uint8)
        r = _measure_blade(blade, fg, resid, mask, (x0, y0), th)
        details["blades"].append(r)
        if r.get("found"):
            results.append(r)
    if not results:
        return Inference(False, "blade_not_found", details=details)
    thetas = np.array([r["theta_deg"] for r in results])
    confs = np.array([r["confidence"] for r in results])
    order = np.argsort(thetas)
    cum = np.cumsum(confs[order])
    median = float(thetas[order][int(np.searchsorted(cum, cum[-1] / 2))])
    agree = np.abs(thetas - median) <= 5.0
    angle = float(np.average(thetas[agree], weights=np.maximum(confs[agree], 1e-6)))
    agreement = float(confs[agree].sum() / max(confs.sum(), 1e-9))
    n_factor = min(1.0, len(results) / 2.0)
    confidence = float(
        np.clip(np.median(confs[agree]) * agreement * (0.75 + 0.25 * n_factor), 0, 1)
    )
    details.update(
        image_angle_deg=round(float(np.median([r["image_angle_deg"] for r in results])), 2),
        agreement=round(agreement, 3),
        blades_found=len(results),
    )
    state = state_from_angle(angle, th)
    return Inference(True, None, state, round(angle, 2), round(confidence, 3), details)
