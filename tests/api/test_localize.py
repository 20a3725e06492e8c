"""POST /localize: a drifted pose corrected against the model render (paper 002)."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

from services.geometry.camera import camera_center, rotation_angle_deg
from services.geometry.frames import AxisMapping, unity_camera_rotation, unity_from_world
from tests.support import localization as L

FAST = {"detector": "akaze", "adapter": "none"}


def _form(fr, *, params=None, image=None, render=None, xyz=None, **override):
    p = {"K": fr.K.tolist(), "cam_from_world": L.pose_json(fr.R_drift, fr.t_drift), **FAST}
    p.update(params or {})
    form = {
        "image": (io.BytesIO(image if image is not None else L.png(fr.photo)), "photo.png"),
        "render": (io.BytesIO(render if render is not None else L.png(fr.render)), "render.png"),
        "xyz": (io.BytesIO(xyz if xyz is not None else L.npy(fr.xyz)), "xyz.npy"),
        "params": p if isinstance(p, str) else json.dumps(p),
    }
    form.update(override)
    return form


def post(api, form, role="viewer"):
    return api.post("/localize", role=role, **L.multipart(form))


def test_a_good_frame_is_corrected_close_to_the_truth(api):
    fr = L.corridor_frame()
    r = post(api, _form(fr))
    assert r.status_code == 200, r.get_json()
    body = r.get_json()
    assert body["status"] == "ok" and body["inliers"] >= 20 and body["matches"] >= body["inliers"]
    R = np.array(body["cam_from_world"]["R"])
    t = np.array(body["cam_from_world"]["t"])
    assert rotation_angle_deg(R, fr.R_true) < 0.3
    assert np.linalg.norm(camera_center(R, t) - camera_center(fr.R_true, fr.t_true)) < 0.05
    assert body["rmse_before_px"] > 5 and body["rmse_after_px"] < 1.5
    assert body["elapsed_ms"] > 0
    # the same pose in Unity (DESIGN §4 default mapping)
    u = body["unity"]
    C = camera_center(R, t)
    pos = unity_from_world(C, AxisMapping.DEFAULT)
    assert [u["position"][k] for k in "xyz"] == pytest.approx(list(pos), abs=1e-9)
    from services.geometry.frames import quaternion_xyzw_from_matrix

    q = quaternion_xyzw_from_matrix(unity_camera_rotation(R.T, AxisMapping.DEFAULT))
    assert [u["rotation"][k] for k in "xyzw"] == pytest.approx(list(q), abs=1e-9)
    assert u["axis_mapping"] == "unity = (x, z, y) + (0, 0, 0)"


def test_the_default_configuration_also_corrects(api):
    fr = L.corridor_frame()
    params = {"detector": None, "adapter": None}
    form = _form(fr)
    p = json.loads(form["params"])
    for k in params:
        p.pop(k)
    form["params"] = json.dumps(p)
    body = post(api, form).get_json()
    assert body["status"] == "ok"
    assert rotation_angle_deg(np.array(body["cam_from_world"]["R"]), fr.R_true) < 0.3
    # the default (auto) answers with the template matcher where it localises: it reports
    # how well the edges fix the rotation
    assert body["method"] == "template"
    assert body["rotation_std_deg"] is not None and 0 < body["rotation_std_deg"] <= 0.25
    assert body["alignment_score"] is not None and 0 < body["alignment_score"] <= 1 + 1e-9


def test_template_options_are_validated_and_honoured(api):
    fr = L.corridor_frame()
    bad = post(api, _form(fr, params={"detector": "template", "max_rotation_std_deg": -1}))
    assert bad.status_code == 422
    strict = {"detector": "template", "adapter": "none", "max_rotation_std_deg": 1e-6}
    body = post(api, _form(fr, params=strict)).get_json()
    assert body["status"] == "insufficient_matches" and body["rotation_std_deg"] > 1e-6
    assert np.allclose(body["cam_from_world"]["R"], fr.R_drift)
    bad = post(api, _form(fr, params={"detector": "template", "min_inlier_share": 1.5}))
    assert bad.status_code == 422
    unanimous = {"detector": "template", "min_inlier_share": 1.0, "min_inliers": 10}
    assert post(api, _form(fr, params=unanimous)).status_code == 200


def test_an_unlocalisable_frame_is_200_insufficient_matches(api):
    fr = L.corridor_frame()
    flat = np.full_like(fr.photo, 120)
    r = post(api, _form(fr, image=L.png(flat), params={"min_inliers": 10}))
    assert r.status_code == 200, r.get_json()
    body = r.get_json()
    assert body["status"] == "insufficient_matches" and body["inliers"] < 10
    assert body["rmse_after_px"] is None
    assert np.allclose(body["cam_from_world"]["R"], fr.R_drift)


def _bad_cases(fr):
    small = L.png(fr.render[:100, :200])
    nan = np.full_like(fr.xyz, np.nan)
    rot = np.eye(3) * 2
    K_bad = fr.K.copy()
    K_bad[0, 0] = -1
    return {
        "sizes_differ": ({"render": small}, "render"),
        "image_not_an_image": ({"image": b"not an image"}, "image"),
        "xyz_float64": ({"xyz": L.npy(fr.xyz.astype(np.float64))}, "xyz"),
        "xyz_wrong_shape": ({"xyz": L.npy(fr.xyz[:10])}, "xyz"),
        "xyz_all_nan": ({"xyz": L.npy(nan)}, "xyz"),
        "xyz_not_npy": ({"xyz": b"\x93NUMPY garbage"}, "xyz"),
        "bad_K": ({"params": {"K": K_bad.tolist()}}, "params.K"),
        "K_not_3x3": ({"params": {"K": [[1, 0], [0, 1]]}}, "params"),
        "not_a_rotation": (
            {"params": {"cam_from_world": {"R": rot.tolist(), "t": [0, 0, 0]}}},
            "params.cam_from_world.R",
        ),
        "unknown_detector": ({"params": {"detector": "surf"}}, "params"),
        "unknown_adapter": ({"params": {"adapter": "magic"}}, "params"),
        "onnx_not_configured": ({"params": {"adapter": "onnx"}}, "adapter"),
    }


@pytest.mark.parametrize("case", list(_bad_cases(L.corridor_frame())))
def test_malformed_input_is_422_naming_the_field(api, case):
    fr = L.corridor_frame()
    change, field = _bad_cases(fr)[case]
    r = post(api, _form(fr, **change) if "params" not in change else _form(fr, **{
        k: v for k, v in change.items() if k != "params"}, params=change["params"]))  # fmt: skip
    assert r.status_code == 422, (case, r.get_json())
    assert r.mimetype == "application/problem+json"
    fields = [e["field"] for e in r.get_json()["errors"]]
    assert any(f == field or f.startswith(field + ".") for f in fields), (case, fields)


def test_bad_json_and_missing_parts_are_422(api):
    fr = L.corridor_frame()
    form = _form(fr)
    form["params"] = "{not json"
    r = post(api, form)
    assert r.status_code == 422 and r.get_json()["errors"][0]["field"].startswith("params")
    form = _form(fr)
    del form["xyz"]
    r = post(api, form)
    assert r.status_code == 422 and "xyz" in [e["field"] for e in r.get_json()["errors"]]


def test_roles_and_size_limits(api, app):
    fr = L.corridor_frame()
    assert post(api, _form(fr), role=None).status_code == 401
    for role in ("viewer", "operator"):
        assert post(api, _form(fr), role=role).status_code == 200
    assert post(api, _form(fr), role="uploader").status_code == 403
    app.config["LOCALIZE_MAX_PIXELS"] = 1000
    r = post(api, _form(fr))
    assert r.status_code == 413 and r.get_json()["errors"][0]["field"] == "image"
    app.config["MAX_CONTENT_LENGTH"] = 10_000
    assert post(api, _form(fr)).status_code == 413
