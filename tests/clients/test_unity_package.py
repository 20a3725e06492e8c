"""The Unity package (clients/unity, issue 18 §1) without Unity: its transport-independent core
and C# tests compiled with Mono's `mcs` and run with `mono` (Debian's mono-mcs, installed by
`make test`), against a live server with the demo site; its Unity components compiled against
a stand-in of the few UnityEngine types they use (clients/unity/Tests~/UnityStub)."""

from __future__ import annotations

import json
import os
import re
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.support import unity_package
from tests.support.unity_package import LANGVERSION, MCS, MONO, PACKAGE, DemoServer, run_mono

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


@pytest.fixture(scope="module")
def build(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    _mono_or_skip()
    return unity_package.build(tmp_path_factory.mktemp("unity-build"))


@pytest.fixture(scope="module")
def demo_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[DemoServer]:
    _mono_or_skip()
    with unity_package.demo_server(tmp_path_factory.mktemp("unity-live")) as server:
        yield server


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
    r = run_mono(build["tests"], "unit")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "SUMMARY passed=10 failed=0" in r.stdout, r.stdout
    assert "FAIL" not in r.stdout


def test_components_apply_what_the_readme_says_on_the_stand_in(build: dict[str, Path]) -> None:
    r = run_mono(build["components"])
    assert r.returncode == 0, r.stdout + r.stderr
    assert "SUMMARY passed=2 failed=0" in r.stdout, r.stdout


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


def test_live_client_against_the_demo(build: dict[str, Path], demo_server: DemoServer) -> None:
    r = run_mono(build["tests"], "live", *demo_server.client_args())
    print(r.stdout)
    assert r.returncode == 0, r.stdout + r.stderr
    assert _passed(r.stdout) == set(LIVE_TESTS), r.stdout
    assert f"SUMMARY passed={len(LIVE_TESTS)} failed=0" in r.stdout
    assert "(lens shift: 1)" in r.stdout  # the off-centre camera was among those checked
    # What the C# client did is on the server: the alarm acknowledged by the operator token
    # with the client's comment.
    alarm = (
        demo_server.app.test_client()
        .get(
            f"/api/v1/alarms/{demo_server.alarm_id}",
            headers={"Authorization": f"Bearer {demo_server.tokens['viewer']}"},
        )
        .get_json()
    )
    assert alarm["acknowledged"] is True
    assert alarm["journal"][-1]["comment"] == "from the Unity client (Mono)"


# C# type → the spec's schema it reads (Runtime/Core/Types.cs, each type's From(JsonValue v)).
TYPE_SCHEMAS = {
    "Intrinsics": "RegistrationOut.IntrinsicsOut",
    "PosedCamera": "RegistrationOut.PosedCameraOut",
    "PosedOverlay": "RegistrationOut.PosedOverlayOut",
    "Residual": "RegistrationOut.ResidualOut",
    "Registration": "RegistrationOut",
    "CameraInfo": "CameraPage.CameraOut",
    "Keypoint": "KeypointList.KeypointOut",
    "ModelKeypoint": "SceneOut.ModelKeypointOut",
    "Scene": "SceneOut",
    "Alarm": "AlarmPage.AlarmOut",
    "Teleport": "TeleportOut",
}


def test_csharp_types_read_only_fields_the_spec_has(client) -> None:
    """Drift check: every member the C# types read is a property of the schema they mirror
    (the spec is the contract, DESIGN §6)."""
    spec = client.get("/api/v1/openapi.json").get_json()["components"]["schemas"]
    text = (PACKAGE / "Runtime/Core/Types.cs").read_text()
    blocks = re.split(r"\n    public (?:sealed class|struct) ", text)
    read: dict[str, set[str]] = {}
    for block in blocks[1:]:
        name = re.match(r"(\w+)", block).group(1)
        read[name] = set(re.findall(r'\bv\["(\w+)"\]', block))
    assert set(TYPE_SCHEMAS) <= set(read), sorted(read)
    for cs_type, schema in TYPE_SCHEMAS.items():
        fields = read[cs_type]
        assert fields, cs_type
        missing = fields - set(spec[schema]["properties"])
        assert not missing, f"{cs_type} reads {sorted(missing)}, not in {schema}"
    # Scene.From reads its assets inline (a[...]): SceneOut.SceneAssetOut.
    scene_assets = set(re.findall(r'\ba\["(\w+)"\]', text))
    assert scene_assets and scene_assets <= set(spec["SceneOut.SceneAssetOut"]["properties"])
