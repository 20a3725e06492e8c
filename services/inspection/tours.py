"""360° tours of a site (paper 000, issue 16 §2): each registered rig capture is stitched into
an equirectangular panorama about its rig centre (services/geometry/panorama.py), cast onto the
site's latest cylinder fit where there is one; the stations are ordered along the tunnel's
chainage, each with its neighbours, its pose in every frame and its panorama at a few levels.
A click on a panorama ("mark anomaly") becomes the ray of that pixel from the station, pinned
by the annotation service on the site's model mesh or fitted cylinder, so the pin is an
ordinary Annotation: it shows in the 3D view, on the photos and on the tunnel pages.

Frames (DESIGN §4): the panorama is world-aligned (see the geometry module); in Unity it is a
skybox or an inverted sphere at the station whose local frame is the default mapping's
Unity frame, so for a site mapping ``S`` the sphere's rotation is ``S·S₀⁻¹`` (identity for the
default, where Unity's ``Skybox/Panoramic`` shows it as is).
"""

from __future__ import annotations

import math
import uuid
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from models import Annotation, CylinderFit, Job, Rig, RigCapture, Tour, TourStation
from models.base import utcnow
from services import jobs
from services.annotations import service as annotations
from services.catalog import axis_mapping_of, get_row, get_site
from services.errors import InvalidInput, NotFound
from services.geometry import panorama as pano
from services.geometry.errors import GeometryError
from services.geometry.frames import (
    AxisMapping,
    axis_mapping_name,
    position_in_frame,
    quaternion_xyzw_from_matrix,
)
from services.geometry.viewpoints import make_viewpoint
from services.inspection.rigs import cam_from_world, model_of
from services.pagination import Page, paginate

JOB_KIND = "tour.build"
MAX_CAPTURES = 500
LEVEL_WIDTHS = (2048, 512)  # the smaller levels, beside the full size (level 0)
DEFAULT_TILE_SIZE = 1024  # px: a level wider than this is also stored as square tiles
MIN_TILE_SIZE, MAX_TILE_SIZE = 64, 4096
JPEG_QUALITY = 90
METHODS = pano.METHODS
# The viewer's marked ray: a 60° view about it, for the BCF viewpoint of the pin.
_VIEW_FOV_DEG = 60.0


# --------------------------------------------------------------------------- surfaces


def _surface_of_fit(fit: CylinderFit | None, sphere_radius_m: float) -> tuple[pano.Surface, dict]:
    if fit is None:
        return pano.sphere_surface(sphere_radius_m), {"sphere_radius_m": sphere_radius_m}
    segments = (fit.summary or {}).get("segments") or []
    detail = {"cylinder_fit_id": fit.id, "mode": fit.mode, "radius": fit.radius}
    if fit.mode == "piecewise" and len(segments) > 1:
        return pano.piecewise_surface(segments), detail
    return pano.cylinder_surface(fit.axis_point, fit.axis_direction, fit.radius), detail


def _chainage(fit: CylinderFit | None, centre: np.ndarray) -> float | None:
    """The station's chainage along the fit (the segment whose span holds it, piecewise)."""
    if fit is None:
        return None
    segments = (fit.summary or {}).get("segments") or []
    if fit.mode != "piecewise" or len(segments) <= 1:
        u = np.asarray(fit.axis_direction, float)
        return float((centre - np.asarray(fit.axis_point, float)) @ (u / np.linalg.norm(u)))

    def placed(seg: dict) -> tuple[float, float]:
        """(how far the station lies outside the segment, its chainage on the segment)"""
        u = np.asarray(seg["axis_direction"], float)
        s = float((centre - np.asarray(seg["axis_point"], float)) @ (u / np.linalg.norm(u)))
        length = float(seg["chainage_end_m"]) - float(seg["chainage_start_m"])
        return max(0.0, -s, s - length), float(seg["chainage_start_m"]) + s

    return min((placed(seg) for seg in segments), key=lambda p: p[0])[1]


def _path_chainages(centres: np.ndarray) -> np.ndarray:
    """Without a fit: distances along the captures' main direction (PCA), from the first."""
    if len(centres) == 1:
        return np.zeros(1)
    c = centres - centres.mean(axis=0)
    _, _, vt = np.linalg.svd(c, full_matrices=False)
    s = c @ vt[0]
    if s[-1] < s[0]:  # keep the order the captures were listed in, where it is monotone
        s = -s
    return s - s.min()


# --------------------------------------------------------------------------- create


def _captures_of(session: Session, site_id: int, capture_ids: list[int]) -> list[RigCapture]:
    if not capture_ids:
        raise InvalidInput("a tour needs at least one capture", field="capture_ids")
    if len(capture_ids) > MAX_CAPTURES:
        raise InvalidInput(f"at most {MAX_CAPTURES} captures a tour", field="capture_ids")
    if len(set(capture_ids)) != len(capture_ids):
        raise InvalidInput("capture ids must be unique", field="capture_ids")
    out = []
    for k, cid in enumerate(capture_ids):
        cap = get_row(session, RigCapture, cid)
        if cap is None:
            raise InvalidInput(f"rig capture {cid} does not exist", field=f"capture_ids.{k}")
        rig = session.get(Rig, cap.rig_id)
        if rig is None or rig.site_id != site_id:
            raise InvalidInput(
                f"rig capture {cid} is not a capture of site {site_id}", field=f"capture_ids.{k}"
            )
        missing = _missing_images(cap, rig)
        if missing:
            raise InvalidInput(
                f"rig capture {cid} has no photo for camera {missing[0]!r}: upload the "
                f"capture's photos first",
                field=f"capture_ids.{k}",
            )
        out.append(cap)
    return out


def create_tour(
    session: Session,
    queue: jobs.JobQueue | None,
    site_id: int,
    *,
    capture_ids: list[int],
    name: str | None = None,
    width: int = pano.DEFAULT_WIDTH,
    method: str = "feather",
    exposure_compensation: bool = True,
    vignetting: bool = True,
    sphere_radius_m: float = pano.DEFAULT_SPHERE_RADIUS_M,
    tile_size: int = DEFAULT_TILE_SIZE,
    created_by: str | None = None,
) -> Tour:
    """Record a tour of the site over these captures (each registered, with its photos) and
    queue the job that stitches them (`queue` None: no job; :func:`build_now` stitches it)."""
    site = get_site(session, site_id)
    if method not in METHODS:
        raise InvalidInput(f"method must be one of {', '.join(METHODS)}", field="method")
    try:
        pano.check_size(width, width // 2)
        pano.sphere_surface(sphere_radius_m)
    except GeometryError as exc:
        raise InvalidInput(exc.message, field=exc.field) from exc
    if (
        isinstance(tile_size, bool)
        or not isinstance(tile_size, int)
        or not (MIN_TILE_SIZE <= tile_size <= MAX_TILE_SIZE and tile_size % 16 == 0)
    ):
        raise InvalidInput(
            f"tile_size must be a multiple of 16 in {MIN_TILE_SIZE}…{MAX_TILE_SIZE}",
            field="tile_size",
        )
    _captures_of(session, site.id, capture_ids)
    tour = Tour(
        site_id=site.id,
        name=name or f"Tour of {len(capture_ids)} captures",
        status="queued",
        capture_ids=list(capture_ids),
        params={
            "width": width,
            "method": method,
            "exposure_compensation": exposure_compensation,
            "vignetting": vignetting,
            "sphere_radius_m": sphere_radius_m,
            "level_widths": [width, *[w for w in LEVEL_WIDTHS if w < width]],
            "tile_size": tile_size,
        },
        created_by=created_by,
    )
    session.add(tour)
    session.flush()
    if queue is not None:
        job = jobs.submit(session, queue, JOB_KIND, {"tour_id": tour.id}, created_by=created_by)
        tour.job_id = job.id
        session.flush()
    return tour


def build_now(session: Session, storage: Any, tour_id: int) -> Tour:
    """Stitch a tour in this process and unit of work (the demo loader; no job queue)."""
    build_tour.run_now(session, storage, {"tour_id": tour_id})
    return get_tour(session, tour_id)


def get_tour(session: Session, tour_id: int) -> Tour:
    tour = get_row(session, Tour, tour_id)
    if tour is None:
        raise NotFound(f"tour {tour_id} does not exist")
    return tour


def list_tours(session: Session, site_id: int, *, limit: int, cursor: str | None) -> Page[Tour]:
    get_site(session, site_id)
    stmt = select(Tour).where(Tour.site_id == site_id)
    return paginate(session, stmt, Tour.id, limit=limit, cursor=cursor)


def get_station(session: Session, tour_id: int, index: int) -> TourStation:
    tour = get_tour(session, tour_id)
    for st in tour.stations:
        if st.index == index:
            return st
    raise NotFound(f"tour {tour_id} has no station {index}")


# --------------------------------------------------------------------------- images


@dataclass(frozen=True)
class _StoredPhoto:
    storage_key: str


def _photo_keys(capture: RigCapture, rig: Rig) -> list[str]:
    """The storage keys of the capture's photos in rig camera order (read by the job's compute,
    one station at a time, so a long tour never holds every photo)."""
    by_index = {p.camera_index: p.storage_key for p in capture.photos}
    missing = _missing_images(capture, rig)
    if missing:
        raise InvalidInput(
            f"rig capture {capture.id} has no photo for camera {missing[0]!r}", field="photos"
        )
    return [by_index[c.index] for c in rig.cameras]


def _images(storage: Any, keys: list[str]) -> list[np.ndarray]:
    from services.inspection.capture_photos import photo_image

    return [photo_image(storage, _StoredPhoto(k)) for k in keys]


def _missing_images(capture: RigCapture, rig: Rig) -> list[str]:
    """The rig cameras (names) without a photo in this capture."""
    have = {p.camera_index for p in capture.photos}
    return [c.name for c in rig.cameras if c.index not in have]


def _photo_url(capture_id: int, camera_index: int) -> str:
    return f"/api/v1/rig-captures/{capture_id}/photos/{camera_index}"


# --------------------------------------------------------------------------- the job


@dataclass(frozen=True)
class _StationInput:
    capture_id: int
    cams: list[pano.PanoCamera]
    photo_keys: list[str]
    centre: np.ndarray
    R_world_from_rig: np.ndarray


def _pano_cameras(rig: Rig, capture: RigCapture) -> list[pano.PanoCamera]:
    from services.inspection.rigs import Pose

    model = model_of(rig)
    rw = Pose(np.asarray(capture.R_rig_from_world, float), np.asarray(capture.t_rig_from_world))
    out = []
    for i, (K, (w, h)) in enumerate(zip(model.K, model.sizes, strict=True)):
        cw = cam_from_world(model, i, rw)
        out.append(pano.PanoCamera(K, cw.R, cw.t, w, h))
    return out


def _prepare(session: Session, payload: dict[str, Any], ctx: jobs.JobContext) -> dict[str, Any]:
    tour = get_tour(session, int(payload["tour_id"]))
    fit = annotations.latest_fit(session, tour.site_id)
    params = tour.params
    surface, detail = _surface_of_fit(fit, float(params["sphere_radius_m"]))
    stations = []
    for cid in tour.capture_ids:
        cap = get_row(session, RigCapture, int(cid))
        if cap is None:
            raise NotFound(f"rig capture {cid} was deleted")
        rig = session.get(Rig, cap.rig_id)
        R = np.asarray(cap.R_rig_from_world, float)
        centre = -R.T @ np.asarray(cap.t_rig_from_world, float)
        stations.append(
            _StationInput(
                cap.id, _pano_cameras(rig, cap), _photo_keys(cap, rig), centre, R.T,
            )
        )  # fmt: skip
    chain = [_chainage(fit, s.centre) for s in stations]
    if any(c is None for c in chain):
        chain = list(_path_chainages(np.array([s.centre for s in stations])))
    return {
        "tour_id": tour.id,
        "params": params,
        "surface": surface,
        "surface_detail": detail,
        "stations": stations,
        "chainages": [float(c) for c in chain],
    }


def _key(tour_id: int, capture_id: int, level: int) -> str:
    # keyed by capture, not station index: a retried run writes the same keys again
    return f"tours/{tour_id}/captures/{capture_id}/level{level}.jpg"


def _tile_key(level_key: str, row: int, col: int) -> str:
    return level_key.removesuffix(".jpg") + f"/tile-{row}-{col}.jpg"


def _store_tiles(storage: Any, image: np.ndarray, level_key: str, size: int) -> dict | None:
    """A level wider than one tile, cut in `size`-px squares (the last row and column
    narrower), row 0 at the top, column 0 at the left edge (u = 0); None: no tiles."""
    h, w = image.shape[:2]
    if w <= size:
        return None
    rows, cols = math.ceil(h / size), math.ceil(w / size)
    total = 0
    for r in range(rows):
        for c in range(cols):
            data = _jpeg(image[r * size : (r + 1) * size, c * size : (c + 1) * size])
            storage.put(_tile_key(level_key, r, c), data)
            total += len(data)
    return {"size": size, "rows": rows, "cols": cols, "bytes": total}


def _jpeg(image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


def _compute(inputs: dict[str, Any], ctx: jobs.JobContext) -> dict[str, Any]:
    """Stitch every station (progress per band of rows) and store its levels; no session."""
    params = inputs["params"]
    stations = inputs["stations"]
    n = len(stations)
    results = []
    for k, st in enumerate(stations):

        def report(f: float, k: int = k) -> None:
            ctx.report(min((k + f) / n, 0.99), f"station {k + 1}/{n}")

        p = pano.stitch(
            _images(ctx.storage, st.photo_keys),
            st.cams,
            st.centre,
            inputs["surface"],
            width=int(params["width"]),
            method=params["method"],
            exposure_compensation=bool(params["exposure_compensation"]),
            vignetting=bool(params.get("vignetting", True)),
            keep_labels=True,
            progress=report,
        )
        seams = pano.seam_difference(p.image, p.labels)
        levels = []
        tile_size = int(params.get("tile_size") or DEFAULT_TILE_SIZE)
        for level, w in enumerate(params["level_widths"]):
            img = pano.resize_level(p.image, int(w))
            data = _jpeg(img)
            key = _key(inputs["tour_id"], st.capture_id, level)
            ctx.storage.put(key, data)
            levels.append({"width": img.shape[1], "height": img.shape[0], "key": key,
                           "bytes": len(data),
                           "tiles": _store_tiles(ctx.storage, img, key, tile_size)})  # fmt: skip
        results.append(
            {
                "capture_id": st.capture_id,
                "chainage_m": inputs["chainages"][k],
                "position": st.centre.tolist(),
                "R_world_from_rig": st.R_world_from_rig.tolist(),
                "surface": p.surface,
                "levels": levels,
                "photometry": {"gains": p.gains.tolist(), "vignetting": list(p.vignetting)},
                "coverage": p.coverage,
                "seams": seams,
            }
        )
    return {"tour_id": inputs["tour_id"], "detail": inputs["surface_detail"], "stations": results}


def _store(session: Session, outputs: dict[str, Any], ctx: jobs.JobContext) -> dict[str, Any]:
    """The stations in chainage order, replacing those of an earlier committed run."""
    tour = get_tour(session, outputs["tour_id"])
    for row in list(tour.stations):
        session.delete(row)
    session.flush()
    ordered = sorted(outputs["stations"], key=lambda r: r["chainage_m"])
    for i, r in enumerate(ordered):
        tour.stations.append(TourStation(index=i, surface_detail=outputs["detail"], **r))
    tour.status = "done"
    tour.error = None
    tour.finished_at = utcnow()
    seams = [r["seams"]["seam"] for r in ordered]
    tour.stats = {
        "n_stations": len(ordered),
        "seam_mean": float(np.mean(seams)) if seams else None,
        "coverage_mean": float(np.mean([r["coverage"] for r in ordered])) if ordered else None,
    }
    session.flush()
    return {"tour_id": tour.id, **tour.stats}


build_tour = jobs.staged(JOB_KIND, jobs.Stages(prepare=_prepare, compute=_compute, store=_store))


# --------------------------------------------------------------------------- answers


def _rotation_in(frame: str, R_world: np.ndarray, mapping: AxisMapping) -> np.ndarray:
    """A body's rotation (its own axes carried along) in a client frame: M·R·M⁻¹."""
    from services.geometry.frames import GLTF_FROM_WORLD

    if frame == "unity":
        return mapping.S @ R_world @ mapping.S.T
    if frame == "gltf":
        return GLTF_FROM_WORLD @ R_world @ GLTF_FROM_WORLD.T
    return R_world


def _xyzw(R: np.ndarray) -> dict[str, float]:
    q = quaternion_xyzw_from_matrix(R)
    return dict(zip("xyzw", (float(v) for v in q), strict=True))


def _xyz(p: Any) -> dict[str, float]:
    return dict(zip("xyz", (float(v) for v in p), strict=True))


def sphere_rotation(frame: str, mapping: AxisMapping) -> np.ndarray:
    """The rotation of the panorama's sphere in a client frame. Unity: the sphere's local
    frame is the default mapping's Unity frame, ``S·S₀ᵀ``; glTF/three.js: identity for a
    three.js SphereGeometry scaled by (1, 1, −1) (then u = its own u, see the viewer); WCS:
    identity (the panorama's own convention)."""
    if frame == "unity":
        return mapping.S @ AxisMapping.DEFAULT.S.T
    return np.eye(3)


def _skybox_rotation_deg(M: np.ndarray) -> float | None:
    """Unity's Skybox/Panoramic `_Rotation` (degrees about y) equal to M, if M is about y."""
    if abs(M[1, 1] - 1.0) > 1e-9:
        return None
    return math.degrees(math.atan2(M[0, 2], M[0, 0])) % 360.0


def _status(session: Session, tour: Tour) -> tuple[str, str | None, Job | None]:
    job = session.get(Job, tour.job_id) if tour.job_id else None
    if tour.status == "done" or job is None:
        return tour.status, tour.error, job
    status = {"queued": "queued", "running": "processing"}.get(job.status, job.status)
    return status, job.error, job


def station_dict(st: TourStation, frame: str, mapping: AxisMapping, n: int) -> dict[str, Any]:
    C = np.asarray(st.position, float)
    R = np.asarray(st.R_world_from_rig, float)
    base = f"/api/v1/tours/{st.tour_id}/stations/{st.index}"
    M = sphere_rotation(frame, mapping)
    sphere: dict[str, Any] = {"position": _xyz(position_in_frame(frame, C, mapping)),
                              "rotation": _xyzw(M)}  # fmt: skip
    if frame == "unity":
        sphere["skybox_rotation_deg"] = _skybox_rotation_deg(M)
    return {
        "index": st.index,
        "capture_id": st.capture_id,
        "chainage_m": st.chainage_m,
        "position": _xyz(position_in_frame(frame, C, mapping)),
        "rotation": _xyzw(_rotation_in(frame, R, mapping)),
        "world": {"position": _xyz(C), "R_world_from_rig": R.tolist()},
        "sphere": sphere,
        "neighbours": {
            "previous": st.index - 1 if st.index > 0 else None,
            "next": st.index + 1 if st.index + 1 < n else None,
        },
        "surface": st.surface,
        "surface_detail": st.surface_detail,
        "coverage": st.coverage,
        "photometry": st.photometry,
        "seams": st.seams,
        "levels": [
            {
                "level": i,
                "width": lv["width"],
                "height": lv["height"],
                "bytes": lv["bytes"],
                "url": f"{base}/panorama.jpg?level={i}",
                "tiles": (
                    {**lv["tiles"], "url_template": f"{base}/tiles/{i}/{{row}}/{{col}}.jpg"}
                    if lv.get("tiles")
                    else None
                ),
            }
            for i, lv in enumerate(st.levels)
        ],  # fmt: skip
        "annotations_url": f"{base}/annotations",
    }


def tour_dict(session: Session, tour: Tour, frame: str = "unity") -> dict[str, Any]:
    frame = annotations.check_frame(frame)
    mapping = axis_mapping_of(get_site(session, tour.site_id))
    status, error, job = _status(session, tour)
    n = len(tour.stations)
    return {
        "id": tour.id,
        "site_id": tour.site_id,
        "name": tour.name,
        "status": status,
        "error": error,
        "capture_ids": tour.capture_ids,
        "params": tour.params,
        "stats": tour.stats,
        "frame": frame,
        "axis_mapping": axis_mapping_name(frame, mapping),
        "panorama_convention": (
            "equirectangular, world-aligned: pixel (u, v) of W×H looks along longitude "
            "π(1 − 2u/W) from world +x towards +y, polar angle πv/H from world +z (up); in "
            "Unity with the default mapping this is Skybox/Panoramic as is"
        ),
        "stations": [station_dict(st, frame, mapping, n) for st in tour.stations],
        "job": jobs.job_dict(job) if job is not None else None,
        "created_by": tour.created_by,
        "created_at": tour.created_at,
        "finished_at": tour.finished_at,
        "url": f"/api/v1/tours/{tour.id}",
    }


def tour_summary(session: Session, tour: Tour) -> dict[str, Any]:
    status, error, _ = _status(session, tour)
    return {
        "id": tour.id,
        "site_id": tour.site_id,
        "name": tour.name,
        "status": status,
        "error": error,
        "n_stations": len(tour.stations),
        "capture_ids": tour.capture_ids,
        "created_at": tour.created_at,
        "url": f"/api/v1/tours/{tour.id}",
    }


def panorama_key(session: Session, tour_id: int, index: int, level: int) -> str:
    st = get_station(session, tour_id, index)
    if not 0 <= level < len(st.levels):
        raise InvalidInput(f"level must be within 0..{len(st.levels) - 1}", field="level")
    return st.levels[level]["key"]


def tile_key(session: Session, tour_id: int, index: int, level: int, row: int, col: int) -> str:
    """The storage key of one tile of a station's panorama level (422 naming the field)."""
    st = get_station(session, tour_id, index)
    if not 0 <= level < len(st.levels):
        raise InvalidInput(f"level must be within 0..{len(st.levels) - 1}", field="level")
    tiles = st.levels[level].get("tiles")
    if not tiles:
        raise InvalidInput(
            f"level {level} is one image (no tiles): GET its panorama.jpg", field="level"
        )
    for name, value, n in (("row", row, tiles["rows"]), ("col", col, tiles["cols"])):
        if not 0 <= value < n:
            raise InvalidInput(f"{name} must be within 0..{n - 1}", field=name)
    return _tile_key(st.levels[level]["key"], row, col)


# --------------------------------------------------------------------------- mark anomaly


def mark_anomaly(
    session: Session,
    storage: Any,
    tour_id: int,
    index: int,
    u: float,
    v: float,
    fields: annotations.NewAnnotation,
    *,
    level: int = 0,
    surface: str = "auto",
    created_by: str | None = None,
) -> Annotation:
    """Pin pixel (u, v) of the station's panorama (level `level`'s pixels): the ray from the
    station's rig centre along that pixel's direction, cast by the annotation service onto the
    site's model or fitted cylinder. The pin remembers the tour, the station and the capture
    photo that sees it best (`rig_photo_id`, its camera and the pin's pixel there)."""
    st = get_station(session, tour_id, index)
    tour = st.tour
    if not 0 <= level < len(st.levels):
        raise InvalidInput(f"level must be within 0..{len(st.levels) - 1}", field="level")
    lw, lh = st.levels[level]["width"], st.levels[level]["height"]
    for name, value, limit in (("u", u, lw), ("v", v, lh)):
        if not (math.isfinite(value) and 0 <= value <= limit):
            raise InvalidInput(
                f"{name}={value:g} lies outside the panorama (0..{limit})", field=name
            )
    if surface == "overlay":
        raise InvalidInput("a panorama ray cannot use a photo's overlay plane", field="surface")
    full_w = st.levels[0]["width"]
    uf, vf = u * full_w / lw, v * (full_w // 2) / lh
    centre = np.asarray(st.position, float)
    d = pano.directions_from_pixels([uf], [vf], full_w, full_w // 2)[0]
    site = get_site(session, tour.site_id)
    hit = annotations.cast_ray(session, storage, site, centre, d, surface=surface)
    row = annotations.new_row(site, fields, hit.point, created_by)
    annotations.apply_hit(row, hit)
    row.surface_detail = {
        **hit.detail,
        "tour_id": tour.id,
        "station": st.index,
        "panorama_pixel": {"u": float(u), "v": float(v), "level": level},
    }
    source = _source_of(session, st, hit.point)
    if source is not None:
        # the capture photo that shows the pin most, and where: a rig photo is no camera
        # Photo row, so it is named here (its camera is the rig camera's, when it has one)
        row.surface_detail["source"] = source
        row.camera_id = source["camera_id"]
        row.rig_photo_id = source["rig_photo_id"]
    up = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.99 else np.array([1.0, 0.0, 0.0])
    vp = make_viewpoint(centre, d, up, _VIEW_FOV_DEG, 2.0)
    row.viewpoint = vp.to_dict()
    row.viewpoint_guid = str(uuid.uuid4())
    return annotations.finish_create(session, row, created_by)


def _source_of(session: Session, st: TourStation, point: np.ndarray) -> dict[str, Any] | None:
    """The station's capture photo that sees the pin best, and the pin's pixel there: of the
    rig cameras the point lies in front of and inside the image of (through the capture's
    registered pose), the one whose ray to the point is nearest its optical axis (the least
    oblique view, nearest the principal point). None without such a camera or photo."""
    if st.capture_id is None:
        return None
    cap = session.get(RigCapture, st.capture_id)
    if cap is None:
        return None
    rig = session.get(Rig, cap.rig_id)
    photos = {p.camera_index: p for p in cap.photos}
    best: tuple[float, int, np.ndarray] | None = None
    for i, cw in enumerate(_pano_cameras(rig, cap)):
        xc = cw.R_cam_from_world @ point + cw.t_cam_from_world
        if not xc[2] > 0 or i not in photos:
            continue
        p = cw.K @ xc
        px = p[:2] / p[2]
        if not (0 <= px[0] <= cw.width and 0 <= px[1] <= cw.height):
            continue
        off_axis = math.atan2(math.hypot(xc[0], xc[1]), xc[2])
        if best is None or off_axis < best[0]:
            best = (off_axis, i, px)
    if best is None:
        return None
    off_axis, i, px = best
    rc = rig.cameras[i]
    return {
        "capture_id": cap.id,
        "rig_camera": rc.name,
        "camera_index": i,
        "camera_id": rc.camera_id,
        "rig_photo_id": photos[i].id,
        "photo_url": _photo_url(cap.id, i),
        "pixel": {"x": float(px[0]), "y": float(px[1])},
        "off_axis_deg": math.degrees(off_axis),
    }
