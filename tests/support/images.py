"""Image bytes for upload tests, made with Pillow."""

from __future__ import annotations

import datetime as dt
import io

import numpy as np
from PIL import Image


def jpeg(
    width: int = 64,
    height: int = 48,
    *,
    seed: int = 0,
    when: dt.datetime | None = None,
    offset: str | None = None,
) -> bytes:
    rng = np.random.default_rng(seed)
    arr = rng.integers(0, 255, size=(height, width, 3), dtype=np.uint8)
    img = Image.fromarray(arr, "RGB")
    out = io.BytesIO()
    exif = Image.Exif()
    if when is not None:
        ifd = exif.get_ifd(0x8769)
        ifd[36867] = when.strftime("%Y:%m:%d %H:%M:%S")
        if offset:
            ifd[36881] = offset
    img.save(out, format="JPEG", quality=90, exif=exif.tobytes() if when else b"")
    return out.getvalue()


def png16(width: int = 64, height: int = 48, *, seed: int = 0) -> bytes:
    rng = np.random.default_rng(seed)
    arr = rng.integers(20000, 40000, size=(height, width), dtype=np.uint16)
    out = io.BytesIO()
    Image.fromarray(arr).save(out, format="PNG")
    return out.getvalue()


def tiff16(width: int = 64, height: int = 48, *, seed: int = 0) -> bytes:
    rng = np.random.default_rng(seed)
    arr = rng.integers(0, 65535, size=(height, width), dtype=np.uint16)
    out = io.BytesIO()
    Image.fromarray(arr).save(out, format="TIFF")
    return out.getvalue()


def gif(width: int = 64, height: int = 48) -> bytes:
    out = io.BytesIO()
    Image.new("P", (width, height)).save(out, format="GIF")
    return out.getvalue()


def png_bomb(side: int = 12000) -> bytes:
    """A tiny file that decodes to side² pixels."""
    out = io.BytesIO()
    Image.new("1", (side, side)).save(out, format="PNG", optimize=True)
    return out.getvalue()
