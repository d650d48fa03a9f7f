"""Payloads of anchor self-calibration (CONTRACT §10); unknown fields are refused."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, StringConstraints, WithJsonSchema, field_validator

from app.deployment.schemas import Coordinate, EntityId
from app.ingestion.schemas import EpochS, Finite, PowerDbm, to_epoch_s


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", populate_by_name=True, strict=True)


def _iso_to_epoch(value):
    return to_epoch_s(value, now_s=0.0) if isinstance(value, str) else value


_TIME_DOC = {"description": "Epoch seconds, or an ISO 8601 string (UTC when it names no zone).",
             "json_schema_extra": {"anyOf": [{"type": "number"}, {"type": "string", "format": "date-time"}]}}


class AnchorRangeIn(_Strict):
    """One range sample between two anchors (one two-way ranging exchange)."""

    from_: EntityId = Field(alias="from")
    to: EntityId
    distance_m: Finite = Field(ge=0.0)
    timestamp: EpochS | None = Field(default=None, **_TIME_DOC)
    rx_power_dbm: PowerDbm | None = None
    fp_power_dbm: PowerDbm | None = None

    @field_validator("timestamp", mode="before")
    @classmethod
    def _timestamp_iso(cls, value):
        return _iso_to_epoch(value)


class AnchorRangesIn(_Strict):
    ranges: list[AnchorRangeIn] = Field(description="Many samples per pair are welcome.")


class AnchorRangesAccepted(BaseModel):
    accepted: int


class PairSummary(BaseModel):
    from_: str = Field(serialization_alias="from")
    to: str
    samples: int
    median_m: float


class AnchorRangesSummary(BaseModel):
    site_id: str
    samples: int
    pairs: list[PairSummary]


# --------------------------------------------------------------------------- calibrate

Fix = Annotated[str, StringConstraints(pattern=r"^(side|x?y?z?)$", min_length=1)]


class PinIn(_Strict):
    """A pinned anchor: which of its deployment coordinates are trusted. ``"xyz"`` (the
    default; a plain id means this) pins the whole position, ``"xy"``, ``"y"``, ``"yz"``...
    some of it (an axis: the y of an anchor on the x axis through the origin), and
    ``"side"`` trusts nothing but which side of the pinned ones the anchor is on (its
    deployment position picks the layout's mirror image)."""

    id: EntityId
    fix: Fix = "xyz"


class CalibrateIn(_Strict):
    pinned: Annotated[list[PinIn], WithJsonSchema({"type": "array", "minItems": 1, "items": {"anyOf": [
        {"type": "string", "description": "an anchor id: its whole position is trusted"},
        PinIn.model_json_schema()]}})] = Field(
        min_length=1,
        description="Anchors whose deployment positions are trusted: at least an origin (x and y of one), an "
                    "axis (x or y of a second) and a side (a third, or one with fix 'side'), or three anchors. "
                    "All on one floor: that floor is calibrated. A plain id pins its whole position.",
    )
    anchors: list[EntityId] | None = Field(
        default=None, min_length=1,
        description="Anchors to place (default: every anchor of the pins' floor that has ranges).")
    since: EpochS | None = Field(default=None,
                                 description="Use only ranges from this time on. " + _TIME_DOC["description"],
                                 json_schema_extra=_TIME_DOC["json_schema_extra"])
    height_sigma_m: float | None = Field(
        default=0.05, gt=0.0, le=100.0, allow_inf_nan=False,
        description="How well the deployment's z_m (mount heights) are known; null = heights unknown, solved "
                    "from the ranges where the geometry allows.")

    @field_validator("pinned", mode="before")
    @classmethod
    def _plain_ids(cls, value):
        # A plain id pins the whole position ({"id": ..., "fix": "xyz"}).
        return [{"id": v} if isinstance(v, str) else v for v in value] if isinstance(value, list) else value

    @field_validator("since", mode="before")
    @classmethod
    def _since_iso(cls, value):
        return _iso_to_epoch(value)


class ProposedAnchor(BaseModel):
    id: str
    x_m: float
    y_m: float
    z_m: float
    sigma_m: float = Field(description="1-sigma 3D error radius, sqrt(trace of the position covariance).")
    sigma_xy_m: float = Field(description="1-sigma horizontal radius (DRMS).")
    sigma_z_m: float
    status: Literal["placed", "pinned"]
    links_used: int
    moved_m: float = Field(description="Distance from the anchor's position in the deployment.")


class UnplacedAnchor(BaseModel):
    id: str
    status: Literal["too_few_links", "not_rigid"]
    reason: str
    links: int


class RejectedLink(BaseModel):
    from_: str = Field(serialization_alias="from")
    to: str
    residual_m: float | None = Field(description="Measured minus fitted distance (positive: measured long, "
                                                 "as NLOS does); null where an end is not placed.")
    reason: Literal["nlos_power", "nlos_spread", "residual"]
    samples: int


class Proposal(BaseModel):
    site_id: str
    floor: str
    anchors: list[ProposedAnchor]
    anchors_unplaced: list[UnplacedAnchor]
    links_rejected: list[RejectedLink]
    rmse_m: float | None
    links_used: int
    samples_used: int
    range_sigma_m: float = Field(description="One range sample's LOS noise, pooled from the within-pair spread.")
    variance_factor: float
    nlos_excess_m: float | None = Field(description="Mean NLOS excess used to correct NLOS links that had to stay.")
    deployment_version: int | None
    basis: str = Field(description="Digest of the site's anchors this proposal was computed from; apply refuses "
                                   "a proposal whose basis no longer matches.")


# --------------------------------------------------------------------------- apply


class ApplyAnchor(_Strict):
    id: EntityId
    x_m: Coordinate
    y_m: Coordinate
    z_m: Coordinate
    sigma_m: float | None = None
    sigma_xy_m: float | None = None
    sigma_z_m: float | None = None
    status: str | None = None
    links_used: int | None = None
    moved_m: float | None = None


class ApplyIn(_Strict):
    """The proposal to write: calibrate's answer as it came (its other fields are read
    and ignored), or with the anchors you do not want moved taken out."""

    anchors: list[ApplyAnchor] = Field(min_length=1)
    basis: str = Field(min_length=1, max_length=128)
    site_id: str | None = None
    floor: str | None = None
    anchors_unplaced: list[dict] | None = None
    links_rejected: list[dict] | None = None
    rmse_m: float | None = None
    links_used: int | None = None
    samples_used: int | None = None
    range_sigma_m: float | None = None
    variance_factor: float | None = None
    nlos_excess_m: float | None = None
    deployment_version: int | None = None


class MovedAnchor(BaseModel):
    id: str
    from_: list[float] = Field(serialization_alias="from")
    to: list[float]
    moved_m: float


class ApplyResult(BaseModel):
    site_id: str
    changed: bool
    version: int
    anchors: list[MovedAnchor]
