"""services/annotations/checks.py: the string and number rules of annotation documents, and
the tolerances that make a BCF round trip `unchanged` (issue 13 item 4)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.annotations import checks
from services.errors import InvalidInput
from services.geometry.viewpoints import make_viewpoint
from services.inspection.control_points import ControlPoint, report

VIEW = {
    "position": [0.1, -7.3, 1.7],
    "direction": [0.3991003527874016, 0.8979757937716536, -0.18957266757401576],
    "up": [0.07707936474815068, 0.17342857068333904, 0.9818248389632427],
    "vertical_fov_deg": 48.5,
    "aspect_ratio": 4 / 3,
}


def _with(key: str, index: int | None, value: float) -> dict:
    vp = {k: list(v) if isinstance(v, list) else v for k, v in VIEW.items()}
    if index is None:
        vp[key] = value
    else:
        vp[key][index] = value
    return vp


def test_the_issue_13_up_vector_differing_in_the_16th_digit_is_the_same_viewpoint():
    a = _with("up", 2, -0.1950805439619371)
    b = _with("up", 2, -0.19508054396193705)
    assert a != b  # exact comparison called this a change
    assert checks.same_viewpoint(a, b)


@pytest.mark.parametrize(
    ("key", "index", "step", "same"),
    [
        ("position", 0, 1e-15, True),
        ("position", 1, 5e-10, True),
        ("position", 1, 2e-9, False),
        ("direction", 1, 1e-16, True),
        ("direction", 1, 1e-11, False),
        ("up", 0, -2e-16, True),
        ("up", 0, 1e-11, False),
        ("vertical_fov_deg", None, 1e-12, True),
        ("vertical_fov_deg", None, 1e-6, False),
        ("aspect_ratio", None, 1e-15, True),
        ("aspect_ratio", None, 1e-9, False),
    ],
)
def test_viewpoint_tolerances(key, index, step, same):
    base = VIEW[key][index] if index is not None else VIEW[key]
    assert checks.same_viewpoint(VIEW, _with(key, index, base + step)) is same


def test_a_perturbed_16th_digit_survives_re_derivation():
    """The path of a BCF round trip: a stored unit vector, moved one ulp per component,
    re-normalised by make_viewpoint, compares the same; the pin within a nanometre too."""
    rng = np.random.default_rng(7)
    for _ in range(200):
        d = rng.normal(size=3)
        u = rng.normal(size=3)
        vp = make_viewpoint(rng.normal(size=3) * 100, d, u, 50.0, 1.5).to_dict()
        moved = {
            k: [float(np.nextafter(x, math.inf)) for x in v] if isinstance(v, list) else v
            for k, v in vp.items()
        }
        again = make_viewpoint(
            moved["position"], moved["direction"], moved["up"], 50.0, 1.5
        ).to_dict()
        assert checks.same_viewpoint(vp, again)
        assert checks.same_position(vp["position"], moved["position"])
    assert not checks.same_viewpoint(VIEW, None) and checks.same_viewpoint(None, None)


@pytest.mark.parametrize(
    ("value", "limit", "message"),
    [
        ("a\x00b", 10, "NUL"),
        ("a\ud800", 10, "surrogate"),
        ("bell\x07", 10, "U+0007"),
        ("a\uffff", 10, "U+FFFF"),
        ("x" * 121, 120, "121 characters"),
        ("   ", 10, "blank"),
    ],
)
def test_clean_text_refuses_what_a_column_cannot_hold(value, limit, message):
    with pytest.raises(InvalidInput) as exc:
        checks.clean_text(value, "Topic/Title", limit, field="file", required=True)
    assert exc.value.field == "file"
    assert "Topic/Title" in exc.value.detail and message in exc.value.detail


def test_clean_text_strips_and_keeps_exactly_the_limit():
    assert checks.clean_text("  " + "x" * 120 + " ", "a", 120, field="f") == "x" * 120
    assert checks.clean_text("", "a", 120, field="f") is None
    assert checks.clean_text("tab\tline\nreturn\r ünï 😀", "a", 120, field="f") == (
        "tab\tline\nreturn\r ünï 😀"
    )


@pytest.mark.parametrize("value", [True, "1", math.inf, -math.nan, 10**400, 1e10, [1]])
def test_finite_number_refuses(value):
    with pytest.raises(InvalidInput) as exc:
        checks.finite_number(value, "distance", field="file")
    assert "distance" in exc.value.detail


def test_coordinates_and_points():
    assert checks.coordinates([1, 2.5, -3], "world", field="f").tolist() == [1.0, 2.5, -3.0]
    with pytest.raises(InvalidInput, match=r"world\[2\]"):
        checks.coordinates([1, 2, 1e300], "world", field="f")
    with pytest.raises(InvalidInput, match="3 numbers"):
        checks.coordinates([1, 2], "world", field="f")
    with pytest.raises(InvalidInput, match="position"):
        checks.check_point(np.array([0.0, math.inf, 0.0]), "position", field="position")


def test_huge_view_directions_normalise_without_overflow():
    vp = make_viewpoint([0, 0, 0], [1e300, 1e300, 0], [0, 0, 1e308], 60, 1.0)
    assert np.allclose(vp.direction, [math.sqrt(0.5), math.sqrt(0.5), 0], atol=1e-15)
    assert np.allclose(vp.up, [0, 0, 1], atol=1e-15)


def test_control_point_report_is_finite_for_large_inputs_and_exact_for_small_ones():
    small = report([ControlPoint("A", (1.0, 2.0, 2.0), (0.0, 0.0, 0.0), 3.0, 2)])
    assert small["points"][0]["total_m"] == pytest.approx(3.0, abs=1e-15)
    assert small["rms"]["image_error_px"] == pytest.approx(3.0, abs=1e-15)
    big = report(
        [
            ControlPoint("A", (1e200, 0.0, 0.0), (-1e200, 0.0, 0.0)),
            ControlPoint("B", (1e308, 1e308, 0.0), (0.0, 0.0, 0.0)),
        ]
    )
    assert big["points"][1]["total_m"] == pytest.approx(1e308 * math.sqrt(2), rel=1e-12)
    assert math.isfinite(big["rms"]["total_m"]) and math.isfinite(big["mean"]["total_m"])
    assert big["mean"]["x_error_m"] == pytest.approx(5e307, rel=1e-12)
    with pytest.raises(InvalidInput) as exc:
        report(
            [
                ControlPoint("Z", (0, 0, 0), (0, 0, 0)),
                ControlPoint("Q", (1.7e308,) * 3, (-1.7e308, 0, 0)),
            ]
        )
    assert exc.value.field == "points.1" and "'Q'" in exc.value.detail


def test_the_bcf_export_writes_parseable_xml_whatever_a_site_name_holds():
    import xml.etree.ElementTree as ET

    from models import Site
    from services.annotations import bcf

    root = ET.fromstring(bcf._project_xml(Site(id=3, name="Yard\x01\x1f\ufffe")))
    assert root.find("Project/Name").text == "Yard\ufffd\ufffd\ufffd"
