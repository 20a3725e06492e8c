"""Issue 12's reproducers: hostile or unlucky input, each on SQLite and on the real
PostgreSQL at 127.0.0.1:5432 (the `backend` fixture of tests/conftest.py)."""

import pytest


@pytest.fixture(autouse=True)
def _every_backend(backend: str) -> str:
    return backend
