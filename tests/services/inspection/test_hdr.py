"""HDR merge on synthetic brackets with known radiance and a known misalignment."""

from __future__ import annotations

import numpy as np
import pytest

from services.errors import InvalidInput
from services.inspection import hdr
from tests.support.hdr import EXPOSURES, brackets


def _log_corr(est: np.ndarray, truth: np.ndarray) -> float:
    """Correlation of log radiance where the brackets can measure it at all."""
    ok = (truth * EXPOSURES[-1] > 0.01) & (truth * EXPOSURES[0] < 0.95)
    return float(np.corrcoef(np.log(est[ok] + 1e-9), np.log(truth[ok]))[0, 1])


def test_debevec_radiance_tracks_the_scene_over_14_stops():
    rad, imgs = brackets(bits=8)
    response = hdr.calibrate_response(imgs, list(EXPOSURES))
    assert response.shape == (256, 1, 3) and np.all(np.diff(response[10:245, 0, 1]) >= 0)
    est = hdr.radiance(imgs, list(EXPOSURES), response).mean(axis=2)
    assert _log_corr(est, rad.mean(axis=2)) > 0.97
    tone = hdr.tonemap_bilateral(hdr.radiance(imgs, list(EXPOSURES), response))
    assert tone.shape == imgs[0].shape and tone.min() >= 0.0 and tone.max() <= 1.0
    # detail survives at both ends: the merge saturates less than the long exposure and
    # crushes less than the short one
    out8 = np.rint(tone * 255).astype(np.uint8).max(axis=2)
    assert np.mean(imgs[2].max(axis=2) >= 250) > 0.2 and np.mean(out8 >= 250) < 0.05
    assert np.mean(imgs[0].max(axis=2) <= 5) > 0.1 and np.mean(out8 <= 5) < 0.02


def test_sixteen_bit_linear_brackets():
    rad, imgs = brackets(bits=16)
    est = hdr.radiance(imgs, list(EXPOSURES), None).mean(axis=2)
    assert _log_corr(est, rad.mean(axis=2)) > 0.99


def test_alignment_finds_the_shift():
    _, imgs = brackets(shift=(3, -2), width=240, height=180)
    aligned, shifts = hdr.align(imgs)
    assert shifts[0] == [-3, 2] and shifts[1] == [0, 0]
    assert np.array_equal(
        aligned[0][10:-10, 10:-10], brackets(width=240, height=180)[1][0][10:-10, 10:-10]
    )


def test_mertens_fusion():
    _, imgs = brackets()
    fused, rad = hdr.merge(imgs, list(EXPOSURES), method="mertens", response=None)
    assert rad is None and fused.shape == imgs[0].shape and fused.dtype == np.float32


@pytest.mark.parametrize("values", [["0.01,abc"], ["0.01", "-1"], ["nan"], ["0.01,0.01,0.02"]])
def test_bad_exposures(values):
    with pytest.raises(InvalidInput) as exc:
        ex = hdr.parse_exposures(values)
        hdr._validate([b"x"] * len(ex), ex)
    assert exc.value.field == "exposure_s"
