"""Rays from pixels and their nearest hits on meshes, cylinders and planes (WCS, metres).

A pixel ``q = (u, v, 1)`` of a camera ``x_cam = R·X + t`` back-projects to the line
``p(λ) = a·λ − b`` with ``a = Rᵀ·K⁻¹·q`` and ``−b = −Rᵀ·t`` the camera centre (paper 001
eqs. 7–8). :func:`pixel_ray` returns that line as an origin and a unit direction, so the
distance of a hit is its ray parameter in metres.

Every ``intersect_*`` function answers the nearest hit with a distance greater than
``MIN_DISTANCE`` (hits behind the origin, or on it, are not hits) or ``None``.

Meshes: :class:`TriangleMesh` finds candidate triangles with Embree (``embreex``, float32)
when it is importable and recomputes the hit exactly in float64 on them (Möller–Trumbore), so
the answer does not carry Embree's single precision; without Embree every triangle is a
candidate (vectorised numpy, in chunks). Vertices are kept relative to the mesh's bounding-box
centre for Embree, so survey coordinates far from the origin (UTM) keep millimetres.
:meth:`TriangleMesh.first_hit_distances` does the same for many rays in one traversal, and
:func:`occluded_from` uses it to tell which points a camera centre cannot see (a pin drawn on
another camera's photo).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from services.geometry.errors import GeometryError

FloatArray = NDArray[np.float64]

MIN_DISTANCE = 1e-9  # metres: a hit must lie strictly in front of the ray's origin
_PARALLEL_EPS = 1e-12
_CHUNK = 200_000  # triangles per numpy block without Embree
_JITTER_RAD = 1e-5
# A point lies on its own surface: the ray towards it meets that surface at about its
# distance. Only a hit nearer by more than this hides it (metres, and a share of the distance
# for far points, whose position carries the registration's error).
OCCLUSION_ABS_TOL = 0.01
OCCLUSION_REL_TOL = 1e-3

try:  # Embree is optional (x86_64 wheels); the numpy path gives the same answers.
    import embreex  # noqa: F401

    HAVE_EMBREE = True
except ImportError:  # pragma: no cover - depends on the platform
    HAVE_EMBREE = False


@dataclass(frozen=True)
class RayHit:
    """The nearest hit of a ray: ``point`` (3,) WCS metres, ``distance`` along the unit ray
    (metres), ``normal`` (3,) unit, facing the ray's origin, ``surface`` ("mesh", "cylinder",
    "plane") and ``detail`` (triangle index, segment index, plane coordinates…)."""

    point: FloatArray
    distance: float
    normal: FloatArray
    surface: str
    detail: dict[str, Any] = field(default_factory=dict)


# --------------------------------------------------------------------------- validation


def _vector(value: ArrayLike, field: str, what: str) -> FloatArray:
    try:
        v = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise GeometryError(f"{what} must be numeric", field=field) from exc
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise GeometryError(f"{what} must be 3 finite numbers", field=field)
    return v


def _ray(origin: ArrayLike, direction: ArrayLike) -> tuple[FloatArray, FloatArray]:
    o = _vector(origin, "origin", "ray origin")
    d = _vector(direction, "direction", "ray direction")
    norm = float(np.linalg.norm(d))
    if norm < _PARALLEL_EPS:
        raise GeometryError("ray direction must not be zero", field="direction")
    return o, d / norm


def _positive(value: float, field: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise GeometryError(f"{field} must be a number", field=field)
    if not (math.isfinite(value) and value > 0):
        raise GeometryError(f"{field} must be positive and finite", field=field)
    return float(value)


def _facing(normal: FloatArray, direction: FloatArray) -> FloatArray:
    """The normal turned towards the ray's origin (against the direction)."""
    return -normal if float(normal @ direction) > 0 else normal


# --------------------------------------------------------------------------- pixel rays


def pixel_ray(
    K: ArrayLike,
    R_cam_from_world: ArrayLike,
    t_cam_from_world: ArrayLike,
    pixel: ArrayLike,
) -> tuple[FloatArray, FloatArray]:
    """The world ray of a pixel: ``(origin, direction)``, both (3,), direction unit.

    ``K`` (3, 3) pixels; ``R_cam_from_world`` (3, 3) and ``t_cam_from_world`` (3,) metres
    (x_cam = R·X + t); ``pixel`` (2,) ``(x, y)`` from the top-left image corner. Origin is the
    camera centre ``−b = −Rᵀ·t``, direction ``a = Rᵀ·K⁻¹·q`` normalised (eqs. 7–8).
    """
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise GeometryError("K must be a finite 3×3 matrix with fx, fy > 0", field="K")
    R = np.asarray(R_cam_from_world, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise GeometryError("R_cam_from_world must be a finite 3×3 matrix", "R_cam_from_world")
    if np.max(np.abs(R.T @ R - np.eye(3))) > 1e-6 or np.linalg.det(R) <= 0:
        raise GeometryError("R_cam_from_world must be a proper rotation", "R_cam_from_world")
    t = _vector(t_cam_from_world, "t_cam_from_world", "t_cam_from_world")
    q = np.asarray(pixel, dtype=np.float64).reshape(-1)
    if q.shape != (2,) or not np.all(np.isfinite(q)):
        raise GeometryError("pixel must be 2 finite numbers (x, y)", field="pixel")
    a = R.T @ np.linalg.solve(K, np.array([q[0], q[1], 1.0]))  # eq. 7
    origin = -R.T @ t  # −b, the camera centre
    return origin, a / np.linalg.norm(a)


# --------------------------------------------------------------------------- planes


def intersect_plane(
    origin: ArrayLike,
    direction: ArrayLike,
    plane_point: ArrayLike,
    plane_normal: ArrayLike,
    *,
    axes: ArrayLike | None = None,
    half_extent: tuple[float, float] | None = None,
) -> RayHit | None:
    """Nearest hit of a ray on a plane, or on a rectangle of it.

    ``plane_point`` (3,) and ``plane_normal`` (3,) define the plane. With ``axes`` (2, 3), two
    orthonormal in-plane directions, and ``half_extent`` ``(a, b)`` metres, only points with
    ``|(p − plane_point)·axes[0]| ≤ a`` and ``|… ·axes[1]| ≤ b`` count (a rectangle centred on
    ``plane_point``); ``detail`` then holds the local coordinates ``u``, ``v`` (metres).
    """
    o, d = _ray(origin, direction)
    c = _vector(plane_point, "plane_point", "plane point")
    n = _vector(plane_normal, "plane_normal", "plane normal")
    n = n / max(float(np.linalg.norm(n)), _PARALLEL_EPS)
    denom = float(n @ d)
    if abs(denom) < _PARALLEL_EPS:
        return None
    lam = float(n @ (c - o)) / denom
    if not lam > MIN_DISTANCE:
        return None
    p = o + lam * d
    detail: dict[str, Any] = {}
    if axes is not None:
        A = np.asarray(axes, dtype=np.float64).reshape(2, 3)
        u, v = (p - c) @ A.T
        detail = {"u": float(u), "v": float(v)}
        if half_extent is not None:
            a, b = half_extent
            tol = 1e-9 * max(1.0, a, b)
            if abs(u) > a + tol or abs(v) > b + tol:
                return None
    return RayHit(p, lam, _facing(n, d), "plane", detail)


# --------------------------------------------------------------------------- cylinders


def intersect_cylinder(
    origin: ArrayLike,
    direction: ArrayLike,
    axis_point: ArrayLike,
    axis_direction: ArrayLike,
    radius: float,
    *,
    s_min: float | None = None,
    s_max: float | None = None,
) -> RayHit | None:
    """Nearest hit of a ray on a cylinder's lateral surface (no caps).

    The axis passes through ``axis_point`` (3,) along ``axis_direction`` (3,); ``radius``
    metres. ``s_min``/``s_max`` bound the chainage ``s = (p − axis_point)·û`` of the hit (a
    finite cylinder); ``None`` leaves that end open. Works from outside (the near wall) and from
    inside (a camera in a tunnel sees the far wall). ``detail`` holds ``chainage`` (metres);
    the normal faces the origin.
    """
    o, d = _ray(origin, direction)
    a = _vector(axis_point, "axis_point", "axis point")
    u = _vector(axis_direction, "axis_direction", "axis direction")
    u_norm = float(np.linalg.norm(u))
    if u_norm < _PARALLEL_EPS:
        raise GeometryError("axis direction must not be zero", field="axis_direction")
    u = u / u_norm
    r = _positive(radius, "radius")
    w = o - a
    d_perp = d - (d @ u) * u
    w_perp = w - (w @ u) * u
    A = float(d_perp @ d_perp)
    if A < _PARALLEL_EPS:
        return None  # along the axis: never meets the wall
    B = 2.0 * float(w_perp @ d_perp)
    C = float(w_perp @ w_perp) - r * r
    disc = B * B - 4.0 * A * C
    if disc < 0:
        return None
    sq = math.sqrt(disc)
    # Numerically stable roots (no cancellation when B² ≫ 4AC).
    qq = -0.5 * (B + math.copysign(sq, B))
    roots = sorted({qq / A, C / qq} if qq != 0 else {0.0})
    for lam in roots:
        if not lam > MIN_DISTANCE:
            continue
        p = o + lam * d
        s = float((p - a) @ u)
        if (s_min is not None and s < s_min) or (s_max is not None and s > s_max):
            continue
        radial = p - a - s * u
        normal = radial / np.linalg.norm(radial)
        return RayHit(p, lam, _facing(normal, d), "cylinder", {"chainage": s})
    return None


# --------------------------------------------------------------------------- meshes


def _moller_trumbore(
    o: FloatArray, d: FloatArray, v0: FloatArray, v1: FloatArray, v2: FloatArray
) -> FloatArray:
    """Ray parameters (n,) of a ray on triangles (n, 3) ×3, NaN where it misses (float64)."""
    e1 = v1 - v0
    e2 = v2 - v0
    p = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, p)
    scale = np.maximum(np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1), 1e-300)
    ok = np.abs(det) > 1e-14 * scale
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = o - v0
    bu = np.einsum("ij,ij->i", s, p) * inv
    q = np.cross(s, e1)
    bv = (q @ d) * inv
    lam = np.einsum("ij,ij->i", e2, q) * inv
    eps = 1e-12
    hit = ok & (bu >= -eps) & (bv >= -eps) & (bu + bv <= 1 + eps) & (lam > MIN_DISTANCE)
    return np.where(hit, lam, np.nan)


class TriangleMesh:
    """A triangle mesh in WCS for ray casting.

    ``vertices`` (n, 3) metres, ``faces`` (m, 3) vertex indices. Build once and keep (the Embree
    scene is built on first use). :meth:`intersect` answers the nearest hit in front of the
    origin with the exact float64 point, the triangle index and its normal.
    """

    def __init__(self, vertices: ArrayLike, faces: ArrayLike) -> None:
        V = np.asarray(vertices, dtype=np.float64)
        F = np.asarray(faces, dtype=np.int64)
        if V.ndim != 2 or V.shape[1] != 3 or not np.all(np.isfinite(V)):
            raise GeometryError("mesh vertices must be finite, shape (n, 3)", field="mesh")
        if F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
            raise GeometryError("mesh needs triangles, shape (m, 3)", field="mesh")
        if F.min() < 0 or F.max() >= len(V):
            raise GeometryError("mesh faces index missing vertices", field="mesh")
        self.vertices = V
        self.faces = F
        self.bounds = np.array([V.min(axis=0), V.max(axis=0)])
        self.center = self.bounds.mean(axis=0)
        self._tri = V[F]  # (m, 3, 3)
        self._embree: Any = None
        self.engine = "embree" if HAVE_EMBREE else "numpy"

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    def _embree_candidates(self, starts: FloatArray, units: FloatArray) -> list[NDArray[np.int64]]:
        """Candidate triangles of rays from ``starts`` (n, 3) along unit ``units`` (n, 3),
        one array per ray."""
        if self._embree is None:
            import trimesh
            from trimesh.ray.ray_pyembree import RayMeshIntersector

            local = trimesh.Trimesh(self.vertices - self.center, self.faces, process=False)
            self._embree = RayMeshIntersector(local)
        # Each ray and four neighbours 1e-5 rad off: a single-precision traversal that slips
        # through a shared edge or vertex still names the triangles around it, which the
        # exact test then checks on the ray itself.
        helper = np.where(np.abs(units[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
        U = np.cross(units, helper)
        U /= np.linalg.norm(U, axis=1, keepdims=True)
        V = np.cross(units, U)
        offsets = np.stack([np.zeros_like(units), U, -U, V, -V], axis=1)  # (n, 5, 3)
        directions = (units[:, None, :] + _JITTER_RAD * offsets).reshape(-1, 3)
        origins = np.repeat(starts - self.center, 5, axis=0)
        tri, ray = self._embree.intersects_id(origins, directions, multiple_hits=True)
        owner = np.asarray(ray, dtype=np.int64) // 5
        tri = np.asarray(tri, dtype=np.int64)
        order = np.argsort(owner, kind="stable")
        splits = np.searchsorted(owner[order], np.arange(1, len(starts)))
        return [np.unique(ids) for ids in np.split(tri[order], splits)]

    def _exact(self, o: FloatArray, d: FloatArray, ids: NDArray[np.int64]) -> tuple[int, float]:
        best_i, best_lam = -1, math.inf
        for start in range(0, len(ids), _CHUNK):
            chunk = ids[start : start + _CHUNK]
            tri = self._tri[chunk]
            lam = _moller_trumbore(o, d, tri[:, 0], tri[:, 1], tri[:, 2])
            if np.all(np.isnan(lam)):
                continue
            k = int(np.nanargmin(lam))
            if lam[k] < best_lam:
                best_i, best_lam = int(chunk[k]), float(lam[k])
        return best_i, best_lam

    def _nearest(
        self, o: FloatArray, d: FloatArray, ids: NDArray[np.int64] | None
    ) -> tuple[int, float]:
        """Nearest exact hit among candidates ``ids`` (None: Embree did not run)."""
        best_i, best_lam = -1, math.inf
        if ids is not None:
            best_i, best_lam = self._exact(o, d, ids)
        if best_i < 0:
            # No Embree, or its single-precision traversal missed a grazing hit: every
            # triangle in float64 (also the answer's guarantee of "no hit").
            best_i, best_lam = self._exact(o, d, np.arange(self.n_faces))
        return best_i, best_lam

    def intersect(self, origin: ArrayLike, direction: ArrayLike) -> RayHit | None:
        o, d = _ray(origin, direction)
        ids = self._embree_candidates(o[None, :], d[None, :])[0] if HAVE_EMBREE else None
        best_i, best_lam = self._nearest(o, d, ids)
        if best_i < 0:
            return None
        v0, v1, v2 = self._tri[best_i]
        n = np.cross(v1 - v0, v2 - v0)
        n = n / np.linalg.norm(n)
        return RayHit(o + best_lam * d, best_lam, _facing(n, d), "mesh", {"triangle": best_i})

    def first_hit_distances(self, origins: ArrayLike, directions: ArrayLike) -> FloatArray:
        """Distances (n,) metres along each ray to its nearest hit in front of its origin,
        ``inf`` where it meets nothing; ``origins`` and ``directions`` (n, 3), directions
        normalised here. The same answer as :meth:`intersect` ray by ray (float64 hits on
        Embree's candidates), with one Embree traversal for all rays."""
        starts = np.asarray(origins, dtype=np.float64)
        units = np.asarray(directions, dtype=np.float64)
        if starts.ndim != 2 or starts.shape[1] != 3 or starts.shape != units.shape:
            raise GeometryError("origins and directions must both be (n, 3)", field="origin")
        if not (np.all(np.isfinite(starts)) and np.all(np.isfinite(units))):
            raise GeometryError("rays must be finite", field="origin")
        norms = np.linalg.norm(units, axis=1)
        if np.any(norms < _PARALLEL_EPS):
            raise GeometryError("ray direction must not be zero", field="direction")
        units = units / norms[:, None]
        out = np.full(len(starts), math.inf)
        if len(starts) == 0:
            return out
        candidates: list[Any] = (
            self._embree_candidates(starts, units) if HAVE_EMBREE else [None] * len(starts)
        )
        for i, ids in enumerate(candidates):
            best_i, best_lam = self._nearest(starts[i], units[i], ids)
            if best_i >= 0:
                out[i] = best_lam
        return out


def occluded_from(
    eye_world: ArrayLike,
    points_world: ArrayLike,
    mesh: TriangleMesh,
    *,
    abs_tol: float = OCCLUSION_ABS_TOL,
    rel_tol: float = OCCLUSION_REL_TOL,
) -> NDArray[np.bool_]:
    """Which points (n, 3) WCS metres a viewer at ``eye_world`` (3,) cannot see: the ray from
    the eye towards a point meets ``mesh`` nearer than the point by more than
    ``max(abs_tol, rel_tol × distance)`` (n,) bool. A point on a surface is not hidden by that
    surface; a point at the eye itself is not hidden."""
    eye = _vector(eye_world, "eye", "eye")
    P = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    if not np.all(np.isfinite(P)):
        raise GeometryError("points must be finite, shape (n, 3)", field="points")
    D = P - eye
    dist = np.linalg.norm(D, axis=1)
    away = dist > MIN_DISTANCE
    hidden = np.zeros(len(P), dtype=bool)
    if np.any(away):
        first = mesh.first_hit_distances(np.repeat(eye[None, :], away.sum(), 0), D[away])
        d = dist[away]
        hidden[away] = first < d - np.maximum(abs_tol, rel_tol * d)
    return hidden


__all__ = [
    "HAVE_EMBREE",
    "MIN_DISTANCE",
    "OCCLUSION_ABS_TOL",
    "OCCLUSION_REL_TOL",
    "RayHit",
    "TriangleMesh",
    "intersect_cylinder",
    "intersect_plane",
    "occluded_from",
    "pixel_ray",
]
