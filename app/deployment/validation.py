"""Checks a deployment document as a whole: references, duplicates, geometry."""

from __future__ import annotations

import numpy as np

from dataclasses import dataclass

from app.deployment.schemas import COLLECTIONS, DeploymentDocument
from app.errors import LocusError, TooLarge
from app.estimation.geometry import polygon_area_m2

# Anchors are mounted on walls, so allow them a little outside the drawn floor.
ANCHOR_MARGIN_M = 0.5


@dataclass(frozen=True)
class DeploymentLimits:
    """How big a deployment may be (LOCUS_MAX_WALLS, LOCUS_MAX_ZONES, LOCUS_MAX_ITEMS_PER_COLLECTION):
    every edit re-validates the whole document, so its size bounds the cost of each edit."""

    max_walls: int = 5000
    max_zones: int = 1000
    max_items_per_collection: int = 10_000

    @classmethod
    def from_settings(cls, settings) -> DeploymentLimits:
        return cls(max_walls=settings.max_walls, max_zones=settings.max_zones,
                   max_items_per_collection=settings.max_items_per_collection)


def check_limits(doc: DeploymentDocument, limits: DeploymentLimits) -> None:
    """413 naming the first count past its limit."""
    walls = sum(len(floor.walls) for floor in doc.floors)
    if walls > limits.max_walls:
        raise TooLarge(f"{walls} walls in the deployment; at most {limits.max_walls} (LOCUS_MAX_WALLS)",
                       field="floors[].walls")
    if len(doc.zones) > limits.max_zones:
        raise TooLarge(f"{len(doc.zones)} zones in the deployment; at most {limits.max_zones} (LOCUS_MAX_ZONES)",
                       field="zones")
    for collection in COLLECTIONS:
        n = len(getattr(doc, collection))
        if collection != "zones" and n > limits.max_items_per_collection:
            raise TooLarge(f"{n} {collection} in the deployment; at most {limits.max_items_per_collection} "
                           "(LOCUS_MAX_ITEMS_PER_COLLECTION)", field=collection)


def _duplicates(items, key: str, collection: str) -> list[dict]:
    seen: dict = {}
    errors = []
    for i, item in enumerate(items):
        value = getattr(item, key)
        if value in seen:
            errors.append(
                {
                    "field": f"{collection}[{i}].{key}",
                    "message": f"duplicate {key} {value!r} (also {collection}[{seen[value]}])",
                }
            )
        else:
            seen[value] = i
    return errors


def deployment_errors(doc: DeploymentDocument) -> list[dict]:
    """Every problem in ``doc``, each ``{"field": "anchors[2].floor", "message": ...}``."""
    errors: list[dict] = []
    for collection, key in [
        ("floors", "id"),
        ("anchors", "id"),
        ("anchors", "index"),
        ("wifi_aps", "bssid"),
        ("zones", "id"),
        ("reference_points", "id"),
        ("tags", "id"),
    ]:
        errors += _duplicates(getattr(doc, collection), key, collection)

    floors = {floor.id: floor for floor in doc.floors}
    anchor_ids = {anchor.id for anchor in doc.anchors}

    def check_floor(collection: str, i: int, floor_id: str | None) -> None:
        if floor_id is not None and floor_id not in floors:
            errors.append(
                {"field": f"{collection}[{i}].floor", "message": f"unknown floor {floor_id!r}"}
            )

    for i, anchor in enumerate(doc.anchors):
        check_floor("anchors", i, anchor.floor)
        floor = floors.get(anchor.floor)
        if floor is not None and floor.floorplan is not None:
            w, h = floor.floorplan.width_m, floor.floorplan.height_m
            m = ANCHOR_MARGIN_M
            if not (-m <= anchor.x_m <= w + m and -m <= anchor.y_m <= h + m):
                errors.append(
                    {
                        "field": f"anchors[{i}]",
                        "message": f"anchor {anchor.id!r} at ({anchor.x_m}, {anchor.y_m}) lies outside "
                        f"every floor: floor {floor.id!r} spans 0..{w} x 0..{h} m",
                    }
                )
    for i, ap in enumerate(doc.wifi_aps):
        check_floor("wifi_aps", i, ap.floor)
    for i, point in enumerate(doc.reference_points):
        check_floor("reference_points", i, point.floor)
    for i, zone in enumerate(doc.zones):
        check_floor("zones", i, zone.floor)
        if polygon_area_m2(np.asarray(zone.polygon)) <= 1e-9:
            errors.append({"field": f"zones[{i}].polygon", "message": "polygon has zero area"})
        for j, member in enumerate(zone.los_set or []):
            if member not in anchor_ids:
                errors.append(
                    {
                        "field": f"zones[{i}].los_set[{j}]",
                        "message": f"unknown anchor {member!r} in the LOS-set of zone {zone.id!r}",
                    }
                )
    return errors


def validate_deployment(doc: DeploymentDocument, limits: DeploymentLimits | None = None) -> None:
    """Raise a 413 past a limit, else one 422 naming every problem, or return quietly."""
    check_limits(doc, limits or DeploymentLimits())
    errors = deployment_errors(doc)
    if errors:
        raise LocusError.from_errors(errors)
