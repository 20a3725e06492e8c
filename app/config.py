"""Configuration in layers (STYLE 1): code defaults → environment → instance file → test override.

Only `SECRET_KEY` has no default: outside development and tests the app refuses to start
without one, so a production deployment can never run on a key that is written down here.
"""

from __future__ import annotations

import logging
import os
import secrets
from pathlib import Path
from typing import Any

from services import ratelimit  # importing it registers avreg+sql:// with `limits`

log = logging.getLogger(__name__)

# Environment variables read verbatim (DESIGN §12 names them without a prefix).
ENV_KEYS = ("DATABASE_URL", "REDIS_URL", "STORAGE_URL", "JOBS_URL", "SECRET_KEY")
# Further settings may come from AVREG_<NAME> variables.
ENV_PREFIX = "AVREG_"


class ConfigError(RuntimeError):
    pass


SWAGGER_UI = "/static/vendor/swagger-ui"  # vendored swagger-ui-dist (see its VERSION file)


def defaults(instance_path: Path) -> dict[str, Any]:
    return {
        "ENV": "production",
        "INSTANCE_PATH": str(instance_path),
        "DATABASE_URL": f"sqlite:///{instance_path / 'avreg.sqlite3'}",
        "SQLITE_BUSY_TIMEOUT_MS": 5000,
        "STORAGE_URL": f"file://{instance_path / 'photos'}",
        # Background jobs: SqliteHuey beside the database; redis://… to scale out;
        # "immediate" runs each job in-process right after its request commits.
        "JOBS_URL": f"sqlite:///{instance_path / 'jobs.sqlite3'}",
        "JOBS_QUEUE": "avreg",  # the queue's name (Redis keys): apart per deployment on one Redis
        "WORKER_THREADS": 2,
        # Job leases (services/jobs.py): a running job's worker renews its lease every
        # JOB_HEARTBEAT_S; a job whose lease is JOB_LEASE_S old lost its worker and runs
        # again (at most JOB_MAX_ATTEMPTS runs); every worker's reaper looks every JOB_REAP_S.
        "JOB_LEASE_S": 30.0,
        "JOB_HEARTBEAT_S": 5.0,
        "JOB_MAX_ATTEMPTS": 3,
        "JOB_REAP_S": 10.0,
        "JOB_PROGRESS_INTERVAL_S": 0.5,
        # A job queued this long and never claimed is put on the queue again (its message
        # may have been lost between the web process's commit and its enqueue).
        "JOB_REDELIVER_AFTER_S": 600.0,
        # POST /jobs/selftest may ask its job to stay busy this long (at most 120 s).
        "JOB_SELFTEST_MAX_SLEEP_S": 120.0,
        # Request bodies: multipart uploads at most MAX_CONTENT_LENGTH in all, JSON bodies at
        # most JSON_MAX_BYTES (a route may document more); refused by Content-Length before
        # anything is read, and while streaming for chunked bodies.
        "MAX_CONTENT_LENGTH": 64 * 1024 * 1024,
        "JSON_MAX_BYTES": 4 * 1024 * 1024,
        "ADMIN_FORM_MAX_BYTES": 4 * 1024 * 1024,  # admin page forms (a keypoint CSV: 2 MB)
        "MAX_KEYPOINTS": 20000,
        # Seconds a verified token is remembered per process (0: check every request). A
        # token revoked through another process stops working within this time.
        "AUTH_CACHE_TTL_S": 5.0,
        "PHOTO_MAX_BYTES": 50 * 1024 * 1024,
        # Serve plain latest-photo requests beneath Flask (app/fastpath.py); off = always Flask.
        "LATEST_PHOTO_FAST_PATH": True,
        # The fast path's latest photo per camera, held per process and refreshed by the
        # event log (services/photos/latest_index.py); re-read at least this often anyway
        # (changes that publish no event: the storage sweep).
        "LATEST_INDEX_MAX_AGE_S": 60.0,
        # Behind nginx: a 200 of a photo in file storage is an empty answer with
        # `X-Accel-Redirect: <this prefix><storage key>`, and nginx sends the file from its
        # `internal` location of that prefix (deploy/nginx/avreg-proxy.conf). None: the
        # server sends the bytes itself (sendfile). Only for file:// storage.
        "PHOTO_ACCEL_REDIRECT": None,
        # S3 storage: `?redirect=true` on a photo route answers 302 to a presigned GET URL
        # valid this many seconds (clients that may reach S3 fetch the bytes there).
        "PHOTO_PRESIGN_TTL_S": 60,
        "PHOTO_MAX_PIXELS": 64_000_000,
        # A photo's capture time (form field or EXIF) may lie this far ahead of the server's
        # clock before the upload is refused (422): a photo from the future would stay the
        # camera's latest until the calendar caught up with it.
        "PHOTO_MAX_CLOCK_SKEW_S": 300.0,
        # Serialised current registrations kept per process, by ETag (registration, frame,
        # axis mapping); and GET …/registration answered beneath Flask (app/fastpath.py).
        "REGISTRATION_CACHE_ENTRIES": 1024,
        "REGISTRATION_FAST_PATH": True,
        "PHOTO_CACHE_BYTES": 128 * 1024 * 1024,  # per process, immutable photos by hash
        "PHOTO_SWEEP_GRACE_S": 600,  # files younger than this may belong to an upload in flight
        # GET /metrics (app/metrics.py): scrapes from these addresses (CIDRs, comma-separated)
        # need no token unless relayed by a proxy; others need a token with METRICS_ROLE.
        # Multiprocess files live in PROMETHEUS_MULTIPROC_DIR, default METRICS_DIR.
        "METRICS_ALLOW": "127.0.0.1/32,::1/128",
        "METRICS_ROLE": "viewer",
        "METRICS_DIR": str(instance_path / "prometheus"),
        # Proxies in front (nginx: 1) whose X-Forwarded-For/-Proto/-Host are trusted for the
        # client address (login limits, logs) and https URLs; 0 = served directly.
        "PROXY_HOPS": 0,
        "PAGE_LIMIT_DEFAULT": 50,
        "PAGE_LIMIT_MAX": 500,
        "LOG_LEVEL": "INFO",
        "JSON_LOGS": True,
        # Event log notifier (services/events.py): auto = Redis when REDIS_URL is set, else
        # the table follower that polls max(id) every EVENTS_POLL_INTERVAL_S.
        "EVENTS_NOTIFIER": "auto",
        "EVENTS_POLL_INTERVAL_S": 0.05,
        "EVENTS_REDIS_CHANNEL": "avreg:events",
        "EVENTS_REDIS_FALLBACK_POLL_S": 2.0,  # safety-net poll while Redis answers
        "EVENTS_KEEPALIVE_S": 15.0,  # SSE comment line after this much silence
        "EVENTS_RETRY_MS": 3000,  # SSE `retry:` sent to clients
        "EVENTS_BATCH": 500,  # rows per replay read
        # Caps on what a client may ask for: the stream's lifetime (clients reconnect with
        # Last-Event-ID, losing nothing; None = unbounded) and the long-poll's wait.
        "EVENTS_STREAM_MAX_S": None,
        "EVENTS_WAIT_MAX_S": 30.0,
        # SCADA feeds (services/scada): a pushed source time may lie this far ahead of our
        # clock, or this far behind it, before the reading is refused.
        "SCADA_FUTURE_SKEW_S": 5.0,
        "SCADA_MAX_AGE_S": 3600.0,
        "SCADA_BATCH_MAX": 1000,
        # OPC UA gateway (`flask scada-gateway`): endpoint, {node id: tag}, publishing interval,
        # reconnect back-off (doubling from MIN to MAX seconds).
        "SCADA_OPCUA_ENDPOINT": None,
        "SCADA_OPCUA_NODES": {},
        "SCADA_OPCUA_PUBLISHING_MS": 50,
        "SCADA_OPCUA_TIMEOUT_S": 4.0,
        "SCADA_BACKOFF_MIN_S": 0.5,
        "SCADA_BACKOFF_MAX_S": 30.0,
        # Middleware poller (`flask scada poll`, or inside the gateway when the URL is set):
        # fields of each item mapped to ours, e.g. {"tag": "name", "dbpos": "dp"}.
        "SCADA_POLL_URL": None,
        "SCADA_POLL_INTERVAL_S": 2.0,
        "SCADA_POLL_ITEMS_PATH": "",
        "SCADA_POLL_MAPPING": {},
        # IEC 60870-5-104 links (per site, in the database: /api/v1/sites/<id>/scada/iec104-links),
        # run by the gateway: seconds to wait for an open link before backing off and retrying.
        "SCADA_IEC104_CONNECT_TIMEOUT_S": 5.0,
        # Alarms (services/alarms): on-delay (switch travel time) before a mismatch alarms,
        # stuck-in-intermediate delay, photo age that makes an image stale, shelving maximum,
        # operators sharing the alarm load (ISA-18.2 rates), periodic evaluation interval.
        "ALARM_ON_DELAY_S": 10.0,
        "ALARM_STUCK_INTERMEDIATE_S": 30.0,
        "ALARM_IMAGE_STALE_S": 900.0,
        "ALARM_QUALITY_DELAY_S": 0.0,
        "ALARM_SHELVE_MAX_MIN": 480.0,
        "ALARM_OPERATORS": 1,
        "ALARM_PRIORITIES": {},
        # The alarm clock's period: the worker holding the "alarms.tick" lease evaluates
        # on-delays, stuck intermediates, stale images and shelving expiry this often.
        "ALARM_TICK_S": 1.0,
        # Admin UI sign-in (app/admin): session cookies are Secure, HttpOnly, SameSite=Lax
        # (browsers accept Secure cookies from http://127.0.0.1 and localhost, so the demo works
        # on loopback; anything else must be served over HTTPS). Sessions last 12 hours.
        "SESSION_COOKIE_NAME": "avreg_session",
        "SESSION_COOKIE_SECURE": True,
        "SESSION_COOKIE_HTTPONLY": True,
        "SESSION_COOKIE_SAMESITE": "Lax",
        "REMEMBER_COOKIE_SECURE": True,
        "REMEMBER_COOKIE_HTTPONLY": True,
        "REMEMBER_COOKIE_SAMESITE": "Lax",
        "PERMANENT_SESSION_LIFETIME": 12 * 3600,
        # A session is bound to its browser's User-Agent (services/sessions.py); True binds it
        # to the client address as well (only where clients keep one address).
        "SESSION_BIND_ADDRESS": False,
        # CSRF tokens live as long as the session (control-room pages stay open all shift).
        "WTF_CSRF_TIME_LIMIT": None,
        # Failed and successful sign-ins per client address (Flask-Limiter syntax); the
        # counters live in Redis when REDIS_URL is set (in the database while Redis does not
        # answer, services/ratelimit.py), else in the database, shared by every process
        # (RATELIMIT_STORAGE_URI="memory://" counts in each process alone).
        "LOGIN_RATE_LIMIT": "10 per minute;100 per day",
        "RATELIMIT_STORAGE_URI": None,
        "RATELIMIT_HEADERS_ENABLED": True,
        # APIFlask: OpenAPI 3.1 served at /api/v1/openapi.json
        "OPENAPI_VERSION": "3.1.0",
        "VALIDATION_ERROR_STATUS_CODE": 422,
        "AUTH_ERROR_STATUS_CODE": 401,
        "SPEC_FORMAT": "json",
        "SYNC_LOCAL_SPEC": False,
        # The docs page (/api/v1/docs) loads Swagger UI from static/vendor/swagger-ui/, never
        # from a CDN: substations run air-gapped. APIFlask exposes no ReDoc page (docs_ui is
        # swagger-ui), so there is nothing else to vendor.
        "SWAGGER_UI_CSS": f"{SWAGGER_UI}/swagger-ui.css",
        "SWAGGER_UI_BUNDLE_JS": f"{SWAGGER_UI}/swagger-ui-bundle.js",
        "SWAGGER_UI_STANDALONE_PRESET_JS": f"{SWAGGER_UI}/swagger-ui-standalone-preset.js",
        "DOCS_FAVICON": f"{SWAGGER_UI}/favicon-32x32.png",
        # No badge from validator.swagger.io (the standalone layout would fetch one).
        "SWAGGER_UI_CONFIG": {"validatorUrl": None},
        "INFO": {
            "description": (
                "Registers fixed field cameras onto 3D digital twins and serves Unity-ready "
                "poses. Errors are RFC 9457 application/problem+json."
            ),
        },
    }


def _coerce(value: str) -> Any:
    low = value.lower()
    if low in ("true", "false"):
        return low == "true"
    for cast in (int, float):
        try:
            return cast(value)
        except ValueError:
            pass
    return value


def from_environment(environ: os._Environ[str] | dict[str, str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key in ENV_KEYS:
        if environ.get(key):
            out[key] = environ[key]
    for key, value in environ.items():
        if key.startswith(ENV_PREFIX):
            out[key[len(ENV_PREFIX) :]] = _coerce(value)
    return out


def finalise(config: dict[str, Any]) -> None:
    """Checks that need every layer applied."""
    env = config.get("ENV", "production")
    if env not in ("production", "development", "testing"):
        raise ConfigError(f"AVREG_ENV must be production, development or testing, not {env!r}")
    config["TESTING"] = config.get("TESTING", env == "testing")
    key_file = Path(config.get("SECRET_KEY_FILE") or Path(config["INSTANCE_PATH"]) / "secret_key")
    if not config.get("SECRET_KEY") and key_file.is_file():
        # A key kept beside the database (created by `make demo`), never in the code.
        config["SECRET_KEY"] = key_file.read_text().strip()
    if not config.get("SECRET_KEY"):
        if env in ("development", "testing") or config["TESTING"]:
            # A throw-away key: sessions do not survive a restart, which is fine here.
            config["SECRET_KEY"] = secrets.token_hex(32)
            log.warning("no SECRET_KEY set; using an ephemeral one (%s mode)", env)
        else:
            raise ConfigError(
                "SECRET_KEY must be set (environment variable SECRET_KEY, or "
                "instance/config.py) outside development and tests"
            )
    if not config.get("RATELIMIT_STORAGE_URI"):
        # Counters every process shares: in Redis when there is one, else in the database
        # (services/ratelimit.py). "memory://" (each process alone) only when asked for.
        database = ratelimit.storage_uri(config["DATABASE_URL"])
        if config.get("REDIS_URL"):
            # Redis, with the database taking over while Redis does not answer.
            config["RATELIMIT_STORAGE_URI"] = ratelimit.redis_storage_uri(config["REDIS_URL"])
            config["RATELIMIT_STORAGE_OPTIONS"] = {
                "fallback_uri": database,
                **(config.get("RATELIMIT_STORAGE_OPTIONS") or {}),
            }
        else:
            config["RATELIMIT_STORAGE_URI"] = database
