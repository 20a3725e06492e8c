"""Equirectangular 360° panoramas of a rig capture (paper 000 §"Processing", issue 16 §2).

Paper 000 stitches each TunnelCAM station into a photo-sphere "naively": panorama stitchers
assume every camera rotates about one focal point, which the rig (seven cameras on a ring) does
not, so near walls ghost at the seams. Here every output pixel is a ray from the station (the
rig centre ``C``); the ray is cast onto the fitted tunnel surface (the cylinder fit, or its
piecewise axis; a sphere of radius ``r`` around ``C`` where the site has no fit), and the
surface point ``X`` is projected into every camera that sees it (pinhole, OpenCV axes:
``x = K·(R_cam_from_world·X + t)``). Parallax is therefore handled exactly where the surface is
right, and the panorama pixel's ray lands on the world point it shows.

Colour: each camera's exposure differs (the rig's off-axis cameras bracket longer, paper 000
§"Lighting"), so a gain per camera and channel is found by least squares over the overlaps
(Brown & Lowe 2007, "Automatic panoramic image stitching", §6, eq. 29:
``e = Σᵢⱼ Nᵢⱼ((gᵢĪᵢⱼ − gⱼĪⱼᵢ)²/σ_N² + (1 − gᵢ)²/σ_g²)``, :func:`estimate_gains`). Wide
lenses also darken towards their corners, and neighbouring cameras see an overlap at
different distances from their centres, so by default the gains are found together with one
vignetting ``V(ρ) = exp(c₁ρ² + c₂ρ⁴)`` shared by the rig's identical lenses, in the log
domain (Goldman & Chen 2005, :func:`estimate_photometry`). The seams are feathered with the
weight ``w(x)·w(y)`` that falls linearly from 1 at an image's centre to 0 at its border
(Brown & Lowe §7); the output is ``Σ wᵢ·gᵢ·Iᵢ/V(ρᵢ) / Σ wᵢ``. Multi-band blending is not
used: with the overlaps registered through the surface and the photometry compensated, the
cameras disagree in their overlaps at the level of the sensor noise (bench/panorama.py), so
there is no low-frequency step left for it to spread.

The paper's naive stitch (``method="naive"``) is kept as the reference: every ray meets a
sphere of radius ``sphere_radius_m`` about ``C``, each pixel takes the single camera whose
optical axis is nearest the ray, no gains.

Frame of the panorama (the Unity skybox convention for the default axis mapping, DESIGN §4):
pixel ``(u, v)`` (origin at the top-left pixel's corner, x right, y down, pixel centres at
``+0.5``) of a ``W × H`` image looks along the world (WCS, z up) direction with longitude
``λ = π·(1 − 2u/W)`` measured from +x towards +y and polar angle ``θ = π·v/H`` from +z:
``d = (sin θ cos λ, sin θ sin λ, cos θ)``. The panorama is world-aligned (north stays put from
station to station), not rig-aligned. With Unity = (x, z, y) this is exactly Unity's
``Skybox/Panoramic`` lookup ``u = ½ − atan2(z, x)/2π``, ``v = acos(y)/π`` from the top.

Everything is vectorised and computed in bands of rows (``tile_rows``), so an 8192 × 4096
output holds one band's maps at a time. Coordinates are taken relative to ``C`` in float64
before anything goes to float32 (survey coordinates of 10⁶ m keep millimetres).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from services.geometry.errors import GeometryError

FloatArray = NDArray[np.float64]


def _dot3(v: NDArray, a: ArrayLike) -> NDArray:
    """v (..., 3) · a (3,) as element-wise products: a matrix product of a tall array calls
    BLAS, whose threads, oversubscribed on a shared machine, make it 10-100× slower."""
    a0, a1, a2 = (float(c) for c in np.asarray(a).reshape(3))
    return v[..., 0] * a0 + v[..., 1] * a1 + v[..., 2] * a2


METHODS = ("feather", "naive")
DEFAULT_WIDTH = 8192
DEFAULT_SPHERE_RADIUS_M = 10.0
# A ray that meets no wall (along the tunnel axis, or out of a finite piece) is sampled at
# this distance: far enough that the rig's 0.25 m baseline makes < 0.3° of parallax.
FAR_DISTANCE_M = 50.0
# Brown & Lowe's σ_N (intensity noise, 0..255) and σ_g (prior spread of the gains). They
# use σ_g = 0.1; that prior pulls a bracketed camera's gain halfway back to 1 (on the synthetic
# rig, ±12 % exposures were only half compensated), so ours is looser: the prior then only
# fixes the overall scale.
SIGMA_N = 10.0
SIGMA_G = 1.0
# Samples near black or saturated say nothing about gain.
_DARK, _BRIGHT = 8.0, 247.0
_MIN_OVERLAP_SAMPLES = 20
_MAX_SIDE = 16384


# --------------------------------------------------------------------------- inputs


@dataclass(frozen=True, eq=False)
class PanoCamera:
    """One registered camera: ``K`` (3, 3) px, ``R_cam_from_world`` (3, 3),
    ``t_cam_from_world`` (3,) metres, image ``width × height`` px."""

    K: FloatArray
    R_cam_from_world: FloatArray
    t_cam_from_world: FloatArray
    width: int
    height: int

    @property
    def center(self) -> FloatArray:
        return -self.R_cam_from_world.T @ self.t_cam_from_world


@dataclass(frozen=True)
class CylinderPiece:
    """A piece of the fitted tunnel: axis through ``axis_point`` along unit ``axis_direction``,
    ``radius`` metres; chainage ``s = (X − axis_point)·û`` bounded by ``s_min``/``s_max``
    (``None``: open), ``chainage_start_m`` added to report the tunnel's chainage."""

    axis_point: tuple[float, float, float]
    axis_direction: tuple[float, float, float]
    radius: float
    s_min: float | None = None
    s_max: float | None = None
    chainage_start_m: float = 0.0


@dataclass(frozen=True)
class Surface:
    """What the rays are cast on: the tunnel's pieces, or (none) a sphere about the station."""

    pieces: tuple[CylinderPiece, ...] = ()
    sphere_radius_m: float = DEFAULT_SPHERE_RADIUS_M

    @property
    def kind(self) -> str:
        return "cylinder" if self.pieces else "sphere"


def sphere_surface(radius_m: float = DEFAULT_SPHERE_RADIUS_M) -> Surface:
    if not (math.isfinite(radius_m) and radius_m > 0):
        raise GeometryError("the sphere radius must be a positive number", field="sphere_radius_m")
    return Surface((), float(radius_m))


def cylinder_surface(
    axis_point: ArrayLike, axis_direction: ArrayLike, radius: float, **kw: float | None
) -> Surface:
    return Surface((_piece(axis_point, axis_direction, radius, **kw),))


def _piece(
    axis_point: ArrayLike,
    axis_direction: ArrayLike,
    radius: float,
    s_min: float | None = None,
    s_max: float | None = None,
    chainage_start_m: float = 0.0,
) -> CylinderPiece:
    a = np.asarray(axis_point, dtype=np.float64).reshape(-1)
    u = np.asarray(axis_direction, dtype=np.float64).reshape(-1)
    finite = np.all(np.isfinite(a)) and np.all(np.isfinite(u))
    if a.shape != (3,) or u.shape != (3,) or not finite:
        raise GeometryError("a cylinder needs a finite axis point and direction", field="surface")
    n = float(np.linalg.norm(u))
    if n < 1e-12:
        raise GeometryError("the cylinder axis direction must not be zero", field="surface")
    if not (math.isfinite(radius) and radius > 0):
        raise GeometryError("the cylinder radius must be positive", field="surface")
    u = u / n
    return CylinderPiece(
        (float(a[0]), float(a[1]), float(a[2])),
        (float(u[0]), float(u[1]), float(u[2])),
        float(radius),
        s_min,
        s_max,
        float(chainage_start_m),
    )


def piecewise_surface(pieces: Sequence[dict], *, seam_fraction: float = 0.02) -> Surface:
    """The chained segments of a piecewise fit (``axis_point``, ``axis_direction``,
    ``radius``, ``chainage_start_m``, ``chainage_end_m`` each), overlapping by
    ``seam_fraction`` of their length, the outer ends open (as the annotation service)."""
    out = []
    last = len(pieces) - 1
    for i, seg in enumerate(pieces):
        length = float(seg["chainage_end_m"]) - float(seg["chainage_start_m"])
        seam = seam_fraction * length
        out.append(
            _piece(
                seg["axis_point"],
                seg["axis_direction"],
                float(seg["radius"]),
                None if i == 0 else -seam,
                None if i == last else length + seam,
                float(seg["chainage_start_m"]),
            )
        )
    if not out:
        raise GeometryError("a piecewise surface needs at least one segment", field="surface")
    return Surface(tuple(out))


# --------------------------------------------------------------------------- the frame


def check_size(width: int, height: int) -> tuple[int, int]:
    """An equirectangular size: width = 2·height, 16 ≤ width ≤ 16384."""
    if not (isinstance(width, int) and isinstance(height, int)):
        raise GeometryError("panorama width and height must be integers", field="width")
    if width != 2 * height:
        raise GeometryError("an equirectangular panorama is twice as wide as high", field="width")
    if not 16 <= width <= _MAX_SIDE:
        raise GeometryError(f"panorama width must be within 16..{_MAX_SIDE}", field="width")
    return width, height


def directions_from_pixels(u: ArrayLike, v: ArrayLike, width: int, height: int) -> FloatArray:
    """World unit directions (n, 3) of panorama pixel positions ``u, v`` (n,) px."""
    uu = np.asarray(u, dtype=np.float64)
    vv = np.asarray(v, dtype=np.float64)
    lon = math.pi * (1.0 - 2.0 * uu / width)
    theta = math.pi * vv / height
    st = np.sin(theta)
    return np.stack([st * np.cos(lon), st * np.sin(lon), np.cos(theta)], axis=-1)


def pixels_from_directions(d: ArrayLike, width: int, height: int) -> tuple[FloatArray, FloatArray]:
    """Panorama pixel positions ``(u, v)`` of world directions (n, 3) (need not be unit)."""
    d = np.asarray(d, dtype=np.float64)
    n = np.linalg.norm(d, axis=-1)
    if np.any(~np.isfinite(n)) or np.any(n <= 0):
        raise GeometryError("directions must be finite and non-zero", field="direction")
    lon = np.arctan2(d[..., 1], d[..., 0])
    theta = np.arccos(np.clip(d[..., 2] / n, -1.0, 1.0))
    u = np.mod(0.5 - lon / (2.0 * math.pi), 1.0) * width
    return u, theta / math.pi * height


def _band_directions(width: int, height: int, row0: int, row1: int) -> NDArray[np.float32]:
    """Directions (rows, width, 3) of pixel centres of rows row0..row1−1."""
    u = np.arange(width, dtype=np.float64) + 0.5
    v = np.arange(row0, row1, dtype=np.float64) + 0.5
    lon = math.pi * (1.0 - 2.0 * u / width)
    theta = math.pi * v / height
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    d = np.empty((row1 - row0, width, 3), dtype=np.float32)
    d[..., 0] = st * np.cos(lon)[None, :]
    d[..., 1] = st * np.sin(lon)[None, :]
    d[..., 2] = np.broadcast_to(ct, (row1 - row0, width))
    return d


# --------------------------------------------------------------------------- casting


def cast_distances(center: ArrayLike, d: NDArray, surface: Surface) -> NDArray:
    """Distance λ along unit rays ``center + λ·d`` (d (..., 3)) to the surface: the nearest
    hit in front on any tunnel piece (``FAR_DISTANCE_M`` where none is hit), or the sphere's
    radius. Same dtype as ``d``."""
    shape = d.shape[:-1]
    if not surface.pieces:
        return np.full(shape, surface.sphere_radius_m, dtype=d.dtype)
    C = np.asarray(center, dtype=np.float64)
    best = np.full(shape, np.inf, dtype=np.float64)
    for p in surface.pieces:
        a = np.asarray(p.axis_point)
        uax = np.asarray(p.axis_direction)
        w = C - a  # float64: the station relative to the axis point (small)
        w_s = float(w @ uax)
        w_perp = w - w_s * uax
        d_s = _dot3(d, uax)
        d_perp = d - d_s[..., None] * uax.astype(d.dtype)
        A = np.einsum("...k,...k->...", d_perp, d_perp).astype(np.float64)
        B = 2.0 * _dot3(d_perp, w_perp).astype(np.float64)
        Cc = float(w_perp @ w_perp) - p.radius**2
        disc = B * B - 4.0 * A * Cc
        ok = (A > 1e-12) & (disc >= 0)
        sq = np.sqrt(np.where(ok, disc, 0.0))
        Asafe = np.where(ok, A, 1.0)
        near = (-B - sq) / (2.0 * Asafe)
        far = (-B + sq) / (2.0 * Asafe)
        for lam in (near, far):
            s = w_s + lam * d_s
            good = ok & (lam > 1e-6)
            if p.s_min is not None:
                good &= s >= p.s_min
            if p.s_max is not None:
                good &= s <= p.s_max
            best = np.where(good & (lam < best), lam, best)
    best[~np.isfinite(best)] = FAR_DISTANCE_M
    return best.astype(d.dtype)


def surface_points(
    center: ArrayLike, u: ArrayLike, v: ArrayLike, width: int, height: int, surface: Surface
) -> FloatArray:
    """World points (n, 3) that panorama pixels ``(u, v)`` show (float64)."""
    d = directions_from_pixels(u, v, width, height)
    lam = cast_distances(center, d, surface)
    return np.asarray(center, dtype=np.float64) + lam[..., None] * d


# --------------------------------------------------------------------------- sampling


def _project(cam: PanoCamera, center: FloatArray, rel: NDArray[np.float32]):
    """Pixel maps (x, y) and depth of points ``center + rel`` (..., 3) in one camera."""
    R = cam.R_cam_from_world.astype(np.float32)
    t0 = (cam.R_cam_from_world @ center + cam.t_cam_from_world).astype(np.float32)
    xc0 = _dot3(rel, R[0]) + t0[0]
    xc1 = _dot3(rel, R[1]) + t0[1]
    z = _dot3(rel, R[2]) + t0[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        zi = np.where(z > 1e-6, 1.0 / z, 0.0).astype(np.float32)
    K = cam.K
    x = (K[0, 0] * xc0 + K[0, 1] * xc1) * zi + K[0, 2]
    y = K[1, 1] * xc1 * zi + K[1, 2]
    inside = (z > 1e-6) & (x >= 0) & (x <= cam.width) & (y >= 0) & (y <= cam.height)
    return x.astype(np.float32), y.astype(np.float32), inside


def _feather(cam: PanoCamera, x: NDArray, y: NDArray, inside: NDArray) -> NDArray[np.float32]:
    """Brown & Lowe's w(x)·w(y): 1 at the image centre, 0 at its border."""
    wx = 1.0 - np.abs(2.0 * x / cam.width - 1.0)
    wy = 1.0 - np.abs(2.0 * y / cam.height - 1.0)
    return np.where(inside, np.clip(wx, 0, 1) * np.clip(wy, 0, 1), 0.0).astype(np.float32)


def _sample(image: NDArray, x: NDArray, y: NDArray) -> NDArray[np.float32]:
    """Bilinear samples (..., 3) float32 of a BGR image at pixel positions (corner origin)."""
    shape = x.shape
    mx, my = x.reshape(-1) - 0.5, y.reshape(-1) - 0.5
    n = mx.size
    cols = 4096  # cv2.remap wants maps under 32767 on a side
    rows = -(-n // cols)
    pad = rows * cols - n
    mx = np.pad(mx, (0, pad)).reshape(rows, cols).astype(np.float32)
    my = np.pad(my, (0, pad)).reshape(rows, cols).astype(np.float32)
    out = cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1, image.shape[2])[:n].reshape(*shape, image.shape[2]).astype(np.float32)


def _optical_axes(cams: Sequence[PanoCamera]) -> NDArray[np.float32]:
    return np.array([c.R_cam_from_world[2] for c in cams], dtype=np.float32)


# --------------------------------------------------------------------------- gains


def estimate_gains(
    images: Sequence[NDArray],
    cams: Sequence[PanoCamera],
    center: ArrayLike,
    surface: Surface,
    *,
    grid_width: int = 512,
) -> FloatArray:
    """Per camera and channel gains (n, 3) by Brown & Lowe's least squares (eq. 29) over the
    overlaps, sampled on a ``grid_width × grid_width/2`` panorama grid."""
    C = np.asarray(center, dtype=np.float64)
    n = len(cams)
    gh = grid_width // 2
    d = _band_directions(grid_width, gh, 0, gh).reshape(-1, 3)
    lam = cast_distances(C, d, surface)
    rel = d * lam[:, None]
    samples, seen = [], []
    for img, cam in zip(images, cams, strict=True):
        x, y, inside = _project(cam, C, rel)
        s = _sample(img, x, y)
        ok = inside & np.all((s > _DARK) & (s < _BRIGHT), axis=1)
        samples.append(s)
        seen.append(ok)
    gains = np.ones((n, 3))
    for ch in range(3):
        A = np.zeros((n, n))
        b = np.zeros(n)
        for i in range(n):
            for j in range(n):
                if i == j:
                    continue
                m = seen[i] & seen[j]
                N = int(m.sum())
                if N < _MIN_OVERLAP_SAMPLES:
                    continue
                Ii = float(samples[i][m, ch].mean())
                Ij = float(samples[j][m, ch].mean())
                # ∂e/∂gᵢ of eq. 29 (the pair (i, j) and its mirror (j, i) both count)
                A[i, i] += N * (2 * Ii * Ii / SIGMA_N**2 + 1.0 / SIGMA_G**2)
                A[i, j] -= N * 2 * Ii * Ij / SIGMA_N**2
                b[i] += N / SIGMA_G**2
        for i in range(n):
            if A[i, i] == 0:  # a camera overlapping nobody keeps gain 1
                A[i, i], b[i] = 1.0, 1.0
        gains[:, ch] = np.linalg.solve(A, b)
    if not np.all(np.isfinite(gains)) or np.any(gains <= 0):
        raise GeometryError("exposure compensation found no positive gains", field="images")
    return gains


def _rho2(cam: PanoCamera, x: NDArray, y: NDArray) -> NDArray[np.float32]:
    """Squared distance from the principal point over the half-diagonal (0 centre, 1 corner)."""
    K = cam.K
    half = (cam.width / 2.0) ** 2 + (cam.height / 2.0) ** 2
    r2 = ((x - K[0, 2]) ** 2 + (y - K[1, 2]) ** 2) / half
    return np.clip(r2, 0.0, 2.0).astype(np.float32)  # outside the image: irrelevant, finite


def vignetting_factor(rho2: NDArray, coeffs: ArrayLike) -> NDArray[np.float32]:
    """The lens fall-off V = exp(c₁ρ² + c₂ρ⁴) (1 at the principal point)."""
    c1, c2 = (float(c) for c in coeffs)
    return np.exp(c1 * rho2 + c2 * rho2 * rho2).astype(np.float32)


@dataclass(frozen=True)
class Photometry:
    """Per camera and channel gains (n, 3) and the rig's common vignetting ``(c₁, c₂)``."""

    gains: FloatArray
    vignetting: tuple[float, float] = (0.0, 0.0)


def estimate_photometry(
    images: Sequence[NDArray],
    cams: Sequence[PanoCamera],
    center: ArrayLike,
    surface: Surface,
    *,
    grid_width: int = 512,
) -> Photometry:
    """Gains and a vignetting shared by the rig's identical lenses, jointly, in the log domain
    (Goldman & Chen 2005, "Vignette and exposure calibration and compensation", eq. 3 with
    one response: ``log Iᵢ = log Lₓ − log gᵢ + log V(ρᵢ)``): two cameras seeing one point
    differ by ``log gⱼ − log gᵢ + c₁(ρᵢ² − ρⱼ²) + c₂(ρᵢ⁴ − ρⱼ⁴)``. Where neighbours overlap
    at different distances from their centres, the fall-off is observable; a mean log gain of
    0 per channel fixes the scale. Linear least squares over every pair's overlap samples."""
    C = np.asarray(center, dtype=np.float64)
    n = len(cams)
    gh = grid_width // 2
    d = _band_directions(grid_width, gh, 0, gh).reshape(-1, 3)
    rel = d * cast_distances(C, d, surface)[:, None]
    logs, rhos, seen = [], [], []
    for img, cam in zip(images, cams, strict=True):
        x, y, inside = _project(cam, C, rel)
        smp = _sample(img, x, y)
        ok = inside & np.all((smp > _DARK) & (smp < _BRIGHT), axis=1)
        logs.append(np.log(np.maximum(smp, 1.0)))
        rhos.append(_rho2(cam, x, y))
        seen.append(ok)
    # The normal equations summed pair by pair (no design matrix: its rows have three or four
    # non-zeros, and a tall matrix product is slow where BLAS threads are oversubscribed).
    nu = 3 * n + 2  # log-gains (camera-major, BGR), c1, c2
    AtA = np.zeros((nu, nu))
    Atb = np.zeros(nu)
    c1, c2 = nu - 2, nu - 1
    n_rows = 0
    for i in range(n):
        for j in range(i + 1, n):
            m = seen[i] & seen[j]
            cnt = int(m.sum())
            if cnt < _MIN_OVERLAP_SAMPLES:
                continue
            ri, rj = rhos[i][m].astype(np.float64), rhos[j][m].astype(np.float64)
            d2, d4 = ri - rj, ri * ri - rj * rj
            s2, s4 = float(d2.sum()), float(d4.sum())
            s22, s24, s44 = float((d2 * d2).sum()), float((d2 * d4).sum()), float((d4 * d4).sum())
            for ch in range(3):
                # a row: log Iᵢ − log Iⱼ = −log gᵢ + log gⱼ + c₁·d2 + c₂·d4
                b = (logs[i][m, ch] - logs[j][m, ch]).astype(np.float64)
                gi, gj = 3 * i + ch, 3 * j + ch
                AtA[gi, gi] += cnt
                AtA[gj, gj] += cnt
                AtA[gi, gj] -= cnt
                AtA[gj, gi] -= cnt
                for c, sc in ((c1, s2), (c2, s4)):
                    AtA[gi, c] -= sc
                    AtA[c, gi] -= sc
                    AtA[gj, c] += sc
                    AtA[c, gj] += sc
                AtA[c1, c1] += s22
                AtA[c2, c2] += s44
                AtA[c1, c2] += s24
                AtA[c2, c1] += s24
                sb = float(b.sum())
                Atb[gi] -= sb
                Atb[gj] += sb
                Atb[c1] += float((b * d2).sum())
                Atb[c2] += float((b * d4).sum())
                n_rows += cnt
    if n_rows == 0:
        return Photometry(np.ones((n, 3)))
    w2 = float(n_rows)  # the gauge rows weigh like all the data together
    for ch in range(3):
        idx = np.arange(ch, 3 * n, 3)
        AtA[np.ix_(idx, idx)] += w2
    AtA[c1, c1] += 1e-6 * w2  # a ridge: where no overlap tells the fall-off, none is assumed
    AtA[c2, c2] += 1e-6 * w2
    x = np.linalg.solve(AtA, Atb)
    gains = np.exp(x[: 3 * n].reshape(n, 3))
    if not np.all(np.isfinite(gains)) or not np.all(np.isfinite(x[-2:])):
        raise GeometryError("exposure compensation found no finite solution", field="images")
    return Photometry(gains, (float(x[-2]), float(x[-1])))


# --------------------------------------------------------------------------- stitching


@dataclass
class Panorama:
    """The stitched BGR uint8 image (H, W, 3), the gains used (n, 3), and per pixel the camera
    that contributes most (``labels`` int8, −1 where no camera sees it; only when asked)."""

    image: NDArray[np.uint8]
    gains: FloatArray
    vignetting: tuple[float, float]
    method: str
    surface: str
    coverage: float  # fraction of pixels seen by at least one camera
    labels: NDArray[np.int8] | None = None
    stats: dict = field(default_factory=dict)


def stitch(
    images: Sequence[NDArray],
    cams: Sequence[PanoCamera],
    center: ArrayLike,
    surface: Surface,
    *,
    width: int = DEFAULT_WIDTH,
    method: str = "feather",
    exposure_compensation: bool = True,
    vignetting: bool = True,
    tile_rows: int = 256,
    keep_labels: bool = False,
    progress: Callable[[float], None] | None = None,
) -> Panorama:
    """Stitch one station's photos (BGR uint8, one per camera, in ``cams`` order) into a
    ``width × width/2`` equirectangular panorama about ``center`` (the rig centre, WCS).
    ``method="feather"``: rays cast onto ``surface``, gains, feathered blend;
    ``method="naive"``: the paper's (sphere, nearest camera, no gains) — ``surface`` then only
    gives the sphere radius."""
    if method not in METHODS:
        raise GeometryError(f"method must be one of {', '.join(METHODS)}", field="method")
    width, height = check_size(width, width // 2)
    if len(images) != len(cams) or not cams:
        raise GeometryError("one image per camera is needed", field="images")
    for i, (img, cam) in enumerate(zip(images, cams, strict=True)):
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise GeometryError(f"image {i} must be BGR uint8", field="images")
        if img.shape[:2] != (cam.height, cam.width):
            raise GeometryError(
                f"image {i} is {img.shape[1]}×{img.shape[0]}, its camera {cam.width}×{cam.height}",
                field="images",
            )
    C = np.asarray(center, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(C)):
        raise GeometryError("the station centre must be finite", field="center")
    naive = method == "naive"
    cast_on = sphere_surface(surface.sphere_radius_m) if naive else surface
    photometry = Photometry(np.ones((len(cams), 3)))
    if not naive and exposure_compensation:
        grid = min(512, width)  # the overlaps sampled no finer than the output
        if vignetting:
            photometry = estimate_photometry(images, cams, C, cast_on, grid_width=grid)
        else:
            photometry = Photometry(estimate_gains(images, cams, C, cast_on, grid_width=grid))
    gains = photometry.gains
    vig = photometry.vignetting
    g32 = gains.astype(np.float32)
    axes = _optical_axes(cams)
    out = np.zeros((height, width, 3), dtype=np.uint8)
    labels = np.full((height, width), -1, dtype=np.int8) if keep_labels else None
    seen_total = 0
    for row0 in range(0, height, tile_rows):
        row1 = min(height, row0 + tile_rows)
        d = _band_directions(width, height, row0, row1)
        lam = cast_distances(C, d, cast_on)
        rel = d * lam[..., None]
        acc = np.zeros((row1 - row0, width, 3), dtype=np.float32)
        wsum = np.zeros((row1 - row0, width), dtype=np.float32)
        wbest = np.full((row1 - row0, width), -np.inf, dtype=np.float32)
        lab = np.full((row1 - row0, width), -1, dtype=np.int8)
        for i, (img, cam) in enumerate(zip(images, cams, strict=True)):
            x, y, inside = _project(cam, C, rel)
            if not inside.any():
                continue
            if naive:
                score = np.where(inside, _dot3(d, axes[i]), -np.inf).astype(np.float32)
                better = score > wbest
                if better.any():
                    s = _sample(img, x, y)
                    acc[better] = s[better]
                    wbest[better] = score[better]
                    lab[better] = i
                    wsum[better] = 1.0
                continue
            wgt = _feather(cam, x, y, inside)
            s = _sample(img, x, y)
            # the sample corrected by 1/V(ρ): the weight carries it (wsum does not)
            wgt_v = wgt / vignetting_factor(_rho2(cam, x, y), vig) if vig != (0.0, 0.0) else wgt
            acc += s * (g32[i] * wgt_v[..., None])
            wsum += wgt
            better = wgt > wbest
            wbest[better] = wgt[better]
            lab[better & (wgt > 0)] = i
        seen = wsum > 0
        seen_total += int(seen.sum())
        band = np.zeros_like(acc)
        band[seen] = acc[seen] / wsum[seen][:, None]
        out[row0:row1] = np.clip(np.rint(band), 0, 255).astype(np.uint8)
        if labels is not None:
            labels[row0:row1] = lab
        if progress is not None:
            progress(row1 / height)
    return Panorama(
        image=out,
        gains=gains,
        vignetting=vig,
        method=method,
        surface=cast_on.kind,
        coverage=seen_total / float(width * height),
        labels=labels,
    )


# --------------------------------------------------------------------------- sources, seams


@dataclass(frozen=True)
class PixelSource:
    """What a panorama pixel shows: the surface point (WCS), and the camera that contributes
    most to it with the pixel there (``camera`` −1 when none sees it)."""

    point: FloatArray  # (n, 3)
    camera: NDArray[np.int64]  # (n,)
    pixel: FloatArray  # (n, 2), NaN where camera is −1


def pixel_sources(
    cams: Sequence[PanoCamera],
    center: ArrayLike,
    surface: Surface,
    u: ArrayLike,
    v: ArrayLike,
    width: int,
) -> PixelSource:
    """The rays of panorama pixels ``(u, v)`` cast on ``surface`` and projected into the
    cameras: the point each shows, and the camera of the largest feathering weight."""
    height = width // 2
    C = np.asarray(center, dtype=np.float64)
    d = directions_from_pixels(u, v, width, height)
    lam = cast_distances(C, d, surface)
    X = C + lam[:, None] * d
    rel = (lam[:, None] * d).astype(np.float32)
    best = np.zeros(len(d), dtype=np.float32)
    cam_of = np.full(len(d), -1, dtype=np.int64)
    px = np.full((len(d), 2), np.nan)
    for i, cam in enumerate(cams):
        x, y, inside = _project(cam, C, rel)
        wgt = _feather(cam, x, y, inside)
        better = wgt > best
        best[better] = wgt[better]
        cam_of[better] = i
        # float64 reprojection of the exact point for the reported pixel
        xc = (X @ cam.R_cam_from_world.T + cam.t_cam_from_world)[better]
        p = xc @ cam.K.T
        px[better] = p[:, :2] / p[:, 2:3]
    return PixelSource(X, cam_of, px)


def seam_difference(
    image: NDArray[np.uint8], labels: NDArray[np.int8], *, band_rows: int = 256
) -> dict[str, float]:
    """Colour difference across seams: the mean absolute BGR difference (0..255, averaged over
    channels) of neighbouring pixels (right and down neighbours) whose contributing cameras
    differ (``seam``), beside the same for neighbours of one camera (``interior``, the texture's
    own variation) and their ratio. In bands of rows (an 8192-wide image in float would be
    400 MB)."""
    sums = {"seam": 0.0, "in": 0.0}
    counts = {"seam": 0, "in": 0}
    H = image.shape[0]
    for r0 in range(0, H, band_rows):
        r1 = min(H, r0 + band_rows + 1)  # one row more: the down neighbours of the last row
        img = image[r0:r1].astype(np.float32)
        lab = labels[r0:r1]
        pairs = [(img[:, :-1], img[:, 1:], lab[:, :-1], lab[:, 1:])]
        if r1 - r0 > 1:
            pairs.append((img[:-1], img[1:], lab[:-1], lab[1:]))
        for k, (a, b, la, lb) in enumerate(pairs):
            if k == 0 and r0 + band_rows < H:  # the extra row's right pairs: the next band's
                a, b, la, lb = a[:-1], b[:-1], la[:-1], lb[:-1]
            valid = (la >= 0) & (lb >= 0)
            dd = np.abs(a - b).mean(axis=-1)
            on_seam = valid & (la != lb)
            inside = valid & (la == lb)
            sums["seam"] += float(dd[on_seam].sum())
            counts["seam"] += int(on_seam.sum())
            sums["in"] += float(dd[inside].sum())
            counts["in"] += int(inside.sum())
    s = sums["seam"] / counts["seam"] if counts["seam"] else 0.0
    t = sums["in"] / counts["in"] if counts["in"] else 0.0
    return {
        "seam": s,
        "interior": t,
        "ratio": s / t if t > 0 else 0.0,
        "n_seam_pairs": counts["seam"],
    }


def overlap_disagreement(
    images: Sequence[NDArray],
    cams: Sequence[PanoCamera],
    center: ArrayLike,
    surface: Surface,
    gains: ArrayLike | None = None,
    *,
    vignetting: tuple[float, float] = (0.0, 0.0),
    width: int = 1024,
) -> dict[str, float]:
    """How much two cameras disagree where both see a panorama pixel: the mean absolute BGR
    difference (0..255) of their samples, each times its gain, over every pair's overlap on a
    ``width × width/2`` grid. This is the colour step a seam shows before any blending hides
    it: parallax (a wrong surface) and exposure differences raise it, while a blend's blur,
    which lowers neighbour differences, does not."""
    C = np.asarray(center, dtype=np.float64)
    g = np.ones((len(cams), 3)) if gains is None else np.asarray(gains, dtype=np.float64)
    h = width // 2
    d = _band_directions(width, h, 0, h).reshape(-1, 3)
    rel = d * cast_distances(C, d, surface)[:, None]
    samples, seen = [], []
    for img, cam, gi in zip(images, cams, g, strict=True):
        x, y, inside = _project(cam, C, rel)
        smp = _sample(img, x, y) * gi.astype(np.float32)
        if vignetting != (0.0, 0.0):
            smp /= vignetting_factor(_rho2(cam, x, y), vignetting)[:, None]
        samples.append(smp)
        seen.append(inside)
    total, count = 0.0, 0
    for i in range(len(cams)):
        for j in range(i + 1, len(cams)):
            m = seen[i] & seen[j]
            n = int(m.sum())
            if n:
                total += float(np.abs(samples[i][m] - samples[j][m]).mean(axis=1).sum())
                count += n
    return {"disagreement": total / count if count else 0.0, "n_overlap_pixels": count}


def resize_level(image: NDArray[np.uint8], width: int) -> NDArray[np.uint8]:
    """A smaller level of a panorama (area-averaged)."""
    if width >= image.shape[1]:
        return image
    return cv2.resize(image, (width, width // 2), interpolation=cv2.INTER_AREA)
