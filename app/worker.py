"""The worker process (`flask --app wsgi worker`, DESIGN §12): huey's consumer threads run
jobs; beside them, periodic tasks under database leases (services/leases.py) run the alarm
clock every ALARM_TICK_S and the job reaper every JOB_REAP_S, so gunicorn plus N workers
on N machines is the whole deployment. SIGTERM or SIGINT stops it within seconds: running
jobs are handed back (queued again), leases released."""

from __future__ import annotations

import datetime as dt
import logging
import os
import signal
import socket
import sys
import threading
import time
from typing import Any

import click
from flask import Flask
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session

from app.extensions import db
from services import alarms
from services.leases import LeasedTask

log = logging.getLogger(__name__)

ALARM_LEASE = "alarms.tick"
REAPER_LEASE = "jobs.reaper"


def periodic_tasks(app: Flask, owner: str) -> list[LeasedTask]:
    """The worker's periodic tasks, each under its own lease."""
    queue = app.extensions["jobs"]
    factory = db.session_factory(app)

    def alarm_tick(session: Session, now: dt.datetime) -> dict[str, int]:
        return alarms.tick(session, now)

    return [
        LeasedTask(ALARM_LEASE, float(app.config["ALARM_TICK_S"]), alarm_tick, factory, owner),
        LeasedTask(REAPER_LEASE, queue.settings.reap_s, queue.reap, factory, owner),
    ]


def run_worker(app: Flask, threads: int, *, stop_within_s: float = 8.0) -> None:
    import services.job_handlers  # noqa: F401  (registers every handler)

    queue = app.extensions["jobs"]
    if queue.immediate:
        raise click.ClickException("JOBS_URL=immediate runs jobs in-process; no worker")
    owner = f"{socket.gethostname()}:{os.getpid()}"
    consumer = queue.huey.create_consumer(workers=threads, worker_type="thread")
    consumer.start()  # installs huey's signal handlers; ours below replace them
    stop = threading.Event()
    received: list[int] = []

    def on_signal(signum: int, _frame: Any) -> None:
        received.append(signum)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    tasks = periodic_tasks(app, owner)
    for task in tasks:
        task.start(stop)
    click.echo(
        f"worker {owner}: {threads} thread(s) on {queue.url}; alarm clock every "
        f"{app.config['ALARM_TICK_S']} s, reaper every {queue.settings.reap_s} s (leased)",
        err=True,
    )
    while not stop.wait(1.0):
        pass
    started = time.monotonic()
    queue.stopping = True  # a job a consumer thread takes from now on goes back on huey
    consumer.stop(graceful=False)  # threads mid-job are daemons
    handed: list[int] = []
    try:
        handed += queue.hand_back()
        time.sleep(0.3)  # a thread that was claiming as the signal came has registered by now
        handed += queue.hand_back()
    except SQLAlchemyError as exc:  # the reaper retries them once their leases expire
        log.warning("could not hand running jobs back: %s", exc)
    deadline = started + stop_within_s / 2
    for task in tasks:
        task.join(max(0.0, deadline - time.monotonic()))
        task.release()
    name = signal.Signals(received[0]).name if received else "stop"
    click.echo(
        f"worker {owner}: {name}; handed back job(s) {handed or 'none'}, leases released",
        err=True,
    )
    # Threads still inside a handler's compute cannot be interrupted; their outcome would be
    # refused anyway (the lease is gone). Leave now rather than wait for them.
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)
