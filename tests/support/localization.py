"""Small seeded frames for the localisation tests: the project's indoor scene rendered at a
true and a drifted pose (services/localization/synthetic.py), and their upload encodings."""

from __future__ import annotations

import io
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from services.localization import synthetic as sy

W, H = 380, 214  # half the paper's 760×428: keeps the suite fast


@dataclass(frozen=True)
class Frame:
    photo: np.ndarray  # RGB uint8 at the true pose
    render: np.ndarray  # model render at the drifted pose
    xyz: np.ndarray  # float32 H×W×3
    K: np.ndarray
    R_true: np.ndarray
    t_true: np.ndarray
    R_drift: np.ndarray
    t_drift: np.ndarray


@lru_cache(maxsize=1)
def scene() -> sy.Scene:
    return sy.indoor_scene()


def drifted(R: np.ndarray, C: np.ndarray, angle_rad: float, shift_m: float, seed: int):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    dR = cv2.Rodrigues(axis * angle_rad)[0]
    d = rng.normal(size=3)
    return sy.pose_from_center(dR @ R, C + d / np.linalg.norm(d) * shift_m)


@lru_cache(maxsize=8)
def corridor_frame(drift_deg: float = 1.5, shift_m: float = 0.05, photo: str = "model",
                   seed: int = 3) -> Frame:  # fmt: skip
    """A view down the corridor. `photo="model"`: the model rendered at the true pose with an
    exposure change and sensor noise (a mild, dependable domain gap); `"real"`: the textured,
    lit photo of synthetic.render_photo."""
    K = sy.intrinsics(W, H)
    R = sy.look_rotation(8.0, -3.0, 1.0)
    C = np.array([1.5, -0.2, 1.6])
    R_true, t_true = sy.pose_from_center(R, C)
    R_d, t_d = drifted(R_true, C, np.radians(drift_deg), shift_m, seed)
    render, xyz = sy.render_model(scene(), K, R_d, t_d, W, H)
    rng = np.random.default_rng(seed)
    if photo == "model":
        img, _ = sy.render_model(scene(), K, R_true, t_true, W, H)
        img = img.astype(np.float32) * 0.8 + rng.normal(0, 2.0, img.shape)
        img = np.clip(img, 0, 255).astype(np.uint8)
    else:
        img = sy.render_photo(scene(), K, R_true, t_true, rng, width=W, height=H)
    return Frame(img, render, xyz, K, R_true, t_true, R_d, t_d)


def png(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    assert ok
    return buf.tobytes()


def npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return buf.getvalue()


def pose_json(R: np.ndarray, t: np.ndarray) -> dict:
    return {"R": np.asarray(R).tolist(), "t": np.asarray(t).tolist()}


def multipart(form: dict) -> dict:
    """`api.post` keywords for a multipart body encoded in memory (werkzeug's test client
    spools bodies over 500 kB to a temporary file it never closes: a ResourceWarning)."""
    from werkzeug.datastructures import FileStorage
    from werkzeug.test import encode_multipart

    values = {
        k: FileStorage(v[0], filename=v[1], content_type="application/octet-stream")
        if isinstance(v, tuple) else v
        for k, v in form.items()
    }  # fmt: skip
    boundary, data = encode_multipart(values)
    return {"data": data, "content_type": f"multipart/form-data; boundary={boundary}"}
