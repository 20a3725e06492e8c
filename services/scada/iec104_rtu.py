"""A real IEC 60870-5-104 controlled station (a c104 Server) simulating an RTU, to try the
gateway without one (`flask scada rtu-sim`), and for the tests and the benchmark:

    python -m services.scada.iec104_rtu PORT CA IOA=VALUE[:TYPE] ...

serves double points (VALUE 0..3; TYPE M_DP_TB_1, the default, M_DP_NA_1, or MIXED: answers
interrogations as M_DP_NA_1 and reports changes as M_DP_TB_1, as many RTUs do) of common
address CA at 127.0.0.1:PORT, answers general interrogations, prints `ready` once it
listens, then reads commands from stdin, one per line (each answered `ok <monotonic ns>`
right after the spontaneous transmission, COT 3):

- `set IOA VALUE` — the double point changes, time tag now;
- `quality IOA FLAGS` — FLAGS `good` or a comma list of iv, nt, sb, bl (same value);
- `time IOA VALUE SECONDS` — a change whose CP56Time2a tag is SECONDS from now (skew).
"""

from __future__ import annotations

import datetime as dt
import sys
import time

FLAGS = {"iv": "Invalid", "nt": "NonTopical", "sb": "Substituted", "bl": "Blocked"}


def main(port: int, ca: int, specs: list[str], host: str = "127.0.0.1") -> None:
    import c104

    server = c104.Server(ip=host, port=port, tick_rate_ms=50)
    station = server.add_station(common_address=ca)
    points: dict[int, object] = {}
    qualities: dict[int, object] = {}
    mixed: set[int] = set()

    def place(ioa: int, type_name: str, info: object) -> object:
        # c104 keeps one type per address: a MIXED point is swapped between the two types.
        station.remove_point(ioa)
        point = station.add_point(io_address=ioa, type=getattr(c104.Type, type_name))
        point.info = info
        points[ioa] = point
        return point

    for spec in specs:
        ioa_text, _, rest = spec.partition("=")
        value_text, _, type_name = rest.partition(":")
        ioa = int(ioa_text)
        if type_name == "MIXED":
            mixed.add(ioa)
        info = c104.DoubleInfo(
            state=c104.Double(int(value_text)),
            quality=c104.Quality(),
            recorded_at=dt.datetime.now(dt.UTC),
        )
        place(ioa, "M_DP_NA_1" if ioa in mixed else type_name or "M_DP_TB_1", info)
        qualities[ioa] = c104.Quality()

    def command(parts: list[str]) -> str:
        if parts[0] not in ("set", "time", "quality"):
            raise ValueError(f"unknown command {parts[0]!r}")
        ioa = int(parts[1])
        point = points[ioa]
        state = point.info.state  # type: ignore[attr-defined]
        at = dt.datetime.now(dt.UTC)
        if parts[0] == "set":
            state = c104.Double(int(parts[2]))
        elif parts[0] == "time":
            state = c104.Double(int(parts[2]))
            at += dt.timedelta(seconds=float(parts[3]))
        else:
            quality = c104.Quality()
            if parts[2] != "good":
                for flag in parts[2].split(","):
                    quality = quality | getattr(c104.Quality, FLAGS[flag])
            qualities[ioa] = quality
        info = c104.DoubleInfo(state=state, quality=qualities[ioa], recorded_at=at)
        if ioa in mixed:
            place(ioa, "M_DP_TB_1", info).transmit(cause=c104.Cot.SPONTANEOUS)  # type: ignore[attr-defined]
            answer = f"ok {time.monotonic_ns()}"
            time.sleep(0.2)  # the server thread sends on its tick; then back to NA
            place(ioa, "M_DP_NA_1", c104.DoubleInfo(state=state, quality=qualities[ioa]))
            return answer
        point.info = info  # type: ignore[attr-defined]
        point.transmit(cause=c104.Cot.SPONTANEOUS)  # type: ignore[attr-defined]
        return f"ok {time.monotonic_ns()}"

    server.start()
    deadline = time.monotonic() + 10
    while not server.is_running and time.monotonic() < deadline:
        time.sleep(0.01)
    print("ready", flush=True)
    try:
        for line in sys.stdin:
            parts = line.split()
            if not parts:
                continue
            try:
                answer = command(parts)
            except (IndexError, KeyError, ValueError) as exc:  # a typo: say so, run on
                answer = (
                    f"error {type(exc).__name__}: {exc}; commands: set IOA VALUE, "
                    "quality IOA good|iv,nt,sb,bl, time IOA VALUE SECONDS"
                )
            print(answer, flush=True)
    finally:
        server.stop()


if __name__ == "__main__":
    main(int(sys.argv[1]), int(sys.argv[2]), sys.argv[3:])
