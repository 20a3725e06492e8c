"""Synthetic HDR bracket sets with known radiance (for the HDR tests)."""

from __future__ import annotations

import cv2
import numpy as np

EXPOSURES = (1 / 200, 1 / 50, 1 / 12.5)


def scene(width: int = 96, height: int = 64, seed: int = 0) -> np.ndarray:
    """Radiance (H×W×3 float64) spanning ~14 stops: a lit near wall fading into a dark far
    tunnel, with texture for the alignment to lock on."""
    rng = np.random.default_rng(seed)
    x = np.linspace(0.0, 1.0, width)[None, :]
    y = np.linspace(0.0, 1.0, height)[:, None]
    base = 10 ** (2.0 - 4.0 * x)  # 100 … 0.01
    blobs = cv2.GaussianBlur(rng.normal(0, 1, (height, width)), (0, 0), 2.0)
    texture = np.exp(1.2 * blobs / blobs.std())  # aperiodic, so alignment is unambiguous
    lum = base * texture + 0 * y
    tint = np.array([0.9, 1.0, 1.1])  # BGR
    return lum[..., None] * tint


def expose(radiance: np.ndarray, t: float, *, bits: int = 8) -> np.ndarray:
    """A camera with a gamma-like response (8-bit) or a linear sensor (16-bit)."""
    x = np.clip(radiance * t, 0.0, 1.0)
    if bits == 8:
        return np.rint(255.0 * x ** (1 / 2.2)).astype(np.uint8)
    return np.rint(65535.0 * x).astype(np.uint16)


def brackets(*, bits: int = 8, shift=(0, 0), seed: int = 0, width=96, height=64):
    rad = scene(width, height, seed)
    imgs = [expose(rad, t, bits=bits) for t in EXPOSURES]
    if shift != (0, 0):
        imgs[0] = np.roll(imgs[0], shift=(shift[1], shift[0]), axis=(0, 1))
    return rad, imgs


def encode(img: np.ndarray, ext: str = ".png") -> bytes:
    ok, buf = cv2.imencode(ext, img)
    if not ok:
        raise RuntimeError("encode failed")
    return buf.tobytes()
