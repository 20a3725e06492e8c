"""Domain adapters: make a real photo and a flat-shaded model render look alike before
feature detection (paper 002 §3.3, §4.4–4.5: a CycleGAN turned photos into BIM-looking images).

Every adapter maps `(photo RGB uint8 H×W×3, render RGB uint8 H×W×3)` to two grey uint8 images
of the same size. Classical ones need nothing; `onnx` runs a user-supplied image-to-image
generator (e.g. a CycleGAN exported to ONNX) on the photo with onnxruntime.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from services.errors import InvalidInput

Adapter = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


def _grey(rgb: np.ndarray) -> np.ndarray:
    return rgb if rgb.ndim == 2 else cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


def _stretch(img: np.ndarray) -> np.ndarray:
    """Percentile contrast stretch to 0..255 (undoes an exposure change)."""
    lo, hi = np.percentile(img, (1.0, 99.0))
    scale = 255.0 / max(float(hi - lo), 1.0)
    return np.clip((img.astype(np.float32) - lo) * scale, 0, 255).astype(np.uint8)


def none(photo: np.ndarray, render: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Luminance only, as the paper (§4.6: both images converted to greyscale)."""
    return _grey(photo), _grey(render)


def grey(photo: np.ndarray, render: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Luminance with a percentile stretch per image (exposure and white balance)."""
    return _stretch(_grey(photo)), _stretch(_grey(render))


_CLAHE = threading.local()


def _clahe(img: np.ndarray) -> np.ndarray:
    if not hasattr(_CLAHE, "op"):  # CLAHE objects are not thread-safe: one per thread
        _CLAHE.op = cv2.createCLAHE(clipLimit=2.5, tileGridSize=(8, 8))
    return _CLAHE.op.apply(img)


def clahe(photo: np.ndarray, render: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Contrast-limited adaptive histogram equalisation: evens out the photo's light fall-off
    (local contrast instead of global exposure)."""
    return _clahe(_grey(photo)), _clahe(_grey(render))


def _flat(img: np.ndarray) -> np.ndarray:
    """Edge-preserving smoothing: keeps the boundaries between surfaces, flattens the texture
    inside them, so the photo looks more like flat-shaded faces."""
    return cv2.bilateralFilter(img, d=7, sigmaColor=18, sigmaSpace=5)


def flatten(photo: np.ndarray, render: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """CLAHE, then edge-preserving smoothing of the photo (the render is flat already)."""
    return _flat(_clahe(_grey(photo))), _clahe(_grey(render))


def _gradient(img: np.ndarray, sigma: float) -> np.ndarray:
    g = cv2.GaussianBlur(img.astype(np.float32), (0, 0), sigma)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    mag = cv2.magnitude(gx, gy)
    # log compression: an edge's strength depends on the lighting, its place does not
    return _stretch(np.log1p(mag))


def gradient(photo: np.ndarray, render: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Log gradient magnitude of both (after CLAHE and, for the photo, edge-preserving
    smoothing): surfaces become dark, their boundaries bright, whatever their shading."""
    return _gradient(_flat(_clahe(_grey(photo))), 1.0), _gradient(_clahe(_grey(render)), 1.0)


def edges(photo: np.ndarray, render: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Canny edge maps, blurred into soft ridges so descriptors have something to describe."""

    def one(img: np.ndarray) -> np.ndarray:
        e = cv2.Canny(img, 20, 60, L2gradient=True)
        return _stretch(cv2.GaussianBlur(e.astype(np.float32), (0, 0), 1.5))

    return one(_flat(_clahe(_grey(photo)))), one(_clahe(_grey(render)))


CLASSICAL: dict[str, Adapter] = {
    "none": none,
    "grey": grey,
    "clahe": clahe,
    "flatten": flatten,
    "gradient": gradient,
    "edges": edges,
}
ADAPTERS = (*CLASSICAL, "onnx")


# ----------------------------------------------------------------------------- ONNX generator


class OnnxGenerator:
    """An image-to-image generator (photo → model-looking image) run with onnxruntime.

    The graph takes one float32 NCHW tensor with 3 (or 1) channels and returns one of the same
    layout; values in `value_range` ("tanh": −1..1 as CycleGAN's, "unit": 0..1). A fixed input
    size (e.g. CycleGAN's 256×256) is honoured by resizing in and back out (paper 002 §4.5
    rescaled by 2.968 × 1.672; linear here, since nearest-neighbour would cost sub-pixel
    accuracy); dynamic axes take the photo as it is. One session per process, single-threaded
    (the server scales with processes).
    """

    def __init__(self, path: str | Path, value_range: str = "tanh") -> None:
        import onnxruntime as ort

        if value_range not in ("tanh", "unit"):
            raise InvalidInput("ONNX value range must be 'tanh' or 'unit'", field="adapter")
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        options.inter_op_num_threads = 1
        try:
            self.session = ort.InferenceSession(
                str(path), sess_options=options, providers=["CPUExecutionProvider"]
            )
        except Exception as exc:  # noqa: BLE001  (onnxruntime raises its own exception types)
            detail = f"the ONNX model could not be loaded: {exc}"
            raise InvalidInput(detail, field="adapter") from exc
        inp = self.session.get_inputs()[0]
        self.input_name = inp.name
        shape = list(inp.shape)
        if len(shape) != 4:
            raise InvalidInput("the ONNX model must take one NCHW image tensor", field="adapter")
        self.channels = shape[1] if isinstance(shape[1], int) else 3
        self.size = (shape[3], shape[2]) if all(isinstance(s, int) for s in shape[2:]) else None
        self.value_range = value_range
        self._lock = threading.Lock()

    def __call__(self, photo: np.ndarray) -> np.ndarray:
        """Grey uint8 H×W of the generated image for an RGB uint8 photo H×W×3."""
        h, w = photo.shape[:2]
        img = photo if self.size is None else cv2.resize(photo, self.size, cv2.INTER_AREA)
        x = img.astype(np.float32) / 255.0
        if self.channels == 1:
            x = _grey(img).astype(np.float32)[..., None] / 255.0
        if self.value_range == "tanh":
            x = x * 2.0 - 1.0
        tensor = np.ascontiguousarray(x.transpose(2, 0, 1)[None])
        with self._lock:
            (out,) = self.session.run(None, {self.input_name: tensor})[:1]
        out = np.asarray(out, dtype=np.float32)
        if out.ndim != 4 or out.shape[0] != 1 or out.shape[1] not in (1, 3):
            raise InvalidInput("the ONNX model must return one NCHW image", field="adapter")
        y = out[0].transpose(1, 2, 0)
        if self.value_range == "tanh":
            y = (y + 1.0) * 0.5
        y = np.clip(y * 255.0 + 0.5, 0, 255).astype(np.uint8)
        y = _grey(y) if y.shape[2] == 3 else y[..., 0]
        if y.shape != (h, w):
            y = cv2.resize(y, (w, h), interpolation=cv2.INTER_LINEAR)
        return y


_GENERATORS: dict[tuple[str, str], OnnxGenerator] = {}
_GEN_LOCK = threading.Lock()


def onnx_generator(path: str | None, value_range: str = "tanh") -> OnnxGenerator:
    """The cached generator for `path` (config LOCALIZE_ONNX_MODEL); 422 naming `adapter`
    when none is configured or the file is missing."""
    if not path:
        raise InvalidInput(
            "adapter 'onnx' needs a generator model: set LOCALIZE_ONNX_MODEL "
            "(AVREG_LOCALIZE_ONNX_MODEL) to an .onnx file",
            field="adapter",
        )
    if not Path(path).is_file():
        raise InvalidInput(f"the configured ONNX model {path!r} does not exist", field="adapter")
    key = (str(path), value_range)
    with _GEN_LOCK:
        if key not in _GENERATORS:
            _GENERATORS[key] = OnnxGenerator(path, value_range)
        return _GENERATORS[key]


def adapt(
    name: str,
    photo: np.ndarray,
    render: np.ndarray,
    *,
    onnx_model: str | None = None,
    onnx_range: str = "tanh",
) -> tuple[np.ndarray, np.ndarray]:
    """Grey (photo, render) after adapter `name` (one of ADAPTERS)."""
    if name == "onnx":
        return onnx_generator(onnx_model, onnx_range)(photo), _grey(render)
    fn = CLASSICAL.get(name)
    if fn is None:
        raise InvalidInput(
            f"unknown adapter {name!r}; use one of {', '.join(ADAPTERS)}", field="adapter"
        )
    return fn(photo, render)
