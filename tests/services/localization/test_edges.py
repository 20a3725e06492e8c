"""detector="edges" (services/localization/edges.py): model-based edge alignment on real photos
of Sceaux castle against grey renders of their untextured mesh (../shared/data/sceaux-mesh,
read in place), and its refusals."""

from __future__ import annotations

import json

import numpy as np
import pytest

from services.localization import edges, pipeline
from tests.support import localization as L
from tests.support import sceaux

needs_data = pytest.mark.skipif(
    not sceaux.available(), reason="../shared/data/sceaux-mesh (real Sceaux photos) is absent"
)
EDGES = pipeline.Params(detector="edges")
# (seed, photo): seeded drifts the bench's ≈ 40 % within-2-px share includes, one per photo
# where possible (bench/RESULTS.md "Localization on real photos" has the share over many)
LOCALISED = ((3, 2), (1, 2), (3, 1), (4, 2))


def _drifted(seed: int, k: int) -> sceaux.Drifted:
    sc = sceaux.scene()
    return sc.drift(sc.views[k], np.random.default_rng([14, seed, k]))


@needs_data
@pytest.mark.parametrize(("seed", "k"), LOCALISED)
def test_real_drifted_frames_are_localised_within_2_px(seed, k):
    sc = sceaux.scene()
    d = _drifted(seed, k)
    v = d.view
    assert d.rmse_before_px > 5.0 and 0.5 <= d.drift_deg <= 2.0 and 0.01 <= d.drift_share <= 0.03
    r = pipeline.localize(v.photo, d.render, d.xyz, v.K, d.R, d.t, EDGES)
    assert r.status == "ok"
    assert sc.true_rmse_px(v, r.R_cam_from_world, r.t_cam_from_world) < 2.0
    assert r.edge_share is not None and r.edge_share >= EDGES.min_edge_share
    assert r.rmse_after_px is not None and r.rmse_after_px < r.rmse_before_px


@needs_data
def test_a_frame_the_scene_does_not_fix_is_refused():
    d = _drifted(0, 0)
    v = d.view
    blank = np.full_like(v.photo, 140)
    r = pipeline.localize(blank, d.render, d.xyz, v.K, d.R, d.t, EDGES)
    assert r.status == "insufficient_matches"
    np.testing.assert_array_equal(r.R_cam_from_world, d.R)
    # the wrong place: photo 0 against the render of photo 2's view
    other = _drifted(0, 2)
    r = pipeline.localize(v.photo, other.render, other.xyz, v.K, other.R, other.t, EDGES)
    assert r.status == "insufficient_matches"
    # the default (auto) falls back to edges when the template matcher refuses, and refuses too
    r = pipeline.localize(blank, d.render, d.xyz, v.K, d.R, d.t, pipeline.Params())
    assert r.status == "insufficient_matches" and r.method == "edges"


@needs_data
def test_the_overlay_holds_the_edges_before_and_after():
    d = _drifted(3, 2)
    v = d.view
    r = pipeline.localize(v.photo, d.render, d.xyz, v.K, d.R, d.t,
                          pipeline.Params(detector="edges", debug_edges=True))  # fmt: skip
    o = r.edges
    assert o is not None
    n = len(o["model_after"])
    assert n == r.keypoints_render > 100
    assert len(o["model_before"]) == len(o["photo_match"]) == len(o["silhouette"]) == n
    json.dumps(o)  # JSON-ready
    matched = [(a, q) for a, q in zip(o["model_after"], o["photo_match"], strict=True) if q]
    assert 100 < len(matched) <= r.inliers
    # a match shown is a photo edge pixel within 3 px of the corrected point (both rounded to
    # 0.01 px)
    gap = np.array([np.hypot(a[0] - q[0], a[1] - q[1]) for a, q in matched])
    assert gap.max() <= edges.MATCH_PX + 0.015


def test_model_edges_find_the_boxes_of_a_synthetic_render():
    fr = L.corridor_frame()
    me = edges.model_edges(fr.xyz, fr.R_drift, fr.t_drift)
    assert len(me.xy) > 200 and me.silhouette.any() and (~me.silhouette).any()
    np.testing.assert_allclose(np.linalg.norm(me.normal, axis=1), 1.0, atol=1e-6)
    # each lifted point lies on the surface its pixel shows (within a pixel's footprint)
    i, j = (me.xy[:, 1] - 0.5).astype(int), (me.xy[:, 0] - 0.5).astype(int)
    near = np.linalg.norm(fr.xyz[i, j] - me.points_world, axis=1)
    assert np.nanmedian(near) < 0.05


def test_edges_without_photo_edges_refuse_and_keep_the_pose():
    fr = L.corridor_frame()
    flat = np.full_like(fr.photo, 90)
    r = pipeline.localize(flat, fr.render, fr.xyz, fr.K, fr.R_drift, fr.t_drift, EDGES)
    assert r.status == "insufficient_matches"
    np.testing.assert_array_equal(r.t_cam_from_world, fr.t_drift)
