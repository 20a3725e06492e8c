"""The surface preference of annotations (mesh, then cylinder, then overlay) on a tunnel site
with a fitted cylinder, straight and piecewise; and the site model's frame (glTF y up)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from app.extensions import db, storage
from models import CylinderFit, PointCloud
from services import catalog
from services.annotations import service, site_model
from services.errors import InvalidInput
from services.geometry.frames import gltf_from_world


def _fit(session, site_id: int, *, mode: str, segments: list[dict], radius: float) -> None:
    pc = PointCloud(
        site_id=site_id,
        name="tunnel",
        status="done",
        format="ply",
        source_key="x",
        bytes=1,
        sha256="0" * 64,
        n_points=1,
        params={},
    )
    session.add(pc)
    session.flush()
    first = segments[0]
    session.add(
        CylinderFit(
            point_cloud_id=pc.id,
            mode=mode,
            axis_point=first["axis_point"],
            axis_direction=first["axis_direction"],
            radius=radius,
            inlier_ratio=1.0,
            summary={"mode": mode, "segments": segments},
            elapsed_ms=1.0,
        )
    )
    session.flush()


def _seg(i: int, start: float, end: float, point, direction, radius=3.0) -> dict:
    return {
        "index": i,
        "chainage_start_m": start,
        "chainage_end_m": end,
        "axis_point": list(point),
        "axis_direction": list(direction),
        "radius": radius,
    }


def test_straight_cylinder_is_hit_exactly_from_inside(app):
    with app.app_context(), db.unit_of_work() as session:
        site = catalog.create_site(session, name="T", kind="tunnel")
        _fit(
            session,
            site.id,
            mode="straight",
            radius=3.0,
            segments=[_seg(0, 0.0, 50.0, (0, 0, 2), (1, 0, 0))],
        )
        a = math.radians(30)
        target = np.array([20.0, 3 * math.sin(a), 2 + 3 * math.cos(a)])
        o = np.array([5.0, 0.3, 1.6])
        hit = service.cast_ray(session, storage(), site, o, target - o)
        assert hit.surface == "cylinder"
        assert np.allclose(hit.point, target, atol=1e-12)
        assert hit.detail["chainage_m"] == pytest.approx(20.0)
        # Straight fits are infinite: beyond the cloud's extent still a hit.
        far = service.cast_ray(session, storage(), site, o, np.array([1.0, 0, 0.05]))
        assert far.point[0] > 50
        # Forcing a surface the site lacks names the field.
        with pytest.raises(InvalidInput) as err:
            service.cast_ray(session, storage(), site, o, target - o, surface="mesh")
        assert err.value.field == "surface"


def test_piecewise_axis_picks_the_segment_and_chainage(app):
    with app.app_context(), db.unit_of_work() as session:
        site = catalog.create_site(session, name="Curved", kind="tunnel")
        d2 = np.array([math.cos(0.2), math.sin(0.2), 0.0])
        p1 = np.array([10.0, 0.0, 0.0])
        _fit(
            session,
            site.id,
            mode="piecewise",
            radius=3.0,
            segments=[_seg(0, 0.0, 10.0, (0, 0, 0), (1, 0, 0)), _seg(1, 10.0, 20.0, p1, d2)],
        )
        # A point on the second segment's wall, at its chainage 6 (overall 16), straight up.
        target = p1 + 6 * d2 + np.array([0, 0, 3.0])
        o = p1 + 6 * d2
        hit = service.cast_ray(session, storage(), site, o, target - o)
        assert hit.detail["segment"] == 1
        assert hit.detail["chainage_m"] == pytest.approx(16.0)
        assert np.allclose(hit.point, target, atol=1e-12)
        # Past the last segment's end the axis is extrapolated (open end).
        o2 = p1 + 14 * d2
        hit = service.cast_ray(session, storage(), site, o2, np.array([0, 0, 1.0]))
        assert hit.detail["segment"] == 1 and np.allclose(hit.point, o2 + [0, 0, 3.0])


def test_the_mesh_is_preferred_and_is_read_in_gltf_frame(app):
    with app.app_context(), db.unit_of_work() as session:
        site = catalog.create_site(session, name="Both", kind="tunnel")
        _fit(
            session,
            site.id,
            mode="straight",
            radius=3.0,
            segments=[_seg(0, 0.0, 50.0, (0, 0, 0), (1, 0, 0))],
        )
        # A wall at world x = 10 (a plate facing -x), written in glTF coordinates (y up).
        plate = trimesh.creation.box(extents=(0.2, 4.0, 4.0))
        plate.apply_translation((10.1, 0.0, 0.0))
        glb = trimesh.Scene(
            trimesh.Trimesh(gltf_from_world(plate.vertices), plate.faces, process=False)
        ).export(file_type="glb")
        row = site_model.put_model(
            session, storage(), site.id, glb, filename="w.glb", uploaded_by="t"
        )
        assert row.bounds_wcs[0] == pytest.approx([10.0, -2.0, -2.0])
        hit = service.cast_ray(
            session, storage(), site, np.array([0.0, 0.5, 1.0]), np.array([1.0, 0, 0])
        )
        assert hit.surface == "mesh" and np.allclose(hit.point, [10.0, 0.5, 1.0])
        # Where the mesh is missed, the cylinder answers.
        hit = service.cast_ray(session, storage(), site, np.zeros(3), np.array([0, 0, 1.0]))
        assert hit.surface == "cylinder" and np.allclose(hit.point, [0, 0, 3.0])
        # The process cache gives the same mesh object back for the same content.
        assert site_model.mesh_of(storage(), row) is site_model.mesh_of(storage(), row)
