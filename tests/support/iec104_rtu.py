"""The IEC 104 RTU simulator (services/scada/iec104_rtu.py) as a process for tests and the
benchmark: start it on a free loopback port, send it commands, stop it."""

from __future__ import annotations

import subprocess
import sys


def start(port: int, ca: int, values: dict[int, int | str]) -> subprocess.Popen[str]:
    """Run the RTU in its own process on 127.0.0.1:`port`; returns once it listens."""
    from tests.support.servers import ROOT

    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.scada.iec104_rtu",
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
