"""A site's deployment and survey in the arrays the core works on, built once per version."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from app.deployment.schemas import DeploymentDocument
from app.estimation.faul import DistanceFingerprintKnn, Faul
from app.estimation.geometry import points_in_polygon
from app.estimation.los_classifiers import WindowStatisticsSvm
from app.estimation.wifi import WifiKnn, select_wifi_knn
from app.estimation.wifi_models import (
    GaussianRpClassifier,
    KnnRpClassifier,
    MlpRpClassifier,
    cross_val_predict_rp,
    rp_accuracy_by_cv,
)

# Reference-point classifiers (seed 001's DNN, a kNN vote, seed 002's Gaussian ML).
RP_CLASSIFIERS = {"dnn": MlpRpClassifier, "knn": KnnRpClassifier, "gauss": GaussianRpClassifier}
# Below this many scans a cross-validated choice of k / metric / representation is noise.
MIN_SCANS_TO_SELECT = 60
# Seed 001's LOS/NLOS windows: k ranges per window (METHODS.md: "statistics of 10 ranges"),
# and the label of a surveyed window: NLOS when its mean exceeds the true distance by more
# than this (twice seed 000's ~15 cm through-wall excess: a bias that hurts a fix).
SVM_WINDOW = 10
NLOS_LABEL_EXCESS_M = 0.3
MIN_SVM_WINDOWS = 20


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

    def zones_of(self, points_m: np.ndarray) -> list[str | None]:
        """The first zone containing each point (zones may overlap; the first by id wins)."""
        points_m = np.atleast_2d(points_m)
        found: list[str | None] = [None] * len(points_m)
        for zone_id, polygon in zip(self.zone_ids, self.zone_polygons_m):
            inside = points_in_polygon(points_m, polygon)
            for i in np.flatnonzero(inside):
                if found[i] is None:
                    found[i] = zone_id
        return found


@dataclass(frozen=True)
class WifiFingerprints:
    """A survey's scans: (f, a) RSS in dBm over the site's AP columns, NaN = not heard."""

    rss_dbm: np.ndarray
    positions_m: np.ndarray  # (f, 2)
    floors: np.ndarray  # (f,) object
    rp_ids: np.ndarray  # (f,) object, None where unlabelled


@dataclass
class SiteModel:
    site_id: str
    version: int
    floors: dict[str, FloorModel]
    anchor_floor: dict[str, tuple[str, int]]
    anchor_by_index: dict[int, str]
    ap_columns: dict[str, int]
    tag_heights_m: dict[str, float]
    zone_names: dict[str, str | None]
    wifi: WifiKnn | None = None
    wifi_fingerprints: WifiFingerprints | None = None
    los_sets: dict[str, tuple[str, ...]] = field(default_factory=dict)
    # The site's own estimation method and NLOS classifier (its settings), None = the
    # server's LOCUS_METHOD / LOCUS_NLOS_CLASSIFIER.
    method: str | None = None
    nlos_classifier: str | None = None
    # Per floor, fitted from the UWB survey: FAUL (seed 000), and where survey points carry
    # coordinates the labelled-fingerprint baselines C-kNN (k = 3) and FPE (k = 1, seed 003).
    faul: dict[str, tuple[Faul, tuple[str, ...]]] = field(default_factory=dict)
    distance_knn: dict[str, DistanceFingerprintKnn] = field(default_factory=dict)
    distance_fpe: dict[str, DistanceFingerprintKnn] = field(default_factory=dict)
    # Seed 001's per-anchor LOS/NLOS SVMs over windows of ranges, from a survey whose
    # reports carry ``samples_m`` at known positions (None: no such survey).
    window_svm: WindowStatisticsSvm | None = None
    # Survey reports in the ranges form at known positions (seed 001's UWB offline phase):
    # the SVMs' windows, and the UWB side of the per-site choice of tau.
    located_uwb_survey: list[dict] = field(default_factory=list)
    extras: dict = field(default_factory=dict)

    @classmethod
    def build(
        cls,
        doc: DeploymentDocument,
        *,
        version: int = 1,
        wifi_fingerprints: list[dict] | None = None,
        uwb_fingerprints: list[dict] | None = None,
        wifi_neighbors: int = 3,
        default_tag_height_m: float = 1.0,
        method: str | None = None,
        nlos_classifier: str | None = None,
    ) -> SiteModel:
        """``wifi_fingerprints``: dicts with ``floor``, ``x_m``, ``y_m``, ``rss`` (bssid -> dBm)
        and optional ``rp_id``."""
        floors: dict[str, FloorModel] = {}
        anchor_floor: dict[str, tuple[str, int]] = {}
        for floor in doc.floors:
            anchors = [a for a in doc.anchors if a.floor == floor.id]
            for column, anchor in enumerate(anchors):
                anchor_floor[anchor.id] = (floor.id, column)
            zones = sorted((z for z in doc.zones if z.floor == floor.id), key=lambda z: z.id)
            floors[floor.id] = FloorModel(
                id=floor.id,
                anchor_ids=tuple(a.id for a in anchors),
                anchor_positions_m=np.array([[a.x_m, a.y_m, a.z_m] for a in anchors], dtype=float).reshape(-1, 3),
                anchor_is_primary=np.array([a.role == "primary" for a in anchors], dtype=bool),
                anchor_indexes=np.array([a.index for a in anchors], dtype=int),
                zone_ids=tuple(z.id for z in zones),
                zone_names=tuple(z.name for z in zones),
                zone_polygons_m=tuple(np.asarray(z.polygon, dtype=float) for z in zones),
            )
        model = cls(
            site_id=doc.site.id,
            version=version,
            floors=floors,
            anchor_floor=anchor_floor,
            anchor_by_index={a.index: a.id for a in doc.anchors},
            ap_columns={ap.bssid: i for i, ap in enumerate(doc.wifi_aps)},
            tag_heights_m={t.id: t.height_m for t in doc.tags if t.height_m is not None},
            zone_names={z.id: z.name for z in doc.zones},
            los_sets={z.id: tuple(z.los_set) for z in doc.zones if z.los_set},
            method=method,
            nlos_classifier=nlos_classifier,
        )
        # Survey models are fitted on first use by the engine (``fit_surveys``), not here:
        # ingestion validates against the deployment alone and must not wait for a WiFi
        # model selection that takes seconds on a large survey.
        model._pending = (wifi_fingerprints or [], uwb_fingerprints or [], wifi_neighbors, default_tag_height_m)
        return model

    def fit_surveys(self) -> None:
        """Fit the WiFi model and FAUL from the survey, once (idempotent)."""
        pending = getattr(self, "_pending", None)
        if pending is None:
            return
        wifi_fingerprints, uwb_fingerprints, wifi_neighbors, tag_height_m = pending
        if wifi_fingerprints:
            self.fit_wifi(wifi_fingerprints, n_neighbors=wifi_neighbors)
        if uwb_fingerprints:
            self.fit_uwb(uwb_fingerprints, tag_height_m=tag_height_m)
            self.located_uwb_survey = [f for f in uwb_fingerprints
                                       if f.get("ranges") and f.get("x_m") is not None and f.get("y_m") is not None]
            self.fit_window_svm(self.located_uwb_survey, tag_height_m=tag_height_m)
        self._pending = None

    def survey_windows(self, fingerprints: list[dict], *, tag_height_m: float = 1.0):
        """Labelled windows of the survey reports that carry ``samples_m`` at a known position:
        (w, k) ranges, (w,) NLOS labels, (w,) anchor ids. Longer sample lists give several
        consecutive windows of ``SVM_WINDOW``; shorter ones none."""
        k = SVM_WINDOW
        windows, labels, anchors = [], [], []
        for f in fingerprints:
            if f.get("x_m") is None or f.get("y_m") is None or not f.get("ranges"):
                continue
            tag = np.array([f["x_m"], f["y_m"], tag_height_m])
            for r in f["ranges"]:
                samples = np.asarray(r.get("samples_m") or [], dtype=float)
                where = self.anchor_floor.get(r["anchor_id"])
                if samples.size < k or where is None:
                    continue
                anchor = self.floors[where[0]].anchor_positions_m[where[1]]
                true_m = float(np.linalg.norm(anchor - tag))
                for start in range(0, samples.size - k + 1, k):
                    window = samples[start:start + k]
                    windows.append(window)
                    labels.append(window.mean() - true_m > NLOS_LABEL_EXCESS_M)
                    anchors.append(r["anchor_id"])
        if not windows:
            return np.zeros((0, k)), np.zeros(0, dtype=bool), np.zeros(0, dtype=str)
        return np.array(windows), np.array(labels), np.array(anchors, dtype=str)

    def fit_window_svm(self, fingerprints: list[dict], *, tag_height_m: float = 1.0) -> None:
        """Seed 001's offline phase: one SVM per anchor on the survey's labelled windows."""
        windows, labels, anchors = self.survey_windows(fingerprints, tag_height_m=tag_height_m)
        if len(windows) < MIN_SVM_WINDOWS:
            return
        self.window_svm = WindowStatisticsSvm(window=SVM_WINDOW).fit(windows, labels, anchors)
        self.extras["window_svm"] = {"windows": int(len(windows)), "nlos_share": round(float(labels.mean()), 3),
                                     "anchors_with_own_svm": len(self.window_svm.models_)}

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

    def fit_uwb(self, fingerprints: list[dict], *, tag_height_m: float = 1.0) -> None:
        """Fit FAUL per floor from zone-labelled survey vectors, and the labelled baselines
        where survey points carry coordinates."""
        zone_floor = {zone_id: floor.id for floor in self.floors.values() for zone_id in floor.zone_ids}
        for floor in self.floors.values():
            prints = [f for f in fingerprints if zone_floor.get(f["zone"]) == floor.id]
            if not prints or floor.anchor_is_primary.sum() < 3:
                continue
            distances = self.distance_columns(floor, [f["distances_m"] for f in prints])
            column = {anchor_id: j for j, anchor_id in enumerate(floor.anchor_ids)}
            zones = [z for z in floor.zone_ids
                     if len(self.los_sets.get(z, ())) == 3 and all(a in column for a in self.los_sets[z])]
            if zones:
                zone_row = {z: i for i, z in enumerate(zones)}
                keep = np.array([f["zone"] in zone_row for f in prints])
                if keep.any():
                    faul = Faul().fit(
                        floor.anchor_positions_m, floor.anchor_is_primary,
                        np.array([[column[a] for a in self.los_sets[z]] for z in zones], dtype=int),
                        np.nan_to_num(distances[keep], nan=0.0),
                        np.array([zone_row[f["zone"]] for f, k in zip(prints, keep) if k], dtype=int),
                        tag_height_m=tag_height_m,
                    )
                    self.faul[floor.id] = (faul, tuple(zones))
            labelled = np.array([f.get("x_m") is not None and f.get("y_m") is not None for f in prints])
            if labelled.sum() >= 3:
                xy = np.array([[f["x_m"], f["y_m"]] for f, k in zip(prints, labelled) if k], dtype=float)
                vectors = np.nan_to_num(distances[labelled], nan=0.0)
                self.distance_knn[floor.id] = DistanceFingerprintKnn(n_neighbors=3).fit(vectors, xy)
                self.distance_fpe[floor.id] = DistanceFingerprintKnn(n_neighbors=1).fit(vectors, xy)

    def rss_matrix(self, scans: list[dict[str, float]]) -> np.ndarray:
        """(n, a) dBm over the site's AP columns, NaN where an AP was not heard."""
        matrix = np.full((len(scans), len(self.ap_columns)), np.nan)
        for i, scan in enumerate(scans):
            for bssid, rss in scan.items():
                column = self.ap_columns.get(bssid)
                if column is not None:
                    matrix[i, column] = rss
        return matrix

    def fit_wifi(self, fingerprints: list[dict], *, n_neighbors: int = 3) -> None:
        usable = [f for f in fingerprints if f["floor"] in self.floors or not self.floors]
        if not usable or not self.ap_columns:
            return
        prints = WifiFingerprints(
            rss_dbm=self.rss_matrix([f["rss"] for f in usable]),
            positions_m=np.array([[f["x_m"], f["y_m"]] for f in usable], dtype=float),
            floors=np.array([f["floor"] for f in usable], dtype=object),
            rp_ids=np.array([f.get("rp_id") for f in usable], dtype=object),
        )
        self.wifi_fingerprints = prints
        if len(usable) >= MIN_SCANS_TO_SELECT:
            # k, metric, representation and weighting chosen per site by grouped
            # cross-validation on the survey (scans of one reference point stay together).
            self.wifi, self.extras["wifi_selection"] = select_wifi_knn(
                prints.rss_dbm, prints.positions_m, prints.floors, groups=self._rp_labels(prints), rng=0)
        else:
            k = min(n_neighbors, len(usable))
            self.wifi = WifiKnn(n_neighbors=k).fit(prints.rss_dbm, prints.positions_m, prints.floors)

    @staticmethod
    def _rp_labels(prints: WifiFingerprints) -> np.ndarray:
        """Each scan's reference point: its rp_id, else its floor and position."""
        return np.array([rp if rp is not None else f"{floor}:{x:.2f}:{y:.2f}"
                         for rp, floor, (x, y) in zip(prints.rp_ids, prints.floors, prints.positions_m)], dtype=object)

    def rp_model(self, kind: str):
        """(classifier, accuracy per RP) for seed 001's selection and the RP methods; fitted
        on first use and kept (the MLP takes seconds on a hall-sized survey)."""
        key = f"rp_{kind}"
        if key not in self.extras:
            prints = self.wifi_fingerprints
            if prints is None:
                return None
            labels = self._rp_labels(prints)
            if len(set(labels.tolist())) < 2:
                return None
            factory = RP_CLASSIFIERS[kind]
            classifier = factory().fit(prints.rss_dbm, labels, prints.positions_m, prints.floors)
            predictions = cross_val_predict_rp(factory, prints.rss_dbm, labels, folds=3, rng=0,
                                               positions_m=prints.positions_m, floors=prints.floors)
            accuracy = rp_accuracy_by_cv(factory, prints.rss_dbm, labels, by="predicted", predictions=predictions)
            self.extras[key] = (classifier, accuracy)
            # Every survey scan's out-of-fold prediction: the WiFi side of the choice of tau.
            self.extras[f"{key}_out_of_fold"] = predictions
        return self.extras[key]
