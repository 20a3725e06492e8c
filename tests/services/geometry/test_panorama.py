"""The equirectangular panorama of a rig capture (services/geometry/panorama.py): its frame,
rays cast onto the tunnel, exposure gains, seams against the paper's naive stitch."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.geometry import panorama as P
from services.geometry.errors import GeometryError
from tests.support.rig_scene import RADIUS_M, render_rig, world_point_at

WIDTH = 512


@pytest.fixture(scope="module")
def rig():
    return render_rig(scale=0.25)


@pytest.fixture(scope="module")
def tunnel():
    return P.cylinder_surface([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], RADIUS_M)


def test_directions_and_pixels_round_trip():
    rng = np.random.default_rng(1)
    u = rng.uniform(0, 800, 200)
    v = rng.uniform(1, 399, 200)
    d = P.directions_from_pixels(u, v, 800, 400)
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    u2, v2 = P.pixels_from_directions(d, 800, 400)
    du = (u2 - u + 400) % 800 - 400
    assert np.max(np.abs(du)) < 1e-9 and np.max(np.abs(v2 - v)) < 1e-9


def test_frame_convention_is_unitys_panoramic_skybox():
    # centre column looks along world +x; a quarter to the right looks along −y (clockwise
    # from above, as a skybox seen from inside); the top row is the zenith
    d = P.directions_from_pixels([400.0, 600.0, 200.0], [200.0, 200.0, 0.0], 800, 400)
    assert np.allclose(d[0], [1, 0, 0], atol=1e-12)
    assert np.allclose(d[1], [0, -1, 0], atol=1e-12)
    assert np.allclose(d[2], [0, 0, 1], atol=1e-12)
    # Unity (x, z, y): u = ½ − atan2(z_u, x_u)/2π, v = acos(y_u)/π, written independently
    rng = np.random.default_rng(2)
    w = rng.normal(size=(50, 3))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    xu, yu, zu = w[:, 0], w[:, 2], w[:, 1]
    u_unity = np.mod(0.5 - np.arctan2(zu, xu) / (2 * math.pi), 1.0) * 800
    v_unity = np.arccos(yu) / math.pi * 400
    u, v = P.pixels_from_directions(w, 800, 400)
    assert np.allclose(u, u_unity, atol=1e-9) and np.allclose(v, v_unity, atol=1e-9)


def test_rays_cast_from_inside_the_tunnel_land_on_its_wall(tunnel):
    centre = np.array([10.0, 0.4, -0.3])
    rng = np.random.default_rng(3)
    u, v = rng.uniform(0, 1000, 300), rng.uniform(60, 440, 300)
    X = P.surface_points(centre, u, v, 1000, 500, tunnel)
    r = np.hypot(X[:, 1], X[:, 2])
    assert np.max(np.abs(r - RADIUS_M)) < 1e-9
    d = P.directions_from_pixels(u, v, 1000, 500)
    along = np.einsum("ij,ij->i", X - centre, d)
    assert np.all(along > 0)  # in front of the station


def test_rays_along_the_axis_fall_back_to_the_far_distance(tunnel):
    lam = P.cast_distances([0.0, 0.0, 0.0], np.array([[1.0, 0.0, 0.0]]), tunnel)
    assert lam[0] == pytest.approx(P.FAR_DISTANCE_M)
    sphere = P.sphere_surface(7.5)
    assert P.cast_distances([5, 5, 5], np.array([[0.0, 1.0, 0.0]]), sphere)[0] == pytest.approx(7.5)


def test_piecewise_pieces_bound_their_chainage():
    pieces = [
        {
            "axis_point": [0, 0, 0],
            "axis_direction": [1, 0, 0],
            "radius": 3.0,
            "chainage_start_m": 0.0,
            "chainage_end_m": 10.0,
        },
        {
            "axis_point": [10, 0, 0],
            "axis_direction": [1, 0, 0],
            "radius": 4.0,
            "chainage_start_m": 10.0,
            "chainage_end_m": 20.0,
        },
    ]
    surf = P.piecewise_surface(pieces)
    d = np.array([[0.0, 1.0, 0.0]])
    assert P.cast_distances([5, 0, 0], d, surf)[0] == pytest.approx(3.0)
    assert P.cast_distances([15, 0, 0], d, surf)[0] == pytest.approx(4.0)


def test_a_panorama_pixels_ray_lands_within_1_cm_of_the_world_point_it_shows(rig, tunnel):
    """Issue 16 §2: exact poses, the panorama pixel's ray vs the true world point (from the
    camera's exact depth) at the camera pixel the panorama sampled it from."""
    rng = np.random.default_rng(4)
    u, v = rng.uniform(0, WIDTH, 4000), rng.uniform(0, WIDTH / 2, 4000)
    src = P.pixel_sources(rig.cams, rig.center, tunnel, u, v, WIDTH)
    seen = np.flatnonzero(src.camera >= 0)
    assert len(seen) > 1500
    errs = []
    for k in seen:
        i = int(src.camera[k])
        x, y = src.pixel[k]
        cam = rig.cams[i]
        if not (0.5 <= x < cam.width - 0.5 and 0.5 <= y < cam.height - 0.5):
            continue
        # depth at the exact pixel: interpolate the ray through (x, y) onto the true wall
        X_true = world_point_at(rig, i, x, y)
        ray = cam.R_cam_from_world.T @ np.linalg.solve(cam.K, [x, y, 1.0])
        ray /= np.linalg.norm(ray)
        # the depth map is per pixel centre: move along the exact ray to the true wall
        o = cam.center
        a2 = ray[1] ** 2 + ray[2] ** 2
        b2 = 2 * (o[1] * ray[1] + o[2] * ray[2])
        c2 = o[1] ** 2 + o[2] ** 2 - RADIUS_M**2
        lam = (-b2 + math.sqrt(b2 * b2 - 4 * a2 * c2)) / (2 * a2)
        X_exact = o + lam * ray
        assert np.linalg.norm(X_true - X_exact) < 0.1  # the depth map agrees to its pixel
        errs.append(np.linalg.norm(src.point[k] - X_exact))
    errs = np.array(errs)
    assert len(errs) > 1500
    assert errs.max() < 0.01


def test_a_panorama_pixel_shows_the_colour_of_its_world_point(rig, tunnel):
    from tests.support.rig_scene import lining_colour

    pano = P.stitch(rig.images, rig.cams, rig.center, tunnel, width=WIDTH, keep_labels=True)
    rng = np.random.default_rng(5)
    vv, uu = rng.integers(0, WIDTH // 2, 3000), rng.integers(0, WIDTH, 3000)
    ok = pano.labels[vv, uu] >= 0
    X = P.surface_points(rig.center, uu[ok] + 0.5, vv[ok] + 0.5, WIDTH, WIDTH // 2, tunnel)
    truth = lining_colour(X)
    got = pano.image[vv[ok], uu[ok]].astype(float)
    # the gains bring every camera to one common exposure: compare up to that one scale
    scale = np.median(got / truth)
    assert np.median(np.abs(got - scale * truth)) < 6.0


def test_gains_and_the_rigs_vignetting_are_found_together(tunnel):
    """Goldman & Chen's joint fit: the exposures and a 30 % lens fall-off of the rig."""
    vig = render_rig(scale=0.25, vignetting=0.3)
    ph = P.estimate_photometry(vig.images, vig.cams, vig.center, tunnel, grid_width=256)
    product = ph.gains.mean(axis=1) * np.asarray(vig.exposures)
    assert np.ptp(product) / product.mean() < 0.02
    rho2 = np.linspace(0.0, 1.0, 11)
    assert np.max(np.abs(P.vignetting_factor(rho2, ph.vignetting) - (1 - 0.3 * rho2))) < 0.03
    fixed = P.overlap_disagreement(
        vig.images, vig.cams, vig.center, tunnel, ph.gains, vignetting=ph.vignetting, width=256
    )
    gains_only = P.estimate_gains(vig.images, vig.cams, vig.center, tunnel, grid_width=256)
    left = P.overlap_disagreement(vig.images, vig.cams, vig.center, tunnel, gains_only, width=256)
    assert fixed["disagreement"] < 2.0
    assert left["disagreement"] > 2 * fixed["disagreement"]


def test_gains_undo_the_exposure_differences(rig, tunnel):
    g = P.estimate_gains(rig.images, rig.cams, rig.center, tunnel, grid_width=256)
    product = g[:, 0] * np.asarray(rig.exposures)
    assert np.ptp(product) / product.mean() < 0.02


def test_feathering_with_the_tunnel_beats_the_papers_naive_stitch_at_the_seams(rig, tunnel):
    ours = P.stitch(rig.images, rig.cams, rig.center, tunnel, width=WIDTH, keep_labels=True)
    naive = P.stitch(
        rig.images, rig.cams, rig.center, tunnel, width=WIDTH, method="naive", keep_labels=True
    )
    s_ours = P.seam_difference(ours.image, ours.labels)
    s_naive = P.seam_difference(naive.image, naive.labels)
    assert s_ours["n_seam_pairs"] > 100 and s_naive["n_seam_pairs"] > 100
    assert s_ours["ratio"] < 1.5  # a seam looks like the texture
    assert s_naive["seam"] > 3 * s_ours["seam"]
    assert ours.coverage > 0.5


def test_tiling_does_not_change_the_image(rig, tunnel):
    kw = {"width": 256, "exposure_compensation": False}
    a = P.stitch(rig.images, rig.cams, rig.center, tunnel, tile_rows=128, **kw)
    b = P.stitch(rig.images, rig.cams, rig.center, tunnel, tile_rows=7, **kw)
    assert np.array_equal(a.image, b.image)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"width": 1000, "method": "best"}, "method"),
        ({"width": 1001}, "width"),
        ({"width": 8}, "width"),
    ],
)
def test_bad_input_names_the_field(rig, tunnel, kwargs, field):
    with pytest.raises(GeometryError) as exc:
        P.stitch(rig.images, rig.cams, rig.center, tunnel, **kwargs)
    assert exc.value.field == field


def test_an_image_of_the_wrong_size_is_refused(rig, tunnel):
    images = list(rig.images)
    images[0] = images[0][:-1]
    with pytest.raises(GeometryError) as exc:
        P.stitch(images, rig.cams, rig.center, tunnel, width=64)
    assert exc.value.field == "images"


def test_bad_surfaces_are_refused():
    with pytest.raises(GeometryError):
        P.sphere_surface(float("nan"))
    with pytest.raises(GeometryError):
        P.cylinder_surface([0, 0, 0], [0, 0, 0], 3.0)
    with pytest.raises(GeometryError):
        P.cylinder_surface([0, 0, 0], [1, 0, 0], -1.0)
    with pytest.raises(GeometryError):
        P.pixels_from_directions(np.zeros((1, 3)), 10, 5)


def test_cameras_agree_in_their_overlaps_only_with_the_tunnel_and_the_gains(rig, tunnel):
    """The colour step at a seam before blending: parallax on the paper's sphere and the
    exposure differences without gains each show up; the tunnel and the gains remove both."""
    g = P.estimate_gains(rig.images, rig.cams, rig.center, tunnel, grid_width=256)
    ours = P.overlap_disagreement(rig.images, rig.cams, rig.center, tunnel, g, width=256)
    no_gains = P.overlap_disagreement(rig.images, rig.cams, rig.center, tunnel, width=256)
    sphere = P.overlap_disagreement(
        rig.images, rig.cams, rig.center, P.sphere_surface(10.0), g, width=256
    )
    assert ours["n_overlap_pixels"] > 500
    assert ours["disagreement"] < 2.0
    assert no_gains["disagreement"] > 3 * ours["disagreement"]
    assert sphere["disagreement"] > 3 * ours["disagreement"]


def test_seam_difference_in_bands_counts_every_pair_once():
    rng = np.random.default_rng(9)
    img = rng.integers(0, 255, (37, 50, 3), dtype=np.uint8)
    lab = rng.integers(-1, 3, (37, 50)).astype(np.int8)
    whole = P.seam_difference(img, lab, band_rows=1000)
    banded = P.seam_difference(img, lab, band_rows=4)
    assert banded["n_seam_pairs"] == whole["n_seam_pairs"]
    assert banded["seam"] == pytest.approx(whole["seam"], rel=1e-6)
    assert banded["interior"] == pytest.approx(whole["interior"], rel=1e-6)
    # by hand: right and down neighbours with two different cameras
    f = img.astype(float)
    d_r = np.abs(f[:, 1:] - f[:, :-1]).mean(-1)
    d_d = np.abs(f[1:] - f[:-1]).mean(-1)
    m_r = (lab[:, 1:] >= 0) & (lab[:, :-1] >= 0) & (lab[:, 1:] != lab[:, :-1])
    m_d = (lab[1:] >= 0) & (lab[:-1] >= 0) & (lab[1:] != lab[:-1])
    assert whole["n_seam_pairs"] == m_r.sum() + m_d.sum()
    expect = (d_r[m_r].sum() + d_d[m_d].sum()) / (m_r.sum() + m_d.sum())
    assert whole["seam"] == pytest.approx(expect, rel=1e-6)
