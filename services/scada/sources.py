"""SCADA sources behind one interface (STYLE 9): each `run`s until `stop` is set and hands
batches of raw readings (`{tag, state | dbpos, quality?, quality_kind?, source_time?}`, the
push endpoint's item shape) to an async sink, which writes them through `ingest_batch`.

- `FakeSource`: scripted batches, for tests and the demo;
- `HttpPollSource`: GETs a middleware URL and maps its fields by configuration;
- `OpcUaSource`: OPC UA subscriptions (asyncua) with reconnect and exponential back-off.

No source touches the database: the gateway process owns that (services/scada/gateway.py).
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import logging
import random
from collections.abc import Awaitable, Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Protocol

log = logging.getLogger(__name__)

Sink = Callable[[str, list[dict[str, Any]]], Awaitable[None]]


class ScadaSource(Protocol):
    name: str

    async def run(self, sink: Sink, stop: asyncio.Event) -> None: ...


async def _sleep_or_stop(stop: asyncio.Event, seconds: float) -> bool:
    """Sleep; True if `stop` was set meanwhile."""
    with contextlib.suppress(TimeoutError):
        await asyncio.wait_for(stop.wait(), timeout=max(0.0, seconds))
    return stop.is_set()


async def run_reconnecting(
    session: Callable[[Sink, asyncio.Event], Awaitable[None]],
    sink: Sink,
    stop: asyncio.Event,
    backoff: Backoff,
    label: str,
    ended: str,
    sleep: Callable[[asyncio.Event, float], Awaitable[bool]] = _sleep_or_stop,
    logger: logging.Logger = log,
) -> None:
    """Run one `session` after another until `stop`: a session that fails, or ends while
    not stopped, is logged and followed by the back-off's next delay (the OPC UA and IEC 104
    sources share this loop)."""
    while not stop.is_set():
        try:
            await session(sink, stop)
            if stop.is_set():
                return
            raise ConnectionError(f"the {label} {ended}")
        except Exception as exc:  # noqa: BLE001  (reconnect on anything)
            delay = backoff.next_delay()
            logger.warning(
                "%s: %s: %s; reconnecting in %.2f s", label, type(exc).__name__, exc, delay
            )
            if await sleep(stop, delay):
                return


@dataclass
class Backoff:
    """Exponential back-off with full jitter, reset by a success."""

    minimum_s: float = 0.5
    maximum_s: float = 30.0
    attempt: int = 0

    def next_delay(self) -> float:
        ceiling = min(self.maximum_s, self.minimum_s * 2**self.attempt)
        self.attempt += 1
        return random.uniform(self.minimum_s, max(self.minimum_s, ceiling))

    def reset(self) -> None:
        self.attempt = 0


def _iso(t: dt.datetime | None) -> str | None:
    if t is None:
        return None
    return (t if t.tzinfo else t.replace(tzinfo=dt.UTC)).astimezone(dt.UTC).isoformat()


@dataclass
class FakeSource:
    """Emits scripted `(delay_s, [items])` batches, then waits for `stop`."""

    script: list[tuple[float, list[dict[str, Any]]]]
    name: str = "simulator"

    async def run(self, sink: Sink, stop: asyncio.Event) -> None:
        for delay_s, items in self.script:
            if await _sleep_or_stop(stop, delay_s):
                return
            await sink(self.name, list(items))
        await stop.wait()


def map_fields(item: Any, mapping: dict[str, str]) -> dict[str, Any]:
    """A middleware item → our item shape. `mapping` maps our field names (tag, state, dbpos,
    quality, quality_kind, source_time) to the middleware's (dotted paths allowed); fields it
    does not name keep their own name."""
    if not isinstance(item, dict):
        return {"item": item}
    out: dict[str, Any] = {}
    ours = ("tag", "state", "dbpos", "quality", "quality_kind", "source_time")
    for key in ours:
        path = mapping.get(key, key)
        value: Any = item
        for part in path.split("."):
            value = value.get(part) if isinstance(value, dict) else None
        if value is not None:
            out[key] = value
    return out


def _items_at(doc: Any, path: str) -> Any:
    for part in [p for p in path.split(".") if p]:
        doc = doc.get(part) if isinstance(doc, dict) else None
    return doc


@dataclass
class HttpPollSource:
    """GET `url` every `interval_s`; the answer (or `items_path` inside it) is a list of
    items mapped by `mapping`. Only changed readings are passed on."""

    url: str
    mapping: dict[str, str] = field(default_factory=dict)
    items_path: str = ""
    interval_s: float = 2.0
    timeout_s: float = 5.0
    backoff: Backoff = field(default_factory=Backoff)
    fetch: Callable[[str, float], Any] | None = None
    name: str = "poll"
    _last: dict[str, tuple[Any, ...]] = field(default_factory=dict)

    def _get(self, url: str, timeout_s: float) -> Any:
        import requests

        response = requests.get(url, timeout=timeout_s, headers={"Accept": "application/json"})
        response.raise_for_status()
        return response.json()

    def changed(self, doc: Any) -> list[dict[str, Any]]:
        items = _items_at(doc, self.items_path)
        if not isinstance(items, list):
            return [{"item": items, "_error": "the answer holds no list of items"}]
        out = []
        for raw in items:
            item = map_fields(raw, self.mapping)
            key = str(item.get("tag"))
            value = tuple(str(item.get(k)) for k in ("state", "dbpos", "quality", "source_time"))
            if self._last.get(key) != value:
                self._last[key] = value
                out.append(item)
        return out

    async def run(self, sink: Sink, stop: asyncio.Event) -> None:
        fetch = self.fetch or self._get
        while not stop.is_set():
            try:
                doc = await asyncio.to_thread(fetch, self.url, self.timeout_s)
            except Exception as exc:  # noqa: BLE001  (any failure: back off and retry)
                delay = self.backoff.next_delay()
                log.warning("poll of %s failed (%s); retrying in %.1f s", self.url, exc, delay)
                if await _sleep_or_stop(stop, delay):
                    return
                continue
            self.backoff.reset()
            items = self.changed(doc)
            if items:
                await sink(self.name, items)
            if await _sleep_or_stop(stop, self.interval_s):
                return


def reading_from_datavalue(tag: str, value: Any, status_code: int, source_time: Any) -> dict:
    """An OPC UA DataValue → our item: Int32 values are double points (0..3), strings are
    state words, booleans are closed (True) / open (False), no value is `bad`."""
    item: dict[str, Any] = {"tag": tag, "quality": int(status_code), "quality_kind": "opcua"}
    if value is None:  # a bad status code may come without a value: the position is unknown
        item["state"] = "bad"
    elif isinstance(value, bool):
        item["state"] = "closed" if value else "open"
    elif isinstance(value, int):
        item["dbpos"] = value
    else:
        item["state"] = value
    if isinstance(source_time, dt.datetime):
        item["source_time"] = _iso(source_time)
    return item


class _Handler:
    def __init__(self, queue: asyncio.Queue[dict[str, Any]], tags: dict[Any, str]) -> None:
        self.queue = queue
        self.tags = tags

    def datachange_notification(self, node: Any, val: Any, data: Any) -> None:
        dv = data.monitored_item.Value
        tag = self.tags.get(node.nodeid)
        if tag is None:
            return
        status = dv.StatusCode.value if dv.StatusCode is not None else 0
        self.queue.put_nowait(reading_from_datavalue(tag, val, status, dv.SourceTimestamp))

    def status_change_notification(self, status: Any) -> None:
        log.warning("OPC UA subscription status changed: %s", status)


@dataclass
class OpcUaSource:
    """Subscribes to `nodes` ({node id string: tag}) at `endpoint`. A lost connection (the
    watchdog read fails or times out) is dropped and retried with exponential back-off; the
    new subscription delivers every node's current value again."""

    endpoint: str
    nodes: dict[str, str]
    publishing_ms: float = 50.0
    timeout_s: float = 4.0
    watchdog_s: float = 1.0
    backoff: Backoff = field(default_factory=Backoff)
    name: str = "opcua"
    connections: int = 0

    async def run(self, sink: Sink, stop: asyncio.Event) -> None:
        await run_reconnecting(
            self._session, sink, stop, self.backoff, f"OPC UA {self.endpoint}", "session ended"
        )

    async def _session(self, sink: Sink, stop: asyncio.Event) -> None:
        from asyncua import Client

        client = Client(url=self.endpoint, timeout=self.timeout_s)
        queue: asyncio.Queue[dict[str, Any]] = asyncio.Queue()
        await client.connect()
        try:
            nodes = [client.get_node(nid) for nid in self.nodes]
            tags = {node.nodeid: tag for node, tag in zip(nodes, self.nodes.values(), strict=True)}
            sub = await client.create_subscription(self.publishing_ms, _Handler(queue, tags))
            await sub.subscribe_data_change(nodes, sampling_interval=self.publishing_ms / 2)
            self.connections += 1
            self.backoff.reset()
            log.info("OPC UA %s: subscribed to %d nodes", self.endpoint, len(nodes))
            await self._pump(client, queue, sink, stop)
        finally:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(client.disconnect(), timeout=1.0)

    async def _pump(
        self, client: Any, queue: asyncio.Queue[dict[str, Any]], sink: Sink, stop: asyncio.Event
    ) -> None:
        loop = asyncio.get_running_loop()
        next_check = loop.time() + self.watchdog_s
        while not stop.is_set():
            try:
                first = await asyncio.wait_for(queue.get(), timeout=0.1)
            except TimeoutError:
                first = None
            if first is not None:
                batch = [first]
                while not queue.empty():
                    batch.append(queue.get_nowait())
                await sink(self.name, batch)
            if loop.time() >= next_check:
                next_check = loop.time() + self.watchdog_s
                await client.check_connection()
                await asyncio.wait_for(
                    client.nodes.server_state.read_value(), timeout=self.timeout_s
                )


def describe(sources: Iterable[ScadaSource]) -> str:
    return ", ".join(s.name for s in sources)
