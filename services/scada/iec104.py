"""IEC 60870-5-104 SCADA source (issue 18 §2): this server is the controlling station, an
RTU or gateway is the controlled station (the `c104` library, lib60870 underneath).

Per link (host, port, the double points it maps):

- connect; on STARTDT confirmation (state OPEN) send a general interrogation C_IC_NA_1
  (QOI 20, station) to every common address the link maps, at start and after every
  reconnect, so the interrogation refills whatever changed while the link was down;
- double points M_DP_NA_1 (type 3) and M_DP_TB_1 (type 31) arrive by (common address, IOA)
  and become readings of the mapped asset tag: DIQ bits 0–1 are the double point (the
  existing `dbpos` mapping, services/scada/values.py), its quality bits IV/NT/SB/BL go as a
  `quality_kind: "iec104"` code; M_DP_TB_1's CP56Time2a time tag is the source time (read as
  UTC; the ingest refuses one further ahead of our clock than SCADA_FUTURE_SKEW_S);
- spontaneous changes (COT 3) and interrogated values (COT 20) go through the same ingest;
- a lost link (or none within `connect_timeout_s`) is dropped and tried again after an
  exponential back-off with jitter (services/scada/sources.Backoff); the sleep is injected.

c104 keeps one type per information object address and discards a message of another type
at a known address (iec104-python issue #60), while RTUs commonly answer an interrogation
with M_DP_NA_1 and report changes as M_DP_TB_1 at the same address. So no point is declared
up front: c104 asks `on_new_point` about each message at an address without one, a mapped
address gets a point of the message's type, and that point is removed again once its message
is taken, so the next message may be of either type. A message at an address the link does
not map (or not a double point) is logged once and dropped.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import logging
import socket
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

from services.scada.sources import Backoff, Sink, _iso, _sleep_or_stop, run_reconnecting

log = logging.getLogger(__name__)

SOURCE_NAME = "iec104"


@dataclass(frozen=True)
class Iec104Point:
    common_address: int
    ioa: int
    tag: str


def reading_from_info(tag: str, state: Any, quality: Any, recorded_at: Any) -> dict[str, Any]:
    """A c104 DoubleInfo's parts → our item: the double point as `dbpos`, the quality
    descriptor's bits as an iec104 code, the CP56Time2a tag (naive: UTC) as source time."""
    qds = int(quality.value) if quality is not None and hasattr(quality, "value") else 0
    item: dict[str, Any] = {
        "tag": tag,
        "dbpos": int(state.value) if hasattr(state, "value") else int(state),
        "quality": qds,
        "quality_kind": "iec104",
    }
    if isinstance(recorded_at, dt.datetime):
        item["source_time"] = _iso(recorded_at)
    return item


Sleep = Callable[[asyncio.Event, float], Awaitable[bool]]


@dataclass
class Iec104Source:
    """One IEC 104 link; `run` until `stop`. `connections` and `interrogations` count what
    happened (tests and the bench read them)."""

    host: str
    port: int
    points: list[Iec104Point]
    connect_timeout_s: float = 5.0
    command_timeout_s: float = 5.0
    tick_ms: int = 50  # c104's thread period; its minimum
    backoff: Backoff = field(default_factory=Backoff)
    sleep: Sleep = _sleep_or_stop
    name: str = SOURCE_NAME
    connections: int = 0
    interrogations: int = 0
    _unknown: set[tuple[int, int]] = field(default_factory=set)

    async def run(self, sink: Sink, stop: asyncio.Event) -> None:
        await run_reconnecting(
            self._session,
            sink,
            stop,
            self.backoff,
            f"IEC 104 {self.host}:{self.port}",
            "link was closed",
            sleep=self.sleep,
            logger=log,
        )

    def _client(self, queue: asyncio.Queue[dict[str, Any]], ip: str) -> tuple[Any, Any]:
        """A fresh c104 client per attempt: its own reconnect timer never runs, ours does."""
        import c104

        loop = asyncio.get_running_loop()
        client = c104.Client(
            tick_rate_ms=max(50, int(self.tick_ms)),
            command_timeout_ms=int(self.command_timeout_s * 1000),
        )
        connection = client.add_connection(ip=ip, port=self.port, init=c104.Init.NONE)
        if connection is None:
            raise ValueError(f"c104 refused the address {ip}:{self.port}")
        tags = {(p.common_address, p.ioa): p.tag for p in self.points}
        double_points = {c104.Type.M_DP_NA_1, c104.Type.M_DP_TB_1}
        stations = {
            ca: connection.add_station(common_address=ca)
            for ca in sorted({p.common_address for p in self.points})
        }

        def forget(ca: int, ioa: int) -> None:
            # Let the next message at this address create its point again, whatever its type.
            with contextlib.suppress(Exception):
                stations[ca].remove_point(ioa)

        def on_receive(
            point: c104.Point, previous_info: c104.Information, message: c104.IncomingMessage
        ) -> c104.ResponseState:
            key = (message.common_address, message.io_address)
            tag = tags.get(key)
            if tag is not None:
                info = message.info
                item = reading_from_info(tag, info.state, info.quality, info.recorded_at)
                loop.call_soon_threadsafe(queue.put_nowait, item)
                loop.call_soon_threadsafe(forget, *key)
            return c104.ResponseState.SUCCESS

        def on_new_point(
            client: c104.Client, station: c104.Station, io_address: int, point_type: c104.Type
        ) -> None:
            """c104 asks here what to do with a message at an address it has no point for:
            a mapped double point gets one of the message's type, which takes the message."""
            key = (station.common_address, io_address)
            if key in tags and point_type in double_points:
                point = station.add_point(io_address=io_address, type=point_type)
                if point is not None:
                    point.on_receive(callable=on_receive)
                return
            if key not in self._unknown:
                self._unknown.add(key)
                log.warning(
                    "IEC 104 %s:%d: %s at CA %d IOA %d is not a mapped double point: ignored",
                    self.host,
                    self.port,
                    point_type,
                    *key,
                )

        # c104 compares a callback's annotations with its own types, not with the strings
        # that `from __future__ import annotations` leaves.
        on_receive.__annotations__ = {
            "point": c104.Point,
            "previous_info": c104.Information,
            "message": c104.IncomingMessage,
            "return": c104.ResponseState,
        }
        on_new_point.__annotations__ = {
            "client": c104.Client,
            "station": c104.Station,
            "io_address": int,
            "point_type": c104.Type,
            "return": None,
        }
        client.on_new_point(callable=on_new_point)
        return client, connection

    async def _session(self, sink: Sink, stop: asyncio.Event) -> None:
        import c104

        queue: asyncio.Queue[dict[str, Any]] = asyncio.Queue()
        # A DNS name is resolved on every attempt (an RTU may move); lib60870 wants an address.
        infos = await asyncio.to_thread(
            socket.getaddrinfo, self.host, self.port, socket.AF_INET, socket.SOCK_STREAM
        )
        client, connection = self._client(queue, infos[0][4][0])
        client.start()
        try:
            connection.connect()
            await self._await_open(connection, stop)
            if stop.is_set():
                return
            self.connections += 1
            self.backoff.reset()
            log.info("IEC 104 %s:%d: link open", self.host, self.port)
            interrogation = asyncio.create_task(self._interrogate(connection))
            try:
                await self._pump(connection, queue, sink, stop, c104.ConnectionState.OPEN)
            finally:
                interrogation.cancel()
                with contextlib.suppress(BaseException):
                    await interrogation
        finally:
            await asyncio.to_thread(client.stop)

    async def _await_open(self, connection: Any, stop: asyncio.Event) -> None:
        import c104

        deadline = time.monotonic() + self.connect_timeout_s
        unmuted = False
        while connection.state != c104.ConnectionState.OPEN:
            if stop.is_set():
                return
            if time.monotonic() > deadline:
                raise TimeoutError(
                    f"no open link within {self.connect_timeout_s:g} s ({connection.state.name})"
                )
            if connection.state == c104.ConnectionState.OPEN_MUTED and not unmuted:
                # STARTDT act: lib60870 sometimes leaves a fresh link muted until asked.
                connection.unmute()
                unmuted = True
            await asyncio.sleep(0.01)

    async def _interrogate(self, connection: Any) -> None:
        """C_IC_NA_1 (QOI 20) to each mapped common address; the answers (COT 20) arrive
        through the points' callbacks like spontaneous changes."""
        import c104

        for ca in sorted({p.common_address for p in self.points}):
            ok = await asyncio.to_thread(
                connection.interrogation,
                common_address=ca,
                cause=c104.Cot.ACTIVATION,
                qualifier=c104.Qoi.STATION,
                wait_for_response=True,
            )
            if ok:
                self.interrogations += 1
            else:
                log.warning(
                    "IEC 104 %s:%d: interrogation of CA %d failed", self.host, self.port, ca
                )

    async def _pump(
        self,
        connection: Any,
        queue: asyncio.Queue[dict[str, Any]],
        sink: Sink,
        stop: asyncio.Event,
        open_state: Any,
    ) -> None:
        while not stop.is_set():
            try:
                first = await asyncio.wait_for(queue.get(), timeout=0.05)
            except TimeoutError:
                first = None
            if first is not None:
                batch = [first]
                while not queue.empty():
                    batch.append(queue.get_nowait())
                await sink(self.name, batch)
            elif connection.state != open_state:
                raise ConnectionError(f"link state {connection.state.name}")
