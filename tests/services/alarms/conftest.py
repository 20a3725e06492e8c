"""The alarm fixtures (tests/support/alarm_fixtures.py), shared with the SCADA tests."""

from tests.support.alarm_fixtures import session, settings  # noqa: F401
