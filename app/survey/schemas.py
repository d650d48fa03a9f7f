"""Training lines (CONTRACT §5): ``wifi_fingerprint`` and ``uwb_fingerprint``."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from app.deployment.schemas import Bssid, Coordinate, EntityId
from app.ingestion.schemas import RangeIn

Rss = Annotated[float, Field(allow_inf_nan=False, ge=-120.0, le=0.0)]


class _Line(BaseModel):
    # Survey lines come from replay files, which carry scoring extras; those are ignored.
    model_config = ConfigDict(extra="ignore", strict=True)

    tag_id: EntityId | None = None
    site_id: EntityId | None = None
    timestamp: float | str | None = None


class WifiFingerprintIn(_Line):
    kind: Literal["wifi_fingerprint"] = "wifi_fingerprint"
    floor: EntityId
    x_m: Coordinate
    y_m: Coordinate
    rp_id: EntityId | None = None
    rss: dict[Bssid, Rss] = Field(min_length=1)


class UwbFingerprintIn(_Line):
    """A survey distance report (CONTRACT §3's either form) labelled with its zone; with
    ``x_m``/``y_m`` and ``samples_m`` windows it also trains seed 001's LOS/NLOS SVMs."""

    kind: Literal["uwb_fingerprint"] = "uwb_fingerprint"
    zone: EntityId
    distances_m: list[Annotated[float, Field(allow_inf_nan=False, ge=0.0)]] | None = Field(
        default=None, min_length=1, max_length=10_000)
    ranges: list[RangeIn] | None = Field(default=None, min_length=1, max_length=1000)
    floor: EntityId | None = None
    x_m: Coordinate | None = None
    y_m: Coordinate | None = None

    @model_validator(mode="after")
    def _one_form(self):
        if (self.distances_m is None) == (self.ranges is None):
            raise ValueError("expected exactly one of 'distances_m' and 'ranges'")
        return self


class SurveySummary(BaseModel):
    site_id: str
    wifi_fingerprints: int
    uwb_fingerprints: int
    wifi_by_floor: dict[str, int]
    uwb_by_zone: dict[str, int]
