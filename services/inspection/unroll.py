"""Unrolled cylindrical images (chainage × angle) and the defects in them (paper 000: "all
points are then remapped into cylindrical coordinates to form a 2D cylindrical image of the
tunnel, with RGB and distance values for every point").

A cell's deviation is the median of its points' deviations (robust to the stray outliers
that dense stereo leaves inside the tunnel); points further than `max_deviation_mm` from the
surface are not lining and are left out. Defects are 8-connected regions of cells beyond the
tolerance with one sign (the angle wraps around at the crown), described by the points in them
that are beyond the tolerance.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageDraw, ImageFont
from scipy import ndimage

TARGET_POINTS_PER_CELL = 6
MIN_CELL_M = 0.01
MAX_CELLS_ALONG = 16_000
MAX_CELLS_AROUND = 3_600


@dataclass
class Grid:
    cell_m: float  # along the axis
    cell_deg: float  # around it
    length_m: float
    radius_m: float
    median_mm: np.ndarray  # (n_around, n_along) float32, NaN where empty
    count: np.ndarray  # (n_around, n_along) int32
    rgb: np.ndarray | None  # (n_around, n_along, 3) uint8

    @property
    def shape(self) -> tuple[int, int]:
        return self.median_mm.shape  # type: ignore[return-value]

    @property
    def cell_area_m2(self) -> float:
        return self.cell_m * self.radius_m * math.radians(self.cell_deg)

    def meta(self) -> dict:
        return {
            "cell_m": self.cell_m,
            "cell_deg": self.cell_deg,
            "width_px": self.shape[1],
            "height_px": self.shape[0],
            "length_m": self.length_m,
        }


def auto_cell(n_points: int, radius_m: float, length_m: float) -> float:
    """A cell size holding about TARGET_POINTS_PER_CELL points (metres)."""
    area = 2 * math.pi * radius_m * max(length_m, 1e-6)
    density = max(n_points, 1) / area
    return max(MIN_CELL_M, math.sqrt(TARGET_POINTS_PER_CELL / density))


def grid_geometry(
    n_used: int, radius_m: float, length_m: float, cell_m: float | None = None
) -> tuple[float, float, int, int]:
    """(cell_m, cell_deg, n_along, n_around) of the grid for `n_used` points on the lining."""
    cell = cell_m or auto_cell(n_used, radius_m, length_m)
    n_along = max(1, min(MAX_CELLS_ALONG, math.ceil(length_m / cell)))
    cell = max(cell, length_m / n_along) if length_m > 0 else cell
    n_around = max(8, min(MAX_CELLS_AROUND, round(360.0 / math.degrees(cell / radius_m))))
    return cell, 360.0 / n_around, n_along, n_around


def _cells(chainage, angle_deg, cell_m, cell_deg, n_along, n_around):
    ci = np.floor(chainage / cell_m).astype(np.int64)
    ai = np.floor(angle_deg / cell_deg).astype(np.int64) % n_around
    inside = (ci >= 0) & (ci < n_along)
    return ci, ai, inside


def build_grid(
    chainage: np.ndarray,
    angle_deg: np.ndarray,
    deviation_mm: np.ndarray,
    *,
    radius_m: float,
    length_m: float,
    colors: np.ndarray | None = None,
    use: np.ndarray | None = None,
    cell_m: float | None = None,
    max_deviation_mm: float = 150.0,
) -> tuple[Grid, np.ndarray, np.ndarray]:
    """The unrolled grid; also each point's flat cell index (−1: not in the grid) and the mask
    of points used. `use` (bool, n) excludes points (e.g. below the confidence threshold)."""
    keep = np.abs(deviation_mm) < max_deviation_mm
    if use is not None:
        keep &= use
    n_used = int(np.count_nonzero(keep))
    cell, cell_deg, n_along, n_around = grid_geometry(n_used, radius_m, length_m, cell_m)
    ci, ai, inside = _cells(chainage, angle_deg, cell, cell_deg, n_along, n_around)
    keep &= inside
    flat = np.where(keep, ai * n_along + ci, -1)
    n_cells = n_along * n_around
    key = flat[keep]
    dev = np.clip(deviation_mm[keep].astype(np.float64), -max_deviation_mm, max_deviation_mm)
    count = np.bincount(key, minlength=n_cells)
    # One sort of (cell + a fraction that orders deviations) gives every cell's median.
    composite = np.sort(key + (dev + max_deviation_mm) / (2 * max_deviation_mm * (1 + 1e-9)))
    starts = np.concatenate([[0], np.cumsum(count)[:-1]])
    has = count > 0
    lo = starts + (count - 1) // 2
    hi = starts + count // 2
    med = np.full(n_cells, np.nan)
    frac = composite - np.floor(composite)
    to_mm = 2 * max_deviation_mm * (1 + 1e-9)
    med[has] = (0.5 * (frac[lo[has]] + frac[hi[has]])) * to_mm - max_deviation_mm
    rgb = None
    if colors is not None:
        c = colors[keep].astype(np.float64)
        rgb = np.zeros((n_cells, 3), np.uint8)
        for j in range(3):
            s = np.bincount(key, weights=c[:, j], minlength=n_cells)
            rgb[has, j] = np.clip(np.rint(s[has] / count[has]), 0, 255).astype(np.uint8)
        rgb = rgb.reshape(n_around, n_along, 3)
    grid = Grid(
        cell_m=cell,
        cell_deg=cell_deg,
        length_m=length_m,
        radius_m=radius_m,
        median_mm=med.reshape(n_around, n_along).astype(np.float32),
        count=count.reshape(n_around, n_along).astype(np.int32),
        rgb=rgb,
    )
    return grid, flat, keep


def _label_wrapped(mask: np.ndarray) -> tuple[np.ndarray, int]:
    """8-connected labels where the first and last rows (angle 0 and 360) touch."""
    labels, n = ndimage.label(mask, structure=np.ones((3, 3), dtype=bool))
    if n == 0 or mask.shape[0] < 2:
        return labels, n
    parent = np.arange(n + 1)

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = int(parent[a])
        return a

    top, bottom = labels[0], labels[-1]
    for shift in (-1, 0, 1):
        b = np.roll(bottom, shift)
        if shift == -1:
            b[-1] = 0
        elif shift == 1:
            b[0] = 0
        for x, y in zip(top[(top > 0) & (b > 0)], b[(top > 0) & (b > 0)], strict=True):
            ra, rb = find(int(x)), find(int(y))
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)
    roots = np.array([find(i) for i in range(n + 1)])
    uniq, relabel = np.unique(roots, return_inverse=True)
    return relabel[labels].astype(np.int32), len(uniq) - 1


def find_defects(
    grid: Grid,
    flat: np.ndarray,
    keep: np.ndarray,
    chainage: np.ndarray,
    angle_deg: np.ndarray,
    deviation_mm: np.ndarray,
    *,
    tolerance_mm: float,
    min_cells: int = 2,
    min_points: int = 5,
) -> list[dict]:
    """Connected regions beyond ±tolerance, each at its centre: `{chainage_m, angle_deg,
    length_m, width_deg, area_m2, peak_mm}` (+ kind, n_points), peak signed like the
    deviation (the region's extreme cell median)."""
    n_around, n_along = grid.shape
    out: list[dict] = []
    med = np.nan_to_num(grid.median_mm, nan=0.0)
    for sign in (1.0, -1.0):
        labels, n = _label_wrapped(sign * med > tolerance_mm)
        if n == 0:
            continue
        sizes = np.bincount(labels.ravel(), minlength=n + 1)
        label_of_point = np.zeros(len(flat), dtype=np.int32)
        label_of_point[keep] = labels.ravel()[flat[keep]]
        beyond = (label_of_point > 0) & (sign * deviation_mm > tolerance_mm)
        cells_pts = np.bincount(label_of_point[keep], minlength=n + 1)  # points in region cells
        lab = label_of_point[beyond]
        ch = chainage[beyond]
        ang = np.radians(angle_deg[beyond].astype(np.float64))
        order = np.argsort(lab, kind="stable")
        lab, ch, ang = lab[order], ch[order], ang[order]
        bounds = np.searchsorted(lab, np.arange(n + 2))
        # peak: the 90th percentile of the region's cell medians (cells with ≥ 3 points), so
        # one outlier-dominated cell does not set it
        solid = (grid.count >= 3) & (labels > 0)
        cell_lab, cell_val = labels[solid], (sign * med)[solid]
        co = np.argsort(cell_lab, kind="stable")
        cell_lab, cell_val = cell_lab[co], cell_val[co]
        cb = np.searchsorted(cell_lab, np.arange(n + 2))
        extreme = ndimage.maximum(sign * med, labels, index=np.arange(1, n + 1))
        for r in range(1, n + 1):
            i0, i1 = bounds[r], bounds[r + 1]
            if sizes[r] < min_cells or i1 - i0 < min_points:
                continue
            c, a = ch[i0:i1], ang[i0:i1]
            centre = math.atan2(float(np.sin(a).mean()), float(np.cos(a).mean()))
            rel = np.degrees((a - centre + math.pi) % (2 * math.pi) - math.pi)
            fraction = (i1 - i0) / max(int(cells_pts[r]), 1)
            out.append(
                {
                    "chainage_m": float(c.mean()),
                    "angle_deg": float(math.degrees(centre) % 360.0),
                    "length_m": float(c.max() - c.min()),
                    "width_deg": float(rel.max() - rel.min()),
                    "area_m2": float(fraction * sizes[r] * grid.cell_area_m2),
                    "peak_mm": float(
                        sign
                        * (
                            np.percentile(cell_val[cb[r] : cb[r + 1]], 90)
                            if cb[r + 1] > cb[r]
                            else extreme[r - 1]
                        )
                    ),
                    "kind": "spall" if sign > 0 else "bulge",
                    "n_points": int(i1 - i0),
                }
            )
    out.sort(key=lambda d: d["chainage_m"])
    return out


def drop_small(defects: list[dict], min_area_m2: float | None) -> list[dict]:
    """The defects of at least `min_area_m2` (None: all). A dense stereo cloud's depth errors
    are correlated over the matcher's block (a 7 px block is ~14 cm on the lining at the
    synthetic rig's 2 cm/px), so a region smaller than a few blocks cannot be told from one
    bad match; a laser cloud's errors are not, and its default keeps every region."""
    if min_area_m2 is None:
        return defects
    return [d for d in defects if d["area_m2"] >= float(min_area_m2)]


# ------------------------------------------------------------------------------ images


def _diverging(values: np.ndarray, scale: float) -> np.ndarray:
    """Blue (−scale, inward) → white (0) → red (+scale, outward); NaN → dark grey."""
    out = np.empty(values.shape + (3,), np.uint8)
    flat_in = values.reshape(-1)
    flat_out = out.reshape(-1, 3)
    # in blocks of rows' worth of cells: a streamed cloud's grid has ~19 M cells, whose
    # float64 (n, 3) image alone took 450 MB (issue 17); the same numbers block by block
    step = 1 << 20
    for i in range(0, len(flat_in), step):
        v = flat_in[i : i + step]
        t = np.clip(np.nan_to_num(v, nan=0.0) / scale, -1.0, 1.0)
        pos = t >= 0
        # white to red for t > 0, white to blue for t < 0
        o = flat_out[i : i + step]
        # each channel in t's own dtype, then × 255 in float64 (as the (n, 3) float64 image
        # did) and truncated to uint8
        o[:, 0] = np.where(pos, 1.0, 1.0 + t).astype(np.float64) * 255
        o[:, 1] = (1.0 - np.abs(t) * 0.85).astype(np.float64) * 255
        o[:, 2] = np.where(pos, 1.0 - t, 1.0).astype(np.float64) * 255
        o[np.isnan(v)] = (60, 60, 60)
    return out


def _upscale(img: np.ndarray, min_height: int = 180) -> tuple[np.ndarray, int]:
    k = max(1, math.ceil(min_height / img.shape[0]))
    return (np.repeat(np.repeat(img, k, axis=0), k, axis=1) if k > 1 else img), k


def _nice_step(span: float, target: int = 8) -> float:
    raw = span / target
    mag = 10 ** math.floor(math.log10(raw)) if raw > 0 else 1
    for m in (1, 2, 5, 10):
        if raw <= m * mag:
            return m * mag
    return 10 * mag


def render_png(grid: Grid, layer: str, *, tolerance_mm: float) -> bytes:
    """The unrolled image: x = chainage (left = 0), y = angle from the crown (top = 0°,
    clockwise downwards). The deviation layer carries a colour bar in mm over ±tolerance."""
    if layer == "rgb":
        if grid.rgb is None:
            raise ValueError("the cloud has no colours")
        body = grid.rgb.copy()
        body[grid.count == 0] = (0, 0, 0)
    else:
        body = _diverging(grid.median_mm, tolerance_mm)
    body, k = _upscale(body)
    h, w = body.shape[:2]
    font = ImageFont.load_default()
    left, bottom, right = 44, 28, (96 if layer == "deviation" else 10)
    canvas = Image.new("RGB", (left + w + right, h + bottom + 8), (255, 255, 255))
    canvas.paste(Image.fromarray(body), (left, 4))
    draw = ImageDraw.Draw(canvas)
    for deg in (0, 90, 180, 270, 360):
        y = 4 + round(deg / 360 * h)
        draw.line([(left - 4, y), (left, y)], fill=(0, 0, 0))
        draw.text((2, max(0, y - 6)), f"{deg}°", fill=(0, 0, 0), font=font)
    step = _nice_step(grid.length_m)
    px_per_m = w / max(grid.length_m, 1e-9)
    ch = 0.0
    while ch <= grid.length_m + 1e-9:
        x = left + round(ch * px_per_m)
        draw.line([(x, h + 4), (x, h + 9)], fill=(0, 0, 0))
        draw.text((x - 8, h + 11), f"{ch:g}", fill=(0, 0, 0), font=font)
        ch += step
    draw.text((left + w - 80, h + 11 + 0), "", fill=(0, 0, 0), font=font)
    if layer == "deviation":
        bar_x, bar_w = left + w + 12, 18
        levels = np.linspace(tolerance_mm, -tolerance_mm, h)[:, None]
        bar = _diverging(np.repeat(levels, bar_w, axis=1), tolerance_mm)
        canvas.paste(Image.fromarray(bar), (bar_x, 4))
        for v in (tolerance_mm, tolerance_mm / 2, 0.0, -tolerance_mm / 2, -tolerance_mm):
            y = 4 + round((tolerance_mm - v) / (2 * tolerance_mm) * (h - 1))
            draw.line([(bar_x + bar_w, y), (bar_x + bar_w + 4, y)], fill=(0, 0, 0))
            draw.text((bar_x + bar_w + 6, max(0, y - 6)), f"{v:+g}", fill=(0, 0, 0), font=font)
        draw.text((bar_x, h + 11), "mm", fill=(0, 0, 0), font=font)
    buf = io.BytesIO()
    canvas.save(buf, format="PNG", compress_level=3)
    return buf.getvalue()
