"""`make fuzz`: schemathesis over the whole OpenAPI spec, with every role, for a set time, on a
populated database (the demo substation, a tunnel cloud, SCADA states; tests/support/populated.py).

Every generated case is sent through the WSGI app with each role's token in turn and its
answer checked: no server error (5xx), status code, content type, headers and body as the
spec documents them, and invalid data refused (schemathesis' negative-data check). Figures
(operations, cases, failures by kind) go to the "Fuzzing" section of bench/RESULTS.md.

    FUZZ_SECONDS   total budget (default 600)
    FUZZ_BACKEND   sqlite (default) or postgresql (the server at 127.0.0.1:5432)
    FUZZ_EXAMPLES  examples per operation and role per round (default 20)
"""

from __future__ import annotations

import collections
import os
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench._results import machine_description, write_section  # noqa: E402
from tests.api.test_openapi import SPEC_CHECKS  # noqa: E402

ROLES = ("viewer", "operator", "admin", "uploader", "scada")


def _database(backend: str, tmp: Path) -> tuple[str, Any]:
    if backend == "sqlite":
        return f"sqlite:///{tmp / 'fuzz.sqlite3'}", None
    import sqlalchemy as sa

    admin_url = os.environ.get(
        "AVREG_TEST_PG_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/postgres"
    )
    name = f"avreg_fuzz_{uuid.uuid4().hex[:8]}"
    admin = sa.create_engine(admin_url, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(sa.text(f'CREATE DATABASE "{name}"'))

    def drop() -> None:
        with admin.connect() as conn:
            conn.execute(sa.text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))

    return admin_url.rsplit("/", 1)[0] + "/" + name, drop


def main() -> int:
    import schemathesis
    from alembic import command
    from hypothesis import HealthCheck, given, settings

    from app import create_app
    from app.cli import alembic_config
    from app.extensions import db
    from services.auth import create_token
    from tests.conftest import Api
    from tests.support.populated import populate

    budget = float(os.environ.get("FUZZ_SECONDS", "600"))
    backend = os.environ.get("FUZZ_BACKEND", "sqlite")
    examples = int(os.environ.get("FUZZ_EXAMPLES", "20"))
    tmp = Path(tempfile.mkdtemp(prefix="avreg-fuzz-"))
    url, drop = _database(backend, tmp)
    try:
        command.upgrade(alembic_config(url), "head")
        app = create_app(
            {
                "ENV": "testing",
                "SECRET_KEY": "fuzz",
                "TESTING": True,
                "DATABASE_URL": url,
                "INSTANCE_PATH": str(tmp / "instance"),
                "JSON_LOGS": False,
                "LOG_LEVEL": "CRITICAL",
                "EVENTS_STREAM_MAX_S": 0.3,
                "EVENTS_WAIT_MAX_S": 0.1,
                "JOBS_URL": "immediate",
                "JOB_SELFTEST_MAX_SLEEP_S": 0.2,  # immediate jobs sleep in the request
            }
        )
        tokens = {}
        with app.app_context(), db.unit_of_work() as session:
            for role in ROLES:
                tokens[role] = create_token(session, name=f"fuzz-{role}", role=role)[1]
        started = time.monotonic()
        populate(app, Api(app.test_client(), tokens), tmp)
        print(f"populated in {time.monotonic() - started:.0f} s", flush=True)
        schema = schemathesis.openapi.from_wsgi("/api/v1/openapi.json", app)
        operations = [r.ok() for r in schema.get_all_operations()]
        cases: collections.Counter[str] = collections.Counter()
        failures: collections.Counter[str] = collections.Counter()
        examples_seen: dict[str, str] = {}
        deadline = time.monotonic() + budget
        rounds = 0
        while time.monotonic() < deadline:
            rounds += 1
            for op in operations:
                for role in ROLES:
                    if time.monotonic() >= deadline:
                        break
                    label = f"{op.method.upper()} {op.path}"

                    run = _runner(
                        op,
                        role,
                        label,
                        app,
                        tokens,
                        examples,
                        cases,
                        failures,
                        examples_seen,
                        given,
                        settings,
                        HealthCheck,
                    )
                    try:
                        run()
                    except (KeyboardInterrupt, SystemExit):
                        raise
                    except BaseException as exc:  # noqa: BLE001  (schemathesis' FailureGroup)
                        for kind in _kinds(exc):
                            failures[kind] += 1
                            examples_seen.setdefault(kind, f"{label} as {role}: {str(exc)[:600]}")
        elapsed = time.monotonic() - started
    finally:
        if drop is not None:
            db.dispose(app)
            drop()
    total = sum(cases.values())
    rows = [
        "| backend | operations | roles | rounds | cases | seconds | server errors | "
        "schema violations | other failures |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    server = failures.get("Server error", 0)
    schema_kinds = (
        "Response violates schema",
        "Undocumented Content-Type",
        "Undocumented HTTP status code",
        "Missing header not in the schema",
    )
    schema_bad = sum(failures.get(k, 0) for k in schema_kinds)
    other = sum(failures.values()) - server - schema_bad
    rows.append(
        f"| {backend} | {len(operations)} | {len(ROLES)} | {rounds} | {total} | {elapsed:.0f} | "
        f"{server} | {schema_bad} | {other} |"
    )
    body = "\n".join(rows)
    if failures:
        body += "\n\nFailures by kind:\n\n| kind | count | first example |\n|---|---:|---|\n"
        for kind, n in failures.most_common():
            example = examples_seen[kind].replace("|", "\\|").replace("\n", " ")[:300]
            body += f"| {kind} | {n} | {example} |\n"
    body += (
        "\n\nTarget (issue 12): 0 server errors, 0 schema violations in answers. "
        f"`make fuzz` (FUZZ_SECONDS={budget:.0f}, FUZZ_EXAMPLES={examples}).\n"
    )
    print(body)
    if os.environ.get("FUZZ_WRITE", "1") == "1":
        write_section(f"Fuzzing ({backend})", body, machine_description())
    return 1 if server or schema_bad else 0


def _runner(
    op: Any,
    role: str,
    label: str,
    app: Any,
    tokens: dict[str, str],
    examples: int,
    cases: Any,
    failures: Any,
    examples_seen: dict[str, str],
    given: Any,
    settings: Any,
    health_check: Any,
) -> Any:
    """A hypothesis test of one operation as one role (@given takes no default arguments,
    so each closure is built here)."""

    @given(case=op.as_strategy())
    @settings(
        max_examples=examples,
        deadline=None,
        database=None,
        derandomize=False,
        suppress_health_check=list(health_check),
    )
    def run(case: Any) -> None:
        case.headers = {**(case.headers or {}), "Authorization": f"Bearer {tokens[role]}"}
        response = case.call(app=app)
        cases[label] += 1
        try:
            case.validate_response(response, checks=SPEC_CHECKS)
        except (KeyboardInterrupt, SystemExit):
            raise
        except BaseException as exc:  # noqa: BLE001  (count, keep going)
            for kind in _kinds(exc):
                failures[kind] += 1
                examples_seen.setdefault(kind, f"{label} as {role}: {str(exc)[:600]}")

    return run


def _kinds(exc: BaseException) -> list[str]:
    """The titles of the checks that failed (schemathesis groups them)."""
    inner = getattr(exc, "exceptions", None)
    if inner:
        return [k for e in inner for k in _kinds(e)]
    title = getattr(exc, "title", None)
    return [str(title) if title else type(exc).__name__]


if __name__ == "__main__":
    sys.exit(main())
