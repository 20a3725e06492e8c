"""Every API test runs twice: on SQLite and on the real PostgreSQL at 127.0.0.1:5432."""

import pytest


@pytest.fixture(autouse=True)
def _every_backend(backend: str) -> str:
    return backend
