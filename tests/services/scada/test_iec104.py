"""The IEC 104 source's pieces without a gateway: c104's double-point info → our reading,
and the reconnect back-off with an injected sleep (no RTU listening)."""

from __future__ import annotations

import asyncio
import datetime as dt

import pytest

from services.scada.iec104 import Iec104Point, Iec104Source, reading_from_info
from services.scada.sources import Backoff
from services.scada.values import normalise_quality
from tests.support.servers import free_port

c104 = pytest.importorskip("c104")


def test_a_double_point_info_becomes_a_reading():
    at = dt.datetime(2026, 12, 17, 5, 0, 1, 250000, tzinfo=dt.UTC)
    info = c104.DoubleInfo(
        state=c104.Double.ON, quality=c104.Quality.Blocked | c104.Quality.Invalid, recorded_at=at
    )
    item = reading_from_info("Q1", info.state, info.quality, info.recorded_at)
    assert item == {
        "tag": "Q1",
        "dbpos": 2,
        "quality": 0x90,
        "quality_kind": "iec104",
        "source_time": "2026-12-17T05:00:01.250000+00:00",
    }
    plain = c104.DoubleInfo(state=c104.Double.OFF, quality=c104.Quality.Blocked)
    item = reading_from_info("Q2", plain.state, plain.quality, plain.recorded_at)
    assert item["dbpos"] == 1 and "source_time" not in item
    assert normalise_quality(item["quality"], kind="iec104") == "bad"  # BL suppresses
    nt = c104.DoubleInfo(state=c104.Double.INTERMEDIATE, quality=c104.Quality.NonTopical)
    item = reading_from_info("Q3", nt.state, nt.quality, None)
    assert item["dbpos"] == 0 and normalise_quality(item["quality"], kind="iec104") == "uncertain"
    bad = c104.DoubleInfo(state=c104.Double.INDETERMINATE, quality=c104.Quality())
    assert reading_from_info("Q4", bad.state, bad.quality, None)["dbpos"] == 3


def test_no_rtu_backs_off_exponentially_with_the_injected_sleep():
    delays: list[float] = []

    async def sleep(stop: asyncio.Event, seconds: float) -> bool:
        delays.append(seconds)
        if len(delays) >= 4:
            stop.set()
        return stop.is_set()

    async def sink(name, items):
        raise AssertionError("nothing can arrive")

    source = Iec104Source(
        host="127.0.0.1",
        port=free_port(),  # nothing listens there
        points=[Iec104Point(1, 100, "Q1")],
        connect_timeout_s=0.2,
        backoff=Backoff(minimum_s=0.5, maximum_s=3.0),
        sleep=sleep,
    )

    async def main() -> None:
        await asyncio.wait_for(source.run(sink, asyncio.Event()), timeout=20)

    asyncio.run(main())
    assert len(delays) == 4 and source.connections == 0 and source.interrogations == 0
    for attempt, delay in enumerate(delays):
        ceiling = min(3.0, 0.5 * 2**attempt)
        assert 0.5 - 1e-9 <= delay <= ceiling + 1e-9, (attempt, delay)
    assert source.backoff.attempt == 4  # never reset: no link ever opened


def test_the_rtu_simulator_command_refuses_bad_points(runner):
    for bad in ("100=7", "x=1", "100", "100=1:M_SP_NA_1"):
        result = runner.invoke(args=["scada", "rtu-sim", "--port", "1", bad])
        assert result.exit_code == 2 and "IOA=VALUE" in result.output, (bad, result.output)
    result = runner.invoke(args=["scada", "rtu-sim", "--ca", "0", "100=1"])
    assert result.exit_code == 2 and "--ca" in result.output
