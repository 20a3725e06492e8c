"""Commands of the SCADA feeds and alarms: `flask scada-gateway`, `flask scada poll`,
`flask scada simulate`, `flask scada rtu-sim`, `flask alarms tick`. Registered by app/cli.py."""

from __future__ import annotations

import asyncio
import datetime as dt
import json
import logging
import random
import time
from typing import Any

import click
from flask import Flask

from app.extensions import db
from services import alarms
from services.scada import ingest
from services.scada.ingest import ScadaLimits

log = logging.getLogger(__name__)


def _mapping(value: Any) -> dict[str, str]:
    # Dict settings may arrive from AVREG_* environment variables as JSON text.
    if isinstance(value, str):
        value = json.loads(value) if value.strip() else {}
    return {str(k): str(v) for k, v in (value or {}).items()}


def _now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def register_scada_commands(app: Flask) -> None:
    alarms.attach_settings(db.engine(app), alarms.AlarmSettings.from_config(app.config))

    def limits(*, feed: bool) -> ScadaLimits:
        c = app.config
        return ScadaLimits(
            future_skew_s=float(c["SCADA_FUTURE_SKEW_S"]),
            # A subscription's value is the server's current value, however old its source
            # timestamp (a switch may not move for months): only pushes are refused as stale.
            max_age_s=3.2e8 if feed else float(c["SCADA_MAX_AGE_S"]),
            batch_max=int(c["SCADA_BATCH_MAX"]) if not feed else 10**9,
        )

    def write(source: str, items: list[dict[str, Any]]) -> None:
        with app.app_context(), db.unit_of_work() as session:
            result = ingest.ingest_batch(
                session,
                items,
                source=source,
                principal=f"gateway:{source}",
                limits=limits(feed=True),
                atomic=False,
            )
        for p in result.problems:
            log.warning("refused reading from %s: %s: %s", source, p.path, p.message)

    def tick() -> dict[str, int]:
        with app.app_context(), db.unit_of_work() as session:
            return alarms.tick(session, _now())

    def poll_source(url: str | None, mapping: str | None, items_path: str | None) -> Any:
        from services.scada.sources import Backoff, HttpPollSource

        c = app.config
        return HttpPollSource(
            url=url or c["SCADA_POLL_URL"],
            mapping=_mapping(mapping if mapping is not None else c["SCADA_POLL_MAPPING"]),
            items_path=items_path if items_path is not None else c["SCADA_POLL_ITEMS_PATH"],
            interval_s=float(c["SCADA_POLL_INTERVAL_S"]),
            backoff=Backoff(float(c["SCADA_BACKOFF_MIN_S"]), float(c["SCADA_BACKOFF_MAX_S"])),
        )

    @app.cli.command("scada-gateway")
    @click.option("--endpoint", help="OPC UA endpoint (default SCADA_OPCUA_ENDPOINT)")
    @click.option("--node", "nodes", multiple=True, help="NODE_ID=TAG, repeatable")
    @click.option(
        "--interval-ms", type=float, help="publishing interval (SCADA_OPCUA_PUBLISHING_MS)"
    )
    @click.option("--poll-url", help="also poll this middleware URL (SCADA_POLL_URL)")
    @click.option(
        "--iec104/--no-iec104",
        default=True,
        help="connect to the enabled IEC 104 links of the database (read at start)",
    )
    @click.option("--site-id", "site_ids", type=int, multiple=True, help="only these sites' links")
    @click.option("--tick/--no-tick", default=True, help="run the periodic alarm evaluation")
    def scada_gateway(
        endpoint: str | None,
        nodes: tuple[str, ...],
        interval_ms: float | None,
        poll_url: str | None,
        iec104: bool,
        site_ids: tuple[int, ...],
        tick: bool,
    ) -> None:
        """Run the SCADA gateway: OPC UA subscriptions, IEC 104 links (and a poller), in this
        process."""
        from services.scada.gateway import run_gateway
        from services.scada.sources import Backoff, OpcUaSource

        c = app.config
        sources: list[Any] = []
        node_map = _mapping(c["SCADA_OPCUA_NODES"])
        for spec in nodes:
            node_id, sep, tag = spec.rpartition("=")
            if not sep or not node_id or not tag:
                raise click.BadParameter(f"{spec!r} is not NODE_ID=TAG", param_hint="--node")
            node_map[node_id] = tag
        endpoint = endpoint or c["SCADA_OPCUA_ENDPOINT"]
        if endpoint:
            if not node_map:
                raise click.UsageError("no OPC UA nodes: give --node NODE_ID=TAG")
            sources.append(
                OpcUaSource(
                    endpoint=endpoint,
                    nodes=node_map,
                    publishing_ms=float(interval_ms or c["SCADA_OPCUA_PUBLISHING_MS"]),
                    timeout_s=float(c["SCADA_OPCUA_TIMEOUT_S"]),
                    backoff=Backoff(
                        float(c["SCADA_BACKOFF_MIN_S"]), float(c["SCADA_BACKOFF_MAX_S"])
                    ),
                )
            )
        if poll_url or c["SCADA_POLL_URL"]:
            sources.append(poll_source(poll_url, None, None))
        n_links = 0
        if iec104:
            from services.scada.iec104 import Iec104Source
            from services.scada.links import enabled_links

            with app.app_context(), db.unit_of_work() as session:
                configured = enabled_links(session, list(site_ids) or None)
            for host, port, points in configured:
                sources.append(
                    Iec104Source(
                        host=host,
                        port=port,
                        points=points,
                        connect_timeout_s=float(c["SCADA_IEC104_CONNECT_TIMEOUT_S"]),
                        backoff=Backoff(
                            float(c["SCADA_BACKOFF_MIN_S"]), float(c["SCADA_BACKOFF_MAX_S"])
                        ),
                    )
                )
            n_links = len(configured)
        if not sources and not tick:
            raise click.UsageError(
                "nothing to do: no OPC UA endpoint, no IEC 104 link, no poll URL, --no-tick"
            )
        click.echo(
            f"scada-gateway: {len(node_map) if endpoint else 0} OPC UA nodes at {endpoint}, "
            f"{n_links} IEC 104 links, poll {poll_url or c['SCADA_POLL_URL']}, tick {tick}",
            err=True,
        )
        asyncio.run(
            run_gateway(sources, write, tick_fn if tick else None, tick_s=float(c["ALARM_TICK_S"]))
        )

    leased_tick: list[Any] = []

    def tick_fn() -> None:
        # Under the workers' alarm-clock lease: one evaluation per period, whoever runs it.
        if not leased_tick:
            import os
            import socket

            from app.worker import ALARM_LEASE
            from services.leases import LeasedTask

            leased_tick.append(
                LeasedTask(
                    ALARM_LEASE,
                    float(app.config["ALARM_TICK_S"]),
                    alarms.tick,
                    db.session_factory(app),
                    f"{socket.gethostname()}:{os.getpid()}:gateway",
                )
            )
        leased_tick[0].run_once()

    @app.cli.group("scada")
    def scada_group() -> None:
        """SCADA feeds: poll a middleware URL, simulate the demo's switching."""

    @scada_group.command("poll")
    @click.option("--url", help="middleware URL (default SCADA_POLL_URL)")
    @click.option("--mapping", help='JSON {our field: theirs}, e.g. {"tag": "name", "dbpos": "dp"}')
    @click.option("--items-path", help="dotted path of the item list in the answer")
    @click.option("--once", is_flag=True, help="one GET, then exit")
    def scada_poll(
        url: str | None, mapping: str | None, items_path: str | None, once: bool
    ) -> None:
        """Poll a middleware URL for switch states (with the periodic alarm evaluation)."""
        from services.scada.gateway import run_gateway

        source = poll_source(url, mapping, items_path)
        if not source.url:
            raise click.UsageError("no URL: give --url or set SCADA_POLL_URL")
        if once:
            items = source.changed(source._get(source.url, source.timeout_s))
            write(source.name, items)
            click.echo(f"{len(items)} readings")
            return
        asyncio.run(run_gateway([source], write, tick_fn, tick_s=float(app.config["ALARM_TICK_S"])))

    @scada_group.command("rtu-sim")
    @click.option("--host", default="127.0.0.1", show_default=True, help="address to listen on")
    @click.option("--port", type=click.IntRange(1, 65535), default=2404, show_default=True)
    @click.option("--ca", type=click.IntRange(1, 65534), default=1, show_default=True)
    @click.argument("points", nargs=-1, required=True)
    def scada_rtu_sim(host: str, port: int, ca: int, points: tuple[str, ...]) -> None:
        """A simulated IEC 60870-5-104 RTU to try the gateway with: POINTS are IOA=VALUE[:TYPE]
        (VALUE a double point 0..3; TYPE M_DP_TB_1, M_DP_NA_1 or MIXED). Prints `ready`, then
        reads `set IOA VALUE`, `quality IOA good|iv,nt,sb,bl`, `time IOA VALUE SECONDS` lines
        from stdin and transmits each change spontaneously."""
        from services.scada.iec104_rtu import main

        for spec in points:
            ioa, sep, rest = spec.partition("=")
            value, _, kind = rest.partition(":")
            if (
                not sep
                or not ioa.isdigit()
                or value not in ("0", "1", "2", "3")
                or kind not in ("", "M_DP_TB_1", "M_DP_NA_1", "MIXED")
            ):
                raise click.BadParameter(f"{spec!r} is not IOA=VALUE[:TYPE]", param_hint="POINTS")
        main(port, ca, list(points), host=host)

    @scada_group.command("simulate")
    @click.option("--site-id", type=int, help="only this site's assets")
    @click.option("--period", type=float, default=5.0, show_default=True, help="s between actions")
    @click.option("--travel", type=float, default=2.0, show_default=True, help="s in intermediate")
    @click.option(
        "--discrepancy-every",
        type=int,
        default=4,
        show_default=True,
        help="every Nth action injects a contradicting state (0: never)",
    )
    @click.option(
        "--hold",
        type=float,
        default=20.0,
        show_default=True,
        help="s an injected discrepancy stands before it is put right",
    )
    @click.option("--steps", type=int, default=0, help="stop after this many actions (0: run on)")
    @click.option("--seed", type=int, default=1)
    def scada_simulate(
        site_id: int | None,
        period: float,
        travel: float,
        discrepancy_every: int,
        hold: float,
        steps: int,
        seed: int,
    ) -> None:
        """Drive the demo's SCADA through the push service: switching with travel time and
        injected discrepancies. An asset whose photos are inferred follows its photo (so that
        only injected discrepancies alarm); one without switches freely."""
        from services.scada.simulator import Simulator

        sim = Simulator(
            random.Random(seed), travel_s=travel, hold_s=hold, discrepancy_every=discrepancy_every
        )
        with app.app_context():
            if not sim.tags(db.session, site_id):
                raise click.UsageError("no asset has a scada_tag to simulate")
        step = 0
        next_action = time.monotonic()
        while not steps or step < steps or sim.pending():
            now_m = time.monotonic()
            with app.app_context(), db.unit_of_work() as session:
                now = _now()
                if now_m >= next_action and (not steps or step < steps):
                    message = sim.act(session, now, site_id=site_id)
                    if message:  # "" while every asset is still travelling
                        step += 1
                        next_action = now_m + period
                        click.echo(message)
                sim.flush_due(session, now)
                alarms.tick(session, now)
            time.sleep(min(float(app.config["ALARM_TICK_S"]), 0.5))

    @app.cli.group("alarms")
    def alarms_group() -> None:
        """Alarms: the periodic evaluation."""

    @alarms_group.command("tick")
    @click.option("--every", type=float, default=0.0, help="repeat every N s (0: once)")
    def alarms_tick(every: float) -> None:
        """Evaluate time-based alarm conditions: on-delays, stuck intermediate, stale images,
        shelving expiry."""
        while True:
            result = tick()
            # Repeating, only ticks that changed something are printed (not one line a second).
            if every <= 0 or result.get("raised") or result.get("unshelved"):
                click.echo(json.dumps(result))
            if every <= 0:
                return
            time.sleep(every)
