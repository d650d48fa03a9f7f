"""Plain report and fix types passed between ingestion, the engine and the outputs."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import ClassVar


@dataclass(frozen=True, slots=True)
class RangeReading:
    anchor_id: str
    distance_m: float
    rx_power_dbm: float | None = None
    fp_power_dbm: float | None = None
    # The ranges this distance summarises (a window of k, seed 001's classifier input).
    samples_m: tuple[float, ...] | None = None


@dataclass(frozen=True, slots=True)
class UwbReport:
    """One ranging round of one tag; ``ranges`` holds only anchors that answered."""

    site_id: str
    tag_id: str
    timestamp_s: float
    ranges: tuple[RangeReading, ...]
    kind: ClassVar[str] = "uwb"
    # The stored report's row id (None outside the server, as in ``locus eval``).
    id: int | None = None
    # The tag's own height above its floor when the report gives it (CONTRACT §3), else None.
    height_m: float | None = None

    def with_id(self, report_id: int) -> UwbReport:
        return replace(self, id=report_id)


@dataclass(frozen=True, slots=True)
class WifiScanReport:
    """One WiFi scan; ``rss_dbm`` holds only APs the deployment knows."""

    site_id: str
    tag_id: str
    timestamp_s: float
    rss_dbm: dict[str, float]
    kind: ClassVar[str] = "wifi"
    id: int | None = None

    def with_id(self, report_id: int) -> WifiScanReport:
        return replace(self, id=report_id)


Report = UwbReport | WifiScanReport


@dataclass(slots=True)
class Fix:
    """A position in the one shape of CONTRACT §4 (plus quality figures)."""

    tag_id: str
    site_id: str
    floor: str | None
    x_m: float
    y_m: float
    z_m: float
    accuracy_m: float | None
    method: str
    anchors_used: list[str]
    nlos_anchors: list[str]
    zone_id: str | None
    timestamp: float
    computed_at: float
    quality: dict = field(default_factory=dict)
    # The zone the tag is in as the zone events tell it (debounced; ``zone_id`` is where this
    # fix lies). Not part of the §4 shape: it feeds zone occupancy.
    occupied_zone_id: str | None = None

    def to_dict(self) -> dict:
        return {
            "tag_id": self.tag_id,
            "site_id": self.site_id,
            "floor": self.floor,
            "x_m": round(self.x_m, 4),
            "y_m": round(self.y_m, 4),
            "z_m": round(self.z_m, 4),
            "accuracy_m": None if self.accuracy_m is None else round(self.accuracy_m, 4),
            "method": self.method,
            "anchors_used": self.anchors_used,
            "nlos_anchors": self.nlos_anchors,
            "zone_id": self.zone_id,
            "timestamp": self.timestamp,
            "computed_at": self.computed_at,
        }


@dataclass(frozen=True, slots=True)
class ZoneEvent:
    tag_id: str
    site_id: str
    zone_id: str
    zone_name: str | None
    floor: str | None
    event: str  # "enter" | "exit"
    timestamp: float

    def to_dict(self) -> dict:
        return {
            "type": "zone_event",
            "tag_id": self.tag_id,
            "site_id": self.site_id,
            "zone_id": self.zone_id,
            "zone_name": self.zone_name,
            "floor": self.floor,
            "event": self.event,
            "timestamp": self.timestamp,
        }
