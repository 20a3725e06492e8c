"""The SCADA gateway process against a real OPC UA server process on loopback: values flow,
and flow again after the server is killed and restarted (reconnect with back-off)."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest
import sqlalchemy as sa

from tests.support import opcua_server
from tests.support.servers import ROOT, free_port, kill_group, server_env

# serial: asserts wall-clock bounds (latency, kill/restart timing); make test runs it alone
pytestmark = pytest.mark.serial

pytest.importorskip("asyncua")


def start_opcua(port: int, **values: int) -> subprocess.Popen[str]:
    return opcua_server.start(port, values)


stop_opcua = opcua_server.stop


def command(proc: subprocess.Popen[str], line: str) -> None:
    assert opcua_server.command(proc, line).startswith("ok")


def seed_database(instance: Path) -> str:
    """Schema from the models (tests only, like tests/conftest.py) and two tagged assets."""
    from models import Asset, Base, Site

    instance.mkdir(parents=True, exist_ok=True)
    url = f"sqlite:///{instance / 'server.sqlite3'}"
    engine = sa.create_engine(url)
    Base.metadata.create_all(engine)
    with sa.orm.Session(engine) as session, session.begin():
        site = Site(name="Sub", kind="substation")
        session.add_all(
            [
                site,
                Asset(site=site, name="Q1", kind="disconnector", scada_tag="Q1"),
                Asset(site=site, name="Q2", kind="disconnector", scada_tag="Q2"),
            ]
        )
    engine.dispose()
    return url


def states(url: str, tag: str) -> list[tuple[str, str, str]]:
    from models import ScadaPoint, ScadaSample

    engine = sa.create_engine(url)
    try:
        with sa.orm.Session(engine) as session:
            rows = session.execute(
                sa.select(ScadaSample.state, ScadaSample.quality, ScadaSample.source)
                .join(ScadaPoint, ScadaPoint.id == ScadaSample.point_id)
                .where(ScadaPoint.tag == tag)
                .order_by(ScadaSample.id)
            ).all()
            return [tuple(r) for r in rows]
    finally:
        engine.dispose()


def wait_for(predicate, timeout_s: float = 20.0, what: str = "") -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def test_gateway_subscribes_and_survives_a_server_restart(tmp_path):
    instance = tmp_path / "instance"
    url = seed_database(instance)
    port = free_port()
    endpoint = f"opc.tcp://127.0.0.1:{port}/avreg/"
    env = server_env(
        instance,
        AVREG_SCADA_BACKOFF_MIN_S="0.2",
        AVREG_SCADA_BACKOFF_MAX_S="1.0",
        AVREG_SCADA_OPCUA_TIMEOUT_S="2",
        AVREG_ALARM_TICK_S="0.2",
    )
    log = (tmp_path / "gateway.log").open("w")
    server = start_opcua(port, Q1=1, Q2=2)
    gateway = None
    try:
        gateway = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "flask",
                "--app",
                "wsgi",
                "scada-gateway",
                "--endpoint",
                endpoint,
                "--node",
                "ns=2;s=Q1=Q1",
                "--node",
                "ns=2;s=Q2=Q2",
                "--interval-ms",
                "50",
            ],
            cwd=ROOT,
            env=env,
            stdout=log,
            stderr=log,
            start_new_session=True,
        )
        # The subscription delivers the current values, then every change.
        wait_for(lambda: ("open", "good", "opcua") in states(url, "Q1"), what="Q1 open")
        wait_for(lambda: ("closed", "good", "opcua") in states(url, "Q2"), what="Q2 closed")
        command(server, "set Q1 2")
        wait_for(lambda: states(url, "Q1")[-1][0] == "closed", what="Q1 closed")
        command(server, "set Q1 3")  # double point 11: bad state, bad quality
        wait_for(lambda: states(url, "Q1")[-1][:2] == ("bad", "bad"), what="Q1 bad")
        command(server, "set Q1 1")
        command(server, "quality Q1 bad")  # a bad OPC UA status code
        wait_for(
            lambda: (
                states(url, "Q1")[-2:]
                and states(url, "Q1")[-1][1] == "bad"
                and any(s[0] == "open" for s in states(url, "Q1")[-3:])
            ),
            what="Q1 bad quality",
        )

        # Kill the server; the gateway keeps retrying; a new server gets subscribed again.
        stop_opcua(server)
        time.sleep(1.5)
        assert gateway.poll() is None, "the gateway died with the server"
        n_before = len(states(url, "Q1"))
        server = start_opcua(port, Q1=0, Q2=2)
        wait_for(
            lambda: (
                len(states(url, "Q1")) > n_before and states(url, "Q1")[-1][0] == "intermediate"
            ),
            timeout_s=30,
            what="Q1 intermediate after the restart",
        )
        command(server, "set Q1 2")
        wait_for(lambda: states(url, "Q1")[-1][0] == "closed", what="Q1 closed after restart")
        assert gateway.poll() is None
    finally:
        stop_opcua(server)
        if gateway is not None:
            kill_group(gateway)  # type: ignore[arg-type]
        log.close()
    text = (tmp_path / "gateway.log").read_text()
    assert "reconnecting" in text, text[-2000:]
