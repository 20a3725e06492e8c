"""Alarms after ISA-18.2 / IEC 62682 / OPC UA Part 9 (DESIGN §7)."""

from services.alarms.engine import (
    alarm_dict,
    evaluate_asset,
    expire_shelving,
    on_inferred_state,
    tick,
    verdicts,
)
from services.alarms.metrics import alarm_metrics
from services.alarms.operations import (
    acknowledge,
    best_camera,
    confirm,
    get_alarm,
    list_alarms,
    shelve,
    teleport,
    unshelve,
)
from services.alarms.settings import AlarmSettings, attach_settings, settings_for

__all__ = [
    "AlarmSettings",
    "acknowledge",
    "alarm_dict",
    "alarm_metrics",
    "attach_settings",
    "best_camera",
    "confirm",
    "evaluate_asset",
    "expire_shelving",
    "get_alarm",
    "list_alarms",
    "on_inferred_state",
    "settings_for",
    "shelve",
    "teleport",
    "tick",
    "unshelve",
    "verdicts",
]
