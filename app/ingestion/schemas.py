"""Payloads of the ingestion API. Numbers must be finite; unknown fields are refused."""

from __future__ import annotations

from datetime import datetime, timezone
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, StringConstraints, field_validator, model_validator

from app.deployment.schemas import Bssid, EntityId, PlainText
from app.estimation.ranging import CLOCK_OFFSET_TOLERANCE, twr_distance_m

Finite = Annotated[float, Field(allow_inf_nan=False)]
PowerDbm = Annotated[float, Field(allow_inf_nan=False, ge=-200.0, le=30.0)]
# Epoch seconds between 1970 and 2200 (an ISO 8601 string is converted on the way in).
MAX_EPOCH_S = 7_258_118_400.0
EpochS = Annotated[float, Field(allow_inf_nan=False, ge=0.0, le=MAX_EPOCH_S)]


def to_epoch_s(value: float | str | None, *, now_s: float) -> float:
    if value is None:
        return now_s
    if isinstance(value, (int, float)):
        return float(value)
    if not isinstance(value, str):
        raise ValueError(f"expected epoch seconds or an ISO 8601 string, got {type(value).__name__}")
    try:
        parsed = datetime.fromisoformat(value.replace("Z", "+00:00"))
    except ValueError as exc:
        raise ValueError(f"not epoch seconds nor an ISO 8601 time: {value!r}") from exc
    if parsed.tzinfo is None:
        parsed = parsed.replace(tzinfo=timezone.utc)
    return parsed.timestamp()


class _Payload(BaseModel):
    # strict: a boolean is not a distance nor a time, a string is not a number.
    model_config = ConfigDict(extra="forbid", strict=True)

    tag_id: EntityId
    site_id: EntityId | None = None
    timestamp: EpochS | None = Field(
        default=None,
        description="Epoch seconds, or an ISO 8601 string (UTC when it names no zone); absent = now.",
        json_schema_extra={"anyOf": [{"type": "number"}, {"type": "string", "format": "date-time"}]},
    )

    @field_validator("timestamp", mode="before")
    @classmethod
    def _parse_iso(cls, value):
        if isinstance(value, str):
            return to_epoch_s(value, now_s=0.0)
        if isinstance(value, (int, float)) and not isinstance(value, bool) and value > MAX_EPOCH_S:
            hint = " (milliseconds? divide by 1000)" if value < MAX_EPOCH_S * 1000 else ""
            raise ValueError(f"{value} is not a time Locus can take: epoch seconds are expected{hint}")
        return value


IntervalS = Annotated[float, Field(allow_inf_nan=False, gt=0.0, le=1.0)]


class TwrIn(BaseModel):
    """A ranging exchange's raw intervals (seed 000 eq. 1, AltDS-TWR), in seconds."""

    model_config = ConfigDict(extra="forbid", strict=True)

    round1_s: IntervalS = Field(description="initiator: poll sent -> response received")
    reply1_s: IntervalS = Field(description="responder: poll received -> response sent")
    round2_s: IntervalS = Field(description="responder: response sent -> final received")
    reply2_s: IntervalS = Field(description="initiator: response received -> final sent")

    @model_validator(mode="after")
    def _replies_within_rounds(self):
        slack = 1.0 + CLOCK_OFFSET_TOLERANCE  # the two radios' clocks differ by a few ppm
        if not self.reply1_s < self.round1_s * slack:
            raise ValueError("reply1_s must be shorter than round1_s")
        if not self.reply2_s < self.round2_s * slack:
            raise ValueError("reply2_s must be shorter than round2_s")
        return self

    def distance_m(self) -> float:
        return float(twr_distance_m(self.round1_s, self.reply1_s, self.round2_s, self.reply2_s))


class RangeIn(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)

    anchor_id: EntityId
    distance_m: Finite | None = Field(default=None, ge=0.0, description="The range; or give `twr` instead.")
    twr: TwrIn | None = Field(default=None, description="Raw AltDS-TWR intervals, converted by seed 000 eq. 1 "
                                                        "(instead of `distance_m`).")
    samples_m: list[Annotated[float, Field(allow_inf_nan=False, ge=0.0)]] | None = Field(default=None, max_length=1000)
    rx_power_dbm: PowerDbm | None = None
    fp_power_dbm: PowerDbm | None = None

    @model_validator(mode="after")
    def _distance_or_intervals(self):
        if (self.distance_m is None) == (self.twr is None):
            raise ValueError("give exactly one of 'distance_m' or 'twr'")
        if self.twr is not None:
            self.distance_m = self.twr.distance_m()
            if not self.distance_m >= 0.0:
                raise ValueError("the 'twr' intervals give a negative time of flight")
        return self


class UwbReportIn(_Payload):
    """A ranging round: ``ranges`` with diagnostics, or the FAUL distance vector."""

    gateway_id: Annotated[PlainText, StringConstraints(min_length=1, max_length=64)] | None = None
    seq: int | None = Field(default=None, ge=0, le=2**62)
    ranges: list[RangeIn] | None = Field(default=None, max_length=1000)
    distances_m: list[Annotated[float, Field(allow_inf_nan=False, ge=0.0)]] | None = Field(default=None, max_length=10_000)
    height_m: float | None = Field(
        default=None, ge=-10.0, le=100.0, allow_inf_nan=False,
        description="The tag's height above its floor when the tag knows it (a drone's altimeter); otherwise "
                    "the tag's height_m from the deployment, or LOCUS_DEFAULT_TAG_HEIGHT_M (CONTRACT §3, v2).")

    @model_validator(mode="after")
    def _one_form(self):
        if (self.ranges is None) == (self.distances_m is None):
            raise ValueError("give exactly one of 'ranges' or 'distances_m'")
        if self.ranges is not None and not self.ranges:
            raise ValueError("'ranges' is empty: a report needs at least one range")
        if self.distances_m is not None and not any(d > 0 for d in self.distances_m):
            raise ValueError("'distances_m' holds no measured (non-zero) distance")
        return self


class WifiScanIn(_Payload):
    rss: dict[Bssid, Annotated[float, Field(allow_inf_nan=False, ge=-120.0, le=0.0)]] = Field(min_length=1)


class Accepted(BaseModel):
    accepted: int
    duplicates: int = 0
    ignored_aps: int = 0
