"""Fixtures for the alarm and SCADA service tests: a request-like session carrying alarm
settings with short delays."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest

from app.extensions import db
from services.alarms import AlarmSettings


@pytest.fixture
def settings() -> AlarmSettings:
    return AlarmSettings(
        on_delay_s=8.0, stuck_intermediate_s=30.0, image_stale_s=600.0, shelve_max_min=60.0
    )


@pytest.fixture
def session(app: Any, settings: AlarmSettings) -> Iterator[Any]:
    with app.app_context():
        s = db.session
        s.info["alarm_settings"] = settings
        yield s
        s.rollback()
