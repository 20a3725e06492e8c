"""Trajectories: a zipped sequence of frames localised in a background job (DESIGN §8, §12).

Upload format — a zip holding `manifest.json` and the files it names (paths inside the zip,
forward slashes, no `..`):

```
{"name": "walk 1",                      optional
 "K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],   default for every frame
 "pose_frame": "model" | "device",      default "model"; "device" needs an alignment
 "params": {"detector": "sift", ...},   optional, as POST /localize's params
 "frames": [{"name": "f000", "image": "f000.png", "render": "f000_render.png",
             "xyz": "f000.npy", "cam_from_world": {"R": 3×3, "t": [3]},
             "K": optional, "true_cam_from_world": optional {"R", "t"}}]}
```

The upload is validated whole before anything is stored (a bad zip, a missing manifest or
file, a zip-slip name, too many bytes → 422/413 naming the field), then kept under
`trajectories/<id>/upload.zip`; the job writes `frames.json`, `results.csv`, `rmse.png`
(paper 002 Fig. 10: RMSE before/after per frame, log scale) and `cdf.png` (Fig. 16) beside it.
"""

from __future__ import annotations

import csv
import io
import json
import posixpath
import zipfile
import zlib
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import IO, Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from models import DeviceAlignment, Job, Site, Trajectory, TrajectoryFrame
from services import jobs, safejson, uow
from services.catalog import get_row
from services.errors import InvalidInput, NotFound, PayloadTooLarge
from services.geometry.camera import camera_center, rotation_angle_deg
from services.localization import alignment as align
from services.localization import pipeline
from services.photos.ingest import remove_unless_referenced

MANIFEST = "manifest.json"
MAX_FRAMES = 5000
JOB_KIND = "localize.trajectory"
# What reading a member of a hostile zip can raise (zlib.error is not an OSError).
_ZIP_READ_ERRORS = (zipfile.BadZipFile, NotImplementedError, RuntimeError, OSError, EOFError,
                    zlib.error)  # fmt: skip
CSV_COLUMNS = (
    "index", "name", "status", "inliers", "matches", "rmse_before_px", "rmse_after_px",
    "rotation_error_deg", "translation_error_m", "rotation_error_before_deg",
    "translation_error_before_m", "elapsed_ms",
)  # fmt: skip


# ----------------------------------------------------------------------------- the upload


def _safe_name(name: str) -> bool:
    if not name or name.startswith("/") or "\\" in name or "\x00" in name:
        return False
    if len(name) > 2 and name[1] == ":":  # a drive letter
        return False
    norm = posixpath.normpath(name)
    return not (norm.startswith("../") or norm == ".." or norm.startswith("/"))


def read_manifest(
    data: bytes, *, max_bytes: int, max_uncompressed: int
) -> tuple[dict[str, Any], dict[str, zipfile.ZipInfo]]:
    """Validate a trajectory zip; returns (manifest, members by name)."""
    if len(data) > max_bytes:
        raise PayloadTooLarge(f"the zip is larger than {max_bytes} bytes", field="file")
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
        infos = zf.infolist()
    except (zipfile.BadZipFile, ValueError, OSError) as exc:
        raise InvalidInput("file is not a readable zip archive", field="file") from exc
    for info in infos:
        if not _safe_name(info.filename):
            raise InvalidInput(
                f"unsafe member name {info.filename!r} in the zip (absolute or '..')", field="file"
            )
    if sum(i.file_size for i in infos) > max_uncompressed:
        raise PayloadTooLarge(
            f"the zip unpacks to more than {max_uncompressed} bytes", field="file"
        )
    members = {posixpath.normpath(i.filename): i for i in infos if not i.is_dir()}
    if MANIFEST not in members:
        raise InvalidInput(f"the zip has no {MANIFEST} at its top level", field="file")
    try:
        raw = zf.read(members[MANIFEST])
    except (*_ZIP_READ_ERRORS, ValueError) as exc:
        raise InvalidInput(f"{MANIFEST} cannot be read from the zip", field=MANIFEST) from exc
    # bounded nesting, finite numbers: `"[" * 1000` is a 422, not a RecursionError
    manifest = safejson.loads(raw, field=MANIFEST)
    _check_manifest(manifest, members)
    return manifest, members


def _check_manifest(manifest: Any, members: dict[str, zipfile.ZipInfo]) -> None:
    if not isinstance(manifest, dict):
        raise InvalidInput("the manifest must be a JSON object", field="manifest")
    frames = manifest.get("frames")
    if not isinstance(frames, list) or not frames:
        raise InvalidInput("the manifest needs a non-empty 'frames' list", field="manifest.frames")
    if len(frames) > MAX_FRAMES:
        raise InvalidInput(f"at most {MAX_FRAMES} frames", field="manifest.frames")
    if manifest.get("pose_frame", "model") not in ("model", "device"):
        raise InvalidInput("pose_frame must be 'model' or 'device'", field="manifest.pose_frame")
    if manifest.get("params") is not None and not isinstance(manifest["params"], dict):
        raise InvalidInput("params must be an object", field="manifest.params")
    for i, fr in enumerate(frames):
        where = f"manifest.frames[{i}]"
        if not isinstance(fr, dict):
            raise InvalidInput("each frame must be an object", field=where)
        for key in ("image", "render", "xyz"):
            name = fr.get(key)
            if not isinstance(name, str) or not _safe_name(name):
                raise InvalidInput(f"{key} must name a file in the zip", field=f"{where}.{key}")
            if posixpath.normpath(name) not in members:
                raise InvalidInput(f"{name!r} is not in the zip", field=f"{where}.{key}")
        if fr.get("K", manifest.get("K")) is None:
            raise InvalidInput("K is missing (per frame or for all)", field=f"{where}.K")
        for key in ("cam_from_world", "true_cam_from_world"):
            pose = fr.get(key)
            if pose is None and key == "true_cam_from_world":
                continue
            if not isinstance(pose, dict) or "R" not in pose or "t" not in pose:
                raise InvalidInput(f"{key} must be {{R, t}}", field=f"{where}.{key}")
            pipeline.check_pose(pose["R"], pose["t"], prefix=f"{where}.{key}")


def check_frames(
    data: bytes,
    manifest: dict[str, Any],
    members: dict[str, zipfile.ZipInfo],
    *,
    max_pixels: int,
) -> None:
    """What the job would refuse frame by frame, refused at upload from the headers alone
    (nothing is decoded): too many pixels (413, /localize's LOCALIZE_MAX_PIXELS), a render
    of another size, K that does not fit the image, an .npy map of the wrong dtype or shape.
    Each error names the frame: `manifest.frames[3].image`."""
    zf = zipfile.ZipFile(io.BytesIO(data))

    @contextmanager
    def member(fr: dict[str, Any], key: str, field: str) -> Iterator[IO[bytes]]:
        try:
            with zf.open(members[posixpath.normpath(fr[key])]) as f:
                yield f
        except _ZIP_READ_ERRORS as exc:  # a corrupt or unsupported member, e.g. Deflate64
            raise InvalidInput(f"{fr[key]!r} cannot be read from the zip", field=field) from exc

    for i, fr in enumerate(manifest["frames"]):
        where = f"manifest.frames[{i}]"
        with member(fr, "image", f"{where}.image") as f:
            w, h = pipeline.check_image_pixels(f, f"{where}.image", max_pixels)
        with member(fr, "render", f"{where}.render") as f:
            size = pipeline.check_image_pixels(f, f"{where}.render", max_pixels)
        if size != (w, h):
            raise InvalidInput(
                f"the render is {size[0]}×{size[1]} but the image is {w}×{h}: they must be "
                "the same size",
                field=f"{where}.render",
            )
        own_k = fr.get("K") is not None
        pipeline.check_intrinsics(
            fr["K"] if own_k else manifest.get("K"), w, h, f"{where}.K" if own_k else "manifest.K"
        )
        with member(fr, "xyz", f"{where}.xyz") as f:
            pipeline.check_xyz_header(f, (h, w), f"{where}.xyz")


def create_trajectory(
    session: Session,
    storage: Any,
    queue: jobs.JobQueue,
    data: bytes,
    *,
    name: str | None,
    params: dict[str, Any],
    alignment_id: int | None,
    limits: dict[str, int],
    check_params: Callable[[Any, str], dict[str, Any]],
    created_by: str | None,
) -> Trajectory:
    """Validate the whole upload (`check_params(spec, field)` validates the manifest's
    `params` as POST /localize's options, raising InvalidInput naming the field), store the
    zip, record the trajectory and queue its job."""
    manifest, members = read_manifest(
        data, max_bytes=limits["max_bytes"], max_uncompressed=limits["max_uncompressed"]
    )
    manifest_params = check_params(manifest.get("params") or {}, "manifest.params")
    check_frames(data, manifest, members, max_pixels=limits["max_pixels"])
    if manifest.get("pose_frame", "model") == "device" and alignment_id is None:
        raise InvalidInput("device poses need an alignment_id", field="alignment_id")
    if alignment_id is not None and get_row(session, DeviceAlignment, alignment_id) is None:
        raise InvalidInput(f"device alignment {alignment_id} does not exist", field="alignment_id")
    merged = {**manifest_params, **params}
    traj = Trajectory(
        name=name or manifest.get("name"),
        alignment_id=alignment_id,
        storage_key="",
        n_frames=len(manifest["frames"]),
        params=merged,
        created_by=created_by,
    )
    session.add(traj)
    session.flush()
    key = traj.storage_key = f"trajectories/{traj.id}/upload.zip"
    storage.put(key, data)
    # A commit that fails (the database went away) must not leave the zip behind.
    uow.on_rollback(
        session, lambda: remove_unless_referenced(session, storage, key, Trajectory.storage_key)
    )
    job = jobs.submit(session, queue, JOB_KIND, {"trajectory_id": traj.id}, created_by=created_by)
    traj.job_id = job.id
    session.flush()
    return traj


def get_trajectory(session: Session, trajectory_id: int) -> Trajectory:
    traj = session.get(Trajectory, trajectory_id) if 0 < trajectory_id <= 2**31 - 1 else None
    if traj is None:
        raise NotFound(f"trajectory {trajectory_id} does not exist")
    return traj


def trajectory_dict(session: Session, traj: Trajectory) -> dict[str, Any]:
    job = session.get(Job, traj.job_id) if traj.job_id else None
    base = f"/api/v1/trajectories/{traj.id}"
    return {
        "id": traj.id,
        "name": traj.name,
        "status": job.status if job else "failed",
        "n_frames": traj.n_frames,
        "alignment_id": traj.alignment_id,
        "params": traj.params,
        "summary": traj.summary,
        "job": jobs.job_dict(job) if job else None,
        "created_at": traj.created_at,
        "created_by": traj.created_by,
        "links": {
            "self": base,
            "frames": f"{base}/frames",
            "csv": f"{base}.csv",
            "rmse_plot": f"{base}/plots/rmse.png",
            "cdf_plot": f"{base}/plots/cdf.png",
        },
    }


def list_frames(session: Session, trajectory_id: int) -> list[dict[str, Any]]:
    get_trajectory(session, trajectory_id)
    rows = session.scalars(
        select(TrajectoryFrame)
        .where(TrajectoryFrame.trajectory_id == trajectory_id)
        .order_by(TrajectoryFrame.index)
    )
    return [{"index": r.index, "name": r.name, **r.result} for r in rows]


def result_file(session: Session, storage: Any, trajectory_id: int, name: str) -> bytes:
    """`results.csv`, `rmse.png` or `cdf.png` once the job is done (404 before)."""
    traj = get_trajectory(session, trajectory_id)
    key = f"trajectories/{traj.id}/{name}"
    if traj.summary is None or not storage.exists(key):
        raise NotFound(f"trajectory {traj.id} has no {name} yet (its job has not finished)")
    return storage.get(key)


# ----------------------------------------------------------------------------- the job


def _prepare(session: Session, payload: dict[str, Any], ctx: jobs.JobContext) -> dict[str, Any]:
    """Read what the run needs (the trajectory, its alignment); writes nothing."""
    traj = get_trajectory(session, int(payload["trajectory_id"]))
    fit = None
    if traj.alignment_id is not None:
        a = session.get(DeviceAlignment, traj.alignment_id)
        if a is not None:
            M = np.asarray(a.model_from_device, float)
            fit = align.Similarity(M[:3, :3] / a.scale, M[:3, 3], a.scale)
    return {
        "trajectory_id": traj.id,
        "storage_key": traj.storage_key,
        "params": params_from(traj.params, ctx.config),
        "fit": fit,
    }


def _compute(inputs: dict[str, Any], ctx: jobs.JobContext) -> dict[str, Any]:
    """Localise every frame (progress per frame) and write the result files; no session."""
    import cv2

    data = ctx.storage.get(inputs["storage_key"])
    manifest, members = read_manifest(data, max_bytes=len(data) + 1, max_uncompressed=2**62)
    zf = zipfile.ZipFile(io.BytesIO(data))
    fit = inputs["fit"] if manifest.get("pose_frame", "model") == "device" else None
    cv2.setNumThreads(1)
    results = []
    n = len(manifest["frames"])
    ctx.report(0.0, f"frame 0/{n}")
    for i, fr in enumerate(manifest["frames"]):
        name = str(fr.get("name") or i)

        def read(key: str, fr: dict[str, Any] = fr) -> bytes:
            return zf.read(members[posixpath.normpath(fr[key])])

        out = _one_frame(read, fr, manifest, inputs["params"], fit, i)
        results.append({"index": i, "name": name, **out})
        # The last frame is reported at 0.99: 1.0 is the outcome, written with the results.
        ctx.report(min((i + 1) / n, 0.99), f"frame {i + 1}/{n}")
    ctx.report(0.99, "plots")
    # Fixed keys, overwritten by a retried run.
    prefix = f"trajectories/{inputs['trajectory_id']}/"
    ctx.storage.put(prefix + "frames.json", json.dumps(results).encode())
    ctx.storage.put(prefix + "results.csv", to_csv(results))
    rmse_png, cdf_png = plots(results)
    ctx.storage.put(prefix + "rmse.png", rmse_png)
    ctx.storage.put(prefix + "cdf.png", cdf_png)
    return {"trajectory_id": inputs["trajectory_id"], "results": results}


def _store(session: Session, outputs: dict[str, Any], ctx: jobs.JobContext) -> dict[str, Any]:
    """Per-frame rows and the summary in one short transaction; rows of an earlier run that
    never committed cannot exist, those of a committed one are replaced (idempotent)."""
    traj = get_trajectory(session, outputs["trajectory_id"])
    for row in list(traj.frames):
        session.delete(row)
    session.flush()
    results = outputs["results"]
    for r in results:
        session.add(TrajectoryFrame(trajectory_id=traj.id, index=r["index"],
                                    name=r["name"][:200], status=r["status"],
                                    result={k: v for k, v in r.items()
                                            if k not in ("index", "name")}))  # fmt: skip
    summary = summarise(results)
    traj.summary = summary
    session.flush()
    return {"trajectory_id": traj.id, **summary}


run_trajectory = jobs.staged(
    JOB_KIND, jobs.Stages(prepare=_prepare, compute=_compute, store=_store)
)


def params_from(spec: dict[str, Any], config: dict[str, Any]) -> pipeline.Params:
    allowed = set(pipeline.Params.__dataclass_fields__) - {"onnx_model", "onnx_range"}
    kw = {k: v for k, v in spec.items() if k in allowed}
    return pipeline.Params(
        **kw,
        onnx_model=config.get("LOCALIZE_ONNX_MODEL") or None,
        onnx_range=config.get("LOCALIZE_ONNX_RANGE", "tanh"),
    )


def _one_frame(read, fr, manifest, params, fit, index) -> dict[str, Any]:  # noqa: ANN001
    """One frame's result; a frame with bad data is recorded as `invalid`, not fatal."""
    try:
        photo = pipeline.decode_image(read("image"), "image")
        render = pipeline.decode_image(read("render"), "render")
        pipeline.check_pair(photo, render)
        h, w = photo.shape[:2]
        xyz = pipeline.load_xyz(read("xyz"), (h, w))
        K = pipeline.check_intrinsics(fr.get("K", manifest.get("K")), w, h)
        R, t = pipeline.check_pose(fr["cam_from_world"]["R"], fr["cam_from_world"]["t"])
        if fit is not None:
            R, t = fit.cam_from_model(R, t)
        res = pipeline.localize(photo, render, xyz, K, R, t, params)
    except InvalidInput as exc:
        return {"status": "invalid", "error": exc.detail, "field": exc.field}
    out = pipeline.result_dict(res, K, w, h)
    truth = fr.get("true_cam_from_world")
    if truth is not None:
        Rt, tt = np.asarray(truth["R"], float), np.asarray(truth["t"], float)
        Ct = camera_center(Rt, tt)
        for suffix, (Ra, ta) in (("", (res.R_cam_from_world, res.t_cam_from_world)),
                                 ("_before", (R, t))):  # fmt: skip
            out[f"rotation_error{suffix}_deg"] = rotation_angle_deg(Ra, Rt)
            out[f"translation_error{suffix}_m"] = float(np.linalg.norm(camera_center(Ra, ta) - Ct))
    return out


def summarise(results: list[dict[str, Any]]) -> dict[str, Any]:
    ok = [r for r in results if r["status"] == "ok"]

    def med(key: str, rows: list[dict[str, Any]]) -> float | None:
        vals = [r[key] for r in rows if r.get(key) is not None]
        return float(np.median(vals)) if vals else None

    return {
        "frames": len(results),
        "localized": len(ok),
        "localized_share": len(ok) / len(results) if results else 0.0,
        "insufficient": sum(r["status"] == "insufficient_matches" for r in results),
        "invalid": sum(r["status"] == "invalid" for r in results),
        "median_rmse_before_px": med("rmse_before_px", ok),
        "median_rmse_after_px": med("rmse_after_px", ok),
        "median_rotation_error_deg": med("rotation_error_deg", ok),
        "median_translation_error_m": med("translation_error_m", ok),
        "median_elapsed_ms": med("elapsed_ms", results),
    }


def to_csv(results: list[dict[str, Any]]) -> bytes:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for r in results:
        writer.writerow(["" if r.get(c) is None else r.get(c) for c in CSV_COLUMNS])
    return buf.getvalue().encode()


def plots(results: list[dict[str, Any]]) -> tuple[bytes, bytes]:
    """PNG bytes of paper 002's Fig. 10 (RMSE before/after per frame, log y; gaps where a
    frame was not localised) and Fig. 16 (their CDFs, log x)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    idx = np.array([r["index"] for r in results])
    ok = np.array([r["status"] == "ok" for r in results])
    before = np.array([r.get("rmse_before_px") or np.nan for r in results], float)
    after = np.array([r.get("rmse_after_px") or np.nan for r in results], float)
    before[~ok], after[~ok] = np.nan, np.nan

    fig = Figure(figsize=(9, 3.6), dpi=100)
    ax = fig.subplots()
    ax.plot(idx, before, color="tab:red", lw=1, label="RMSE before (tracked pose)")
    ax.plot(idx, after, color="tab:blue", lw=1, label="RMSE after (corrected)")
    if np.isfinite(before).any():
        ax.set_yscale("log")
    ax.set_xlabel("frame")
    ax.set_ylabel("RMSE (px)")
    ax.set_title(f"{int(ok.sum())} of {len(results)} frames localised")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    rmse_png = _png(fig)

    fig = Figure(figsize=(6, 4), dpi=100)
    ax = fig.subplots()
    for vals, colour, label in ((before, "tab:red", "before"), (after, "tab:blue", "after")):
        v = np.sort(vals[np.isfinite(vals)])
        if len(v):
            ax.step(v, np.arange(1, len(v) + 1) / len(v), where="post", color=colour, label=label)
    if np.isfinite(before).any():
        ax.set_xscale("log")
    ax.set_xlabel("RMSE (px)")
    ax.set_ylabel("share of localised frames")
    ax.set_ylim(0, 1.02)
    ax.grid(True, which="both", alpha=0.3)
    if ax.get_legend_handles_labels()[0]:  # no localised frame: no curve, no legend (a warning)
        ax.legend(loc="lower right")
    fig.tight_layout()
    return rmse_png, _png(fig)


def _png(fig: Any) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


# ----------------------------------------------------------------------------- alignments


def create_alignment(
    session: Session,
    site_id: int,
    *,
    pairs: list[dict[str, Any]],
    device_cloud: bytes | None,
    model_cloud: bytes | None,
    with_scale: bool,
    name: str | None,
    created_by: str | None,
) -> DeviceAlignment:
    """Coarse similarity from picked pairs, ICP when both clouds are given; stored."""
    if get_row(session, Site, site_id) is None:
        raise NotFound(f"site {site_id} does not exist")
    device = [p.get("device") for p in pairs]
    model = [p.get("model") for p in pairs]
    coarse, coarse_rmse = align.coarse_from_pairs(device, model, with_scale=with_scale)
    fit, rmse, iterations, n_cloud, details = coarse, coarse_rmse, 0, 0, {}
    if (device_cloud is None) != (model_cloud is None):
        missing = "model_cloud" if model_cloud is None else "device_cloud"
        raise InvalidInput("ICP needs both device_cloud and model_cloud", field=missing)
    if device_cloud is not None and model_cloud is not None:
        Dv = align.load_cloud(device_cloud, "device_cloud")
        Mc = align.load_cloud(model_cloud, "model_cloud")
        res = align.icp(Dv, Mc, coarse, with_scale=with_scale)
        fit, rmse, iterations, n_cloud = res.fit, res.rmse_m, res.iterations, len(Dv)
        details = {"inlier_fraction": res.inlier_fraction, "model_cloud_points": len(Mc)}
    row = DeviceAlignment(
        site_id=site_id, name=name, model_from_device=fit.matrix().tolist(), scale=fit.scale,
        coarse_rmse_m=coarse_rmse, rmse_m=rmse, n_pairs=len(pairs), n_cloud_points=n_cloud,
        icp_iterations=iterations, details=details, created_by=created_by,
    )  # fmt: skip
    session.add(row)
    session.flush()
    return row


def alignment_dict(a: DeviceAlignment) -> dict[str, Any]:
    return {
        "id": a.id,
        "site_id": a.site_id,
        "name": a.name,
        "model_from_device": a.model_from_device,
        "scale": a.scale,
        "coarse_rmse_m": a.coarse_rmse_m,
        "rmse_m": a.rmse_m,
        "n_pairs": a.n_pairs,
        "n_cloud_points": a.n_cloud_points,
        "icp_iterations": a.icp_iterations,
        "details": a.details,
        "created_at": a.created_at,
    }


def get_alignment(session: Session, alignment_id: int) -> DeviceAlignment:
    a = session.get(DeviceAlignment, alignment_id) if 0 < alignment_id <= 2**31 - 1 else None
    if a is None:
        raise NotFound(f"device alignment {alignment_id} does not exist")
    return a
