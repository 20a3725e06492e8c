"""The Unity package (clients/unity, issue 18 §1) without Unity: its transport-independent core
and C# tests compiled with Mono's `mcs` and run with `mono` (Debian's mono-mcs, installed by
`make test`), against a live server with the demo site; its Unity components compiled against
a stand-in of the few UnityEngine types they use (clients/unity/Tests~/UnityStub)."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import sqlalchemy as sa
from werkzeug.serving import make_server

from app import create_app
from app.extensions import db
from models import Camera
from tests.support.images import jpeg

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = ROOT / "clients" / "unity"
MCS = shutil.which("mcs")
MONO = shutil.which("mono")
# The language level both Mono's mcs and Unity 2021.3+ accept (README, "Unity package").
LANGVERSION = "7"
LIVE_TESTS = (
    "live_cameras_keyset_paging",
    "live_problem_json_errors_name_the_field",
    "live_projection_lands_within_the_residual",
    "live_latest_photo_304_keeps_the_bytes",
    "live_alarm_teleport_and_acknowledge",
    "live_sse_reconnects_without_missing_an_event",
)


def _mono_or_skip() -> None:
    if MCS is None or MONO is None:
        reason = "no mcs/mono (`make test` installs Debian's mono-mcs)"
        if os.environ.get("CI") == "true":
            pytest.fail(reason)
        pytest.skip(reason)


def _mcs(out: Path, sources: list[Path], *, target: str, refs: list[str] = ()) -> None:
    args = [
        MCS,
        f"-langversion:{LANGVERSION}",
        f"-target:{target}",
        "-warnaserror+",
        f"-out:{out}",
        *(f"-r:{r}" for r in refs),
        *map(str, sources),
    ]
    r = subprocess.run(args, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, f"mcs failed:\n{r.stdout}\n{r.stderr}"


def _cs(folder: str) -> list[Path]:
    files = sorted((PACKAGE / folder).glob("*.cs"))
    assert files, folder
    return files


@pytest.fixture(scope="module")
def build(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The core alone (no UnityEngine reference at all), the test runner, the stand-in, and
    the Unity components and sample against the stand-in."""
    _mono_or_skip()
    out = tmp_path_factory.mktemp("unity-build")
    paths = {
        "core": out / "Avreg.Core.dll",
        "tests": out / "AvregCoreTests.exe",
        "stub": out / "UnityEngine.dll",
        "unity": out / "Avreg.Unity.dll",
        "sample": out / "TeleportOnAlarm.dll",
    }
    core = _cs("Runtime/Core")
    _mcs(paths["core"], core, target="library")
    tests = core + _cs("Tests~/Core")
    _mcs(paths["tests"], tests, target="exe", refs=["System.dll", "System.Core.dll"])
    _mcs(paths["stub"], _cs("Tests~/UnityStub"), target="library")
    _mcs(
        paths["unity"],
        _cs("Runtime/Unity"),
        target="library",
        refs=[str(paths["stub"]), str(paths["core"])],
    )
    _mcs(
        paths["sample"],
        _cs("Samples~/TeleportOnAlarm"),
        target="library",
        refs=[str(paths["stub"]), str(paths["core"]), str(paths["unity"])],
    )
    return paths


def _mono(exe: Path, *args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [MONO, "--debug", str(exe), *args], capture_output=True, text=True, timeout=timeout
    )


def _passed(stdout: str) -> set[str]:
    return set(re.findall(r"^PASS (\S+)", stdout, flags=re.M))


def test_package_layout_and_metadata() -> None:
    meta = json.loads((PACKAGE / "package.json").read_text())
    assert re.fullmatch(r"[a-z0-9-]+(\.[a-z0-9-]+){2,}", meta["name"]), meta["name"]
    assert re.fullmatch(r"\d+\.\d+\.\d+", meta["version"])
    assert meta["unity"] == "2021.3"
    assert meta.get("dependencies", {}) == {}  # UnityEngine and .NET Standard 2.1 only
    for sample in meta["samples"]:
        assert (PACKAGE / sample["path"]).is_dir(), sample
    for required in ("README.md", "LICENSE.md", "CHANGELOG.md", "Documentation~/index.md"):
        assert (PACKAGE / required).is_file(), required
    core = json.loads((PACKAGE / "Runtime/Core/Avreg.Core.asmdef").read_text())
    unity = json.loads((PACKAGE / "Runtime/Unity/Avreg.Unity.asmdef").read_text())
    assert core["noEngineReferences"] is True and core["references"] == []
    assert unity["references"] == [core["name"]]
    # The core is plain C#: it never names UnityEngine (the compile below proves it too).
    for path in (PACKAGE / "Runtime/Core").glob("*.cs"):
        assert not re.search(r"using\s+UnityEngine|UnityEngine\.", path.read_text()), path


def test_every_imported_asset_has_a_meta_file() -> None:
    """A package installed from git is read-only: Unity ignores an asset without its .meta.
    Folders ending in ~ (samples, docs, tests) are not imported and need none."""
    guids: list[str] = []
    for path in sorted(PACKAGE.rglob("*")):
        rel = path.relative_to(PACKAGE)
        if any(part.endswith("~") for part in rel.parts) or path.name.startswith("."):
            continue
        if path.suffix == ".meta":
            assert path.with_name(path.name[: -len(".meta")]).exists(), f"orphan {rel}"
            continue
        meta = path.with_name(path.name + ".meta")
        assert meta.is_file(), f"{rel} has no .meta"
        m = re.search(r"^guid: ([0-9a-f]{32})$", meta.read_text(), flags=re.M)
        assert m, meta
        guids.append(m.group(1))
    assert len(guids) == len(set(guids)) and len(guids) >= 20


def test_core_unit_tests_pass_under_mono(build: dict[str, Path]) -> None:
    r = _mono(build["tests"], "unit")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "SUMMARY passed=10 failed=0" in r.stdout, r.stdout
    assert "FAIL" not in r.stdout


def test_components_compile_only_against_what_the_stand_in_declares(
    build: dict[str, Path], tmp_path: Path
) -> None:
    """The stand-in is not a blank cheque: a member Unity does not have fails the compile."""
    assert build["unity"].is_file() and build["sample"].is_file()
    bad = tmp_path / "Bad.cs"
    bad.write_text(
        "using UnityEngine;\nclass Bad : MonoBehaviour { void Start() "
        "{ GetComponent<Camera>().verticalFieldOfView = 40f; } }\n"
    )
    r = subprocess.run(
        [MCS, f"-langversion:{LANGVERSION}", "-target:library", f"-r:{build['stub']}", str(bad)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
    )
    assert r.returncode != 0 and "verticalFieldOfView" in r.stdout + r.stderr, r.stdout


def _token(runner: Any, role: str) -> str:
    r = runner.invoke(args=["tokens", "create", "--role", role, "--name", f"unity-{role}"])
    assert r.exit_code == 0, r.output
    return r.output.strip().splitlines()[-1]


@pytest.fixture(scope="module")
def demo_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """The demo site (no tunnel, no generated photos: one photo is uploaded instead) served
    on 127.0.0.1 by a threaded server, with viewer and operator tokens and one open alarm."""
    _mono_or_skip()
    tmp = tmp_path_factory.mktemp("unity-live")
    app = create_app(
        {
            "ENV": "testing",
            "SECRET_KEY": "k",
            "LOG_LEVEL": "WARNING",
            "JSON_LOGS": False,
            "DATABASE_URL": f"sqlite:///{tmp / 'unity.sqlite3'}",
            "INSTANCE_PATH": str(tmp / "instance"),
            "AUTH_CACHE_TTL_S": 0,
            "JOBS_URL": "immediate",
            "EVENTS_KEEPALIVE_S": 1.0,
            "EVENTS_RETRY_MS": 200,
        }
    )
    runner = app.test_cli_runner()
    assert runner.invoke(args=["db", "upgrade"]).exit_code == 0
    r = runner.invoke(args=["demo", "--no-tunnel", "--no-photos"])
    assert r.exit_code == 0, r.output
    tokens = {role: _token(runner, role) for role in ("viewer", "operator", "uploader", "scada")}
    client = app.test_client()

    def auth(role: str) -> dict[str, str]:
        return {"Authorization": f"Bearer {tokens[role]}"}

    with app.app_context():
        cam = db.session.scalars(sa.select(Camera).order_by(Camera.id)).first()
        width, height = cam.width, cam.height
        cam_id = cam.id
        db.session.rollback()
    up = client.post(
        f"/api/v1/cameras/{cam_id}/photos",
        data={"file": (__import__("io").BytesIO(jpeg(width, height, seed=18)), "shot.jpg")},
        headers=auth("uploader"),
        content_type="multipart/form-data",
    )
    assert up.status_code == 201, up.get_json()
    # One camera with known intrinsics off the image centre, so the registration carries a
    # lens shift and the C# projection check covers Camera.lensShift.
    with app.app_context():
        shifted = db.session.scalars(sa.select(Camera).order_by(Camera.id.desc())).first()
        shifted_id, sw, sh = shifted.id, shifted.width, shifted.height
        db.session.rollback()
    reg = client.get(f"/api/v1/cameras/{shifted_id}/registration", headers=auth("viewer"))
    fx = reg.get_json()["intrinsics"]["fx"]
    intrinsics = {"fx": fx, "fy": fx, "cx": sw / 2 + 37.5, "cy": sh / 2 - 21.25}
    patch = client.patch(
        f"/api/v1/cameras/{shifted_id}", json={"intrinsics": intrinsics}, headers=auth("operator")
    )
    assert patch.status_code == 200, patch.get_json()
    cal = client.post(f"/api/v1/cameras/{shifted_id}/calibrate", json={}, headers=auth("operator"))
    assert cal.status_code == 201, cal.get_json()
    shift = cal.get_json()["camera"]["lens_shift"]
    assert abs(shift["x"] + 37.5 / sw) < 1e-9 and abs(shift["y"] + 21.25 / sh) < 1e-9, shift
    tag = client.get("/api/v1/sites/1/assets", headers=auth("viewer")).get_json()["items"][0]
    push = client.post(
        "/api/v1/scada/states",
        json=[{"tag": tag["scada_tag"], "state": "closed", "quality": "bad"}],
        headers=auth("scada"),
    )
    assert push.status_code == 200, push.get_json()
    alarms = client.get("/api/v1/alarms?state=active_unacknowledged", headers=auth("viewer"))
    (alarm,) = alarms.get_json()["items"]
    assert alarm["condition"] == "scada_quality_bad"
    server = make_server("127.0.0.1", 0, app, threaded=True)
    thread = threading.Thread(target=server.serve_forever, name="unity-live", daemon=True)
    thread.start()
    try:
        yield {
            "app": app,
            "url": f"http://127.0.0.1:{server.server_port}",
            "tokens": tokens,
            "alarm_id": alarm["id"],
            "camera_id": cam_id,
        }
    finally:
        server.shutdown()
        thread.join(timeout=5)
        db.dispose(app)


def test_live_client_against_the_demo(build: dict[str, Path], demo_server: dict[str, Any]) -> None:
    r = _mono(
        build["tests"],
        "live",
        "--base-url",
        demo_server["url"],
        "--viewer-token",
        demo_server["tokens"]["viewer"],
        "--operator-token",
        demo_server["tokens"]["operator"],
        "--alarm-id",
        str(demo_server["alarm_id"]),
    )
    print(r.stdout)
    assert r.returncode == 0, r.stdout + r.stderr
    assert _passed(r.stdout) == set(LIVE_TESTS), r.stdout
    assert f"SUMMARY passed={len(LIVE_TESTS)} failed=0" in r.stdout
    # What the C# client did is on the server: the alarm acknowledged by the operator token
    # with the client's comment.
    client = demo_server["app"].test_client()
    alarm = client.get(
        f"/api/v1/alarms/{demo_server['alarm_id']}",
        headers={"Authorization": f"Bearer {demo_server['tokens']['viewer']}"},
    ).get_json()
    assert alarm["acknowledged"] is True
    assert alarm["journal"][-1]["comment"] == "from the Unity client (Mono)"
