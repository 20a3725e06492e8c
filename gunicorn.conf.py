"""gunicorn settings: PhotoWorker (app/gunicorn_worker.py) with a pool of threads for
long-lived event streams. Override with environment variables, e.g. AVREG_BIND=0.0.0.0:8000
AVREG_WORKERS=4 AVREG_WORKER_CLASS=gthread."""

import os
from pathlib import Path

# One address or several, comma-separated: `unix:/run/avreg/gunicorn.sock` for the nginx on
# this host (cheaper per request than loopback TCP: bench/RESULTS.md, issue 19), a TCP
# address for nginx on other hosts, e.g. AVREG_BIND=unix:/run/avreg/gunicorn.sock,10.0.0.11:8000
bind = [a.strip() for a in os.environ.get("AVREG_BIND", "127.0.0.1:8000").split(",") if a.strip()]
workers = int(os.environ.get("AVREG_WORKERS", "2"))
# PhotoWorker, chosen by measurement (bench/photos.py nginx, bench/RESULTS.md "Latest photo
# against nginx (issue 19)", gthread, sync, gevent and it in one run): gthread's threads,
# keep-alive and semantics for every request, and an event loop that answers the latest
# photo from memory without gunicorn's WSGI parsing, writing and thread hand-offs — about
# a third of gthread's CPU per latest-photo request. sync holds a worker per connection (no
# keep-alive; an event stream would take a whole worker); gevent monkey-patches the app's
# threads and costs more than gthread. `gthread` stays a supported choice.
worker_class = os.environ.get("AVREG_WORKER_CLASS", "app.gunicorn_worker.PhotoWorker")
# Each open event stream (SSE) holds one thread (gthread's, or PhotoWorker's pool's) for as
# long as the client listens; a VR control room may keep dozens open. Idle threads cost
# little memory and no CPU.
threads = int(os.environ.get("AVREG_THREADS", "64"))
# Calibrations of thousands of keypoints and slow clients must not be killed early.
timeout = int(os.environ.get("AVREG_TIMEOUT", "60"))
# On SIGTERM/Ctrl-C, requests in flight get this long before the workers are killed; an open
# event stream never ends by itself and would hold the shutdown for the whole timeout (it
# reconnects with Last-Event-ID to the next server, losing nothing). 8 s: every process of
# the deployment stops within 10 s.
graceful_timeout = int(os.environ.get("AVREG_GRACEFUL_TIMEOUT", "8"))
keepalive = 5
accesslog = None  # the app logs each request itself, structured, with its request id
errorlog = "-"
loglevel = os.environ.get("AVREG_GUNICORN_LOGLEVEL", "info")

# SO_REUSEPORT on the listening socket(s). Note: gunicorn's master binds each address once
# and every worker accepts from that one inherited socket, so this does not spread
# connections over the workers by itself (each PhotoWorker accepts in bounded batches).
# Linux refuses SO_REUSEPORT on a unix-domain socket: off when one is bound.
reuse_port = not any(a.startswith("unix:") for a in bind)

# Prometheus multiprocess mode (GET /metrics sums every worker's and job worker's files):
# the folder must be in the environment before any worker imports prometheus_client.
_instance = os.environ.get("AVREG_INSTANCE_PATH") or str(
    Path(__file__).resolve().parent / "instance"
)
os.environ.setdefault("PROMETHEUS_MULTIPROC_DIR", str(Path(_instance) / "prometheus"))


def on_starting(server):  # noqa: ARG001  (gunicorn's hook signature)
    """A fresh start counts afresh: drop the files of processes that no longer run (a job
    worker that is running keeps its own)."""
    from services.metrics import clean_multiprocess_dir, pid_alive

    folder = os.environ["PROMETHEUS_MULTIPROC_DIR"]
    os.makedirs(folder, exist_ok=True)
    clean_multiprocess_dir(folder, pid_alive)


def child_exit(server, worker):  # noqa: ARG001
    from prometheus_client import multiprocess

    multiprocess.mark_process_dead(worker.pid)
