"""Domain adapters (classical and ONNX) and the device → model alignment."""

from __future__ import annotations

import numpy as np
import pytest

from services.errors import InvalidInput
from services.localization import adapters, alignment
from tests.support import localization as L


@pytest.mark.parametrize("name", list(adapters.CLASSICAL))
def test_classical_adapters_give_grey_images_of_the_same_size(name):
    fr = L.corridor_frame(photo="real")
    a, b = adapters.adapt(name, fr.photo, fr.render)
    assert a.shape == b.shape == (L.H, L.W) and a.dtype == b.dtype == np.uint8
    assert a.std() > 1 and b.std() > 1


def test_gradient_adapter_is_blind_to_exposure():
    fr = L.corridor_frame()
    dark = (fr.render.astype(np.float32) * 0.5).astype(np.uint8)
    a, _ = adapters.adapt("gradient", fr.render, fr.render)
    b, _ = adapters.adapt("gradient", dark, fr.render)
    assert np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.9


def _onnx_model(path, size=None, scale=1.0):
    """A tiny generator: a 1×1 convolution (out = scale·in per channel), NCHW float32."""
    import onnx
    from onnx import TensorProto, helper

    dims = [1, 3, size[1], size[0]] if size else [1, 3, "h", "w"]
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, dims)
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, dims)
    w = helper.make_tensor("w", TensorProto.FLOAT, [3, 3, 1, 1],
                           (np.eye(3) * scale).astype(np.float32).ravel().tolist())  # fmt: skip
    node = helper.make_node("Conv", ["x", "w"], ["y"])
    graph = helper.make_graph([node], "g", [x], [y], [w])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    onnx.save(model, str(path))
    return str(path)


def test_onnx_generator_runs_with_dynamic_and_fixed_sizes(tmp_path):
    fr = L.corridor_frame()
    ident = _onnx_model(tmp_path / "id.onnx")
    out, render = adapters.adapt("onnx", fr.photo, fr.render, onnx_model=ident)
    grey, _ = adapters.adapt("none", fr.photo, fr.render)
    assert out.shape == (L.H, L.W) and np.abs(out.astype(int) - grey).max() <= 1
    fixed = _onnx_model(tmp_path / "fixed.onnx", size=(64, 64), scale=0.5)
    out2, _ = adapters.adapt("onnx", fr.photo, fr.render, onnx_model=fixed, onnx_range="unit")
    assert out2.shape == (L.H, L.W) and out2.mean() < grey.mean() * 0.7


def test_onnx_without_a_model_names_the_adapter(tmp_path):
    fr = L.corridor_frame()
    for path in (None, str(tmp_path / "missing.onnx")):
        with pytest.raises(InvalidInput) as exc:
            adapters.adapt("onnx", fr.photo, fr.render, onnx_model=path)
        assert exc.value.field == "adapter"
    (tmp_path / "bad.onnx").write_bytes(b"not a model")
    with pytest.raises(InvalidInput):
        adapters.adapt("onnx", fr.photo, fr.render, onnx_model=str(tmp_path / "bad.onnx"))


def _truth():
    rng = np.random.default_rng(4)
    R = alignment.umeyama(rng.normal(size=(5, 3)), rng.normal(size=(5, 3))).R
    return alignment.Similarity(R, np.array([-1.04, 0.48, 1.17]), 1.03)  # like paper's T_HC


def test_coarse_similarity_from_three_pairs_is_exact():
    truth = _truth()
    device = np.array([[0.0, 0, 0], [2.0, 0, 0], [0.0, 3.0, 0.5]])
    fit, rmse = alignment.coarse_from_pairs(device, truth.apply(device))
    np.testing.assert_allclose(fit.matrix(), truth.matrix(), atol=1e-9)
    assert rmse < 1e-9
    rigid, _ = alignment.coarse_from_pairs(device, truth.apply(device), with_scale=False)
    assert rigid.scale == 1.0
    with pytest.raises(InvalidInput):
        alignment.coarse_from_pairs(device[:2], truth.apply(device[:2]))
    with pytest.raises(InvalidInput):  # collinear picks
        line = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]])
        alignment.coarse_from_pairs(line, truth.apply(line))


def test_icp_refines_a_rough_coarse_fit_to_the_truth():
    rng = np.random.default_rng(5)
    truth = _truth()
    # a room-like cloud: points on the floor and three walls
    pts = rng.uniform([0, 0, 0], [6, 4, 2.8], (3000, 3))
    pts[:1000, 2] = 0.0
    pts[1000:2000, 0] = 0.0
    pts[2000:, 1] = 4.0
    model = truth.apply(pts)
    device = pts[::2] + rng.normal(0, 0.003, pts[::2].shape)
    picks = pts[[0, 1500, 2500, 10]] + rng.normal(0, 0.05, (4, 3))  # sloppy hand picks
    coarse, coarse_rmse = alignment.coarse_from_pairs(picks, truth.apply(pts[[0, 1500, 2500, 10]]))
    res = alignment.icp(device, model, coarse)
    assert coarse_rmse > 0.02
    assert res.rmse_m < 0.01
    err = np.linalg.norm(res.fit.apply(pts) - truth.apply(pts), axis=1)
    assert np.median(err) < 0.01
    # device poses become model-frame poses: a camera at the device origin looking along +x
    R, t = res.fit.cam_from_model(np.eye(3), np.zeros(3))
    np.testing.assert_allclose(-R.T @ t, truth.apply(np.zeros((1, 3)))[0], atol=0.02)
