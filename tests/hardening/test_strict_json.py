"""Issue 12, item 3: every answer is strict JSON. One walk over every GET operation of the
spec, on a populated database (the demo substation with its photos, inferences, model and
annotation, a tunnel point cloud, SCADA states and alarms), parsing each JSON answer and each
SSE message with NaN and Infinity refused."""

from __future__ import annotations

import json
import re
from typing import Any

from tests.support.populated import first_ids, populate


def _strict(text: str) -> Any:
    def refuse(name: str) -> Any:
        raise ValueError(f"non-finite constant {name} in an answer")

    return json.loads(text, parse_constant=refuse)


def test_every_get_answers_strict_json_on_a_populated_database(app, api, tmp_path):
    populate(app, api, tmp_path)
    ids = first_ids(app)
    assert ids["photo_id"] != 999_999 and ids["annotation_id"] != 999_999
    spec = api.get("/api/v1/openapi.json", role=None).get_json()
    walked, json_answers = [], 0
    for path, operations in spec["paths"].items():
        if "get" not in operations:
            continue
        params = {p["name"]: p for p in operations["get"].get("parameters", [])}
        url = path
        for name in re.findall(r"{(\w+)}", path):
            if name in ids:
                value = str(ids[name])
            else:
                enum = (params.get(name, {}).get("schema") or {}).get("enum")
                value = str(enum[0]) if enum else "1"
            url = url.replace("{" + name + "}", value)
        variants = [url]
        if "frame" in params:
            variants += [f"{url}?frame=gltf", f"{url}?frame=wcs"]
        for target in variants:
            r = api.get(target)
            walked.append((target, r.status_code))
            assert r.status_code < 500, (target, r.get_data(as_text=True)[:500])
            text = r.get_data().decode("utf-8", "replace")
            if r.mimetype in ("application/json", "application/problem+json"):
                _strict(text)
                json_answers += 1
            elif r.mimetype == "text/event-stream":
                for line in text.splitlines():
                    if line.startswith("data: "):
                        _strict(line[6:])
                        json_answers += 1
            r.close()
    ok = [t for t, s in walked if s == 200]
    assert len(walked) >= 49 and json_answers >= 40
    # the populated database makes most of them real answers, not 404s
    assert len(ok) >= 35, [w for w in walked if w[1] != 200]
