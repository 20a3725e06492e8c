"""Jobs that are never lost and short transactions (issue 12 items 5–6), against a real
gunicorn (2 gthread workers) and real `flask --app wsgi worker` processes on SQLite, with
the product's default leases (JOB_LEASE_S 30, JOB_HEARTBEAT_S 5, JOB_REAP_S 10):

1. kill -9 of the worker in the middle of a job, then a new worker: how long until the job
   is done, how many runs it took;
2. a ~40 s trajectory job (the issue's 41 s one) while 4 uploaders post distinct photos and
   an admin posts a selftest job every second, all through the HTTP API: failed requests
   by status, and the job's progress as seen by GET /jobs/{id} while it runs.

`--root DIR` runs another checkout's code (e.g. the main branch, to measure the "before");
its worker may not know leases, in which case scenario 1 times out. BENCH_TRAJ_S sets the
target length of the trajectory job (s). Writes the "Jobs: leases, retries, short
transactions" section of bench/RESULTS.md (only when run on this checkout).
"""

from __future__ import annotations

import argparse
import collections
import io
import json
import os
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
import zipfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench._results import machine_description, write_section  # noqa: E402
from bench.photos import photo_jpeg, upload  # noqa: E402
from tests.support import localization as L  # noqa: E402
from tests.support import servers  # noqa: E402
from tests.support.multipart import multipart  # noqa: E402

TRAJ_TARGET_S = float(os.environ.get("BENCH_TRAJ_S", "40"))
UPLOADERS = 4


class Api:
    def __init__(self, port: int, token: str) -> None:
        self.port, self.token = port, token

    def call(self, method: str, path: str, body: object = None, raw: bytes | None = None,
             ctype: str = "application/json") -> tuple[int, dict]:  # fmt: skip
        data = raw if raw is not None else (None if body is None else json.dumps(body).encode())
        req = urllib.request.Request(
            f"http://127.0.0.1:{self.port}/api/v1{path}",
            method=method,
            data=data,
            headers={"Authorization": f"Bearer {self.token}", "Content-Type": ctype},
        )
        try:
            with urllib.request.urlopen(req, timeout=60) as r:
                return r.status, json.loads(r.read())
        except urllib.error.HTTPError as exc:
            return exc.code, json.loads(exc.read() or b"{}")


def start_worker(env: dict[str, str], root: Path, log: Path) -> subprocess.Popen[bytes]:
    with log.open("ab") as err:
        return subprocess.Popen(
            [sys.executable, "-m", "flask", "--app", "wsgi", "worker"],
            cwd=root, env=env, stdout=subprocess.DEVNULL, stderr=err,
        )  # fmt: skip


def wait_job(api: Api, job_id: int, until, timeout_s: float) -> dict:  # noqa: ANN001
    deadline = time.monotonic() + timeout_s
    while True:
        _, job = api.call("GET", f"/jobs/{job_id}")
        if until(job) or time.monotonic() > deadline:
            return job
        time.sleep(0.2)


def setup(tmp: Path, root: Path) -> tuple[dict[str, str], str]:
    env = servers.server_env(tmp)
    subprocess.run([sys.executable, "-m", "flask", "--app", "wsgi", "db", "upgrade"],
                   cwd=root, env=env, check=True, capture_output=True)  # fmt: skip
    out = subprocess.run(
        [sys.executable, "-m", "flask", "--app", "wsgi", "tokens", "create", "--role", "admin",
         "--name", "bench"], cwd=root, env=env, check=True, capture_output=True, text=True,
    ).stdout  # fmt: skip
    return env, out.strip().splitlines()[-1]


def kill_nine(tmp: Path, root: Path) -> dict[str, object]:
    env, token = setup(tmp, root)
    log = tmp / "worker.log"
    with gunicorn_at(env, root) as port:
        api = Api(port, token)
        # A real long job (a 16-frame trajectory, ~1 s a frame), killed a few frames in.
        job = post_trajectory(api, 16)["job"]
        first = start_worker(env, root, log)
        got = wait_job(api, job["id"], lambda j: j["status"] == "running", 120)
        time.sleep(4.0)  # mid-job
        progress_at_kill = api.call("GET", f"/jobs/{job['id']}")[1]["progress"]
        first.send_signal(signal.SIGKILL)
        first.wait(10)
        killed = time.monotonic()
        second = start_worker(env, root, log)
        try:
            got = wait_job(api, job["id"], lambda j: j.get("attempts", 1) > 1
                           or j["status"] in ("done", "failed"), 150)  # fmt: skip
            retried_after = time.monotonic() - killed if got.get("attempts", 1) > 1 else None
            if retried_after is not None:
                got = wait_job(api, job["id"], lambda j: j["status"] in ("done", "failed"), 150)
            done_after = time.monotonic() - killed
        finally:
            second.kill()
            second.wait(10)
    return {
        "status": got["status"],
        "after_s": done_after if got["status"] == "done" else None,
        "progress_at_kill": progress_at_kill,
        "retried_s": retried_after,
        "attempts": got.get("attempts", "n/a"),
    }


def trajectory_zip(frames: int) -> bytes:
    fr = L.corridor_frame()
    buf = io.BytesIO()
    items = []
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("image.png", L.png(fr.photo))
        z.writestr("render.png", L.png(fr.render))
        z.writestr("xyz.npy", L.npy(fr.xyz))
        for i in range(frames):
            items.append({"name": f"f{i}", "image": "image.png", "render": "render.png",
                          "xyz": "xyz.npy", "cam_from_world": L.pose_json(fr.R_drift, fr.t_drift),
                          "true_cam_from_world": L.pose_json(fr.R_true, fr.t_true)})  # fmt: skip
        z.writestr("manifest.json", json.dumps(
            {"K": fr.K.tolist(), "params": {"detector": "sift", "adapter": "none"},
             "frames": items}))  # fmt: skip
    return buf.getvalue()


def post_trajectory(api: Api, frames: int) -> dict:
    body, ctype = multipart([("file", (trajectory_zip(frames), "walk.zip")), ("name", "bench")])
    status, traj = api.call("POST", "/trajectories", raw=body, ctype=ctype)
    if status != 202:
        raise RuntimeError(f"trajectory upload: {status} {traj}")
    return traj


def long_job(tmp: Path, root: Path) -> dict[str, object]:
    env, token = setup(tmp, root)
    log = tmp / "worker.log"
    with gunicorn_at(env, root) as port:
        api = Api(port, token)
        _, site = api.call("POST", "/sites", {"name": "Bench", "kind": "substation"})
        _, asset = api.call("POST", f"/sites/{site['id']}/assets",
                            {"name": "Q1", "kind": "disconnector"})  # fmt: skip
        _, cam = api.call("POST", f"/assets/{asset['id']}/cameras",
                          {"name": "C1", "mode": "color", "width": 1280, "height": 1024})  # fmt: skip
        photos = [photo_jpeg(seed) for seed in range(24)]
        worker = start_worker(env, root, log)
        try:
            # Calibrate the frame count on this machine, now: a 1-frame job warms the worker
            # up (imports, the first plot), then a 10-frame job gives the time per frame.
            took = []
            for n in (1, 10):
                t = post_trajectory(api, n)
                probe = wait_job(api, t["job"]["id"], lambda j: j["status"] in ("done", "failed"),
                                 300)  # fmt: skip
                took.append(_ts(probe["finished_at"]) - _ts(probe["started_at"]))
            frames = min(400, max(8, round(TRAJ_TARGET_S / max(took[1] / 10, 0.05))))
            traj = post_trajectory(api, frames)
            job_id = traj["job"]["id"]
            codes: dict[str, collections.Counter[int]] = {
                "upload": collections.Counter(), "selftest": collections.Counter()}  # fmt: skip
            errors: list[str] = []
            stop = threading.Event()
            seq = iter(range(10**9))
            lock = threading.Lock()

            def uploader() -> None:
                while not stop.is_set():
                    with lock:
                        i = next(seq)
                    # A JPEG comment segment with a counter after SOI: distinct bytes, so a
                    # new photo (and inference job) each time, the image itself unchanged.
                    base = photos[i % len(photos)]
                    note = f"bench {i}".encode()
                    com = b"\xff\xfe" + (len(note) + 2).to_bytes(2, "big") + note
                    try:
                        upload(port, token, cam["id"], base[:2] + com + base[2:])
                        code = 201
                    except RuntimeError as exc:
                        code = int(str(exc).split()[2])
                        errors.append(str(exc)[:200])
                    except OSError as exc:  # refused, reset, timed out
                        code = 0
                        errors.append(f"upload {type(exc).__name__}: {exc}")
                    with lock:
                        codes["upload"][code] += 1

            def selftests() -> None:
                while not stop.wait(1.0):
                    status, body = api.call("POST", "/jobs/selftest", {"echo": "tick"})
                    with lock:
                        codes["selftest"][status] += 1
                    if status != 202:
                        errors.append(f"selftest {status} {str(body)[:200]}")

            threads = [threading.Thread(target=uploader) for _ in range(UPLOADERS)]
            threads.append(threading.Thread(target=selftests))
            progress_seen: list[float] = []
            while True:  # wait for it to start before loading the server
                _, job = api.call("GET", f"/jobs/{job_id}")
                if job["status"] != "queued":
                    break
                time.sleep(0.1)
            for th in threads:
                th.start()
            while job["status"] == "running":
                progress_seen.append(float(job["progress"]))
                time.sleep(1.0)
                _, job = api.call("GET", f"/jobs/{job_id}")
            stop.set()
            for th in threads:
                th.join(60)
        finally:
            worker.kill()
            worker.wait(10)
    duration = _ts(job["finished_at"]) - _ts(job["started_at"])
    during = [p for p in progress_seen if p < 1.0]
    return {
        "frames": frames,
        "status": job["status"],
        "duration_s": duration,
        "uploads": codes["upload"],
        "selftests": codes["selftest"],
        "progress_polls": len(progress_seen),
        "progress_distinct": len(set(during)),
        "progress_max_while_running": max(during) if during else 0.0,
        "errors": errors[:5],
    }


def _ts(value: str) -> float:
    import datetime as dt

    return dt.datetime.fromisoformat(value.replace("Z", "+00:00")).timestamp()


class gunicorn_at:  # noqa: N801  (a context manager like servers.gunicorn, for any checkout)
    def __init__(self, env: dict[str, str], root: Path) -> None:
        self.env, self.root = env, root

    def __enter__(self) -> int:
        self.port = servers.free_port()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "gunicorn", "-c", "gunicorn.conf.py", "wsgi:app"],
            cwd=self.root,
            env={**self.env, "AVREG_BIND": f"127.0.0.1:{self.port}", "AVREG_WORKERS": "2"},
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
        )  # fmt: skip
        servers.wait_for_port(self.port)
        servers.wait_for_app(self.port)
        return self.port

    def __exit__(self, *exc: object) -> None:
        servers.kill_group(self.proc)


def _lscpu() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return "unavailable"
    keep = ("Model name", "CPU(s)", "Thread(s) per core", "Core(s) per socket", "L3 cache")
    fields = dict(line.split(":", 1) for line in out.splitlines() if ":" in line)
    return "; ".join(f"{k} {fields[k].strip()}" for k in keep if k in fields)


def _secs(value: float | None) -> str:
    return "never" if value is None else f"{value:.1f} s"


def _codes(c: collections.Counter[int]) -> str:
    total = sum(c.values())
    failed = sum(n for code, n in c.items() if code >= 400)
    detail = ", ".join(f"{n}× {code}" for code, n in sorted(c.items()) if code >= 400)
    return f"{failed} of {total}" + (f" ({detail})" if detail else "")


def main() -> None:
    import tempfile

    ap = argparse.ArgumentParser()
    ap.add_argument("--root", type=Path, default=ROOT, help="checkout whose code runs")
    ap.add_argument("--label", default=None)
    args = ap.parse_args()
    root = args.root.resolve()
    label = args.label or ("this branch" if root == ROOT else str(root))
    with tempfile.TemporaryDirectory(prefix="bench-jobs-") as tmp:
        k = kill_nine(Path(tmp) / "kill", root)
        j = long_job(Path(tmp) / "long", root)
    after = f"{k['after_s']:.1f} s" if k["after_s"] is not None else "not done within 150 s"
    rows = [
        "| code | scenario | figure |",
        "|---|---|---|",
        f"| {label} | kill -9 of the worker mid-trajectory (16 frames; progress "
        f"{k['progress_at_kill']:.2f} seen), new worker started at once | "
        f"{k['status']}: {after} after the kill, {k['attempts']} runs (the retry started "
        f"{_secs(k['retried_s'])} after the kill) |",
        f"| {label} | {j['frames']}-frame trajectory job on SQLite | {j['status']} in "
        f"{j['duration_s']:.1f} s |",
        f"| {label} | uploads (4 concurrent) during the job: failed | {_codes(j['uploads'])} |",
        f"| {label} | POST /jobs/selftest each second during the job: failed | "
        f"{_codes(j['selftests'])} |",
        f"| {label} | GET /jobs/{{id}} while running: distinct progress values (of polls) | "
        f"{j['progress_distinct']} (of {j['progress_polls']}), up to "
        f"{j['progress_max_while_running']:.2f} |",
    ]
    table = "\n".join(rows)
    print(table)
    if j["errors"]:
        print("first errors:", *j["errors"], sep="\n  ")
    if root == ROOT:
        write_section(
            "Jobs: leases, retries, short transactions",
            "`python bench/jobs.py` (gunicorn 2 gthread workers, one `flask --app wsgi worker` "
            "with 2 threads, SQLite, default leases: JOB_LEASE_S 30, JOB_HEARTBEAT_S 5, "
            "JOB_REAP_S 10). A killed worker's job is retried once its lease expires "
            "(≤ lease + reap period after the kill).\n\n`lscpu`: " + _lscpu() + "\n\n" + table,
            machine_description(),
        )


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()
