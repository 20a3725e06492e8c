"""Alarm settings, built from the app config and attached to an engine so that services called
without Flask (jobs, the gateway, the inference side's hook) find the same values."""

from __future__ import annotations

import weakref
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy.orm import Session

DEFAULT_PRIORITIES = {
    "position_mismatch": "high",
    "stuck_intermediate": "high",
    "scada_quality_bad": "medium",
    "image_stale": "low",
}
# OPC UA Part 9 severity (1..1000) per priority.
SEVERITY = {"critical": 900, "high": 700, "medium": 500, "low": 300}


@dataclass(frozen=True)
class AlarmSettings:
    on_delay_s: float = 10.0  # switch travel time before a mismatch alarms
    stuck_intermediate_s: float = 30.0
    image_stale_s: float = 900.0
    quality_delay_s: float = 0.0
    shelve_max_min: float = 480.0
    operators: int = 1
    priorities: dict[str, str] = field(default_factory=lambda: dict(DEFAULT_PRIORITIES))

    @classmethod
    def from_config(cls, config: Any) -> AlarmSettings:
        return cls(
            on_delay_s=float(config.get("ALARM_ON_DELAY_S", 10.0)),
            stuck_intermediate_s=float(config.get("ALARM_STUCK_INTERMEDIATE_S", 30.0)),
            image_stale_s=float(config.get("ALARM_IMAGE_STALE_S", 900.0)),
            quality_delay_s=float(config.get("ALARM_QUALITY_DELAY_S", 0.0)),
            shelve_max_min=float(config.get("ALARM_SHELVE_MAX_MIN", 480.0)),
            operators=int(config.get("ALARM_OPERATORS", 1)),
            priorities={**DEFAULT_PRIORITIES, **(config.get("ALARM_PRIORITIES") or {})},
        )

    def delay_for(self, condition: str) -> float:
        return {
            "position_mismatch": self.on_delay_s,
            "stuck_intermediate": self.stuck_intermediate_s,
            "scada_quality_bad": self.quality_delay_s,
            "image_stale": 0.0,
        }[condition]


_BY_ENGINE: weakref.WeakKeyDictionary[Any, AlarmSettings] = weakref.WeakKeyDictionary()


def attach_settings(engine: Any, settings: AlarmSettings) -> None:
    _BY_ENGINE[engine] = settings


def settings_for(session: Session) -> AlarmSettings:
    override = session.info.get("alarm_settings")
    if override is not None:
        return override  # type: ignore[no-any-return]
    return _BY_ENGINE.get(session.get_bind(), AlarmSettings())
