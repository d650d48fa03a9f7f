"""The deployment file (CONTRACT §2) as pydantic models; unknown fields are refused."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, StringConstraints

ENTITY_ID_PATTERN = r"^[A-Za-z0-9._:@+\-]+$"
EntityId = Annotated[str, StringConstraints(min_length=1, max_length=64, pattern=ENTITY_ID_PATTERN)]
# Free text: any characters but control characters (a NUL cannot even be stored in PostgreSQL).
PlainText = Annotated[str, StringConstraints(pattern=r"^[^\x00-\x1f\x7f]*$")]
Bssid = Annotated[PlainText, StringConstraints(min_length=1, max_length=64)]
Coordinate = Annotated[float, Field(allow_inf_nan=False, ge=-100_000.0, le=100_000.0)]
Point2 = Annotated[list[Coordinate], Field(min_length=2, max_length=2)]


class Strict(BaseModel):
    # strict: no booleans as numbers, no strings as numbers.
    model_config = ConfigDict(extra="forbid", strict=True)


def _relative_file(value: str) -> str:
    parts = value.replace("\\", "/").split("/")
    if value.startswith(("/", "\\")) or ":" in parts[0] or ".." in parts or "" in parts:
        raise ValueError("expected a file path relative to the deployment file, without '..'")
    return value


# A floorplan's file: relative to the deployment file, never above it.
RelativeFile = Annotated[PlainText, StringConstraints(min_length=1, max_length=300), AfterValidator(_relative_file)]


class SiteIn(Strict):
    id: EntityId
    name: PlainText = Field(default="", max_length=200)


class Floorplan(Strict):
    image: RelativeFile | None = None
    width_m: float = Field(gt=0, le=100_000, allow_inf_nan=False)
    height_m: float = Field(gt=0, le=100_000, allow_inf_nan=False)


class Wall(Strict):
    from_: Point2 = Field(alias="from")
    to: Point2
    attenuation_db: float = Field(default=5.0, ge=0, le=100, allow_inf_nan=False)

    model_config = ConfigDict(extra="forbid", strict=True, populate_by_name=True)


class FloorIn(Strict):
    id: EntityId
    level: int = 0
    building: PlainText | None = Field(default=None, max_length=64)
    name: PlainText | None = Field(default=None, max_length=200)
    floorplan: Floorplan | None = None
    walls: list[Wall] = Field(default_factory=list)


class AnchorIn(Strict):
    id: EntityId
    index: int = Field(ge=0, le=10_000)
    floor: EntityId
    x_m: Coordinate
    y_m: Coordinate
    z_m: Coordinate = 2.0
    role: Literal["primary", "secondary"] = "primary"


class WifiApIn(Strict):
    bssid: Bssid
    floor: EntityId | None = None
    x_m: Coordinate | None = None
    y_m: Coordinate | None = None
    z_m: Coordinate | None = None


class ZoneIn(Strict):
    id: EntityId
    floor: EntityId
    name: PlainText | None = Field(default=None, max_length=200)
    polygon: list[Point2] = Field(min_length=3, max_length=1000)
    los_set: list[EntityId] | None = None


class ReferencePointIn(Strict):
    id: EntityId
    floor: EntityId
    x_m: Coordinate
    y_m: Coordinate


class TagIn(Strict):
    id: EntityId
    name: PlainText | None = Field(default=None, max_length=200)
    height_m: float | None = Field(default=None, ge=0, le=10, allow_inf_nan=False)


class DeploymentDocument(Strict):
    version: Literal[1] = 1
    site: SiteIn
    floors: list[FloorIn] = Field(default_factory=list)
    anchors: list[AnchorIn] = Field(default_factory=list)
    wifi_aps: list[WifiApIn] = Field(default_factory=list)
    zones: list[ZoneIn] = Field(default_factory=list)
    reference_points: list[ReferencePointIn] = Field(default_factory=list)
    tags: list[TagIn] = Field(default_factory=list)

    def dump(self) -> dict:
        """The file's JSON form (``from`` for walls, optional fields left out when unset)."""
        return self.model_dump(mode="json", by_alias=True, exclude_none=True)


# Collections editable one item at a time under /api/v1/sites/{site_id}/<name>:
# the item model and the field that identifies an item.
COLLECTIONS: dict[str, tuple[type[Strict], str]] = {
    "floors": (FloorIn, "id"),
    "anchors": (AnchorIn, "id"),
    "wifi_aps": (WifiApIn, "bssid"),
    "zones": (ZoneIn, "id"),
    "reference_points": (ReferencePointIn, "id"),
    "tags": (TagIn, "id"),
}


class SiteSummary(BaseModel):
    id: str
    name: str
    version: int
    last_fix_at: float | None = Field(
        default=None, description="Epoch seconds of the site's newest fix; null while it has none. The dashboard "
                                  "opens the site in use (the newest fix) first.")


class ImportResult(BaseModel):
    site_id: str
    changed: bool
    version: int
    counts: dict[str, int]
