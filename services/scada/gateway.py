"""The SCADA gateway process (`flask scada-gateway`): runs the sources in one asyncio loop,
writes their readings through the same ingest service as the push endpoint, and runs the
periodic alarm evaluation. Never inside a gunicorn worker: a worker may be killed or forked
at any time, an OPC UA session must not be."""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import logging
import signal
from collections.abc import Callable
from typing import Any

from services.scada.sources import ScadaSource

log = logging.getLogger(__name__)

Writer = Callable[[str, list[dict[str, Any]]], None]


async def run_gateway(
    sources: list[ScadaSource],
    write: Writer,
    tick: Callable[[], None] | None,
    *,
    tick_s: float = 0.5,
    stop: asyncio.Event | None = None,
) -> None:
    """Run until `stop` (or SIGTERM/SIGINT). Database work runs on one thread, in order."""
    stop = stop or asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        with contextlib.suppress(NotImplementedError, RuntimeError):  # not the main thread
            loop.add_signal_handler(sig, stop.set)
    db_thread = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="scada-db")

    async def sink(source: str, items: list[dict[str, Any]]) -> None:
        try:
            await loop.run_in_executor(db_thread, write, source, items)
        except Exception:  # noqa: BLE001  (one bad write must not stop the feed)
            log.exception("writing %d readings from %s failed", len(items), source)

    async def ticker() -> None:
        while not stop.is_set() and tick is not None:
            try:
                await loop.run_in_executor(db_thread, tick)
            except Exception:  # noqa: BLE001
                log.exception("alarm tick failed")
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), timeout=tick_s)

    tasks = [asyncio.create_task(s.run(sink, stop), name=s.name) for s in sources]
    tasks.append(asyncio.create_task(ticker(), name="tick"))
    try:
        await stop.wait()
    finally:
        stop.set()
        await asyncio.gather(*tasks, return_exceptions=True)
        db_thread.shutdown(wait=True)
