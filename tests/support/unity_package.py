"""Build the Unity package (clients/unity) with Mono's mcs and serve the demo site for its C#
client: shared by tests/clients/test_unity_package.py and bench/unity_client.py."""

from __future__ import annotations

import io
import shutil
import subprocess
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import sqlalchemy as sa
from werkzeug.serving import make_server

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = ROOT / "clients" / "unity"
MCS = shutil.which("mcs")
MONO = shutil.which("mono")
# The language level both Mono's mcs and Unity 2021.3+ accept (clients/unity/README.md).
LANGVERSION = "7"


def mcs(out: Path, sources: list[Path], *, target: str, refs: tuple[str, ...] = ()) -> None:
    if MCS is None:
        raise RuntimeError("mcs is not installed (make mono)")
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
    if r.returncode != 0:
        raise AssertionError(f"mcs failed:\n{r.stdout}\n{r.stderr}")


def sources(folder: str) -> list[Path]:
    files = sorted((PACKAGE / folder).glob("*.cs"))
    if not files:
        raise FileNotFoundError(folder)
    return files


def build(out: Path) -> dict[str, Path]:
    """The core alone (no UnityEngine reference at all), the C# test runner, the UnityEngine
    stand-in, the Unity components and the sample compiled against it, and the components'
    test runner."""
    paths = {
        "core": out / "Avreg.Core.dll",
        "tests": out / "AvregCoreTests.exe",
        "stub": out / "UnityEngine.dll",
        "unity": out / "Avreg.Unity.dll",
        "sample": out / "TeleportOnAlarm.dll",
        "components": out / "AvregComponentTests.exe",
    }
    core = sources("Runtime/Core")
    mcs(paths["core"], core, target="library")
    refs = ("System.dll", "System.Core.dll")
    mcs(paths["tests"], core + sources("Tests~/Core"), target="exe", refs=refs)
    mcs(paths["stub"], sources("Tests~/UnityStub"), target="library")
    stub_and_core = (str(paths["stub"]), str(paths["core"]))
    mcs(paths["unity"], sources("Runtime/Unity"), target="library", refs=stub_and_core)
    mcs(
        paths["sample"],
        sources("Samples~/TeleportOnAlarm"),
        target="library",
        refs=(*stub_and_core, str(paths["unity"])),
    )
    # The components run against the stand-in (it keeps what they set); beside the dlls.
    mcs(
        paths["components"],
        [*sources("Tests~/Components"), PACKAGE / "Tests~/Core/Harness.cs"],
        target="exe",
        refs=(*stub_and_core, str(paths["unity"])),
    )
    return paths


def run_mono(exe: Path, *args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    if MONO is None:
        raise RuntimeError("mono is not installed (make mono)")
    return subprocess.run(
        [MONO, "--debug", str(exe), *args], capture_output=True, text=True, timeout=timeout
    )


@dataclass
class DemoServer:
    app: Any
    url: str
    tokens: dict[str, str]
    alarm_id: int
    shifted_camera_id: int

    def client_args(self) -> list[str]:
        return [
            "--base-url",
            self.url,
            "--viewer-token",
            self.tokens["viewer"],
            "--operator-token",
            self.tokens["operator"],
            "--alarm-id",
            str(self.alarm_id),
        ]


def _token(runner: Any, role: str) -> str:
    r = runner.invoke(args=["tokens", "create", "--role", role, "--name", f"unity-{role}"])
    if r.exit_code != 0:
        raise AssertionError(r.output)
    return str(r.output.strip().splitlines()[-1])


def _expect(response: Any, status: int) -> dict[str, Any]:
    if response.status_code != status:
        raise AssertionError(f"{response.status_code}: {response.get_data(as_text=True)}")
    return response.get_json()  # type: ignore[no-any-return]


@contextmanager
def demo_server(tmp: Path) -> Iterator[DemoServer]:
    """The demo site (no tunnel, no generated photos: one photo is uploaded instead), one
    camera given intrinsics off the image centre (so its registration has a lens shift), one
    open alarm, viewer and operator tokens, served on 127.0.0.1 by a threaded server."""
    from app import create_app
    from app.extensions import db
    from models import Camera
    from tests.support.images import jpeg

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
    if runner.invoke(args=["db", "upgrade"]).exit_code != 0:
        raise AssertionError("db upgrade failed")
    r = runner.invoke(args=["demo", "--no-tunnel", "--no-photos"])
    if r.exit_code != 0:
        raise AssertionError(r.output)
    tokens = {role: _token(runner, role) for role in ("viewer", "operator", "uploader", "scada")}
    client = app.test_client()

    def auth(role: str) -> dict[str, str]:
        return {"Authorization": f"Bearer {tokens[role]}"}

    with app.app_context():
        cameras = [(c.id, c.width, c.height) for c in db.session.scalars(sa.select(Camera))]
        db.session.rollback()
    cameras.sort()
    first_id, width, height = cameras[0]
    _expect(
        client.post(
            f"/api/v1/cameras/{first_id}/photos",
            data={"file": (io.BytesIO(jpeg(width, height, seed=18)), "shot.jpg")},
            headers=auth("uploader"),
            content_type="multipart/form-data",
        ),
        201,
    )
    shifted_id, sw, sh = cameras[-1]
    reg = _expect(
        client.get(f"/api/v1/cameras/{shifted_id}/registration", headers=auth("viewer")), 200
    )
    fx = reg["intrinsics"]["fx"]
    intrinsics = {"fx": fx, "fy": fx, "cx": sw / 2 + 37.5, "cy": sh / 2 - 21.25}
    _expect(
        client.patch(
            f"/api/v1/cameras/{shifted_id}",
            json={"intrinsics": intrinsics},
            headers=auth("operator"),
        ),
        200,
    )
    cal = _expect(
        client.post(f"/api/v1/cameras/{shifted_id}/calibrate", json={}, headers=auth("operator")),
        201,
    )
    shift = cal["camera"]["lens_shift"]
    if abs(shift["x"] + 37.5 / sw) > 1e-9 or abs(shift["y"] + 21.25 / sh) > 1e-9:
        raise AssertionError(f"lens shift {shift}")
    asset = _expect(client.get("/api/v1/sites/1/assets", headers=auth("viewer")), 200)["items"][0]
    _expect(
        client.post(
            "/api/v1/scada/states",
            json=[{"tag": asset["scada_tag"], "state": "closed", "quality": "bad"}],
            headers=auth("scada"),
        ),
        200,
    )
    alarms = _expect(
        client.get("/api/v1/alarms?state=active_unacknowledged", headers=auth("viewer")), 200
    )["items"]
    if len(alarms) != 1 or alarms[0]["condition"] != "scada_quality_bad":
        raise AssertionError(alarms)
    server = make_server("127.0.0.1", 0, app, threaded=True)
    thread = threading.Thread(target=server.serve_forever, name="unity-live", daemon=True)
    thread.start()
    try:
        yield DemoServer(
            app=app,
            url=f"http://127.0.0.1:{server.server_port}",
            tokens=tokens,
            alarm_id=int(alarms[0]["id"]),
            shifted_camera_id=shifted_id,
        )
    finally:
        server.shutdown()
        thread.join(timeout=5)
        db.dispose(app)
