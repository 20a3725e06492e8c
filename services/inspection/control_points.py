"""Accuracy against ground control points: paper 000 Table 11.

Per point the X, Y, Z errors (model − reference, metres; X easting, Y northing, Z altitude)
and the total ‖error‖, with the image reprojection error and how many images saw the point;
the "Total" row is the RMS of each column. Table 11's image total (2.691 px) is the RMS over
all image observations: sqrt(Σ nᵢ·eᵢ² / Σ nᵢ), each point's error counted once per image
(without counts every point counts once).

Every input is finite (the schema refuses the rest) but a finite input can still overflow
the arithmetic: (1e200)² is infinite, and so is 1.7e308 − (−1.7e308). Norms and RMS are
therefore computed scaled by the largest magnitude (‖e‖ = s·‖e/s‖), which is exact to a few
ulp and finite whenever the answer is; means divide before they sum. What is left — an
error (model − reference) or a total ‖error‖ beyond 1.8e308 m, which no float can hold — is
a 422 naming the control point (`points.<i>`), never an `Infinity` in the answer.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass

import numpy as np

from services.errors import InvalidInput


@dataclass(frozen=True)
class ControlPoint:
    label: str
    model: tuple[float, float, float]
    reference: tuple[float, float, float]
    image_error_px: float | None = None
    n_images: int | None = None


def report(points: list[ControlPoint]) -> dict:
    """The Table 11 rows and their RMS totals (JSON-able)."""
    if not points:
        raise InvalidInput("give at least one control point", field="points")
    M = np.array([p.model for p in points], dtype=np.float64)
    R = np.array([p.reference for p in points], dtype=np.float64)
    if not (np.all(np.isfinite(M)) and np.all(np.isfinite(R))):
        raise InvalidInput("coordinates must be finite", field="points")
    with np.errstate(over="ignore"):
        E = M - R
        total = _scaled_norm(E)
    overflowed = np.flatnonzero(~np.isfinite(total))
    if overflowed.size:
        i = int(overflowed[0])
        raise InvalidInput(
            f"control point {points[i].label!r}: its error (model − reference) is too large "
            "for a float64 (beyond 1.8e308 m)",
            field=f"points.{i}",
        )
    rows = []
    for p, e, t in zip(points, E, total, strict=True):
        rows.append(
            {
                "label": p.label,
                "x_error_m": float(e[0]),
                "y_error_m": float(e[1]),
                "z_error_m": float(e[2]),
                "total_m": float(t),
                "image_error_px": p.image_error_px,
                "n_images": p.n_images,
            }
        )
    rms = _scaled_rms(E)
    mean = (E / len(E)).sum(axis=0)  # divided first: the sum of 1e308s overflows
    img = [(p.image_error_px, p.n_images) for p in points if p.image_error_px is not None]
    image_rms = None
    n_images = None
    if img:
        weights = np.array([n if n is not None else 1 for _, n in img], dtype=np.float64)
        errors = np.array([e for e, _ in img], dtype=np.float64)
        if weights.sum() > 0:
            s = float(errors.max())  # scaled: (1e200 px)² overflows
            ratio = float(weights @ (errors / s) ** 2) / float(weights.sum()) if s > 0 else 0.0
            image_rms = s * math.sqrt(ratio)
        if all(n is not None for _, n in img):
            n_images = int(weights.sum())
    return {
        "convention": "error = model − reference, metres (X easting, Y northing, Z altitude)",
        "points": rows,
        "rms": {
            "x_error_m": float(rms[0]),
            "y_error_m": float(rms[1]),
            "z_error_m": float(rms[2]),
            "total_m": float(_scaled_rms(total[:, None])[0]),
            "image_error_px": image_rms,
            "n_images": n_images,
        },
        "mean": {
            "x_error_m": float(mean[0]),
            "y_error_m": float(mean[1]),
            "z_error_m": float(mean[2]),
            "total_m": float((total / len(total)).sum()),
        },
        "max_total_m": float(total.max()),
    }


def _scaled_norm(E: np.ndarray) -> np.ndarray:
    """Row norms of (n, k) `E` without squaring overflow: s·‖e/s‖, s = max |eᵢ| of the row."""
    s = np.max(np.abs(E), axis=1)
    safe = np.where(s > 0, s, 1.0)
    with np.errstate(over="ignore", invalid="ignore"):
        return s * np.linalg.norm(E / safe[:, None], axis=1)


def _scaled_rms(E: np.ndarray) -> np.ndarray:
    """Column RMS of (n, k) `E`, scaled by each column's largest magnitude (finite always:
    the RMS never exceeds the largest magnitude)."""
    s = np.max(np.abs(E), axis=0)
    safe = np.where(s > 0, s, 1.0)
    return s * np.sqrt(np.mean((E / safe) ** 2, axis=0))


CSV_COLUMNS = (
    "label",
    "x_error_m",
    "y_error_m",
    "z_error_m",
    "total_m",
    "image_error_px",
    "n_images",
)


def report_csv(table: dict) -> str:
    """Table 11 as CSV, the last row labelled Total (RMS)."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for row in [*table["points"], {"label": "Total", **table["rms"]}]:
        writer.writerow(["" if row.get(c) is None else row[c] for c in CSV_COLUMNS])
    return buf.getvalue()


def site_report(session, site_id: int, points: list[dict]) -> dict:
    """The report for a site's control points (plain dicts as the API parses them)."""
    from services.catalog import get_site

    site = get_site(session, site_id)
    table = report(
        [
            ControlPoint(
                label=p["label"],
                model=(p["model"]["x"], p["model"]["y"], p["model"]["z"]),
                reference=(p["reference"]["x"], p["reference"]["y"], p["reference"]["z"]),
                image_error_px=p.get("image_error_px"),
                n_images=p.get("n_images"),
            )
            for p in points
        ]
    )
    return {"site_id": site.id, **table}
