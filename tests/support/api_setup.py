"""Arrange a camera through the real API: a site, an asset with model keypoints, a camera
with image keypoints (the names pair them). Tests of registration, alarms and annotations
start from here."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np


def camera_with_keypoints(
    api: Any,
    names: Sequence[str],
    points_world: np.ndarray,
    points_image: np.ndarray,
    width: int,
    height: int,
    *,
    site: dict[str, Any] | None = None,
    asset: dict[str, Any] | None = None,
    keypoints: list[dict[str, Any]] | None = None,
) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    """(site, asset, camera) as the API answered them; nothing is calibrated yet."""
    site_row = api.post("/sites", json=site or {"name": "Site", "kind": "substation"}).get_json()
    asset_row = api.post(
        f"/sites/{site_row['id']}/assets", json=asset or {"name": "Q1", "kind": "disconnector"}
    ).get_json()
    model = [
        {"name": n, "x": float(p[0]), "y": float(p[1]), "z": float(p[2])}
        for n, p in zip(names, points_world, strict=True)
    ]
    assert api.put(f"/assets/{asset_row['id']}/model-keypoints", json=model).status_code == 200
    cam = api.post(
        f"/assets/{asset_row['id']}/cameras",
        json={"name": "C1", "mode": "color", "width": width, "height": height},
    ).get_json()
    kps = keypoints or [
        {"name": n, "x": float(q[0]), "y": float(q[1])}
        for n, q in zip(names, points_image, strict=True)
    ]
    assert api.put(f"/cameras/{cam['id']}/keypoints", json=kps).status_code == 200
    return site_row, asset_row, cam
