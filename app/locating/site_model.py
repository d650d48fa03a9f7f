"""A site's deployment in the arrays the core works on, built once per version from plain
data (the deployment file's JSON form, CONTRACT §2), and its survey as the core's
:class:`~app.estimation.contract.Survey`.

The fitted survey models are not here: they are trained beside locating
(:mod:`app.locating.training`) and swapped in whole as ``SiteModel.trained``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from app.estimation.contract import Survey
from app.estimation.geometry import points_in_polygon


@dataclass(frozen=True)
class FloorModel:
    id: str
    anchor_ids: tuple[str, ...]
    anchor_positions_m: np.ndarray  # (m, 3)
    anchor_is_primary: np.ndarray  # (m,) bool
    anchor_indexes: np.ndarray  # (m,) int: each column's slot in a FAUL distance vector
    zone_ids: tuple[str, ...]
    zone_names: tuple[str | None, ...]
    zone_polygons_m: tuple[np.ndarray, ...]
    building: str | None = None  # the deployment floor's building (WiFi votes it before the floor)

    def zones_of(self, points_m: np.ndarray) -> list[str | None]:
        """The first zone containing each point (zones may overlap; the first by id wins)."""
        return [None if k < 0 else self.zone_ids[k] for k in self.zone_index_of(points_m).tolist()]

    def zone_polygon(self, zone_id: str) -> np.ndarray | None:
        try:
            return self.zone_polygons_m[self.zone_ids.index(zone_id)]
        except ValueError:
            return None

    def zone_index_of(self, points_m: np.ndarray) -> np.ndarray:
        """(n,) index into ``zone_ids`` of the first zone containing each point, -1 outside
        every zone: one polygon test per zone over the whole batch."""
        points_m = np.atleast_2d(points_m)
        found = np.full(len(points_m), -1, dtype=np.int64)
        for k in range(len(self.zone_ids) - 1, -1, -1):  # the first zone by id is written last
            found[points_in_polygon(points_m, self.zone_polygons_m[k])] = k
        return found


@dataclass
class SiteModel:
    """The deployment of one site version. ``trained`` holds the fitted survey models
    (:class:`app.locating.training.TrainedModels`) and is replaced whole by training."""

    site_id: str
    version: int
    floors: dict[str, FloorModel]
    anchor_floor: dict[str, tuple[str, int]]
    anchor_by_index: dict[int, str]
    ap_columns: dict[str, int]
    tag_heights_m: dict[str, float]
    zone_names: dict[str, str | None]
    los_sets: dict[str, tuple[str, ...]] = field(default_factory=dict)
    # The site's own estimation method and NLOS classifier (its settings), None = the
    # server's LOCUS_METHOD / LOCUS_NLOS_CLASSIFIER.
    method: str | None = None
    nlos_classifier: str | None = None
    # Zone events: the site's own hysteresis margin and minimum dwell (None: the server's).
    zone_margin_m: float | None = None
    zone_dwell_s: float | None = None
    # FAUL online updates (seed 000 §4.3): the site's own choice and bound (None: the server's).
    faul_online_updates: bool | None = None
    faul_online_max_per_zone: int | None = None
    trained: object | None = None
    # Per floor, the ranging noise estimator the engine locating this site keeps
    # (:class:`app.estimation.ranging_noise.RangingNoise`), published here for the status.
    ranging_noise: dict = field(default_factory=dict)
    # Per floor, the fitted rx - fp threshold of nlos_classifier "adaptive"
    # (:class:`app.estimation.nlos_calibration.PowerThresholdCalibration`).
    nlos_thresholds: dict = field(default_factory=dict)

    def nlos_threshold_status(self) -> dict:
        """Per floor: the adaptive classifier's threshold, whether it is the site's own fit, why."""
        return {floor_id: c.fit_.to_dict() for floor_id, c in sorted(self.nlos_thresholds.items())}

    def ranging_status(self) -> dict:
        """Per floor: the estimated ranging sigma, how many residuals it rests on, its source."""
        return {floor_id: noise.estimate().to_dict() for floor_id, noise in sorted(self.ranging_noise.items())}

    @classmethod
    def from_deployment(cls, doc: Mapping, *, version: int = 1, method: str | None = None,
                        nlos_classifier: str | None = None, zone_margin_m: float | None = None,
                        zone_dwell_s: float | None = None, faul_online_updates: bool | None = None,
                        faul_online_max_per_zone: int | None = None) -> SiteModel:
        """``doc``: the deployment file's JSON form (a validated document's ``dump()``)."""
        floors: dict[str, FloorModel] = {}
        anchor_floor: dict[str, tuple[str, int]] = {}
        anchors_all = list(doc.get("anchors", []))
        zones_all = list(doc.get("zones", []))
        for floor in doc.get("floors", []):
            anchors = [a for a in anchors_all if a["floor"] == floor["id"]]
            for column, anchor in enumerate(anchors):
                anchor_floor[anchor["id"]] = (floor["id"], column)
            zones = sorted((z for z in zones_all if z["floor"] == floor["id"]), key=lambda z: z["id"])
            floors[floor["id"]] = FloorModel(
                id=floor["id"],
                anchor_ids=tuple(a["id"] for a in anchors),
                anchor_positions_m=np.array([[a["x_m"], a["y_m"], a["z_m"]] for a in anchors],
                                            dtype=float).reshape(-1, 3),
                anchor_is_primary=np.array([a.get("role", "primary") == "primary" for a in anchors], dtype=bool),
                anchor_indexes=np.array([a["index"] for a in anchors], dtype=int),
                zone_ids=tuple(z["id"] for z in zones),
                zone_names=tuple(z.get("name") for z in zones),
                zone_polygons_m=tuple(np.asarray(z["polygon"], dtype=float) for z in zones),
                building=floor.get("building"),
            )
        return cls(
            site_id=doc["site"]["id"],
            version=version,
            floors=floors,
            anchor_floor=anchor_floor,
            anchor_by_index={a["index"]: a["id"] for a in anchors_all},
            ap_columns={ap["bssid"]: i for i, ap in enumerate(doc.get("wifi_aps", []))},
            tag_heights_m={t["id"]: t["height_m"] for t in doc.get("tags", []) if t.get("height_m") is not None},
            zone_names={z["id"]: z.get("name") for z in zones_all},
            los_sets={z["id"]: tuple(z["los_set"]) for z in zones_all if z.get("los_set")},
            method=method,
            nlos_classifier=nlos_classifier,
            zone_margin_m=zone_margin_m,
            zone_dwell_s=zone_dwell_s,
            faul_online_updates=faul_online_updates,
            faul_online_max_per_zone=faul_online_max_per_zone,
        )

    def geometry_key(self) -> tuple:
        """What fitted survey models depend on: anchors (ids, positions, roles, indexes),
        APs, zones and LOS-sets. Models trained on another version with the same key fit this
        one's columns."""
        floors = tuple((f.id, f.anchor_ids, f.anchor_positions_m.round(6).tobytes(), f.anchor_is_primary.tobytes(),
                        f.anchor_indexes.tobytes(), f.zone_ids) for f in self.floors.values())
        return floors, tuple(self.ap_columns), tuple(sorted(self.los_sets.items()))

    # ------------------------------------------------------------------ survey arrays

    def distance_columns(self, floor: FloorModel, vectors: list[list[float]]) -> np.ndarray:
        """FAUL vectors (element i = anchor with index i, 0 = not measured) as (n, m) ranges
        over the floor's anchor columns, NaN where not measured."""
        out = np.full((len(vectors), len(floor.anchor_ids)), np.nan)
        for row, vector in enumerate(vectors):
            v = np.asarray(vector, dtype=float)
            inside = floor.anchor_indexes < v.size
            values = np.where(inside, v[np.minimum(floor.anchor_indexes, max(v.size - 1, 0))], 0.0)
            out[row] = np.where(values > 0, values, np.nan)
        return out

    def rss_matrix(self, scans: list[dict[str, float]]) -> np.ndarray:
        """(n, a) dBm over the site's AP columns, NaN where an AP was not heard."""
        matrix = np.full((len(scans), len(self.ap_columns)), np.nan)
        for i, scan in enumerate(scans):
            for bssid, rss in scan.items():
                column = self.ap_columns.get(bssid)
                if column is not None:
                    matrix[i, column] = rss
        return matrix

    def floor_survey(self, floor: FloorModel, uwb_rows: list[dict], *, tag_height_m: float) -> Survey:
        """The ranging survey of one floor: the vectors of the floor's zones (``uwb_rows``:
        dicts with ``zone``, ``distances_m``, ``x_m``, ``y_m``), zones with a complete LOS-set
        on this floor as ``los_sets``."""
        column = {anchor_id: j for j, anchor_id in enumerate(floor.anchor_ids)}
        on_floor = set(floor.zone_ids)
        prints = [f for f in uwb_rows if f["zone"] in on_floor]
        full = [z for z in floor.zone_ids
                if len(self.los_sets.get(z, ())) == 3 and all(a in column for a in self.los_sets[z])]
        zone_row = {z: i for i, z in enumerate(full)}
        return Survey(
            anchor_positions_m=floor.anchor_positions_m, anchor_is_primary=floor.anchor_is_primary,
            los_sets=np.array([[column[a] for a in self.los_sets[z]] for z in full], dtype=np.int64).reshape(-1, 3),
            ranges_m=self.distance_columns(floor, [f["distances_m"] for f in prints]),
            positions_m=np.array([[np.nan if f.get("x_m") is None else f["x_m"],
                                   np.nan if f.get("y_m") is None else f["y_m"]] for f in prints],
                                 dtype=float).reshape(-1, 2),
            zones=np.array([zone_row.get(f["zone"], -1) for f in prints], dtype=np.int64),
            rss_dbm=np.zeros((0, len(self.ap_columns))), tag_height_m=tag_height_m,
        )

    def wifi_survey(self, wifi_rows: list[dict], *, tag_height_m: float) -> Survey:
        """The site's WiFi survey (``wifi_rows``: dicts with ``floor``, ``x_m``, ``y_m``,
        ``rss`` bssid -> dBm and optional ``rp_id``) on the floors the deployment has."""
        usable = [f for f in wifi_rows if f["floor"] in self.floors or not self.floors]
        return Survey(
            rss_dbm=self.rss_matrix([f["rss"] for f in usable]),
            scan_positions_m=np.array([[f["x_m"], f["y_m"]] for f in usable], dtype=float).reshape(-1, 2),
            scan_floors=np.array([f["floor"] for f in usable], dtype=object),
            scan_rp_ids=np.array([f.get("rp_id") for f in usable], dtype=object),
            floor_buildings={fid: fm.building for fid, fm in self.floors.items() if fm.building is not None},
            tag_height_m=tag_height_m,
        )
