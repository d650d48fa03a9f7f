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
    added: int | None = Field(default=None, description="Lines this import stored (imports only).")
    skipped: dict[str, int] = Field(default_factory=dict,
                                    description="Rows left out on purpose, by reason (e.g. scans that heard no AP).")


class SurveyStart(BaseModel):
    """A survey session to open: what to collect from which tag, and until when."""

    model_config = ConfigDict(extra="forbid", strict=True)

    kind: Literal["zone", "wifi", "uwb_labelled"] = Field(
        description="zone: every distance vector of the tag is a fingerprint of zone_id (FAUL, seed 000 §3.4); "
                    "wifi: every scan a fingerprint at the point; uwb_labelled: every distance vector a fingerprint "
                    "at the point (the kNN baselines).")
    tag_id: EntityId = Field(description="The surveying tag (or phone).")
    zone_id: EntityId | None = Field(default=None, description="The zone surveyed (zone); for uwb_labelled, the zone "
                                                               "the point counts for (default: the one it lies in).")
    rp_id: EntityId | None = Field(default=None, description="A reference point of the deployment (wifi, uwb_labelled).")
    floor: EntityId | None = None
    x_m: Coordinate | None = None
    y_m: Coordinate | None = None
    auxiliary_anchors: list[EntityId] | None = Field(
        default=None, max_length=1000,
        description="Secondary placeholders whose auxiliary anchors stand during a zone survey (seed 000).")
    count: int | None = Field(default=None, ge=1, le=10_000_000, description="Stop after this many fingerprints.")
    duration_s: float | None = Field(default=None, gt=0, le=30 * 86_400, allow_inf_nan=False,
                                     description="Stop after this many seconds of collecting (pauses not counted).")


class SurveySessionOut(BaseModel):
    id: int
    site_id: str
    kind: str
    tag_id: str
    zone_id: str | None
    floor: str | None
    x_m: float | None
    y_m: float | None
    rp_id: str | None
    auxiliary_anchors: list[str]
    count: int = Field(description="Fingerprints collected so far.")
    target_count: int | None
    duration_s: float | None
    state: Literal["active", "paused", "stopped"]
    stop_reason: str | None
    active_s: float = Field(description="Seconds collecting so far (pauses not counted).")
    density_per_m2: float | None = Field(description="Fingerprints per square metre of the zone.")
    remaining_count: int | None
    remaining_s: float | None
    created_at: float
    stopped_at: float | None
