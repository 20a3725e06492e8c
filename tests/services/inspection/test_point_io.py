"""PLY / LAS / LAZ round trips at survey-scale coordinates; wrong and truncated files."""

from __future__ import annotations

import numpy as np
import pytest

from services.errors import InvalidInput
from services.inspection import point_io


@pytest.fixture
def cloud():
    rng = np.random.default_rng(0)
    xyz = np.round(np.array([500_000.0, 7_000_000.0, 120.0]) + rng.uniform(0, 300, (5000, 3)), 4)
    colors = rng.integers(0, 256, (5000, 3)).astype(np.uint8)
    conf = rng.uniform(0, 10, 5000).astype(np.float32)
    return xyz, colors, conf


def _write(kind, path, xyz, colors, conf):
    if kind in ("ply", "ply-ascii"):
        point_io.write_ply(path, xyz, colors=colors, confidence=conf, binary=kind == "ply")
    else:
        off = np.floor(xyz.min(axis=0))
        point_io.write_las(
            path, xyz - off, off, colors=colors, confidence=conf, compress=kind == "laz"
        )


@pytest.mark.parametrize("kind", ["ply", "ply-ascii", "las", "laz"])
def test_round_trip_keeps_millimetres(tmp_path, cloud, kind):
    xyz, colors, conf = cloud
    path = tmp_path / f"c.{kind}"
    _write(kind, path, xyz, colors, conf)
    info = point_io.inspect_cloud(path)
    assert info.n_points == 5000 and info.has_color and info.has_confidence
    assert info.format == kind.split("-")[0]
    got = point_io.read_cloud(path, chunk_points=1234)  # several chunks
    assert got.xyz.dtype == np.float32 and np.abs(got.xyz).max() < 400  # local, small numbers
    assert np.abs(got.xyz.astype(np.float64) + got.offset - xyz).max() < 1e-4
    assert np.array_equal(got.colors, colors)
    assert np.allclose(got.confidence, conf, atol=1e-3)


@pytest.mark.parametrize("kind", ["ply", "las", "laz"])
def test_truncated_files_are_refused(tmp_path, cloud, kind):
    path = tmp_path / f"c.{kind}"
    _write(kind, path, *cloud)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(InvalidInput) as exc:
        point_io.inspect_cloud(path)
        point_io.read_cloud(path)
    assert exc.value.field == "file" and "truncated" in exc.value.detail


def test_wrong_format_and_empty(tmp_path):
    p = tmp_path / "x.ply"
    p.write_bytes(b"\x89PNG\r\n\x1a\n....")
    with pytest.raises(InvalidInput, match="neither PLY"):
        point_io.inspect_cloud(p)
    p.write_bytes(b"")
    with pytest.raises(InvalidInput, match="empty"):
        point_io.inspect_cloud(p)
    p.write_bytes(
        b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nend_header\n"
    )
    with pytest.raises(InvalidInput, match="x, y, z"):
        point_io.inspect_cloud(p)
