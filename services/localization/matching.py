"""Local features and matching between the photo and the model render (paper 002 §4.6).

Detectors: KAZE (the paper's, MATLAB `detectKAZEFeatures`), SIFT, ORB, AKAZE. Matching: nearest
neighbour in descriptor space with Lowe's ratio test and a mutual (cross) check, optionally
restricted to pairs whose pixel positions differ by at most `search_radius_px` — the tracked
pose is only off by its drift (paper 002: 1–90 px), so a far match is a wrong one; the prior
turns repetitive structure (bays, identical doors) from a trap into a non-issue.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from services.errors import InvalidInput

# descriptor detectors; "template" is guided template matching (services/localization/dense.py)
DESCRIPTOR_DETECTORS = ("kaze", "akaze", "sift", "orb")
DETECTORS = ("auto", "edges", "template", *DESCRIPTOR_DETECTORS)
BINARY = {"akaze", "orb"}


@dataclass(frozen=True)
class Features:
    """Keypoint positions (n, 2) in pixels (origin at the top-left pixel's corner) and their
    descriptors (n, d): float32, or uint8 packed bits for binary detectors."""

    xy: np.ndarray
    descriptors: np.ndarray
    binary: bool


def _create(detector: str, max_features: int):  # noqa: ANN202  (cv2 has no stubs)
    if detector == "kaze":
        # extended=False: 64-d descriptors, as MATLAB's default; threshold lowered from 1e-3
        # so flat-shaded renders, whose only structure is face boundaries, still give points.
        return cv2.KAZE_create(extended=False, threshold=0.0001)
    if detector == "akaze":
        return cv2.AKAZE_create(threshold=0.0001)
    if detector == "sift":
        return cv2.SIFT_create(nfeatures=max_features, contrastThreshold=0.005)
    if detector == "orb":
        return cv2.ORB_create(nfeatures=max_features, scaleFactor=1.2, nlevels=8, fastThreshold=10)
    raise InvalidInput(
        f"unknown detector {detector!r}; use one of {', '.join(DESCRIPTOR_DETECTORS)}",
        field="detector",
    )


def detect(grey: np.ndarray, detector: str, max_features: int = 3000) -> Features:
    """Keypoints and descriptors of a grey uint8 image, the `max_features` strongest."""
    op = _create(detector, max_features)
    keypoints, descriptors = op.detectAndCompute(grey, None)
    binary = detector in BINARY
    if descriptors is None or not keypoints:
        d = 32 if binary else 64
        empty = np.zeros((0, d), np.uint8 if binary else np.float32)
        return Features(np.zeros((0, 2)), empty, binary)
    if len(keypoints) > max_features:
        order = np.argsort([-k.response for k in keypoints])[:max_features]
        keypoints = [keypoints[i] for i in order]
        descriptors = descriptors[order]
    # OpenCV keypoints are in pixel-centre coordinates (first pixel's centre at 0, 0); the API
    # and DESIGN §4 put the origin at the top-left pixel's corner.
    xy = np.array([k.pt for k in keypoints], dtype=np.float64) + 0.5
    return Features(xy, np.ascontiguousarray(descriptors), binary)


def _distances(a: Features, b: Features) -> np.ndarray:
    """Descriptor distances (n_a, n_b): Euclidean, or Hamming for binary descriptors."""
    if a.binary:
        ba = np.unpackbits(a.descriptors, axis=1).astype(np.float32)
        bb = np.unpackbits(b.descriptors, axis=1).astype(np.float32)
        return ba.sum(1)[:, None] + bb.sum(1)[None, :] - 2.0 * (ba @ bb.T)
    da = a.descriptors.astype(np.float32)
    db = b.descriptors.astype(np.float32)
    d2 = (da * da).sum(1)[:, None] + (db * db).sum(1)[None, :] - 2.0 * (da @ db.T)
    return np.sqrt(np.maximum(d2, 0.0))


@dataclass(frozen=True)
class Matches:
    """Index pairs into the photo's and the render's features, with descriptor distances."""

    photo: np.ndarray  # (m,) int
    render: np.ndarray  # (m,) int
    distance: np.ndarray  # (m,)


def match(
    photo: Features,
    render: Features,
    *,
    ratio: float = 0.8,
    mutual: bool = True,
    search_radius_px: float | None = None,
) -> Matches:
    """Ratio-test (Lowe) and mutually consistent nearest-neighbour matches photo → render.

    With `search_radius_px`, a render feature farther than that from the photo feature is no
    candidate at all (neither for the nearest nor for the ratio test's second nearest).
    """
    empty = Matches(np.zeros(0, int), np.zeros(0, int), np.zeros(0))
    if len(photo.xy) < 2 or len(render.xy) < 2:
        return empty
    D = _distances(photo, render)
    if search_radius_px is not None:
        diff = photo.xy[:, None, :] - render.xy[None, :, :]
        far = (diff * diff).sum(-1) > search_radius_px * search_radius_px
        D[far] = np.inf
    best2 = np.argpartition(D, 1, axis=1)[:, :2]
    rows = np.arange(len(D))
    d0, d1 = D[rows, best2[:, 0]], D[rows, best2[:, 1]]
    swap = d1 < d0
    nn = np.where(swap, best2[:, 1], best2[:, 0])
    first, second = np.minimum(d0, d1), np.maximum(d0, d1)
    keep = np.isfinite(first) & (first < ratio * second)
    if mutual:
        back = np.argmin(D, axis=0)
        keep &= back[nn] == rows
    idx = np.flatnonzero(keep)
    return Matches(idx, nn[idx], first[idx])
