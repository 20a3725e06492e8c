"""SCADA and alarms: end-to-end latency on loopback, every part a real process.

1. OPC UA value change → `alarm.raised` on the SSE stream: an asyncua server process
   (tests/support/opcua_server.py) flips a disconnector's double point between closed (10)
   and open (01) against a photo that shows it closed; `flask scada-gateway` (50 ms publishing
   interval) writes through the ingest service into SQLite; gunicorn (2 gthread workers)
   streams `/events/stream`. The mismatch on-delay is set to 0 for this measurement (the
   demo's is 10 s: with it, every latency below is 10 s longer by design). t0 is the server's
   CLOCK_MONOTONIC right after `write_value`; t1 the subscriber's when the event line arrives
   (one clock: same machine).
2. Photo upload contradicting SCADA → `alarm.raised`: a generated photo of the demo
   (services/inference/generator.py) showing the switch open while SCADA reports closed,
   uploaded to gunicorn; the inference job (another engineer's, JOBS_URL=immediate: in the
   worker right after the upload commits) stores the InferredState; the alarm comes from the
   periodic evaluation (`flask alarms tick --every 0.05`, its own process) until the
   inference job calls `services.alarms.on_inferred_state` itself.

Writes the "SCADA and alarms" section of bench/RESULTS.md. BENCH_N sets the samples.

`python bench/alarms.py iec104` measures instead, in one run against one gunicorn and one
SSE subscriber, change → `alarm.raised` for the same disconnector over OPC UA (as in 1.) and
over IEC 60870-5-104: a c104 RTU process (tests/support/iec104_rtu.py) transmits a
spontaneous M_DP_TB_1, `flask scada-gateway` reads the site's link from the database. t0 is
the RTU's CLOCK_MONOTONIC right after `transmit`. The two gateways run one after the other
(the same asset, the same on-delay 0); writes the "SCADA: IEC 104 beside OPC UA" section.
"""

from __future__ import annotations

import datetime as dt
import http.client
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench._results import machine_description, write_section  # noqa: E402
from tests.support import iec104_rtu, opcua_server  # noqa: E402
from tests.support.inference_rows import store_inference  # noqa: E402
from tests.support.multipart import multipart  # noqa: E402
from tests.support.servers import free_port, gunicorn, kill_group, server_env  # noqa: E402

N = int(os.environ.get("BENCH_N", "100"))
N_PHOTO = int(os.environ.get("BENCH_N_PHOTO", "20"))
PUBLISHING_MS = 50
GATEWAY_TICK_S = 0.5  # the default ALARM_TICK_S
TICK_S = 0.05  # the stand-in for the inference hook (photo path)


class Subscriber(threading.Thread):
    """An SSE client noting when each alarm event arrives (CLOCK_MONOTONIC ns)."""

    def __init__(self, port: int, token: str) -> None:
        super().__init__(daemon=True)
        self.port, self.token = port, token
        self.events: list[tuple[int, str, dict]] = []
        self.ready = threading.Event()
        self.lock = threading.Lock()

    def run(self) -> None:
        import requests

        try:
            self._run(requests)
        except requests.RequestException:  # the server went away at the end of the run
            return

    def _run(self, requests: Any) -> None:
        url = f"http://127.0.0.1:{self.port}/api/v1/events/stream?types=alarm.raised,alarm.cleared"
        with requests.get(
            url, headers={"Authorization": f"Bearer {self.token}"}, stream=True, timeout=600
        ) as r:
            self.ready.set()
            kind = ""
            for line in r.iter_lines(chunk_size=1):
                now = time.monotonic_ns()
                text = line.decode("utf-8", "replace") if line else ""
                if text.startswith("event:"):
                    kind = text.split(":", 1)[1].strip()
                elif text.startswith("data:"):
                    with self.lock:
                        self.events.append((now, kind, json.loads(text.split(":", 1)[1])))

    def wait_for(self, kind: str, after_ns: int, asset_id: int, timeout_s: float = 10.0) -> int:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                for t, k, data in self.events:
                    if k == kind and t >= after_ns and data.get("asset_id") == asset_id:
                        return t
            time.sleep(0.001)
        raise TimeoutError(f"no {kind} for asset {asset_id}")


class OpcUa:
    def __init__(self, port: int, values: dict[str, int]) -> None:
        self.proc = opcua_server.start(port, values)

    def set(self, name: str, value: int) -> int:
        return int(opcua_server.command(self.proc, f"set {name} {value}").split()[1])

    def stop(self) -> None:
        opcua_server.stop(self.proc)


def seed(instance: Path) -> dict:
    """The demo substation (calibrated), a viewer and an uploader token, and for asset A a
    fresh photo inferred closed (so that SCADA open contradicts it)."""
    from sqlalchemy import select

    from app import create_app
    from app.extensions import db
    from models import Base, Camera
    from services.auth import create_token
    from services.demo.load import load_demo
    from services.demo.substation import build_substation

    url = f"sqlite:///{instance / 'server.sqlite3'}"
    app = create_app(
        {
            "ENV": "testing",
            "DATABASE_URL": url,
            "INSTANCE_PATH": str(instance),
            "SECRET_KEY": "bench",
            "JSON_LOGS": False,
            "LOG_LEVEL": "WARNING",
        }
    )
    Base.metadata.create_all(db.engine(app))  # the alarm tables have no migration yet
    scene = build_substation(seed=0)
    with app.app_context(), db.unit_of_work() as session:
        load_demo(session, seed=0)
        _, viewer = create_token(session, name="bench-viewer", role="viewer")
        _, uploader = create_token(session, name="bench-uploader", role="uploader")
        by_asset: dict[int, list[Camera]] = {}
        for c in session.scalars(select(Camera).order_by(Camera.id)):
            by_asset.setdefault(c.asset_id, []).append(c)
        assets = sorted(by_asset)
        a_cam = by_asset[assets[0]][0]
        now = dt.datetime.now(dt.UTC)
        store_inference(session, a_cam, "closed", now, confidence=1.0, method="bench")
        tags = {a.id: a.scada_tag for a in (session.get(type(a_cam.asset), i) for i in assets)}
        b_asset = assets[1] if len(assets) > 1 else assets[0]
        b_cam = next(c for c in by_asset[b_asset] if c.mode == "color")
        out = {
            "url": url,
            "viewer": viewer,
            "uploader": uploader,
            "tags": tags,
            "a_asset": assets[0],
            "b_asset": b_asset,
            "b_cam_id": b_cam.id,
            "b_cam": b_cam.name,
        }
    db.dispose(app)
    out["scene"] = scene
    return out


def upload(port: int, token: str, camera: int, data: bytes) -> int:
    body, ctype = multipart([("file", (data, "p.png"))])
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
    try:
        conn.request(
            "POST",
            f"/api/v1/cameras/{camera}/photos",
            body=body,
            headers={"Authorization": f"Bearer {token}", "Content-Type": ctype},
        )
        r = conn.getresponse()
        payload = r.read()
        if r.status not in (200, 201):
            raise RuntimeError(f"upload failed: {r.status} {payload[:300]!r}")
        return r.status
    finally:
        conn.close()


def pct(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, max(0, round(q / 100 * (len(s) - 1))))]


def stats(ms: list[float]) -> str:
    return (
        f"{len(ms)} | {statistics.median(ms):.1f} | {pct(ms, 95):.1f} | {pct(ms, 99):.1f} | "
        f"{max(ms):.1f}"
    )


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        instance = Path(tmp) / "instance"
        instance.mkdir()
        s = seed(instance)
        tags = s["tags"]
        a_tag, b_tag = tags[s["a_asset"]], tags[s["b_asset"]]
        nodes = {t: 2 for t in tags.values()}  # every switch closed
        port = free_port()
        opc = OpcUa(port, nodes)
        env = server_env(
            instance,
            AVREG_ALARM_ON_DELAY_S="0",
            AVREG_ALARM_TICK_S=str(GATEWAY_TICK_S),
            AVREG_SCADA_OPCUA_PUBLISHING_MS=str(PUBLISHING_MS),
            JOBS_URL="immediate",
            AVREG_EVENTS_POLL_INTERVAL_S="0.02",
        )
        gateway = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "flask",
                "--app",
                "wsgi",
                "scada-gateway",
                "--endpoint",
                f"opc.tcp://127.0.0.1:{port}/avreg/",
                *[a for t in tags.values() for a in ("--node", f"ns=2;s={t}={t}")],
            ],
            cwd=ROOT,
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
        rows_opc: list[float] = []
        rows_clear: list[float] = []
        photo_rows: list[float] = []
        photo_note = ""
        try:
            with gunicorn(env, workers=2) as http_port:
                sub = Subscriber(http_port, s["viewer"])
                sub.start()
                sub.ready.wait(10)
                time.sleep(2.0)  # the gateway's first subscription values settle
                for i in range(N):
                    t0 = opc.set(a_tag, 1)  # open: contradicts the photo
                    rows_opc.append((sub.wait_for("alarm.raised", t0, s["a_asset"]) - t0) / 1e6)
                    time.sleep(0.05 + 0.1 * (i % 3))
                    t0 = opc.set(a_tag, 2)  # closed again: clears
                    rows_clear.append((sub.wait_for("alarm.cleared", t0, s["a_asset"]) - t0) / 1e6)
                    time.sleep(0.05)
                ticker = subprocess.Popen(
                    [
                        sys.executable,
                        "-m",
                        "flask",
                        "--app",
                        "wsgi",
                        "alarms",
                        "tick",
                        "--every",
                        str(TICK_S),
                    ],
                    cwd=ROOT,
                    env=env,
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                    start_new_session=True,
                )
                try:
                    photo_rows = photo_path(s, opc, sub, http_port, b_tag)
                except Exception as exc:  # noqa: BLE001  (another engineer's part may be missing)
                    photo_note = f"could not be measured: {type(exc).__name__}: {exc}"
                finally:
                    kill_group(ticker)  # type: ignore[arg-type]
        finally:
            kill_group(gateway)  # type: ignore[arg-type]
            opc.stop()
    body = [
        f"OPC UA publishing interval {PUBLISHING_MS} ms, gateway alarm tick "
        f"{GATEWAY_TICK_S * 1000:.0f} ms (the default), "
        "SQLite (WAL), event log table follower polling every 20 ms, gunicorn 2 gthread workers, "
        "one SSE subscriber. **Mismatch on-delay set to 0 for this measurement** (the demo's is "
        "10 s; with it the raise latency is 10 s + the figures below, by design).",
        "",
        "| path | n | p50 ms | p95 ms | p99 ms | max ms | target |",
        "|---|---|---|---|---|---|---|",
        f"| OPC UA value change → `alarm.raised` on SSE | {stats(rows_opc)} | p99 ≤ 200 ms "
        f"({'met' if pct(rows_opc, 99) <= 200 else 'NOT met'}) |",
        f"| OPC UA value change → `alarm.cleared` on SSE | {stats(rows_clear)} | — |",
    ]
    if photo_rows:
        body.append(
            f"| photo upload (contradicting SCADA) → `alarm.raised` on SSE, incl. inference | "
            f"{stats(photo_rows)} | ≤ 1000 ms "
            f"({'met' if max(photo_rows) <= 1000 else 'NOT met'}) |"
        )
    else:
        body.append(f"| photo upload → `alarm.raised` | — | — | — | — | — | {photo_note} |")
    body += [
        "",
        "The photo path: upload of a generated 8-bit colour photo of the demo disconnector "
        "(open, SCADA closed) to gunicorn, inference job in the worker right after the commit "
        "(JOBS_URL=immediate), then the alarm from a periodic evaluation "
        f"(`flask alarms tick --every {TICK_S}` in its own process) standing in for the hook: "
        "the inference job does not call `services.alarms.on_inferred_state` yet; once it "
        f"does, the alarm is raised in the job's own transaction and the tick's share "
        f"(≤ {TICK_S * 1000:.0f} ms) goes.",
    ]
    text = "\n".join(body)
    print(text)
    write_section("SCADA and alarms", text, machine_description())


def photo_path(s: dict, opc: OpcUa, sub: Subscriber, http_port: int, b_tag: str) -> list[float]:
    from services.inference.generator import render_for_scene_camera

    opc.set(b_tag, 2)  # SCADA: closed
    time.sleep(0.5)
    out = []
    for i in range(N_PHOTO):
        open_photo = render_for_scene_camera(s["scene"], s["b_cam"], 90.0, seed=100 + i).encode()
        closed = render_for_scene_camera(s["scene"], s["b_cam"], 0.0, seed=500 + i).encode()
        t0 = time.monotonic_ns()
        upload(http_port, s["uploader"], s["b_cam_id"], open_photo)
        out.append((sub.wait_for("alarm.raised", t0, s["b_asset"], timeout_s=20) - t0) / 1e6)
        t1 = time.monotonic_ns()
        upload(http_port, s["uploader"], s["b_cam_id"], closed)
        sub.wait_for("alarm.cleared", t1, s["b_asset"], timeout_s=20)
    return out


class Rtu:
    CA = 47

    def __init__(self, port: int, ioas: dict[int, int]) -> None:
        self.proc = iec104_rtu.start(port, self.CA, ioas)

    def set(self, ioa: int, value: int) -> int:
        return int(iec104_rtu.command(self.proc, f"set {ioa} {value}").split()[1])

    def stop(self) -> None:
        iec104_rtu.stop(self.proc)


def _add_link(url: str, port: int, tags: dict[int, str]) -> dict[str, int]:
    """The site's IEC 104 link: IOA 100, 101, … → every tag; returns {tag: ioa}."""
    import sqlalchemy as sa

    from models import Asset, ScadaIec104Link

    engine = sa.create_engine(url)
    ioas = {tag: 100 + i for i, tag in enumerate(tags.values())}
    try:
        with sa.orm.Session(engine) as session, session.begin():
            site_id = session.scalar(sa.select(Asset.site_id).where(Asset.scada_tag.in_(ioas)))
            now = dt.datetime.now(dt.UTC)
            session.add(
                ScadaIec104Link(
                    site_id=site_id,
                    host="127.0.0.1",
                    port=port,
                    points=[
                        {"common_address": Rtu.CA, "ioa": ioa, "tag": tag}
                        for tag, ioa in ioas.items()
                    ],
                    enabled=True,
                    created_at=now,
                    updated_at=now,
                )
            )
    finally:
        engine.dispose()
    return ioas


def _gateway(env: dict[str, str], log: Path, *args: str) -> subprocess.Popen[bytes]:
    with log.open("ab") as out:
        return subprocess.Popen(
            [sys.executable, "-m", "flask", "--app", "wsgi", "scada-gateway", *args],
            cwd=ROOT,
            env=env,
            stdout=out,
            stderr=out,
            start_new_session=True,
        )


def _wait_for_sample(url: str, tag: str, source: str, timeout_s: float = 60.0) -> None:
    """Until the gateway has written `tag` from `source` (it is up and subscribed)."""
    import sqlalchemy as sa

    from models import ScadaPoint

    engine = sa.create_engine(url)
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            with engine.connect() as conn:
                got = conn.execute(
                    sa.select(ScadaPoint.source).where(ScadaPoint.tag == tag)
                ).scalar()
            if got == source:
                return
            time.sleep(0.1)
    finally:
        engine.dispose()
    raise TimeoutError(f"the gateway wrote no {source} sample of {tag}")


def _flips(sub: Subscriber, asset: int, flip: Any) -> tuple[list[float], list[float]]:
    raised, cleared = [], []
    for i in range(N):
        t0 = flip(1)  # open: contradicts the photo
        raised.append((sub.wait_for("alarm.raised", t0, asset) - t0) / 1e6)
        time.sleep(0.05 + 0.1 * (i % 3))
        t0 = flip(2)  # closed again: clears
        cleared.append((sub.wait_for("alarm.cleared", t0, asset) - t0) / 1e6)
        time.sleep(0.05)
    return raised, cleared


def c104_alone(n: int) -> list[float]:
    """The library's own share: a c104 server and client in this process, spontaneous
    M_DP_TB_1 `transmit` → the client point's `on_receive` (both threads at 50 ms, c104's
    minimum tick)."""
    import c104

    port = free_port()
    server = c104.Server(ip="127.0.0.1", port=port, tick_rate_ms=50)
    point = server.add_station(common_address=Rtu.CA).add_point(
        io_address=1, type=c104.Type.M_DP_TB_1
    )
    client = c104.Client(tick_rate_ms=50, command_timeout_ms=2000)
    connection = client.add_connection(ip="127.0.0.1", port=port, init=c104.Init.NONE)
    got = threading.Event()
    at = [0]

    def on_receive(
        point: c104.Point, previous_info: c104.Information, message: c104.IncomingMessage
    ) -> c104.ResponseState:
        at[0] = time.monotonic_ns()
        got.set()
        return c104.ResponseState.SUCCESS

    on_receive.__annotations__ = {
        "point": c104.Point,
        "previous_info": c104.Information,
        "message": c104.IncomingMessage,
        "return": c104.ResponseState,
    }
    remote = connection.add_station(common_address=Rtu.CA).add_point(
        io_address=1, type=c104.Type.M_DP_TB_1
    )
    remote.on_receive(callable=on_receive)
    server.start()
    client.start()
    connection.connect()
    deadline = time.monotonic() + 10
    while connection.state != c104.ConnectionState.OPEN and time.monotonic() < deadline:
        if connection.state == c104.ConnectionState.OPEN_MUTED:
            connection.unmute()
        time.sleep(0.01)
    out = []
    try:
        for i in range(n):
            got.clear()
            point.info = c104.DoubleInfo(
                state=c104.Double.ON if i % 2 else c104.Double.OFF,
                quality=c104.Quality(),
                recorded_at=dt.datetime.now(dt.UTC),
            )
            t0 = time.monotonic_ns()
            point.transmit(cause=c104.Cot.SPONTANEOUS)
            if not got.wait(5):
                raise TimeoutError("c104 delivered nothing")
            out.append((at[0] - t0) / 1e6)
            time.sleep(0.03 + 0.017 * (i % 5))
    finally:
        client.stop()
        server.stop()
    return out


def iec104_beside_opcua() -> None:
    load_before = os.getloadavg()
    cpu0 = time.process_time()
    with tempfile.TemporaryDirectory() as tmp:
        instance = Path(tmp) / "instance"
        instance.mkdir()
        s = seed(instance)
        tags = s["tags"]
        a_tag = tags[s["a_asset"]]
        opc_port, rtu_port = free_port(), free_port()
        ioas = _add_link(s["url"], rtu_port, tags)
        env = server_env(
            instance,
            AVREG_ALARM_ON_DELAY_S="0",
            AVREG_ALARM_TICK_S=str(GATEWAY_TICK_S),
            AVREG_SCADA_OPCUA_PUBLISHING_MS=str(PUBLISHING_MS),
            AVREG_EVENTS_POLL_INTERVAL_S="0.02",
        )
        results: dict[str, tuple[list[float], list[float]]] = {}
        with gunicorn(env, workers=2) as http_port:
            sub = Subscriber(http_port, s["viewer"])
            sub.start()
            sub.ready.wait(10)
            opc = OpcUa(opc_port, {t: 2 for t in tags.values()})
            log = Path(tmp) / "gateway.log"
            gateway = _gateway(
                env,
                log,
                "--no-iec104",
                "--endpoint",
                f"opc.tcp://127.0.0.1:{opc_port}/avreg/",
                *[a for t in tags.values() for a in ("--node", f"ns=2;s={t}={t}")],
            )
            try:
                _wait_for_sample(s["url"], a_tag, "opcua")  # up and subscribed
                time.sleep(0.5)
                results["OPC UA"] = _flips(sub, s["a_asset"], lambda v: opc.set(a_tag, v))
            finally:
                kill_group(gateway)  # type: ignore[arg-type]
                opc.stop()
            rtu = Rtu(rtu_port, {ioa: 2 for ioa in ioas.values()})
            gateway = _gateway(env, log)  # the link from the database; no OPC UA endpoint
            try:
                _wait_for_sample(s["url"], a_tag, "iec104")  # the general interrogation
                time.sleep(0.5)
                results["IEC 104"] = _flips(sub, s["a_asset"], lambda v: rtu.set(ioas[a_tag], v))
            finally:
                kill_group(gateway)  # type: ignore[arg-type]
                rtu.stop()
                if os.environ.get("BENCH_VERBOSE"):
                    print(log.read_text()[-3000:])
    floor = c104_alone(N)
    load_after = os.getloadavg()
    rows = []
    for name, (raised, cleared) in results.items():
        verdict = "met" if pct(raised, 99) <= 200 else "NOT met"
        rows.append(
            f"| {name} change → `alarm.raised` on SSE | {stats(raised)} | p99 ≤ 200 ms ({verdict}) |"
        )
        rows.append(f"| {name} change → `alarm.cleared` on SSE | {stats(cleared)} | — |")
    rows.append(
        f"| c104 alone: RTU `transmit` → client callback, one process | {stats(floor)} | — |"
    )
    body = [
        f"One run, one gunicorn (2 gthread workers), one SSE subscriber, SQLite (WAL), event "
        f"follower polling every 20 ms, gateway alarm tick {GATEWAY_TICK_S * 1000:.0f} ms, "
        "**mismatch on-delay 0** (the demo's is 10 s). OPC UA: asyncua server process, 50 ms "
        "publishing interval. IEC 104: c104 RTU process on loopback, spontaneous M_DP_TB_1 "
        "(CP56Time2a), c104 client and server threads at their minimum 50 ms tick. The same "
        "disconnector, the same photo (closed), flipped open/closed "
        f"{N} times per protocol, one protocol after the other. Load average "
        f"{load_before[0]:.2f} before, {load_after[0]:.2f} after (1 min; the machine is shared); "
        f"bench process CPU {time.process_time() - cpu0:.1f} s.",
        "",
        "| path | n | p50 ms | p95 ms | p99 ms | max ms | target |",
        "|---|---|---|---|---|---|---|",
        *rows,
        "",
        "The last row is the library's own share of the IEC 104 path, measured in the same "
        "run: a c104 server and client in one process, nothing else; their threads tick at "
        "50 ms at least (c104 refuses less), and the IEC 104 rows above include this share. "
        'The p99 ≤ 200 ms target is the OPC UA path\'s ("SCADA and alarms"), applied to both.',
    ]
    text = "\n".join(body)
    print(text)
    write_section("SCADA: IEC 104 beside OPC UA", text, machine_description())


if __name__ == "__main__":
    if sys.argv[1:] == ["iec104"]:
        iec104_beside_opcua()
    else:
        main()
