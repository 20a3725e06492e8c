"""A real IEC 60870-5-104 controlled station (a c104 Server) simulating an RTU, for tests and
the benchmark, run as its own process:

    python -m tests.support.iec104_rtu PORT CA IOA=VALUE[:TYPE] ...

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
import subprocess
import sys
import time

FLAGS = {"iv": "Invalid", "nt": "NonTopical", "sb": "Substituted", "bl": "Blocked"}


def main(port: int, ca: int, specs: list[str]) -> None:
    import c104

    server = c104.Server(ip="127.0.0.1", port=port, tick_rate_ms=50)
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
            ioa = int(parts[1])
            point = points[ioa]
            state = point.info.state  # type: ignore[attr-defined]
            at = dt.datetime.now(dt.UTC)
            if parts[0] == "set":
                state = c104.Double(int(parts[2]))
            elif parts[0] == "time":
                state = c104.Double(int(parts[2]))
                at += dt.timedelta(seconds=float(parts[3]))
            elif parts[0] == "quality":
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
                print(answer, flush=True)
                continue
            point.info = info  # type: ignore[attr-defined]
            point.transmit(cause=c104.Cot.SPONTANEOUS)  # type: ignore[attr-defined]
            print(f"ok {time.monotonic_ns()}", flush=True)
    finally:
        server.stop()


def start(port: int, ca: int, values: dict[int, int | str]) -> subprocess.Popen[str]:
    """Run the RTU in its own process on 127.0.0.1:`port`; returns once it listens."""
    from tests.support.servers import ROOT

    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tests.support.iec104_rtu",
            str(port),
            str(ca),
            *(f"{k}={v}" for k, v in values.items()),
        ],
        cwd=ROOT,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        start_new_session=True,
    )
    line = proc.stdout.readline() if proc.stdout else ""
    if line.strip() != "ready":
        stop(proc)
        raise RuntimeError(f"IEC 104 RTU did not start: {line!r}")
    return proc


def command(proc: subprocess.Popen[str], line: str) -> str:
    """Send one command line; returns the RTU's answer (`ok <monotonic ns>`)."""
    if proc.stdin is None or proc.stdout is None:
        raise RuntimeError("the RTU was not started with pipes")
    proc.stdin.write(line + "\n")
    proc.stdin.flush()
    return proc.stdout.readline().strip()


def stop(proc: subprocess.Popen[str]) -> None:
    from tests.support.servers import kill_group

    kill_group(proc)  # type: ignore[arg-type]
    for pipe in (proc.stdin, proc.stdout):
        if pipe is not None:
            pipe.close()


if __name__ == "__main__":
    main(int(sys.argv[1]), int(sys.argv[2]), sys.argv[3:])
