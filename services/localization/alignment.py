"""Device frame → model frame (paper 002 §4.2, done there by hand in CloudCompare: point-pair
registration, then ICP; RMSE 0.024 m).

`coarse_from_pairs` fits `model = s·R·device + t` to ≥ 3 picked point pairs (Umeyama 1991,
closed form; `with_scale=False` gives the rigid fit). `icp` refines it on the device's point
cloud against the model's (point-to-point, nearest neighbours by scipy's cKDTree, trimmed to
the closest fraction so parts of the scan the model lacks do not pull). The result is a 4×4
`model_from_device` that maps tracked device poses to initial poses for localisation:
`cam_from_model = cam_from_device · device_from_model`.
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np

from services.errors import InvalidInput


@dataclass(frozen=True)
class Similarity:
    """model = scale · R · device + t."""

    R: np.ndarray  # (3, 3) proper rotation
    t: np.ndarray  # (3,) metres (model frame)
    scale: float

    def matrix(self) -> np.ndarray:
        """4×4 model_from_device."""
        M = np.eye(4)
        M[:3, :3] = self.scale * self.R
        M[:3, 3] = self.t
        return M

    def apply(self, points_device: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(points_device, float) @ self.R.T + self.t

    def cam_from_model(
        self, R_cam_from_device: np.ndarray, t_cam_from_device: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """A tracked pose (device frame) as a pose in the model frame. With a scale ≠ 1 the
        camera's metric translation is rescaled so the centre lands at the mapped centre."""
        Rd = np.asarray(R_cam_from_device, float)
        td = np.asarray(t_cam_from_device, float).reshape(3)
        C_device = -Rd.T @ td
        C_model = self.apply(C_device[None])[0]
        R = Rd @ self.R.T
        return R, -R @ C_model


def _points(value: object, field: str, minimum: int) -> np.ndarray:
    try:
        P = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInput(f"{field} must be numbers", field=field) from exc
    if P.ndim != 2 or P.shape[1] != 3 or not np.all(np.isfinite(P)):
        raise InvalidInput(f"{field} must be finite points of shape (n, 3)", field=field)
    if len(P) < minimum:
        raise InvalidInput(f"{field} needs at least {minimum} points", field=field)
    return P


def umeyama(src: np.ndarray, dst: np.ndarray, *, with_scale: bool = True) -> Similarity:
    """Least-squares similarity dst ≈ s·R·src + t (Umeyama 1991, eqs. 38–42)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    A, B = src - mu_s, dst - mu_d
    var_s = float((A * A).sum() / len(src))
    U, D, Vt = np.linalg.svd(B.T @ A / len(src))
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    scale = float(np.trace(np.diag(D) @ S) / var_s) if with_scale else 1.0
    return Similarity(R, mu_d - scale * R @ mu_s, scale)


def coarse_from_pairs(
    device: object, model: object, *, with_scale: bool = True
) -> tuple[Similarity, float]:
    """(fit, RMSE in metres) from picked pairs; 422 for < 3 pairs or collinear picks."""
    D = _points(device, "pairs", 3)
    M = _points(model, "pairs", 3)
    if len(D) != len(M):
        raise InvalidInput("pairs need as many device as model points", field="pairs")
    s = np.linalg.svd(D - D.mean(0), compute_uv=False)
    if s[0] <= 1e-9 or s[1] <= 1e-6 * s[0]:
        raise InvalidInput("the picked device points are collinear or coincide", field="pairs")
    fit = umeyama(D, M, with_scale=with_scale)
    return fit, rms(fit.apply(D) - M)


def rms(residuals: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(np.asarray(residuals) ** 2, axis=1))))


@dataclass(frozen=True)
class IcpResult:
    fit: Similarity
    rmse_m: float  # over the kept (trimmed) correspondences
    iterations: int
    inlier_fraction: float


def icp(
    device_cloud: np.ndarray,
    model_cloud: np.ndarray,
    init: Similarity,
    *,
    with_scale: bool = True,
    max_iterations: int = 50,
    trim: float = 0.9,
    tolerance: float = 1e-7,
) -> IcpResult:
    """Point-to-point ICP from `init`: each iteration pairs every (transformed) device point
    with its nearest model point, keeps the closest `trim` fraction and refits (Umeyama)."""
    from scipy.spatial import cKDTree

    Dv = _points(device_cloud, "device_cloud", 10)
    Mc = _points(model_cloud, "model_cloud", 10)
    tree = cKDTree(Mc)
    fit, prev, iterations = init, np.inf, 0
    for iterations in range(1, max_iterations + 1):  # noqa: B007  (reported after the loop)
        moved = fit.apply(Dv)
        dist, nn = tree.query(moved)
        cut = np.quantile(dist, trim)
        keep = dist <= cut
        fit = umeyama(Dv[keep], Mc[nn[keep]], with_scale=with_scale)
        err = float(np.sqrt(np.mean(dist[keep] ** 2)))
        if abs(prev - err) < tolerance:
            break
        prev = err
    dist, nn = tree.query(fit.apply(Dv))
    keep = dist <= np.quantile(dist, trim)
    return IcpResult(fit, float(np.sqrt(np.mean(dist[keep] ** 2))), iterations, float(keep.mean()))


def load_cloud(data: bytes, field: str) -> np.ndarray:
    """Points (n, 3) from a .npy array (float, shape (n, 3) or (n, ≥3)) or a PLY file's
    vertex x, y, z; 422 naming the field otherwise."""
    if data[:3] == b"ply":
        try:
            from plyfile import PlyData

            v = PlyData.read(io.BytesIO(data))["vertex"]
            P = np.stack([np.asarray(v[k], float) for k in ("x", "y", "z")], 1)
        except Exception as exc:  # noqa: BLE001  (plyfile raises many kinds)
            raise InvalidInput(f"{field} is not a readable PLY point cloud", field=field) from exc
    else:
        try:
            P = np.load(io.BytesIO(data), allow_pickle=False)
        except Exception as exc:  # noqa: BLE001
            raise InvalidInput(
                f"{field} is neither a .npy array nor a PLY file", field=field
            ) from exc
        if not isinstance(P, np.ndarray) or P.ndim != 2 or P.shape[1] < 3:
            raise InvalidInput(f"{field} must be an (n, 3) array", field=field)
        if P.dtype.kind != "f":
            raise InvalidInput(f"{field} must hold floats, not {P.dtype}", field=field)
        P = P[:, :3].astype(np.float64)
    return _points(P, field, 10)
