"""deploy/ is a recipe that works: Debian's nginx accepts the site as written (TLS included,
with a throw-away certificate), and the systemd units and env file name what the app reads."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

from app.config import ENV_KEYS, defaults

ROOT = Path(__file__).resolve().parent.parent
DEPLOY = ROOT / "deploy"
NGINX = shutil.which("nginx") or ("/usr/sbin/nginx" if Path("/usr/sbin/nginx").exists() else None)


@pytest.mark.skipif(
    NGINX is None and os.environ.get("CI") != "true",
    reason="nginx is not installed (`make test` installs Debian's nginx-light)",
)
def test_nginx_accepts_the_site(tmp_path: Path) -> None:
    assert NGINX is not None and shutil.which("openssl")
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1"]
        + ["-subj", "/CN=avreg.test", "-keyout", str(key), "-out", str(cert)],
        check=True,
        capture_output=True,
    )
    site = (DEPLOY / "nginx" / "avreg.conf").read_text()
    site = site.replace("/etc/ssl/avreg/fullchain.pem", str(cert))
    site = site.replace("/etc/ssl/avreg/privkey.pem", str(key))
    site = site.replace(
        "/etc/nginx/snippets/avreg-proxy.conf", str(DEPLOY / "nginx" / "avreg-proxy.conf")
    )
    assert str(cert) in site and "avreg-proxy.conf" in site
    (tmp_path / "site.conf").write_text(site)
    (tmp_path / "nginx.conf").write_text(
        f"pid {tmp_path}/nginx.pid;\nerror_log {tmp_path}/error.log;\n"
        "events { worker_connections 64; }\n"
        f"http {{ access_log off; client_body_temp_path {tmp_path}/body; "
        f"proxy_temp_path {tmp_path}/proxy; include {tmp_path}/site.conf; }}\n"
    )
    done = subprocess.run(
        [NGINX, "-t", "-p", str(tmp_path), "-c", str(tmp_path / "nginx.conf")]
        + ["-e", str(tmp_path / "error.log")],
        capture_output=True,
        text=True,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert "syntax is ok" in done.stderr


def test_env_file_and_units_agree_with_the_app() -> None:
    env = {}
    for line in (DEPLOY / "avreg.env").read_text().splitlines():
        if line.strip() and not line.lstrip().startswith("#"):
            name, _, value = line.partition("=")
            # systemd's EnvironmentFile keeps a trailing "# comment" in the value
            assert "#" not in value, f"{name}: a comment after the value"
            env[name.strip()] = value
    known = set(defaults(Path("/tmp")))
    for name in env:
        if name.startswith("AVREG_"):
            setting = name.removeprefix("AVREG_")
            assert (
                setting in known
                or setting == "INSTANCE_PATH"
                or setting
                in (
                    "BIND",
                    "WORKERS",
                    "THREADS",
                    "TIMEOUT",
                )
            ), f"{name} is read by nothing"
    assert {"DATABASE_URL", "REDIS_URL", "STORAGE_URL", "JOBS_URL", "SECRET_KEY"} <= set(env)
    assert set(ENV_KEYS) <= set(env)
    for unit in ("avreg-web.service", "avreg-worker.service"):
        text = (DEPLOY / "systemd" / unit).read_text()
        assert "EnvironmentFile=/etc/avreg/avreg.env" in text
    assert (
        "gunicorn -c gunicorn.conf.py wsgi:app"
        in (DEPLOY / "systemd" / "avreg-web.service").read_text()
    )
    assert "flask --app wsgi worker" in (DEPLOY / "systemd" / "avreg-worker.service").read_text()


def test_nginx_reaches_gunicorn_on_the_socket_the_unit_makes() -> None:
    """avreg.env binds gunicorn to the unix-domain socket that avreg.conf's upstreams name,
    in the runtime folder the web unit creates (and nginx's user may enter)."""
    env = {}
    for line in (DEPLOY / "avreg.env").read_text().splitlines():
        if line.strip() and not line.lstrip().startswith("#"):
            name, _, value = line.partition("=")
            env[name.strip()] = value.strip()
    binds = env["AVREG_BIND"].split(",")
    sockets = [b.removeprefix("unix:") for b in binds if b.startswith("unix:")]
    assert sockets == ["/run/avreg/gunicorn.sock"]
    site = (DEPLOY / "nginx" / "avreg.conf").read_text()
    live = [line.split("#")[0] for line in site.splitlines()]
    servers = [  # the upstreams' `server` lines (not the `server {` blocks)
        line.split()[1].rstrip(";")
        for line in live
        if line.strip().startswith("server ") and not line.strip().endswith("{")
    ]
    assert servers == ["unix:/run/avreg/gunicorn.sock"] * 2  # avreg and avreg_local
    # nginx closes idle upstream connections before gunicorn's keep-alive (5 s) would
    keepalive_timeout = next(
        line.split()[1] for line in live if line.strip().startswith("keepalive_timeout")
    )
    assert float(keepalive_timeout.rstrip("s;")) < 5
    unit = (DEPLOY / "systemd" / "avreg-web.service").read_text()
    assert "RuntimeDirectory=avreg\n" in unit
    assert "RuntimeDirectoryMode=0755\n" in unit


def test_the_demo_cli_follows_the_first_tcp_address_of_avreg_bind(monkeypatch) -> None:  # noqa: ANN001
    from app.cli_demo import default_url

    monkeypatch.setenv("AVREG_BIND", "unix:/run/avreg/gunicorn.sock, 10.0.0.11:8000")
    assert default_url() == "http://10.0.0.11:8000"
    monkeypatch.setenv("AVREG_BIND", "127.0.0.1:8080")
    assert default_url() == "http://127.0.0.1:8080"
    monkeypatch.delenv("AVREG_BIND")
    assert default_url() == "http://127.0.0.1:8000"
