"""The SCADA gateway against a real IEC 60870-5-104 RTU process on loopback (a c104 server,
tests/support/iec104_rtu.py), the link configured per site in the database (issue 18 §2):

- the general interrogation at start fills every mapped point, whatever its type (an RTU
  answering it with M_DP_NA_1 and reporting changes as M_DP_TB_1 at the same address too);
- a switch operation (spontaneous M_DP_TB_1 with its CP56Time2a tag) raises the mismatch
  alarm against the photo, end to end, and closing again clears it;
- IV (invalid) and BL (blocked) quality suppress the alarm like OPC UA bad quality;
- a time tag beyond the skew bound is refused and recorded;
- the RTU restarting with other values loses nothing: the interrogation after the reconnect
  refills the state (and raises the alarm the new state calls for)."""

from __future__ import annotations

import datetime as dt
import subprocess
import sys
import time
from pathlib import Path

import pytest
import sqlalchemy as sa

from tests.support import iec104_rtu
from tests.support.servers import ROOT, free_port, kill_group, server_env

# serial: asserts wall-clock bounds (latency, kill/restart timing); make test runs it alone
pytestmark = pytest.mark.serial

pytest.importorskip("c104")

CA = 47


def seed_database(instance: Path, port: int) -> str:
    """Schema from the models (tests only, like tests/conftest.py), a site with Q1 (a camera
    whose latest photo shows it closed) and Q2, and the site's IEC 104 link."""
    from models import Asset, Base, Camera, ScadaIec104Link, Site
    from tests.support.inference_rows import store_inference

    instance.mkdir(parents=True, exist_ok=True)
    url = f"sqlite:///{instance / 'server.sqlite3'}"
    engine = sa.create_engine(url)
    Base.metadata.create_all(engine)
    now = dt.datetime.now(dt.UTC)
    with sa.orm.Session(engine) as session, session.begin():
        site = Site(name="Sub", kind="substation")
        q1 = Asset(site=site, name="Q1", kind="disconnector", scada_tag="Q1")
        q2 = Asset(site=site, name="Q2", kind="disconnector", scada_tag="Q2")
        session.add_all([site, q1, q2])
        session.flush()
        camera = Camera(asset_id=q1.id, name="C1", mode="color", width=640, height=480)
        session.add(camera)
        session.flush()
        store_inference(session, camera, "closed", now, confidence=1.0)
        session.add(
            ScadaIec104Link(
                site_id=site.id,
                host="127.0.0.1",
                port=port,
                points=[
                    {"common_address": CA, "ioa": 100, "tag": "Q1"},
                    {"common_address": CA, "ioa": 101, "tag": "Q2"},
                ],
                enabled=True,
                created_at=now,
                updated_at=now,
            )
        )
    engine.dispose()
    return url


def query(url: str, fn):
    engine = sa.create_engine(url)
    try:
        with sa.orm.Session(engine) as session:
            return fn(session)
    finally:
        engine.dispose()


def samples(url: str, tag: str) -> list[tuple]:
    from models import ScadaPoint, ScadaSample

    return query(
        url,
        lambda s: [
            tuple(r)
            for r in s.execute(
                sa.select(
                    ScadaSample.state,
                    ScadaSample.quality,
                    ScadaSample.source,
                    ScadaSample.source_time,
                    ScadaSample.received_at,
                )
                .join(ScadaPoint, ScadaPoint.id == ScadaSample.point_id)
                .where(ScadaPoint.tag == tag)
                .order_by(ScadaSample.id)
            )
        ],
    )


def mismatch(url: str) -> tuple[bool, bool] | None:
    """(active, suppressed) of Q1's newest position_mismatch alarm."""
    from models import Alarm, Asset

    def newest(s):
        row = s.execute(
            sa.select(Alarm.active, Alarm.suppressed)
            .join(Asset, Asset.id == Alarm.asset_id)
            .where(Asset.scada_tag == "Q1", Alarm.condition == "position_mismatch")
            .order_by(Alarm.id.desc())
            .limit(1)
        ).first()
        return tuple(row) if row else None

    return query(url, newest)


def n_mismatch_alarms(url: str) -> int:
    from models import Alarm

    return query(
        url,
        lambda s: s.scalar(
            sa.select(sa.func.count(Alarm.id)).where(Alarm.condition == "position_mismatch")
        ),
    )


def rejections(url: str) -> list[tuple[str, str]]:
    from models import ScadaRejection

    return query(
        url,
        lambda s: [
            tuple(r)
            for r in s.execute(sa.select(ScadaRejection.source, ScadaRejection.field)).all()
        ],
    )


def wait_for(predicate, timeout_s: float = 20.0, what: str = "") -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def send(rtu: subprocess.Popen[str], line: str) -> None:
    assert iec104_rtu.command(rtu, line).startswith("ok")


def test_iec104_link_interrogates_alarms_suppresses_and_survives_an_rtu_restart(tmp_path):
    instance = tmp_path / "instance"
    port = free_port()
    url = seed_database(instance, port)
    env = server_env(
        instance,
        AVREG_SCADA_BACKOFF_MIN_S="0.2",
        AVREG_SCADA_BACKOFF_MAX_S="1.0",
        AVREG_SCADA_IEC104_CONNECT_TIMEOUT_S="2",
        AVREG_ALARM_TICK_S="0.2",
        AVREG_ALARM_ON_DELAY_S="0",
    )
    log = (tmp_path / "gateway.log").open("w")
    rtu = iec104_rtu.start(port, CA, {100: "2:MIXED", 101: "1:M_DP_NA_1", 102: "2:M_DP_TB_1"})
    gateway = None
    try:
        gateway = subprocess.Popen(
            [sys.executable, "-m", "flask", "--app", "wsgi", "scada-gateway"],
            cwd=ROOT,
            env=env,
            stdout=log,
            stderr=log,
            start_new_session=True,
        )
        # The general interrogation fills both points (IOA 100 answers it as M_DP_NA_1 and
        # reports changes as M_DP_TB_1, like many RTUs; 102 is not mapped).
        wait_for(lambda: samples(url, "Q1") and samples(url, "Q2"), what="interrogation")
        assert samples(url, "Q1")[-1][:3] == ("closed", "good", "iec104")
        assert samples(url, "Q2")[-1][:3] == ("open", "good", "iec104")
        assert samples(url, "Q2")[-1][3] is None  # M_DP_NA_1 has no time tag
        assert mismatch(url) is None  # SCADA closed, the photo closed

        # A switch operation: spontaneous double point 01 with its CP56Time2a time tag.
        before = dt.datetime.now(dt.UTC)
        send(rtu, "set 100 1")
        wait_for(lambda: mismatch(url) == (True, False), what="mismatch alarm raised")
        state, quality, source, source_time, received_at = samples(url, "Q1")[-1]
        assert (state, quality, source) == ("open", "good", "iec104")
        assert source_time is not None
        assert abs((source_time - before).total_seconds()) < 2.0  # the RTU's clock: ours
        assert source_time <= received_at + dt.timedelta(seconds=1)

        # IV and BL quality: not evaluable, the standing alarm is suppressed.
        for flags in ("iv", "bl"):
            send(rtu, f"quality 100 {flags}")
            wait_for(lambda: mismatch(url) == (True, True), what=f"suppressed by {flags}")
            assert samples(url, "Q1")[-1][1] == "bad"
            send(rtu, "quality 100 good")
            wait_for(lambda: mismatch(url) == (True, False), what=f"back from {flags}")
        send(rtu, "quality 100 nt")  # not topical: uncertain, still evaluated
        wait_for(lambda: samples(url, "Q1")[-1][1] == "uncertain", what="NT uncertain")
        assert mismatch(url) == (True, False)
        send(rtu, "quality 100 good")

        # A time tag a minute ahead of our clock is refused and recorded.
        send(rtu, "time 100 1 60")
        wait_for(
            lambda: any(
                src == "iec104" and field.endswith("].source_time")
                for src, field in rejections(url)
            ),
            what="skew refused",
        )

        send(rtu, "set 100 2")  # closed again: the alarm clears
        wait_for(lambda: mismatch(url) == (False, False), what="mismatch cleared")
        alarms_before_restart = n_mismatch_alarms(url)

        # The RTU goes away; Q1 opens and Q2 goes intermediate while the link is down.
        iec104_rtu.stop(rtu)
        time.sleep(1.5)
        assert gateway.poll() is None, "the gateway died with the RTU"
        rtu = iec104_rtu.start(port, CA, {100: "1:MIXED", 101: "0:M_DP_NA_1", 102: "1:M_DP_TB_1"})
        wait_for(
            lambda: samples(url, "Q2")[-1][0] == "intermediate",
            timeout_s=30,
            what="Q2 refilled by the interrogation after the reconnect",
        )
        wait_for(lambda: samples(url, "Q1")[-1][0] == "open", what="Q1 refilled")
        wait_for(lambda: mismatch(url) == (True, False), what="alarm from the refilled state")
        assert n_mismatch_alarms(url) == alarms_before_restart + 1
        send(rtu, "set 100 2")
        wait_for(lambda: mismatch(url) == (False, False), what="cleared after the restart")
        assert gateway.poll() is None
    finally:
        iec104_rtu.stop(rtu)
        if gateway is not None:
            kill_group(gateway)  # type: ignore[arg-type]
        log.close()
    text = (tmp_path / "gateway.log").read_text()
    assert "1 IEC 104 links" in text, text[-2000:]
    assert "reconnecting" in text, text[-2000:]
    assert "IOA 102 is not a mapped double point" in text, text[-2000:]
