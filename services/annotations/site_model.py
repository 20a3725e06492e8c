"""A site's 3D model (DESIGN §3): GLB, or glTF with embedded buffers, kept byte for byte as
uploaded (the admin UI's three.js GLTFLoader reads it as is) and cast onto for annotations.

Frame: the file is in glTF's frame (right-handed, y up, metres), the one three.js shows, so
``gltf = G·w`` with ``G = (x, z, −y)`` (services/geometry/frames.py) and WCS = ``Gᵀ·g``. The
site's Unity mapping plays no part: glTF's frame is fixed. Every mesh of the default scene
is taken with its node transforms; points and lines are ignored.

Stored content-addressed under ``models/ab/cd/<sha256>.<glb|gltf>`` (atomic per storage
backend); the row is replaced in the caller's unit of work. Meshes are cached per process
by content hash, so a model is parsed once per worker.

Refused (422, field `file`): a JSON document (the .gltf, or the GLB's JSON chunk) that is
not strict JSON (nested deeper than 64, NaN, 1e999: services/safejson), and any ``uri``
that is not a ``data:`` URI, in GLB and glTF alike: the product stores the one uploaded
file, and every viewer's browser would fetch an external or relative URI.
"""

from __future__ import annotations

import hashlib
import io
import logging
import struct
import threading
from collections import OrderedDict
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from models import SiteModel
from models.base import utcnow
from services import safejson
from services.catalog import get_site
from services.errors import InvalidInput, NotFound, PayloadTooLarge
from services.geometry.frames import world_from_gltf
from services.geometry.rays import TriangleMesh
from services.photos.storage import content_key

log = logging.getLogger(__name__)

CONTENT_TYPES = {"glb": "model/gltf-binary", "gltf": "model/gltf+json"}
DEFAULT_MAX_BYTES = 256 * 1024**2
_GLB_JSON = 0x4E4F534A  # chunk type "JSON"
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


def gltf_json(data: bytes, fmt: str) -> Any:
    """The glTF JSON document of a .gltf file or of a GLB's first (JSON) chunk, parsed by
    services/safejson (nesting at most 64 deep, finite numbers); 422 naming `file`."""
    if fmt == "gltf":
        return safejson.loads(data, field="file")
    if len(data) < 20:
        raise InvalidInput("the GLB is truncated: no JSON chunk header", field="file")
    _, version, length, chunk_length, chunk_type = struct.unpack_from("<4sIIII", data)
    if version != 2:
        raise InvalidInput(f"GLB version {version} is not supported (glTF 2.0 only)", field="file")
    if chunk_type != _GLB_JSON:
        raise InvalidInput("the GLB's first chunk is not its JSON document", field="file")
    if length > len(data) or 20 + chunk_length > min(length, len(data)):
        raise InvalidInput("the GLB is truncated: its lengths exceed the file", field="file")
    return safejson.loads(data[20 : 20 + chunk_length], field="file")


def external_uris(doc: Any, path: str = "") -> list[str]:
    """JSON paths (``buffers[0].uri``) of every ``uri`` that is not a ``data:`` URI.

    glTF 2.0 puts URIs in ``buffers`` and ``images``, extensions elsewhere, so the whole
    document but its ``extras`` is searched. Only ``data:`` URIs are embedded: anything
    else (relative names included, since nothing beside the one uploaded file is stored)
    would be fetched by every viewer's browser from wherever it points."""
    found: list[str] = []
    if isinstance(doc, dict):
        for key, value in doc.items():
            at = f"{path}.{key}" if path else str(key)
            if key == "extras":  # application data, which no loader fetches
                continue
            if key == "uri" and not (isinstance(value, str) and _is_data_uri(value)):
                found.append(at)
            else:
                found.extend(external_uris(value, at))
    elif isinstance(doc, list):
        for i, value in enumerate(doc):
            found.extend(external_uris(value, f"{path}[{i}]"))
    return found


def _is_data_uri(uri: str) -> bool:
    return uri.lstrip()[:5].lower() == "data:"  # schemes are case-insensitive (RFC 3986)


def mesh_from_bytes(data: bytes, fmt: str | None = None) -> TriangleMesh:
    """Parse a GLB/glTF with trimesh and return its triangles in WCS.

    Raises ``InvalidInput(field="file")`` when its JSON document is not strict JSON (nesting,
    NaN, 1e999: services/safejson), when it refers to external buffers or images (any
    ``uri`` but a ``data:`` one, in GLB and glTF alike), when trimesh cannot read it, or
    when it holds no triangles.
    """
    import trimesh

    fmt = fmt or sniff_format(data)
    doc = gltf_json(data, fmt)
    if not isinstance(doc, dict):
        raise InvalidInput("the glTF document must be a JSON object", field="file")
    external = external_uris(doc)
    if external:
        raise InvalidInput(
            f"the {fmt.upper()} refers to an external file at {external[0]}: embed its "
            "buffers and images (data: URIs, or the GLB's binary chunk)",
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
