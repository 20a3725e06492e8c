"""Lifting through the XYZ map and descriptor matching."""

from __future__ import annotations

import numpy as np
import pytest

from services.errors import InvalidInput
from services.localization import lifting, matching
from tests.support import localization as L


def _plane_map(h=20, w=30, z=4.0):
    jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    return np.stack([jj * 0.01, ii * 0.01, np.full_like(jj, z)], -1).astype(np.float32)


def test_bilinear_lifting_is_exact_on_a_plane():
    xyz = _plane_map()
    xy = np.array([[10.25, 7.75], [15.5, 10.5], [5.9, 4.1]])
    out = lifting.lift(xy, xyz, np.zeros(3))
    assert list(out.keep) == [0, 1, 2]
    np.testing.assert_allclose(out.points_world[:, 0], xy[:, 0] * 0.01, atol=1e-6)
    np.testing.assert_allclose(out.points_world[:, 1], xy[:, 1] * 0.01, atol=1e-6)


def test_lifting_rejects_discontinuities_nan_and_borders():
    xyz = _plane_map()
    xyz[:, 16:, 2] = 8.0  # a step in depth between columns 15 and 16
    xyz[2:5, 2:5] = np.nan
    xy = np.array([[16.0, 10.0], [3.5, 3.5], [0.6, 10.0], [8.0, 12.0]])
    out = lifting.lift(xy, xyz, np.zeros(3))
    assert list(out.keep) == [3]


def test_matching_ratio_mutual_and_search_radius():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(50, 64)).astype(np.float32)
    xy = rng.uniform(0, 300, (50, 2))
    a = matching.Features(xy, d, False)
    b = matching.Features(xy + 5.0, d + rng.normal(0, 0.05, d.shape).astype(np.float32), False)
    m = matching.match(a, b)
    assert len(m.photo) == 50 and np.array_equal(m.photo, m.render)
    # duplicated descriptors (repetitive structure) fail the ratio test ...
    b2 = matching.Features(np.vstack([b.xy, b.xy + 150.0]), np.vstack([b.descriptors] * 2), False)
    assert len(matching.match(a, b2).photo) == 0
    # ... unless the drift's search window leaves only one candidate
    assert len(matching.match(a, b2, search_radius_px=50).photo) == 50


@pytest.mark.parametrize("detector", matching.DESCRIPTOR_DETECTORS)
def test_every_detector_finds_features_on_a_render(detector):
    fr = L.corridor_frame()
    grey = fr.render.mean(axis=2).astype(np.uint8)
    f = matching.detect(grey, detector)
    assert len(f.xy) > 30 and f.descriptors.shape[0] == len(f.xy)
    assert f.binary == (detector in matching.BINARY)
    assert np.all((f.xy >= 0) & (f.xy <= [L.W, L.H]))


def test_unknown_detector_names_the_field():
    with pytest.raises(InvalidInput) as exc:
        matching.detect(np.zeros((32, 32), np.uint8), "surf")
    assert exc.value.field == "detector"
