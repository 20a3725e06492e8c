"""Issue 17: the streamed tunnel pipeline equals the in-memory one on a cloud both hold (the
fit from a reservoir sample, the grid from chainage tiles, a spall across a tile border is one
defect); the reservoir sample is uniform; E57 files written by pye57 (several scans, poses,
colour, intensity, invalid points, spherical coordinates) are read with their poses applied,
round-trip through the LAS export, and broken ones are refused on `file`."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.errors import InvalidInput
from services.inspection import point_clouds, point_io, streaming, tunnel, unroll
from services.inspection.synthetic import Defect, write_tunnel_las


def test_reservoir_sample_is_uniform_over_the_stream():
    rng = np.random.default_rng(1)
    res = streaming.Reservoir(2000, rng)
    for start in range(0, 100_000, 7_000):  # chunks of unequal sizes
        idx = np.arange(start, min(start + 7_000, 100_000), dtype=np.float32)
        res.add(np.stack([idx, idx, idx], axis=1))
    s = res.sample()[:, 0]
    assert len(s) == 2000 and res.seen == 100_000
    assert len(np.unique(s)) == 2000
    # uniform on [0, 1e5): mean 5e4 ± 3 standard errors, every tenth of the stream present
    assert abs(s.mean() - 50_000) < 3 * 100_000 / math.sqrt(12 * 2000)
    counts = np.bincount((s // 10_000).astype(int), minlength=10)
    assert counts.min() > 140 and counts.max() < 260


def _in_memory(path, params):
    cloud = point_io.read_cloud(path)
    use = cloud.confidence >= params["min_confidence"]
    fit = tunnel.fit_tunnel(cloud.xyz[use], np.random.default_rng(0))
    co = tunnel.coordinates(cloud.xyz, fit)
    sub = tunnel.Coordinates(
        co.chainage[use], co.angle_deg[use], co.deviation_mm[use], co.segment[use]
    )
    summary = tunnel.fit_summary(fit, cloud.offset, sub)
    grid, flat, keep = unroll.build_grid(
        co.chainage,
        co.angle_deg,
        co.deviation_mm,
        radius_m=summary["radius"],
        length_m=summary["length_m"],
        colors=cloud.colors,
        use=use,
        cell_m=params["cell_m"],
    )
    defects = unroll.find_defects(
        grid, flat, keep, co.chainage, co.angle_deg, co.deviation_mm, tolerance_mm=15.0
    )
    return summary, grid, defects


def test_streamed_pipeline_equals_the_in_memory_one(tmp_path):
    path = tmp_path / "tunnel.laz"
    truth = write_tunnel_las(path, 200_000, chunk_points=70_000, seed=5)
    params = point_clouds.check_params(
        {"min_confidence": 2.0, "cell_m": 0.5, "tile_length_m": 29.0}
    )
    out = streaming.process_file(
        path,
        params,
        tmp_path,
        export_path=tmp_path / "export.las",
        chunk_points=30_000,  # 7 chunks
        sample_points=60_000,  # the fit sees a sample, not every point
    )
    mem, grid, defects = _in_memory(path, params)
    s = out["summary"]
    noise = truth["noise_mm"]
    angle = math.degrees(
        math.acos(min(1.0, abs(float(np.dot(s["axis_direction"], mem["axis_direction"])))))
    )
    assert angle < 0.01
    assert abs(s["radius"] - mem["radius"]) * 1000 < 0.5  # within a tenth of the noise
    assert abs(s["rms_mm"] - mem["rms_mm"]) < 0.05 * noise
    assert abs(s["inlier_ratio"] - mem["inlier_ratio"]) < 0.01
    assert s["n_points"] == mem["n_points"]
    # the same grid geometry (cell_m given); the axes differ within the noise, so a few
    # points change cells
    g = out["grid"]
    assert g.shape == grid.shape and math.isclose(g.cell_m, grid.cell_m, rel_tol=1e-3)
    assert abs(int(g.count.sum()) - int(grid.count.sum())) < 0.002 * grid.count.sum()
    both = (grid.count > 0) & (g.count > 0)
    assert np.median(np.abs(g.median_mm[both] - grid.median_mm[both])) < 0.2 * noise
    plan = out["plan"]
    assert plan["n_tiles"] > 5
    # a tile border runs through the spall (86.2 … 87.8 m), which is still one defect
    borders = np.arange(1, plan["n_tiles"]) * plan["cells_per_tile"] * plan["cell_m"]
    assert np.any((borders > 86.3) & (borders < 87.7)), borders
    assert [d["kind"] for d in out["defects"]] == [d["kind"] for d in defects]
    assert len(out["defects"]) == len(defects) == 2
    for a, b in zip(out["defects"], defects, strict=True):
        assert abs(a["chainage_m"] - b["chainage_m"]) < grid.cell_m
        assert abs((a["angle_deg"] - b["angle_deg"] + 180) % 360 - 180) < grid.cell_deg
        assert abs(a["area_m2"] - b["area_m2"]) < 0.2 * b["area_m2"]
    spall = next(d for d in out["defects"] if d["kind"] == "spall")
    # with every point in the sample, the fit is the in-memory one and the tiles rebuild
    # build_grid's cells exactly
    same = streaming.process_file(path, params, tmp_path / "all", chunk_points=30_000)
    sg = same["grid"]
    assert np.array_equal(sg.count, grid.count)
    assert np.allclose(sg.median_mm, grid.median_mm, atol=1e-4, equal_nan=True)
    assert np.array_equal(sg.rgb, grid.rgb)
    assert len(same["defects"]) == len(defects)
    for a, b in zip(same["defects"], defects, strict=True):
        for key in ("chainage_m", "angle_deg", "length_m", "width_deg", "area_m2", "peak_mm"):
            # chainage travels as float32 in the tile files: 0.1 mm
            assert a[key] == pytest.approx(b[key], rel=1e-5, abs=1e-4), key
        assert a["n_points"] == b["n_points"] and a["kind"] == b["kind"]
    assert abs(spall["chainage_m"] - 87.0) < 0.3
    # the export: every point, with its deviation, chainage and angle
    import laspy

    las = laspy.read(tmp_path / "export.las")
    assert len(las.points) == 200_000
    assert np.isfinite(np.asarray(las["deviation_mm"])).all()
    assert set(out["pngs"]) == {"deviation", "rgb"}


# ------------------------------------------------------------------------------ E57


def _quat(axis, deg):
    a = math.radians(deg) / 2
    v = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.array([math.cos(a), *(math.sin(a) * v)])


def _rot(q):
    return point_io._quat_matrix(list(q))


def _write_e57(path, rng):
    """Three scans: cartesian with colour, intensity and invalid points under a rotated pose;
    cartesian without pose; spherical and structured (row/column indices)."""
    import pye57

    scans = []
    with pye57.E57(str(path), mode="w") as e:
        n = 900
        p = rng.uniform(-4, 4, (n, 3))
        invalid = rng.random(n) < 0.1
        d = {
            "cartesianX": p[:, 0],
            "cartesianY": p[:, 1],
            "cartesianZ": p[:, 2],
            "intensity": rng.uniform(0, 1, n).astype(np.float32),
            "colorRed": rng.integers(0, 256, n).astype(np.uint8),
            "colorGreen": rng.integers(0, 256, n).astype(np.uint8),
            "colorBlue": rng.integers(0, 256, n).astype(np.uint8),
            "cartesianInvalidState": invalid.astype(np.int8),
        }
        q, t = _quat([0, 0, 1], 90), np.array([500_010.0, 7_000_020.0, 120.0])
        e.write_scan_raw(d, name="station 1", rotation=q, translation=t)
        scans.append((d, q, t, ~invalid))
        d2 = {k: v[:500].copy() for k, v in d.items()}
        d2["cartesianInvalidState"][:] = 0
        q2, t2 = _quat([1, 1, 0], 30), np.array([500_000.0, 7_000_000.0, 119.0])
        e.write_scan_raw(d2, name="station 2", rotation=q2, translation=t2)
        scans.append((d2, q2, t2, np.ones(500, bool)))
    return scans


def test_e57_scans_are_read_with_their_poses_colour_and_intensity(tmp_path):
    path = tmp_path / "scan.e57"
    scans = _write_e57(path, np.random.default_rng(3))
    info = point_io.inspect_cloud(path)
    assert info.format == "e57" and info.n_points == 1400
    assert info.has_color and info.has_intensity and not info.has_confidence
    assert [s["name"] for s in info.scans] == ["station 1", "station 2"]
    assert np.allclose(info.scans[0]["origin"], scans[0][2])
    assert np.allclose(info.scans[1]["rotation_wxyz"], scans[1][1], atol=1e-6)
    cloud = point_io.read_cloud(path, chunk_points=256)  # several chunks per scan
    expect = []
    for d, q, t, valid in scans:
        p = np.stack([d["cartesianX"], d["cartesianY"], d["cartesianZ"]], 1)[valid]
        # pye57 stores single-precision coordinates
        expect.append(p.astype(np.float32).astype(np.float64) @ _rot(q).T + t)
    expect = np.concatenate(expect)
    assert cloud.n_points == len(expect) < 1400  # invalid points skipped
    world = cloud.xyz.astype(np.float64) + cloud.offset
    assert np.abs(world - expect).max() < 1e-3
    colors = np.concatenate(
        [
            np.stack([d[c][v] for c in ("colorRed", "colorGreen", "colorBlue")], 1)
            for d, _, _, v in scans
        ]
    )
    assert np.array_equal(cloud.colors, colors)
    assert cloud.intensity is not None and cloud.intensity.max() > 60_000
    # the LAS export keeps coordinates, colour and intensity
    out = tmp_path / "back.las"
    point_io.write_las(out, cloud.xyz, cloud.offset, colors=cloud.colors, intensity=cloud.intensity)
    back = point_io.read_cloud(out)
    assert np.abs(back.xyz.astype(np.float64) + back.offset - expect).max() < 2e-4
    assert np.array_equal(back.colors, cloud.colors)
    assert np.array_equal(back.intensity, cloud.intensity)


def test_e57_spherical_structured_scan(tmp_path):
    import pye57

    path = tmp_path / "sph.e57"
    rows, cols = 20, 30
    r_idx, c_idx = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    rng_m = 5.0 + 0.01 * r_idx.ravel()
    az = np.radians(c_idx.ravel() * 12.0)
    el = np.radians(-30 + r_idx.ravel() * 3.0)
    invalid = np.zeros(rows * cols, np.int8)
    invalid[::7] = 1  # no return
    # pye57's writer lays out cartesian prototypes only; a spherical scan is written with
    # libe57 directly, as scanners do
    from pye57 import libe57

    e = pye57.E57(str(path), mode="w")
    imf = e.image_file
    scan = libe57.StructureNode(imf)
    scan.set("guid", libe57.StringNode(imf, "{spherical}"))
    scan.set("name", libe57.StringNode(imf, "dome"))
    pose = libe57.StructureNode(imf)
    rot = libe57.StructureNode(imf)
    for k, v in zip("wxyz", (1.0, 0.0, 0.0, 0.0), strict=True):
        rot.set(k, libe57.FloatNode(imf, v))
    tr = libe57.StructureNode(imf)
    for k, v in zip("xyz", (10.0, 20.0, 1.5), strict=True):
        tr.set(k, libe57.FloatNode(imf, v))
    pose.set("rotation", rot)
    pose.set("translation", tr)
    scan.set("pose", pose)
    proto = libe57.StructureNode(imf)
    for name in ("sphericalRange", "sphericalAzimuth", "sphericalElevation"):
        proto.set(name, libe57.FloatNode(imf, 0.0, libe57.E57_DOUBLE))
    proto.set("rowIndex", libe57.IntegerNode(imf, 0, 0, rows - 1))
    proto.set("columnIndex", libe57.IntegerNode(imf, 0, 0, cols - 1))
    proto.set("sphericalInvalidState", libe57.IntegerNode(imf, 0, 0, 2))
    codecs = libe57.VectorNode(imf, True)
    points = libe57.CompressedVectorNode(imf, proto, codecs)
    scan.set("points", points)
    e.root["data3D"].append(scan)
    data = {
        "sphericalRange": rng_m,
        "sphericalAzimuth": az,
        "sphericalElevation": el,
        "rowIndex": r_idx.ravel().astype(np.uint16),
        "columnIndex": c_idx.ravel().astype(np.uint16),
        "sphericalInvalidState": invalid,
    }
    bufs = libe57.VectorSourceDestBuffer()
    for name, arr in data.items():
        arr = np.ascontiguousarray(arr.astype(pye57.e57.SUPPORTED_POINT_FIELDS[name]))
        data[name] = arr
        bufs.append(libe57.SourceDestBuffer(imf, name, arr, len(arr), True, True))
    writer = points.writer(bufs)
    writer.write(rows * cols)
    writer.close()
    e.close()

    info = point_io.inspect_cloud(path)
    assert info.scans[0]["coordinates"] == "spherical" and info.scans[0]["structured"]
    assert np.allclose(info.scans[0]["origin"], [10.0, 20.0, 1.5])
    cloud = point_io.read_cloud(path, chunk_points=100)
    ok = invalid == 0
    x = rng_m * np.cos(el) * np.cos(az) + 10.0
    y = rng_m * np.cos(el) * np.sin(az) + 20.0
    z = rng_m * np.sin(el) + 1.5
    world = cloud.xyz.astype(np.float64) + cloud.offset
    assert cloud.n_points == int(ok.sum())
    assert np.abs(world - np.stack([x, y, z], 1)[ok]).max() < 1e-4


def test_broken_e57_files_are_refused_on_file(tmp_path):
    path = tmp_path / "scan.e57"
    _write_e57(path, np.random.default_rng(4))
    data = path.read_bytes()
    cut = tmp_path / "cut.e57"
    cut.write_bytes(data[: len(data) // 2])
    fake = tmp_path / "fake.e57"
    fake.write_bytes(b"ASTM-E57" + b"\0" * 2000)
    import pye57

    empty = tmp_path / "empty.e57"
    with pye57.E57(str(empty), mode="w"):
        pass
    for bad in (cut, fake, empty):
        with pytest.raises(InvalidInput) as exc:
            point_io.inspect_cloud(bad)
            point_io.read_cloud(bad)
        assert exc.value.field == "file", bad


# ------------------------------------------------------------------------------ point ranges


@pytest.fixture(scope="module")
def ranged_cloud(tmp_path_factory):
    path = tmp_path_factory.mktemp("ranges") / "tunnel.laz"
    spall = Defect(chainage_m=30.0, angle_deg=60.0, length_m=1.6, width_m=1.1, depth_mm=25.0)
    truth = write_tunnel_las(
        path, 60_000, chunk_points=20_000, seed=11, length_m=60.0, defects=(spall,)
    )
    return path, truth


def test_point_ranges_give_the_one_range_result_and_one_export(ranged_cloud, tmp_path):
    """Two ranges (50 k, 10 k points), each with its own export part, equal one range:
    the same fit (every point in the sample, in stream order), cells, defects and export."""
    import laspy

    path, _ = ranged_cloud
    params = point_clouds.check_params({"min_confidence": 2.0, "tile_length_m": 15.0})
    runs = {}
    for name, rp in (("one", 10**9), ("two", 50_000)):
        runs[name] = streaming.process_file(
            path,
            params,
            tmp_path / name,
            export_path=tmp_path / f"{name}.laz",
            compress=True,
            chunk_points=20_000,
            sample_points=100_000,
            range_points=rp,
        )
    one, two = runs["one"], runs["two"]
    assert [len(one["plan"]["ranges"]), len(two["plan"]["ranges"])] == [1, 2]
    assert two["plan"]["ranges"] == [[0, 50_000], [50_000, 60_000]]
    assert one["n_used"] == two["n_used"] == two["summary"]["n_points"]
    assert two["summary"]["rms_mm"] == pytest.approx(one["summary"]["rms_mm"], rel=1e-12)
    assert two["summary"]["radius"] == pytest.approx(one["summary"]["radius"], rel=1e-12)
    assert np.array_equal(one["grid"].count, two["grid"].count)
    assert np.array_equal(one["grid"].median_mm, two["grid"].median_mm, equal_nan=True)
    assert len(one["defects"]) == len(two["defects"]) >= 1
    for a, b in zip(one["defects"], two["defects"], strict=True):
        for key in ("chainage_m", "angle_deg", "area_m2", "peak_mm"):
            assert a[key] == pytest.approx(b[key], rel=1e-9, abs=1e-9), key
    # the parts joined: one LAZ with every point, as one writer writes it
    a, b = laspy.read(tmp_path / "one.laz"), laspy.read(tmp_path / "two.laz")
    assert len(a.points) == len(b.points) == 60_000
    for dim in ("X", "Y", "Z", "red", "confidence", "deviation_mm", "chainage_m", "angle_deg"):
        assert np.array_equal(np.asarray(a[dim]), np.asarray(b[dim])), dim
    assert np.allclose(a.header.mins, b.header.mins) and np.allclose(a.header.maxs, b.header.maxs)
    src = laspy.read(path)
    assert np.abs(np.asarray(b.x) - np.asarray(src.x)).max() < 2e-4
    # the range pass carries the source's integers over: the very X, Y, Z and colours the
    # in-memory export (write_las from the float32 local cloud) writes, in point format 2
    cloud = point_io.read_cloud(path)
    point_io.write_las(
        tmp_path / "mem.laz", cloud.xyz, cloud.offset, colors=cloud.colors, compress=True
    )
    mem = laspy.read(tmp_path / "mem.laz")
    assert mem.header.point_format.id == b.header.point_format.id == 2
    for dim in ("X", "Y", "Z", "red", "green", "blue"):
        assert np.array_equal(np.asarray(mem[dim]), np.asarray(b[dim])), dim


def test_sample_pass_reads_every_sth_chunk_of_a_big_cloud(ranged_cloud):
    """Beyond SAMPLE_READ × the sample the pass reads every s-th LAZ chunk: the counts are
    estimates (the coordinate pass counts exactly), the fit is still the tunnel's."""
    path, truth = ranged_cloud
    params = point_clouds.check_params({"min_confidence": 2.0})
    source = point_io.open_chunks(path, chunk_points=20_000)
    full = streaming.sample_pass(source, params, sample_points=20_000)
    part = streaming.sample_pass(source, params, sample_points=3_000)
    assert full["stride"] == 1 and part["stride"] == 60_000 // 30_000 == 2
    assert part["n_points"] == full["n_points"] == 60_000
    assert len(part["sample"]) == 3_000
    # one 50 k chunk in two read: the share that passes min_confidence is estimated
    assert part["n_used"] == pytest.approx(full["n_used"], rel=0.02)
    assert part["n_used"] != full["n_used"]
    fit = tunnel.fit_tunnel(part["sample"], np.random.default_rng(0))
    assert abs(fit.radius - truth["radius_m"]) < 1e-3


def test_join_las_refuses_parts_of_partial_laz_chunks(tmp_path):
    off = np.zeros(3)
    parts = []
    for i, n in enumerate((30_000, 20_000)):  # the first part ends inside a LAZ chunk
        p = tmp_path / f"{i}.laz"
        with point_io.LasWriter(
            p, off, colors=False, confidence=False, intensity=False, extra={}, compress=True
        ) as w:
            w.write(np.full((n, 3), float(i), np.float32))
        parts.append(p)
    with pytest.raises(ValueError, match="whole LAZ chunks"):
        point_io.join_las(parts, tmp_path / "out.laz")
    # LAS parts of any size join
    las = []
    for i, n in enumerate((30_000, 20_000)):
        p = tmp_path / f"{i}.las"
        with point_io.LasWriter(
            p, off, colors=False, confidence=False, intensity=False, extra={}
        ) as w:
            w.write(np.full((n, 3), float(i + 1), np.float32))
        las.append(p)
    assert point_io.join_las(las, tmp_path / "out.las") == 50_000
    back = point_io.read_cloud(tmp_path / "out.las")
    assert back.n_points == 50_000
    assert np.allclose(back.xyz[:30_000] + back.offset, 1.0, atol=1e-3)
    assert np.allclose(back.xyz[30_000:] + back.offset, 2.0, atol=1e-3)


def test_fit_round_trips_through_json():
    import json

    from services.inspection.synthetic import make_tunnel

    t = make_tunnel(15_000, length_m=40.0, curve_radius_m=300.0, seed=2)
    X = (t.points - np.floor(t.points.min(axis=0))).astype(np.float32)
    fit = tunnel.fit_tunnel(X, np.random.default_rng(0), axis="piecewise", segment_length_m=10)
    back = tunnel.fit_from_dict(json.loads(json.dumps(tunnel.fit_to_dict(fit))))
    assert len(back.segments) == len(fit.segments) > 1
    a, b = tunnel.coordinates(X, fit), tunnel.coordinates(X, back)
    assert np.array_equal(a.chainage, b.chainage) and np.array_equal(a.deviation_mm, b.deviation_mm)
    assert np.array_equal(a.segment, b.segment)
