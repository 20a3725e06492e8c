"""Annotation accuracy (issue: anomalies pinned in 3D): how far a marked pixel's pin lands from
the 3D truth, end to end through the API as a client does it.

The scene (tests/support/annotation_scene.py): a ground plane and a 2 × 1.6 × 3 m cabinet
seen from ~10 m (and ~20 m) by a 1280 × 1024 camera with f = 1024 px. The camera is registered
by POST /calibrate from 12 keypoints with Gaussian pixel noise (σ below), the GLB is uploaded,
and the exact projections of known surface points are marked with
POST /cameras/{id}/annotations. Reported: the pin's 3D error (median, p95, max, mm), how
many pins are within 1 cm, and the time of one mark request (median, ms), with Embree and with
the numpy fallback. Target (issue): within 1 cm at 10 m.
Writes the "Annotations" section of bench/RESULTS.md.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench._results import machine_description, write_section  # noqa: E402


def _app(tmp: Path):
    from alembic import command

    from app import create_app
    from app.cli import alembic_config
    from app.extensions import db
    from services.auth import create_token

    url = f"sqlite:///{tmp / 'bench.sqlite3'}"
    command.upgrade(alembic_config(url), "head")
    app = create_app(
        {
            "ENV": "testing",
            "SECRET_KEY": "bench-secret-key-not-for-production",
            "TESTING": True,
            "DATABASE_URL": url,
            "INSTANCE_PATH": str(tmp / "instance"),
            "JSON_LOGS": False,
            "LOG_LEVEL": "WARNING",
            "JOBS_URL": "immediate",
        }
    )
    with app.app_context(), db.unit_of_work() as session:
        _, token = create_token(session, name="bench", role="operator")
    return app, {"Authorization": f"Bearer {token}"}


def run_case(client, auth, *, seed: int, noise_px: float, distance: float, engine: str) -> dict:
    from services.geometry import rays
    from tests.support.annotation_scene import build_scene
    from tests.support.multipart import multipart

    rays.HAVE_EMBREE = engine == "embree" and rays.HAVE_EMBREE
    scene = build_scene(seed=seed, noise_px=noise_px, distance=distance, n_truth=40)
    api = "/api/v1"
    site = client.post(
        f"{api}/sites",
        json={"name": f"bench {seed} {noise_px} {distance} {engine}", "kind": "substation"},
        headers=auth,
    ).get_json()
    asset = client.post(
        f"{api}/sites/{site['id']}/assets", json={"name": "Cab", "kind": "cabinet"}, headers=auth
    ).get_json()
    client.put(
        f"{api}/assets/{asset['id']}/model-keypoints",
        headers=auth,
        json=[
            {"name": n, "x": float(p[0]), "y": float(p[1]), "z": float(p[2])}
            for n, p in zip(scene.keypoint_names, scene.keypoints_world, strict=True)
        ],
    )
    cam = client.post(
        f"{api}/assets/{asset['id']}/cameras",
        headers=auth,
        json={"name": "C", "mode": "color", "width": scene.width, "height": scene.height},
    ).get_json()
    client.put(
        f"{api}/cameras/{cam['id']}/keypoints",
        headers=auth,
        json=[
            {"name": n, "x": float(q[0]), "y": float(q[1])}
            for n, q in zip(scene.keypoint_names, scene.keypoints_image, strict=True)
        ],
    )
    reg = client.post(f"{api}/cameras/{cam['id']}/calibrate", json={}, headers=auth).get_json()
    body, ctype = multipart([("file", (scene.glb, "s.glb"))])
    client.put(f"{api}/sites/{site['id']}/model", data=body, content_type=ctype, headers=auth)
    errors, times, dists = [], [], []
    for X, q in zip(scene.truth_world, scene.truth_image, strict=True):
        t0 = time.perf_counter()
        a = client.post(
            f"{api}/cameras/{cam['id']}/annotations?frame=wcs",
            json={"x": float(q[0]), "y": float(q[1]), "label": "b"},
            headers=auth,
        ).get_json()
        times.append((time.perf_counter() - t0) * 1000)
        errors.append(np.linalg.norm(np.array([a["world"][k] for k in "xyz"]) - X) * 1000)
        dists.append(a["distance"])
    e = np.array(errors)
    return {
        "n": len(e),
        "d_pnp": reg["d_pnp"],
        "distance": float(np.median(dists)),
        "median": float(np.median(e)),
        "p95": float(np.percentile(e, 95)),
        "max": float(e.max()),
        "within_1cm": int((e < 10).sum()),
        "ms": float(np.median(times)),
    }


def main() -> None:
    from services.geometry import rays

    have_embree = rays.HAVE_EMBREE
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        app, auth = _app(Path(tmp))
        client = app.test_client()
        for distance in (10.0, 20.0):
            for noise in (0.0, 0.3, 0.5, 1.0):
                for engine in ("embree", "numpy") if noise == 0.3 else ("embree",):
                    if engine == "embree" and not have_embree:
                        continue
                    rays.HAVE_EMBREE = have_embree
                    per_seed = [
                        run_case(
                            client, auth, seed=s, noise_px=noise, distance=distance, engine=engine
                        )
                        for s in range(3)
                    ]
                    rays.HAVE_EMBREE = have_embree
                    n = sum(r["n"] for r in per_seed)
                    rows.append(
                        f"| {distance:.0f} m (median {np.median([r['distance'] for r in per_seed]):.1f}) "
                        f"| {noise:.1f} | {engine} | {np.median([r['d_pnp'] for r in per_seed]):.2f} "
                        f"| {n} | {np.median([r['median'] for r in per_seed]):.2f} "
                        f"| {max(r['p95'] for r in per_seed):.2f} | {max(r['max'] for r in per_seed):.2f} "
                        f"| {sum(r['within_1cm'] for r in per_seed)}/{n} "
                        f"| {np.median([r['ms'] for r in per_seed]):.1f} |"
                    )
                    print(rows[-1], flush=True)
    header = (
        "| camera distance | keypoint noise σ (px) | ray engine | d_pnp (px) | pins | "
        "error median (mm) | p95 (mm) | max (mm) | within 1 cm | ms / mark (median) |\n"
        "|---|---|---|---|---|---|---|---|---|---|"
    )
    body = (
        "End to end through the API (calibrate from 12 noisy keypoints, upload the GLB, mark the\n"
        "exact projections of known surface points), 3 seeds per row, 40 candidate points per\n"
        "seed on the cabinet and the ground (those inside the image are marked). Target: 1 cm\n"
        "at 10 m.\n\n" + header + "\n" + "\n".join(rows) + "\n\n"
        "The error is the registration's, not the ray cast's: with exact keypoints it is\n"
        "micrometres; it grows with the keypoint noise and with distance. The ms column is one\n"
        "whole request (auth, SQLite, JSON) in Flask's test client on one core.\n"
    )
    print(header)
    print("\n".join(rows))
    write_section("Annotations", body, machine_description())


if __name__ == "__main__":
    main()
