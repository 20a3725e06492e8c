"""A site's 3D model (DESIGN §3): GLB, or glTF with embedded buffers, kept byte for byte as
uploaded (the admin UI's three.js GLTFLoader reads it as is) and cast onto for annotations.

Frame: the file is in glTF's frame (right-handed, y up, metres), the one three.js shows, so
``gltf = G·w`` with ``G = (x, z, −y)`` (services/geometry/frames.py) and WCS = ``Gᵀ·g``. The
site's Unity mapping plays no part: glTF's frame is fixed. Every mesh of the default scene
is taken with its node transforms; points and lines are ignored.

Stored content-addressed under ``models/ab/cd/<sha256>.<glb|gltf>`` (atomic per storage
backend); the row is replaced in the caller's unit of work. Meshes are cached per process
by content hash, so a model is parsed once per worker.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import threading
from collections import OrderedDict
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from models import SiteModel
from models.base import utcnow
from services.catalog import get_site
from services.errors import InvalidInput, NotFound, PayloadTooLarge
from services.geometry.frames import world_from_gltf
from services.geometry.rays import TriangleMesh
from services.photos.storage import content_key

log = logging.getLogger(__name__)

CONTENT_TYPES = {"glb": "model/gltf-binary", "gltf": "model/gltf+json"}
DEFAULT_MAX_BYTES = 256 * 1024**2
_CACHE_SIZE = 8
_cache: OrderedDict[str, TriangleMesh] = OrderedDict()
_cache_lock = threading.Lock()


def sniff_format(data: bytes) -> str:
    """ "glb" (binary container, magic ``glTF``) or "gltf" (a JSON document); 422 otherwise."""
    if data[:4] == b"glTF":
        return "glb"
    if data.lstrip()[:1] == b"{":
        return "gltf"
    raise InvalidInput("the model must be a GLB file or a glTF JSON document", field="file")


def mesh_from_bytes(data: bytes, fmt: str | None = None) -> TriangleMesh:
    """Parse a GLB/glTF with trimesh and return its triangles in WCS.

    Raises ``InvalidInput(field="file")`` when trimesh cannot read it, when a glTF refers to
    external buffers or images (nothing beside the document is stored), or when it holds no
    triangles.
    """
    import trimesh

    fmt = fmt or sniff_format(data)
    if fmt == "gltf":
        try:
            doc = json.loads(data)
        except (UnicodeDecodeError, ValueError) as exc:
            raise InvalidInput(f"the glTF document is not JSON: {exc}", field="file") from exc
        for kind in ("buffers", "images"):
            for item in doc.get(kind, []) if isinstance(doc, dict) else []:
                uri = item.get("uri") if isinstance(item, dict) else None
                if uri is not None and not str(uri).startswith("data:"):
                    raise InvalidInput(
                        f"the glTF refers to an external file ({uri!r}): embed its buffers "
                        "(data: URIs) or upload a GLB",
                        field="file",
                    )
    try:
        scene = trimesh.load_scene(io.BytesIO(data), file_type=fmt)
    except Exception as exc:  # trimesh raises many kinds for a broken file
        raise InvalidInput(f"trimesh cannot read the {fmt.upper()}: {exc}", field="file") from exc
    vertices: list[np.ndarray] = []
    faces: list[np.ndarray] = []
    offset = 0
    for node in scene.graph.nodes_geometry:
        transform, name = scene.graph[node]
        geom = scene.geometry.get(name)
        if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
            continue
        v = np.asarray(geom.vertices, dtype=np.float64)
        v = v @ np.asarray(transform[:3, :3]).T + np.asarray(transform[:3, 3])
        vertices.append(v)
        faces.append(np.asarray(geom.faces, dtype=np.int64) + offset)
        offset += len(v)
    if not faces:
        raise InvalidInput("the model holds no triangles", field="file")
    V = np.vstack(vertices)
    if not np.all(np.isfinite(V)):
        raise InvalidInput("the model has non-finite vertices", field="file")
    return TriangleMesh(world_from_gltf(V), np.vstack(faces))


def cached_mesh(sha256: str, load: Any) -> TriangleMesh:
    """The mesh of a model by content hash, parsed once per process (`load()` → bytes)."""
    with _cache_lock:
        mesh = _cache.get(sha256)
        if mesh is not None:
            _cache.move_to_end(sha256)
            return mesh
    mesh = mesh_from_bytes(load())
    with _cache_lock:
        _cache[sha256] = mesh
        while len(_cache) > _CACHE_SIZE:
            _cache.popitem(last=False)
    return mesh


def put_model(
    session: Session,
    storage: Any,
    site_id: int,
    data: bytes,
    *,
    filename: str | None,
    uploaded_by: str | None,
    max_bytes: int = DEFAULT_MAX_BYTES,
) -> SiteModel:
    """Validate (trimesh loads it), store the bytes as uploaded and make it the site's model."""
    site = get_site(session, site_id)
    if len(data) > max_bytes:
        raise PayloadTooLarge(f"the model exceeds the limit of {max_bytes:,} bytes", field="file")
    if not data:
        raise InvalidInput("the file is empty", field="file")
    fmt = sniff_format(data)
    sha = hashlib.sha256(data).hexdigest()
    mesh = mesh_from_bytes(data, fmt)
    key = content_key(sha, fmt, prefix="models")
    if not storage.exists(key):
        storage.put(key, data)  # atomic; content-addressed, so a rolled-back row leaves no harm
    with _cache_lock:
        _cache[sha] = mesh
    row = session.scalar(select(SiteModel).where(SiteModel.site_id == site.id))
    if row is None:
        row = SiteModel(site_id=site.id)
        session.add(row)
    row.storage_key = key
    row.sha256 = sha
    row.format = fmt
    row.content_type = CONTENT_TYPES[fmt]
    row.filename = filename
    row.bytes = len(data)
    row.n_vertices = int(len(mesh.vertices))
    row.n_faces = int(mesh.n_faces)
    row.bounds_wcs = mesh.bounds.tolist()
    row.uploaded_by = uploaded_by
    row.uploaded_at = utcnow()
    session.flush()
    return row


def site_model(session: Session, site_id: int) -> SiteModel | None:
    get_site(session, site_id)
    return session.scalar(select(SiteModel).where(SiteModel.site_id == site_id))


def require_site_model(session: Session, site_id: int) -> SiteModel:
    row = site_model(session, site_id)
    if row is None:
        raise NotFound(f"site {site_id} has no model: PUT /sites/{site_id}/model")
    return row


def delete_model(session: Session, site_id: int) -> None:
    row = require_site_model(session, site_id)
    session.delete(row)
    session.flush()


def mesh_of(storage: Any, row: SiteModel) -> TriangleMesh:
    return cached_mesh(row.sha256, lambda: storage.get(row.storage_key))


def model_dict(row: SiteModel) -> dict[str, Any]:
    return {
        "site_id": row.site_id,
        "sha256": row.sha256,
        "format": row.format,
        "content_type": row.content_type,
        "filename": row.filename,
        "bytes": row.bytes,
        "n_vertices": row.n_vertices,
        "n_faces": row.n_faces,
        "frame": "gltf",
        "axis_mapping": "gltf = (x, z, -y)",
        "bounds_wcs": {
            "min": dict(zip("xyz", row.bounds_wcs[0], strict=True)),
            "max": dict(zip("xyz", row.bounds_wcs[1], strict=True)),
        },
        "uploaded_by": row.uploaded_by,
        "uploaded_at": row.uploaded_at,
        "url": f"/api/v1/sites/{row.site_id}/model",
    }
