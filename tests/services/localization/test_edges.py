"""detector="edges" (services/localization/edges.py): model-based edge alignment on real photos
of Sceaux castle against grey renders of their untextured mesh (../shared/data/sceaux-mesh,
read in place), and its refusals."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from services.geometry.camera import camera_center, project_points, rotation_angle_deg
from services.localization import dense, edges, pipeline
from tests.support import localization as L
from tests.support import sceaux

needs_data = pytest.mark.skipif(
    not sceaux.available(), reason="../shared/data/sceaux-mesh (real Sceaux photos) is absent"
)
EDGES = pipeline.Params(detector="edges")
# the refusals off: the answer itself, whatever its verdict
OPEN = pipeline.Params(detector="edges", min_edge_share=0.0, min_share_margin=-1.0,
                       max_rotation_std_deg=180.0)  # fmt: skip


def _drifted(seed: int, k: int) -> sceaux.Drifted:
    sc = sceaux.scene()
    return sc.drift(sc.views[k], np.random.default_rng([14, seed, k]))


@needs_data
@pytest.mark.parametrize("k", [0, 2])
def test_moving_edges_hold_the_true_pose_of_a_real_photo(k):
    # the fine stage's own precision: started at the true pose, it stays within 1 px (bench
    # frames: 0.3-0.55 px; nearest-edge ICP drifts to a median 1.6 px from there)
    sc = sceaux.scene()
    d = _drifted(0, k)
    v = d.view
    me = edges.model_edges(d.xyz, d.R, d.t)
    grey = cv2.cvtColor(v.photo, cv2.COLOR_RGB2GRAY)
    grads = {s: edges.gradients(grey, s) for s in (2.0, 1.0)}
    R, t, H = edges.refine(me, grads, v.K, v.R, v.t, ((2.0, 5, 4), (1.0, 2, 5)))
    assert sc.true_rmse_px(v, R, t) < 1.0
    assert edges.edge_score(me, grads, v.K, R, t).inlier_share > 0.2


@needs_data
@pytest.mark.parametrize("k", [1, 3])
def test_a_real_drifted_frame_is_brought_closer(k):
    # one seeded drift per photo (not chosen): the answer, refusals off, is at least twice as
    # close to the truth as the drift (bench: 46 of 48 frames)
    sc = sceaux.scene()
    d = _drifted(0, k)
    v = d.view
    assert d.rmse_before_px > 5.0 and 0.5 <= d.drift_deg <= 2.0 and 0.01 <= d.drift_share <= 0.03
    r = pipeline.localize(v.photo, d.render, d.xyz, v.K, d.R, d.t, OPEN)
    assert r.status == "ok"
    assert sc.true_rmse_px(v, r.R_cam_from_world, r.t_cam_from_world) < 0.5 * d.rmse_before_px
    assert r.edge_share is not None and 0.0 < r.edge_share < 1.0
    assert r.rmse_after_px is not None and r.rmse_after_px < r.rmse_before_px


def _line_camera():  # noqa: ANN202
    K = np.array([[200.0, 0, 80], [0, 200.0, 60], [0, 0, 1]])
    return K, np.eye(3), np.zeros(3)


STEP_X = 90.0  # px: the step of `_step_and_points`, between pixel columns 89 and 90


def _step_and_points(dark: float, bright: float, blur: float):  # noqa: ANN202
    """A vertical step at x = STEP_X (origin at the top-left corner) blurred by `blur` px, and
    four model points near it (off by −2.5…+2.6 px) whose normal points across it."""
    K, R, t = _line_camera()
    xs = np.arange(160) + 0.5
    img = np.where(xs < STEP_X, dark, bright)[None, :].repeat(120, 0)
    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), blur)
    u0 = np.array([87.5, 88.0, 91.0, 92.6])
    v0 = np.array([30.0, 50.0, 70.0, 90.0])
    X = np.stack([(u0 - K[0, 2]) / K[0, 0], (v0 - K[1, 2]) / K[1, 1], np.ones(4)], 1) * 5.0
    me = edges.ModelEdges(np.stack([u0, v0], 1), X, np.tile([1.0, 0.0], (4, 1)),
                          np.zeros(4, bool))  # fmt: skip
    return K, R, t, img, me, X


def test_normal_search_finds_a_step_edge_to_a_tenth_of_a_pixel():
    # a vertical step between pixel columns 89 and 90: at x = 90 px (origin at the top-left
    # corner), sub-pixel on the blurred ramp. Low contrast: the log-gradient's peak sits
    # toward the dark side of a strong step (≈ 0.3 px for 60 → 180 at these blurs)
    K, R, t, img, me, X = _step_and_points(100.0, 112.0, 1.0)
    x_edge = STEP_X
    uv, off, strength, interior, inside = edges.normal_search(
        me, edges.gradients(img, 1.0), K, R, t, 4
    )
    assert interior.all() and inside.all() and np.all(strength > edges.MIN_STRENGTH)
    np.testing.assert_allclose(uv[:, 0] + off, x_edge, atol=0.1)
    # a normal across the edge's direction sees no edge of its orientation
    me_wrong = edges.ModelEdges(me.xy, X, np.tile([0.0, 1.0], (4, 1)), me.silhouette)
    _, _, strength, _, _ = edges.normal_search(me_wrong, edges.gradients(img, 1.0), K, R, t, 4)
    assert np.all(strength < edges.MIN_STRENGTH)


@pytest.mark.parametrize(("dark", "bright"), [(30.0, 200.0), (200.0, 30.0), (60.0, 180.0)])
def test_normal_search_places_a_strong_step_on_the_step(dark, bright):
    # a strong step (3-7× contrast) blurred as a photo's optics blur it: the log-gradient's
    # peak sits 0.2-0.4 px toward the dark side; edge_gradients places it on the linear
    # gradient's peak, on the step
    K, R, t, img, me, _ = _step_and_points(dark, bright, 0.8)
    x_edge = STEP_X
    uv, off, strength, interior, _ = edges.normal_search(
        me, edges.edge_gradients(img, 1.0), K, R, t, 4
    )
    assert interior.all() and np.all(strength > edges.MIN_STRENGTH)
    np.testing.assert_allclose(uv[:, 0] + off, x_edge, atol=0.05)
    # the log-gradient alone: off toward the dark side by ≥ 0.15 px
    uv, off, *_ = edges.normal_search(me, edges.gradients(img, 1.0), K, R, t, 4)
    toward_dark = (uv[:, 0] + off - x_edge) * np.sign(bright - dark)
    assert np.all(toward_dark < -0.15)


def _cast(z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """The XYZ map (camera = world frame) of depths `z` (h, w) at the pixel centres."""
    h, w = z.shape
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    return np.dstack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z,
                      z]).astype(np.float32)  # fmt: skip


@pytest.mark.parametrize("given_k", [True, False])
def test_model_edges_lie_on_the_sub_pixel_edge_of_a_box(given_k):
    K, R, t = _line_camera()
    # a box face in front of a wall, its right side ending at x = 100 px exactly (the rays
    # through pixel centres 99.5 and 100.5 hit the box and the wall): the lifted silhouette
    # points project onto x = 100, at the box's depth; the near pixel's centre is ≥ 0.5 px in
    z = np.full((120, 160), 8.0)
    z[30:90, 40:100] = 5.0
    me = edges.model_edges(_cast(z, K), R, t, K=K if given_k else None)
    uv = project_points(me.points_world, K, R, t)
    right = me.silhouette & (np.abs(me.normal[:, 0]) > 0.95) & (uv[:, 0] > 90)
    right &= (uv[:, 1] > 35) & (uv[:, 1] < 85)
    assert right.sum() >= 8
    np.testing.assert_allclose(uv[right, 0], 100.0, atol=0.1)
    np.testing.assert_allclose(me.points_world[right, 2], 5.0, atol=1e-4)
    # a ridge (two planes meeting at x = 100.3 px, a crease): on it within 0.1 px
    u = np.arange(160) + 0.5
    a = (u - K[0, 2]) / K[0, 0]
    z0, slope = 6.0, 0.4
    xc = (100.3 - K[0, 2]) / K[0, 0] * z0
    ridge = np.where(a * z0 > xc, (z0 - slope * xc) / (1 - slope * a),
                     (z0 + slope * xc) / (1 + slope * a))[None, :].repeat(120, 0)  # fmt: skip
    me = edges.model_edges(_cast(ridge, K), R, t, K=K if given_k else None)
    uv = project_points(me.points_world, K, R, t)
    crease = ~me.silhouette & (np.abs(me.normal[:, 0]) > 0.95) & (uv[:, 1] > 10)
    crease &= uv[:, 1] < 110
    assert crease.sum() >= 8
    np.testing.assert_allclose(uv[crease, 0], 100.3, atol=0.1)


def test_model_edges_at_pixel_centres_are_off_the_edge(monkeypatch):
    # without the sub-pixel placement (the earlier lifting, to the nearest pixel's centre)
    # the same silhouette is ≥ 0.3 px inside the box: what the test above guards against
    K, R, t = _line_camera()
    monkeypatch.setattr(edges, "SUBPIXEL_MODEL", False)
    z = np.full((120, 160), 8.0)
    z[30:90, 40:100] = 5.0
    me = edges.model_edges(_cast(z, K), R, t, K=K)
    uv = project_points(me.points_world, K, R, t)
    right = me.silhouette & (np.abs(me.normal[:, 0]) > 0.95) & (uv[:, 0] > 90)
    right &= (uv[:, 1] > 35) & (uv[:, 1] < 85)
    assert right.sum() >= 8 and np.all(uv[right, 0] <= 100.0 - 0.3)


def test_fit_across_recovers_a_pose_from_across_edge_offsets_only():
    rng = np.random.default_rng(3)
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    X = rng.uniform([-2, -1.5, 6], [2, 1.5, 10], (300, 3))
    ang = rng.uniform(0, np.pi, 300)
    normal = np.stack([np.cos(ang), np.sin(ang)], 1)
    R_true = cv2.Rodrigues(np.array([0.01, -0.015, 0.005]))[0]
    t_true = np.array([0.05, -0.03, 0.1])
    target = project_points(X, K, R_true, t_true)
    R, t = np.eye(3), np.zeros(3)
    for _ in range(6):
        across = np.sum((target - project_points(X, K, R, t)) * normal, axis=1)
        R, t, H = edges.fit_across(X, normal, across, K, R, t, scale=40.0)
    np.testing.assert_allclose(R, R_true, atol=1e-6)
    np.testing.assert_allclose(t, t_true, atol=1e-5)
    assert 0.0 < dense.rotation_std_deg(H) < 0.25  # 300 points in all orientations fix it
    # rotation only: the camera centre stays where it was
    across = np.sum((target - project_points(X, K, np.eye(3), np.zeros(3))) * normal, axis=1)
    R1, t1, _ = edges.fit_across(X, normal, across, K, np.eye(3), np.zeros(3), 40.0,
                                 free=edges.ROT_DOF)  # fmt: skip
    np.testing.assert_allclose(camera_center(R1, t1), 0.0, atol=1e-12)
    assert rotation_angle_deg(R1, np.eye(3)) > 0.3


def test_move_centre_moves_the_camera_and_keeps_the_scene_centre_in_place():
    R = cv2.Rodrigues(np.array([0.1, 0.2, -0.05]))[0]
    t = np.array([0.3, -0.2, 4.0])
    centroid = np.array([0.2, -0.1, 9.0])  # camera axes
    step = np.array([0.18, 0.0, -0.09])
    R1, t1 = edges.move_centre(R, t, step, centroid)
    np.testing.assert_allclose(camera_center(R1, t1), camera_center(R, t) + R.T @ step, atol=1e-12)
    X = R.T @ (centroid - t)  # the same world point, seen from both
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    np.testing.assert_allclose(project_points(X[None], K, R1, t1),
                               project_points(X[None], K, R, t), atol=1e-9)  # fmt: skip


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
    # the default (auto): the template matcher finds nothing in a blank photo, and that
    # refusal stands
    r = pipeline.localize(blank, d.render, d.xyz, v.K, d.R, d.t, pipeline.Params())
    assert r.status == "insufficient_matches" and r.method == "template"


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


def test_coherence_peaks_at_the_true_pose_of_a_synthetic_render():
    # the gradient-orientation agreement along the model edges: highest where the edges line
    # up, lower 4 px away in every direction and at the drifted pose, and ≈ 2/π (random
    # orientations) on a photo of noise
    fr = L.corridor_frame()
    grey = cv2.cvtColor(fr.photo, cv2.COLOR_RGB2GRAY)
    me = edges.model_edges(fr.xyz, fr.R_drift, fr.t_drift)
    g = edges.gradients(grey, 2.0)
    at_truth = edges.coherence(me, g, fr.K, fr.R_true, fr.t_true)
    assert at_truth > 0.9
    assert edges.coherence(me, g, fr.K, fr.R_drift, fr.t_drift) < at_truth - 0.03
    for shift in ((4.0, 0.0), (-4.0, 0.0), (0.0, 4.0), (0.0, -4.0)):
        R, t = edges.rotate_for_shift(fr.K, fr.R_true, fr.t_true, np.array(shift))
        assert edges.coherence(me, g, fr.K, R, t) < at_truth - 0.004
    noise = np.random.default_rng(0).uniform(0, 255, grey.shape).astype(np.uint8)
    assert abs(edges.coherence(me, edges.gradients(noise, 2.0), fr.K, fr.R_true, fr.t_true)
               - 2.0 / np.pi) < 0.03  # fmt: skip
    # nothing under the edges (a flat photo): no agreement, not a division by zero
    flat = np.full_like(grey, 90)
    score = edges.coherence(me, edges.gradients(flat, 2.0), fr.K, fr.R_true, fr.t_true)
    assert score == pytest.approx(0.0, abs=1e-9)


def _grid_scene(K: np.ndarray):  # noqa: ANN202
    """A photo of four vertical steps and one horizontal one on noise, and model edge points
    on them (camera = world frame, depth 5): 200 on the verticals, 20 on the horizontal."""
    rng = np.random.default_rng(5)
    img = np.full((120, 160), 90.0)
    for x in (30, 60, 90, 120):
        img[:, x:] += 25.0 if x % 60 else -25.0
    img[70:, :] += 30.0
    img = np.clip(img + rng.normal(0, 3.0, img.shape), 0, 255).astype(np.uint8)
    uv = [(x, v) for x in (30.0, 60.0, 90.0, 120.0) for v in np.linspace(10, 110, 50)]
    uv += [(u, 70.0) for u in np.linspace(35, 115, 20)]
    uv = np.array(uv)
    normal = np.array([[1.0, 0.0]] * 200 + [[0.0, 1.0]] * 20)
    X = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1],
                  np.ones(len(uv))], 1) * 5.0  # fmt: skip
    return img, edges.ModelEdges(uv, X, normal, np.zeros(len(uv), bool))


@pytest.mark.parametrize("bins", [2, 1])
def test_coherence_sees_the_few_edges_of_another_orientation(bins, monkeypatch):
    # 6 px down, the verticals still line up (they slide along themselves) and only the 20
    # horizontal points leave their edge: per orientation the agreement falls by ≈ 0.028;
    # one ratio over all points (bins = 1, before) by a third of that (≈ 0.009), as the
    # off-edge points also lose their weight in it
    monkeypatch.setattr(edges, "COHERENCE_BINS", bins)
    K, R, t = _line_camera()
    img, me = _grid_scene(K)
    g = edges.gradients(img, 2.0)
    at_truth = edges.coherence(me, g, K, R, t)
    R1, t1 = edges.rotate_for_shift(K, R, t, np.array([0.0, 6.0]))
    drop = at_truth - edges.coherence(me, g, K, R1, t1)
    if bins == 2:
        assert at_truth > 0.9 and drop > 0.02
    else:
        assert 0.0 < drop < 0.012


def _real_frame(k: int):
    """Sceaux photo k drifted (seed 0): the drift, its view, the grey photo and the model
    edges of the render at the drifted pose."""
    d = _drifted(0, k)
    v = d.view
    return d, v, cv2.cvtColor(v.photo, cv2.COLOR_RGB2GRAY), edges.model_edges(d.xyz, d.R, d.t)


@needs_data
@pytest.mark.parametrize("k", [0, 1, 2, 3])
def test_coherence_tells_the_true_pose_of_a_real_photo_from_one_6_px_off(k):
    # across the photo ↔ grey-render gap (where the thresholded share is flat within ±3 px)
    d, v, grey, me = _real_frame(k)
    g = edges.gradients(grey, 2.0)
    at_truth = edges.coherence(me, g, v.K, v.R, v.t)
    assert edges.coherence(me, g, v.K, d.R, d.t) < at_truth - 0.03
    for shift in ((6.0, 0.0), (-6.0, 0.0), (0.0, 6.0), (0.0, -6.0)):
        R, t = edges.rotate_for_shift(v.K, v.R, v.t, np.array(shift))
        assert edges.coherence(me, g, v.K, R, t) < at_truth - 0.015


@needs_data
@pytest.mark.parametrize("k", [1, 3])
def test_polish_climbs_back_towards_the_true_pose(k):
    # 3.7 px off the truth (an image shift of (3, −2) px): the coherence climb of `align`
    # lands at most 2 px from it (measured 0.69 and 1.07 px; 1.34 and 0.83 before the
    # sub-pixel edges and per-orientation coherence)
    sc = sceaux.scene()
    d, v, grey, me = _real_frame(k)
    R, t = edges.rotate_for_shift(v.K, v.R, v.t, np.array([3.0, -2.0]))
    before = sc.true_rmse_px(v, R, t)
    assert before > 3.0
    for sigma, steps in edges.POLISH_PLAN:
        R, t, c = edges.polish(me, edges.gradients(grey, sigma), v.K, R, t, steps)
    assert sc.true_rmse_px(v, R, t) < min(2.0, 0.6 * before)
    assert 0.0 < c < 1.0


def _plane(z: float, K: np.ndarray, w: int = 160, h: int = 120) -> np.ndarray:
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    return np.dstack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z,
                      np.full(u.shape, z)]).astype(np.float32)  # fmt: skip


def test_model_edges_drop_the_mesh_border_and_keep_occluding_contours():
    K, R, t = _line_camera()
    # a face-on patch of mesh ending in nothing: where the reconstruction stops, no edge of
    # the object, so no silhouette point
    patch = np.full((120, 160, 3), np.nan, np.float32)
    patch[30:90, 40:120] = _plane(5.0, K)[30:90, 40:120]
    me = edges.model_edges(patch, R, t)
    assert not me.silhouette.any() and len(me.xy) <= 4  # (a crease point at a corner or so)
    # the same patch in front of a wall: a depth discontinuity to a farther surface is an
    # occluding contour, kept
    front = _plane(8.0, K)
    front[30:90, 40:120] = patch[30:90, 40:120]
    me = edges.model_edges(front, R, t)
    assert me.silhouette.sum() > 50
    near = me.points_world[me.silhouette][:, 2]
    np.testing.assert_allclose(near, 5.0, atol=1e-4)  # lifted to the occluding side


@needs_data
@pytest.mark.parametrize("k", [0, 1, 2, 3])
def test_the_share_gate_accepts_the_true_pose_of_a_real_photo(k):
    # the refusal threshold (calibrated on another seed set) lets the truth through: at the
    # true pose the share of model edge points on a photo edge clears min_edge_share
    d, v, grey, me = _real_frame(k)
    grads = {edges.FINE_SIGMA: edges.gradients(grey, edges.FINE_SIGMA)}
    share = edges.edge_score(me, grads, v.K, v.R, v.t).inlier_share
    assert share >= pipeline.EDGE_MIN_SHARE
    assert not pipeline.edges_refused(True, 100, share, 0.1, 1.0, pipeline.Params())


@needs_data
@pytest.mark.parametrize("k", [1, 2])
def test_auto_stops_the_template_after_its_coarse_stage_on_a_real_photo(k):
    # an untextured render does not look like the photo: the template matcher's best coarse
    # pose scores under min_coarse_alignment, so auto skips its fine stage and edges answer,
    # exactly as detector=edges does (the exit saves time, it changes no answer)
    d = _drifted(0, k)
    v = d.view
    tpl = pipeline.localize(v.photo, d.render, d.xyz, v.K, d.R, d.t,
                            pipeline.Params(detector="template"))  # fmt: skip
    assert tpl.status == "insufficient_matches" and not tpl.appearance_gap
    assert "fine" in tpl.timings_ms
    r = pipeline.localize(v.photo, d.render, d.xyz, v.K, d.R, d.t, pipeline.Params())
    assert r.method == "edges"
    assert "coarse" in r.timings_ms and "fine" not in r.timings_ms
    e = pipeline.localize(v.photo, d.render, d.xyz, v.K, d.R, d.t, EDGES)
    assert r.status == e.status
    np.testing.assert_allclose(r.R_cam_from_world, e.R_cam_from_world, atol=1e-12)
    np.testing.assert_allclose(r.t_cam_from_world, e.t_cam_from_world, atol=1e-12)
