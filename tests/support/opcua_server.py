"""A real OPC UA server (asyncua) for tests and the benchmark, run as its own process:

    python -m tests.support.opcua_server PORT NAME=VALUE ...

serves `ns=2;s=NAME` Int32 double points (0..3) at opc.tcp://127.0.0.1:PORT, prints
`ready` on stdout once it listens, then reads commands from stdin, one per line:
`set NAME VALUE` (the value changes, source timestamp now; answers `ok <monotonic ns>` right
after the write) and `quality NAME bad|good`.
"""

from __future__ import annotations

import asyncio
import datetime
import logging
import subprocess
import sys
import time


async def main(port: int, initial: dict[str, int]) -> None:
    from asyncua import Server, ua

    logging.basicConfig(level=logging.ERROR)
    for name in ("asyncua", "asyncua.server", "asyncua.common"):
        logging.getLogger(name).setLevel(logging.ERROR)
    server = Server()
    await server.init()
    server.set_endpoint(f"opc.tcp://127.0.0.1:{port}/avreg/")
    server.set_security_policy([ua.SecurityPolicyType.NoSecurity])
    idx = await server.register_namespace("urn:avreg:test")
    objects = server.nodes.objects
    folder = await objects.add_folder(idx, "Switches")
    nodes = {}
    for name, value in initial.items():
        nodes[name] = await folder.add_variable(
            ua.NodeId(name, idx), name, ua.Variant(value, ua.VariantType.Int32)
        )
    async with server:
        print("ready", flush=True)
        loop = asyncio.get_running_loop()
        while True:
            line = await loop.run_in_executor(None, sys.stdin.readline)
            if not line:
                return
            parts = line.split()
            if len(parts) == 3 and parts[0] == "set":
                dv = ua.DataValue(
                    ua.Variant(int(parts[2]), ua.VariantType.Int32),
                    SourceTimestamp=datetime.datetime.now(datetime.UTC),
                )
                await nodes[parts[1]].write_value(dv)
                print(f"ok {time.monotonic_ns()}", flush=True)
            elif len(parts) == 3 and parts[0] == "quality":
                code = (
                    ua.StatusCodes.Good if parts[2] == "good" else ua.StatusCodes.BadNoCommunication
                )
                value = await nodes[parts[1]].read_value()
                dv = ua.DataValue(
                    ua.Variant(value, ua.VariantType.Int32),
                    StatusCode_=ua.StatusCode(code),
                    SourceTimestamp=datetime.datetime.now(datetime.UTC),
                )
                await nodes[parts[1]].write_value(dv)
                print(f"ok {time.monotonic_ns()}", flush=True)


def start(port: int, values: dict[str, int]) -> subprocess.Popen[str]:
    """Run this server in its own process on 127.0.0.1:`port`; returns once it listens."""
    from tests.support.servers import ROOT

    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tests.support.opcua_server",
            str(port),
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
        raise RuntimeError(f"OPC UA server did not start: {line!r}")
    return proc


def command(proc: subprocess.Popen[str], line: str) -> str:
    """Send one command line; returns the server's answer (`ok <monotonic ns>`)."""
    if proc.stdin is None or proc.stdout is None:
        raise RuntimeError("the OPC UA server was not started with pipes")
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
    port = int(sys.argv[1])
    initial = {k: int(v) for k, v in (a.split("=") for a in sys.argv[2:])}
    asyncio.run(main(port, initial))
