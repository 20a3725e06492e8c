"""Schemas of the SCADA and alarm endpoints (DESIGN §6; names binding)."""

from __future__ import annotations

import datetime as dt
import ipaddress
import re
from typing import Any, Literal

from pydantic import AwareDatetime, ConfigDict, Field, RootModel, ValidationInfo, field_validator

from app.api.schemas import Frame, In, Out, PosedCameraOut, PosedOverlayOut

ScadaState = Literal["open", "closed", "intermediate", "bad"]
Quality = Literal["good", "uncertain", "bad"]
Condition = Literal["position_mismatch", "stuck_intermediate", "scada_quality_bad", "image_stale"]
Priority = Literal["critical", "high", "medium", "low"]


class ScadaStateItem(In):
    """One reading. Give `state` as a word, or `dbpos` as an IEC 61850 Dbpos / IEC 104 double
    point (0 = 00 intermediate, 1 = 01 open, 2 = 10 closed, 3 = 11 bad)."""

    tag: str = Field(..., min_length=1, max_length=120, description="an asset's scada_tag")
    state: ScadaState | None = None
    dbpos: int | None = Field(None, ge=0, le=3)
    quality: str | int | None = Field(
        None,
        description="good | uncertain | bad (questionable, invalid accepted), or an integer "
        "code read by quality_kind; default good",
    )
    quality_kind: Literal["opcua", "iec104"] | None = Field(
        None, description="how an integer quality reads: OPC UA StatusCode or IEC 104 QDS"
    )
    source_time: AwareDatetime | None = Field(None, description="ISO 8601 with a time zone")


def _states_schema(schema: dict[str, Any]) -> None:
    schema.clear()
    schema.update(
        {
            "type": "array",
            "items": ScadaStateItem.model_json_schema(),
            "description": "A batch of readings; all-or-nothing: one bad item refuses the "
            "batch (422, every bad field named `[index].field`), and every refusal is recorded "
            "(GET /scada/rejections).",
        }
    )


class ScadaStatesIn(RootModel[Any]):
    # Validated by the service, not here, so that every refusal is recorded before we answer.
    model_config = ConfigDict(json_schema_extra=_states_schema)


class ScadaSampleOut(Out):
    id: int
    asset_id: int
    state: ScadaState
    quality: Quality
    source_time: dt.datetime | None
    received_at: dt.datetime
    source: str


class ScadaPushOut(Out):
    accepted: int
    samples: list[ScadaSampleOut]


class ReportQuery(In):
    site_id: int | None = Field(None, ge=1, le=2**31 - 1)
    limit: int = Field(500, ge=1, le=500)
    cursor: str | None = Field(None, pattern=r"^[0-9]{1,10}$")


class ReportItemOut(Out):
    asset_id: int
    asset_name: str
    site_id: int
    scada_tag: str | None
    scada_state: ScadaState | None
    scada_quality: Quality | None
    scada_source_time: dt.datetime | None
    scada_received_at: dt.datetime | None
    inferred_state: Literal["open", "closed", "intermediate"] | None
    angle_deg: float | None
    confidence: float | None
    photo_id: int | None
    camera_id: int | None
    captured_at: dt.datetime | None
    consistent: bool | None


class ReportOut(Out):
    items: list[ReportItemOut]
    next_cursor: str | None


class RejectionQuery(In):
    since: AwareDatetime | None = None
    limit: int = Field(50, ge=1, le=500)
    cursor: str | None = Field(None, pattern=r"^[0-9]{1,10}$")


class RejectionOut(Out):
    id: int
    received_at: dt.datetime
    source: str
    principal: str | None
    index: int | None
    field: str
    message: str
    payload: dict[str, Any] | None


class RejectionPage(Out):
    items: list[RejectionOut]
    next_cursor: str | None


# ---- alarms ------------------------------------------------------------------------------


class AlarmListQuery(In):
    state: str | None = Field(
        None,
        description="comma-separated, OR-ed: active, cleared, unacknowledged, acknowledged, "
        "confirmed, shelved, suppressed, open (not normal), normal, active_unacknowledged, "
        "active_acknowledged, cleared_unacknowledged",
    )
    priority: str | None = Field(None, description="comma-separated: critical, high, medium, low")
    site_id: int | None = Field(None, ge=1, le=2**31 - 1)
    asset_id: int | None = Field(None, ge=1, le=2**31 - 1)
    condition: Condition | None = None
    since: AwareDatetime | None = Field(None, description="raised or cleared at or after")
    until: AwareDatetime | None = Field(None, description="raised at or before")
    limit: int = Field(50, ge=1, le=500)
    cursor: str | None = Field(None, pattern=r"^[0-9]{1,10}$")

    @field_validator("priority")
    @classmethod
    def _priorities(cls, v: str | None) -> str | None:
        if v is None:
            return v
        bad = [p for p in v.split(",") if p not in ("critical", "high", "medium", "low")]
        if bad:
            raise ValueError(f"priority must be critical, high, medium or low, not {bad[0]!r}")
        return v

    @field_validator("until")
    @classmethod
    def _until_after_since(cls, v: dt.datetime | None, info: ValidationInfo) -> dt.datetime | None:
        since = info.data.get("since")
        if v is not None and since is not None and v < since:
            raise ValueError("until must not be before since")
        return v


class JournalEntryOut(Out):
    id: int
    at: dt.datetime
    action: str
    user: str
    comment: str | None
    details: dict[str, Any] | None


class AlarmOut(Out):
    id: int
    asset_id: int
    site_id: int
    condition: Condition
    message: str
    state: Literal[
        "active_unacknowledged", "active_acknowledged", "cleared_unacknowledged", "normal"
    ]
    active: bool
    acknowledged: bool
    confirmed: bool
    shelved: bool
    shelved_until: dt.datetime | None
    suppressed: bool
    priority: Priority
    severity: int
    condition_since: dt.datetime
    raised_at: dt.datetime
    cleared_at: dt.datetime | None
    acknowledged_at: dt.datetime | None
    acknowledged_by: str | None
    confirmed_at: dt.datetime | None
    confirmed_by: str | None
    details: dict[str, Any]
    journal: list[JournalEntryOut]


class AlarmPage(Out):
    items: list[AlarmOut]
    next_cursor: str | None


class CommentIn(In):
    comment: str | None = Field(None, max_length=2000)


class ShelveIn(In):
    minutes: float = Field(..., gt=0, allow_inf_nan=False, description="at most the maximum")
    comment: str | None = Field(None, max_length=2000)


class TeleportQuery(In):
    frame: Frame = Field("unity", description="unity (default), gltf or wcs (DESIGN §4)")


class TeleportOut(Out):
    alarm_id: int
    asset_id: int
    camera_id: int
    registration_id: int
    d_pnp: float
    frame: Frame
    axis_mapping: str
    camera: PosedCameraOut
    overlay: PosedOverlayOut
    photo_id: int | None
    photo_url: str | None
    latest_photo_url: str


class MetricsQuery(In):
    hours: float = Field(24.0, gt=0, le=24 * 31, description="window ending now")
    site_id: int | None = Field(None, ge=1, le=2**31 - 1)


class ChatteringOut(Out):
    asset_id: int
    condition: str
    max_per_minute: int


class ContributorOut(Out):
    asset_id: int
    condition: str
    alarms: int
    pct: float


class MetricsOut(Out):
    window_start: dt.datetime
    window_end: dt.datetime
    window_hours: float
    operators: int
    alarms: int
    per_10min_per_operator_avg: float
    per_10min_per_operator_peak: float
    per_10min_per_operator_series: list[float] = Field(
        description="alarms per 10 minutes per operator in each 10-minute window of the "
        "period, oldest first"
    )
    rating: str
    flood_windows: int
    flood_time_pct: float
    chattering: list[ChatteringOut]
    stale: int
    stale_alarm_ids: list[int]
    top_contributors: list[ContributorOut]
    targets: dict[str, float]


# ---- IEC 60870-5-104 links (issue 18 §2) -----------------------------------------------

_HOST_LABEL = re.compile(r"^(?!-)[A-Za-z0-9-]{1,63}(?<!-)$")


class Iec104PointIn(In):
    """One double point of the RTU: (common address, IOA) → an asset's scada_tag. It may
    arrive as M_DP_NA_1 or M_DP_TB_1 (with a CP56Time2a time tag, the source time)."""

    common_address: int = Field(..., ge=1, le=65534, description="ASDU common address (CA)")
    ioa: int = Field(..., ge=0, le=16777215, description="information object address")
    tag: str = Field(..., min_length=1, max_length=120, description="an asset's scada_tag")


class Iec104LinkIn(In):
    host: str = Field(
        ..., min_length=1, max_length=253, description="the RTU's IPv4 address or DNS name"
    )
    port: int = Field(2404, ge=1, le=65535, description="IEC 104 TCP port (2404)")
    points: list[Iec104PointIn] = Field(..., min_length=1, max_length=10000)
    enabled: bool = Field(True, description="the gateway connects to enabled links")

    @field_validator("host")
    @classmethod
    def _host(cls, v: str) -> str:
        try:
            address = ipaddress.ip_address(v)
        except ValueError:
            address = None
        if address is not None:
            if address.version != 4:  # the gateway resolves and connects over IPv4
                raise ValueError("host must be an IPv4 address or a DNS name")
            return str(address)
        labels = v.rstrip(".").split(".")
        if not all(_HOST_LABEL.match(label) for label in labels):
            raise ValueError("host must be an IPv4 address or a DNS name")
        return v.lower()


class Iec104PointOut(Out):
    common_address: int
    ioa: int
    tag: str


class Iec104LinkOut(Out):
    id: int
    site_id: int
    host: str
    port: int
    points: list[Iec104PointOut]
    enabled: bool
    created_at: dt.datetime
    updated_at: dt.datetime


class Iec104LinkList(Out):
    items: list[Iec104LinkOut]
