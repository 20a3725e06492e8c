"""HDR bracket sets (paper 000 §Image pre-processing): 3, 5 or 7 exposures merged into one
photo that keeps both the lit lining and the dark far tunnel.

- alignment: median threshold bitmaps (cv2.createAlignMTB; hand-held rigs move between
  brackets);
- `debevec`: radiance from the camera's inverse response curve (Debevec & Malik; calibrated
  once with cv2.createCalibrateDebevec and kept per camera), then a bilateral-filter tone
  mapper after Durand & Dorsey (OpenCV's createTonemapDurand lives in the non-free contrib
  module, absent here; paper 000 also uses Tomasi's bilateral filter [14]). 16-bit brackets
  are taken as linear (raw-like) and merged with hat weights;
- `mertens`: exposure fusion (cv2.createMergeMertens), no radiance or response needed.

Outputs: a 16-bit PNG and an 8-bit JPEG of the tone-mapped image.
"""

from __future__ import annotations

import datetime as dt
import math
import re
import time
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from models import CameraResponse, HdrSet, Photo
from services.catalog import get_camera
from services.errors import InvalidInput
from services.photos.ingest import DEFAULT_MAX_CLOCK_SKEW_S, ingest_photo
from services.photos.serving import photo_meta

METHODS = ("debevec", "mertens")
MAX_BRACKETS = 9


def parse_exposures(values: list[str]) -> list[float]:
    """Exposure times from repeated form fields or one comma/space-separated field."""
    parts = [p for v in values for p in re.split(r"[,\s;]+", v.strip()) if p]
    out = []
    for p in parts:
        try:
            t = float(p)
        except ValueError as exc:
            raise InvalidInput(
                f"{p!r} is not an exposure time in seconds", field="exposure_s"
            ) from exc
        if not (math.isfinite(t) and 0 < t <= 3600):
            raise InvalidInput("exposure times must lie in (0, 3600] seconds", field="exposure_s")
        out.append(t)
    return out


def decode(data: bytes) -> np.ndarray:
    """A bracket as H×W×3 (BGR) uint8 or uint16."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InvalidInput("a bracket is not an image OpenCV can read", field="file")
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    if img.dtype not in (np.uint8, np.uint16):
        raise InvalidInput("brackets must have 8 or 16 bits per channel", field="file")
    return img


def _to8(img: np.ndarray) -> np.ndarray:
    return (img >> 8).astype(np.uint8) if img.dtype == np.uint16 else img


def align(images: list[np.ndarray]) -> tuple[list[np.ndarray], list[list[int]]]:
    """MTB alignment of every bracket onto the middle one; the shifts in pixels [dx, dy]."""
    # each pyramid level adds ±1 px; small images cannot afford the default 6 levels
    levels = int(max(1, min(6, math.floor(math.log2(min(images[0].shape[:2]))) - 4)))
    mtb = cv2.createAlignMTB(max_bits=levels)
    ref = len(images) // 2
    grey = [cv2.cvtColor(_to8(im), cv2.COLOR_BGR2GRAY) for im in images]
    out, shifts = [], []
    for i, im in enumerate(images):
        if i == ref:
            out.append(im)
            shifts.append([0, 0])
            continue
        shift = mtb.calculateShift(grey[ref], grey[i])
        dx, dy = int(shift[0]), int(shift[1])
        M = np.float32([[1, 0, dx], [0, 1, dy]])
        out.append(
            cv2.warpAffine(
                im,
                M,
                (im.shape[1], im.shape[0]),
                flags=cv2.INTER_NEAREST,
                borderMode=cv2.BORDER_REPLICATE,
            )
        )
        shifts.append([dx, dy])
    return out, shifts


def calibrate_response(images8: list[np.ndarray], exposures: list[float]) -> np.ndarray:
    """Inverse response (256, 1, 3) float32 by Debevec & Malik."""
    times = np.asarray(exposures, dtype=np.float32)
    return cv2.createCalibrateDebevec(samples=120, random=False).process(images8, times)


def radiance(
    images: list[np.ndarray], exposures: list[float], response: np.ndarray | None
) -> np.ndarray:
    """Relative scene radiance (H×W×3 float32)."""
    times = np.asarray(exposures, dtype=np.float32)
    if images[0].dtype == np.uint8:
        if response is None:
            raise InvalidInput("8-bit brackets need a response curve", field="file")
        return cv2.createMergeDebevec().process(images, times, response)
    # 16-bit: linear sensor values, hat weights that trust the mid-tones (Debevec's w(z))
    num = np.zeros(images[0].shape, np.float64)
    den = np.zeros(images[0].shape, np.float64)
    for im, t in zip(images, times, strict=True):
        z = im.astype(np.float64) / 65535.0
        w = 1.0 - np.abs(2.0 * z - 1.0) + 1e-4
        num += w * z / t
        den += w
    return (num / den).astype(np.float32)


def tonemap_bilateral(hdr: np.ndarray, *, contrast: float = 80.0, gamma: float = 2.2):
    """Durand & Dorsey's fast bilateral tone mapping: compress the log-luminance base layer
    (a bilateral filter of it) to `contrast`:1, keep the detail layer, restore colour.
    Returns float32 [0, 1] H×W×3."""
    hdr = np.maximum(np.nan_to_num(hdr.astype(np.float32), nan=0.0, posinf=0.0), 0.0)
    lum = 0.0722 * hdr[..., 0] + 0.7152 * hdr[..., 1] + 0.2126 * hdr[..., 2] + 1e-8
    log_l = np.log10(lum).astype(np.float32)
    sigma_space = 0.02 * max(hdr.shape[:2])
    base = cv2.bilateralFilter(log_l, d=-1, sigmaColor=0.4, sigmaSpace=sigma_space)
    detail = log_l - base
    lo, hi = np.percentile(base, [0.5, 99.5])
    factor = math.log10(contrast) / max(float(hi - lo), 1e-6)
    # the base's top maps to 0.7, leaving headroom for the detail layer and saturated hues
    out_log = (base - hi) * factor + detail + math.log10(0.7)
    out_l = np.power(10.0, out_log)
    rgb = hdr / lum[..., None] * out_l[..., None]
    rgb = np.clip(rgb, 0.0, 1.0) ** (1.0 / gamma)
    return rgb.astype(np.float32)


def merge(
    images: list[np.ndarray],
    exposures: list[float],
    *,
    method: str,
    response: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """(tone-mapped float32 [0, 1] image, radiance or None for Mertens)."""
    if method == "mertens":
        fused = cv2.createMergeMertens().process(
            [im.astype(np.float32) / (65535.0 if im.dtype == np.uint16 else 255.0) for im in images]
        )
        return np.clip(fused, 0.0, 1.0).astype(np.float32), None
    rad = radiance(images, exposures, response)
    return tonemap_bilateral(rad), rad


@dataclass(frozen=True)
class Encoded:
    png16: bytes
    jpeg8: bytes


def encode(img: np.ndarray) -> Encoded:
    ok16, png16 = cv2.imencode(".png", np.rint(img * 65535.0).astype(np.uint16))
    ok8, jpg = cv2.imencode(
        ".jpg", np.rint(img * 255.0).astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 95]
    )
    if not (ok16 and ok8):
        raise InvalidInput("the merged image could not be encoded", field="file")
    return Encoded(png16.tobytes(), jpg.tobytes())


def _validate(brackets: list[bytes], exposures: list[float]) -> None:
    if len(brackets) < 2:
        raise InvalidInput("an HDR set needs at least 2 brackets (`file` parts)", field="file")
    if len(brackets) > MAX_BRACKETS:
        raise InvalidInput(f"at most {MAX_BRACKETS} brackets", field="file")
    if len(exposures) != len(brackets):
        raise InvalidInput(
            f"{len(brackets)} files but {len(exposures)} exposure times", field="exposure_s"
        )
    if len(set(exposures)) != len(exposures):
        raise InvalidInput("exposure times must differ", field="exposure_s")


def create_hdr_set(
    session: Session,
    storage: Any,
    camera_id: int,
    brackets: list[bytes],
    exposure_values: list[str],
    *,
    method: str = "debevec",
    align_brackets: bool = True,
    recalibrate: bool = False,
    captured_at: dt.datetime | None = None,
    uploaded_by: str | None = None,
    max_bytes: int,
    max_pixels: int,
    max_clock_skew_s: float = DEFAULT_MAX_CLOCK_SKEW_S,
) -> HdrSet:
    """Keep the brackets as photos (with their exposure), merge them, keep the merge as a
    16-bit and an 8-bit photo (the 8-bit one becomes the camera's latest)."""
    camera = get_camera(session, camera_id)
    if method not in METHODS:
        raise InvalidInput(f"method must be one of {', '.join(METHODS)}", field="method")
    exposures = parse_exposures(exposure_values)
    _validate(brackets, exposures)
    order = np.argsort(exposures)  # shortest first, as the mergers expect
    exposures = [exposures[i] for i in order]
    brackets = [brackets[i] for i in order]
    when = captured_at or dt.datetime.now(dt.UTC)
    kept: list[Photo] = []
    for data, t in zip(brackets, exposures, strict=True):
        kept.append(
            ingest_photo(
                session,
                storage,
                camera.id,
                data,
                captured_at=when,
                exposure_s=t,
                uploaded_by=uploaded_by,
                max_bytes=max_bytes,
                max_pixels=max_pixels,
                max_clock_skew_s=max_clock_skew_s,
            ).photo
        )
    images = [decode(b) for b in brackets]
    if len({im.dtype for im in images}) != 1:
        raise InvalidInput("brackets must share one bit depth", field="file")
    t0 = time.perf_counter()
    shifts = [[0, 0]] * len(images)
    if align_brackets:
        images, shifts = align(images)
    response = None
    calibrated = False
    stored = session.scalar(select(CameraResponse).where(CameraResponse.camera_id == camera.id))
    if method == "debevec" and images[0].dtype == np.uint8:
        if stored is None or recalibrate:
            response = calibrate_response(images, exposures)
            calibrated = True
        else:
            response = np.asarray(stored.curve, dtype=np.float32).reshape(256, 1, 3)
    tone, rad = merge(images, exposures, method=method, response=response)
    encoded = encode(tone)
    elapsed_ms = (time.perf_counter() - t0) * 1000
    # 16-bit first, then 8-bit: equal capture times, the later one becomes the latest photo
    photo16 = ingest_photo(
        session,
        storage,
        camera.id,
        encoded.png16,
        captured_at=when,
        uploaded_by=uploaded_by,
        max_bytes=max_bytes * 4,
        max_pixels=max_pixels,
        max_clock_skew_s=max_clock_skew_s,
    ).photo
    photo8 = ingest_photo(
        session,
        storage,
        camera.id,
        encoded.jpeg8,
        captured_at=when,
        uploaded_by=uploaded_by,
        max_bytes=max_bytes * 4,
        max_pixels=max_pixels,
        max_clock_skew_s=max_clock_skew_s,
    ).photo
    stats: dict[str, Any] = {
        "elapsed_ms": elapsed_ms,
        "tone_mapper": "bilateral (Durand & Dorsey)" if method == "debevec" else "mertens fusion",
        "bit_depth_in": 16 if images[0].dtype == np.uint16 else 8,
        "saturated_fraction": [float(np.mean(_to8(im).max(axis=2) >= 250)) for im in images],
    }
    if rad is not None:
        lum = rad.mean(axis=2)
        lo, hi = np.percentile(lum[lum > 0], [0.1, 99.9]) if np.any(lum > 0) else (1.0, 1.0)
        stats["dynamic_range_stops"] = float(math.log2(max(hi, 1e-12) / max(lo, 1e-12)))
    hdr = HdrSet(
        camera_id=camera.id,
        method=method,
        exposures_s=exposures,
        bracket_photo_ids=[p.id for p in kept],
        shifts_px=shifts,
        photo_id=photo8.id,
        photo16_id=photo16.id,
        response_calibrated=calibrated,
        stats=stats,
        created_by=uploaded_by,
    )
    session.add(hdr)
    session.flush()
    if calibrated and response is not None:
        curve = response.reshape(-1).astype(float).tolist()
        if stored is None:
            session.add(CameraResponse(camera_id=camera.id, curve=curve, hdr_set_id=hdr.id))
        else:
            stored.curve, stored.hdr_set_id = curve, hdr.id
        session.flush()
    return hdr


def hdr_set_dict(session: Session, hdr: HdrSet) -> dict[str, Any]:
    photos = {
        p.id: p
        for p in session.scalars(
            select(Photo).where(
                Photo.id.in_([*hdr.bracket_photo_ids, hdr.photo_id, hdr.photo16_id])
            )
        )
    }
    return {
        "id": hdr.id,
        "camera_id": hdr.camera_id,
        "method": hdr.method,
        "exposures_s": hdr.exposures_s,
        "brackets": [
            {"photo_id": pid, "exposure_s": t, "shift_px": s}
            for pid, t, s in zip(hdr.bracket_photo_ids, hdr.exposures_s, hdr.shifts_px, strict=True)
        ],
        "photo": photo_meta(photos[hdr.photo_id]),
        "photo_16bit": photo_meta(photos[hdr.photo16_id]),
        "response_calibrated": hdr.response_calibrated,
        "stats": hdr.stats,
        "created_at": hdr.created_at,
    }
