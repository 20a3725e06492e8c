"""A rendered rig capture registered over the API, its photos uploaded (issue 16)."""

from __future__ import annotations

from services.inspection.rig_render import (
    RenderedCapture,
    encode_png,
    observations,
    render_rig_capture,
    rig_spec,
)
from tests.support.multipart import multipart


def upload_photo(api, capture_id: int, index: int, data: bytes, role="uploader", **form):
    body, ctype = multipart([("file", (data, f"cam{index}.png")), *form.items()])
    return api.put(
        f"/rig-captures/{capture_id}/photos/{index}", data=body, content_type=ctype, role=role
    )


def registered_captures(
    api, *, stations=(86.0,), seed=1, width=160, height=128, photos=True, **render
) -> tuple[dict, list[dict], list[RenderedCapture]]:
    """(rig, [capture], [render]): a site, its rig, one registered capture per station with
    every camera's photo uploaded."""
    site = api.post("/sites", json={"name": "Dense tunnel", "kind": "tunnel"}).get_json()
    renders = [
        render_rig_capture(station=s, seed=seed, width=width, height=height, **render)
        for s in stations
    ]
    r = api.post(f"/sites/{site['id']}/rigs", json=rig_spec(renders[0]), role="operator")
    assert r.status_code == 201, r.get_json()
    rig = r.get_json()
    captures = []
    for k, cap in enumerate(renders):
        body = {"observations": observations(cap, per_camera=10, seed=k), "max_error_px": 2.0}
        r = api.post(f"/rigs/{rig['id']}/captures", json=body, role="uploader")
        assert r.status_code == 201, r.get_json()
        capture = r.get_json()
        if photos:
            for i, img in enumerate(cap.images):
                up = upload_photo(
                    api, capture["id"], i, encode_png(img), exposure=str(cap.exposures[i])
                )
                assert up.status_code == 201, up.get_json()
        captures.append(capture)
    return rig, captures, renders
