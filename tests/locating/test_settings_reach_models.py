"""Every setting reaches every model that takes it, on the server's path (the site cache's
background training) as on `locus eval`'s."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from app.config import Settings
from app.estimation.los_classifiers import survey_windows
from app.estimation.methods import ESTIMATORS, build, settings_of
from app.evaluation.runner import build_site
from app.locating.engine import EngineSettings
from app.locating.site_cache import SiteCache
from app.locating.training import located_ranges
from app.simulation import scenarios

# Non-default values for every estimation setting of the server.
CHANGED = {"default_tag_height_m": 1.6, "range_sigma_m": 0.2, "nlos_power_threshold_db": 6.0, "nlos_weight": 0.3,
           "wifi_fallback_after_s": 5.0, "nlos_classifier": "window_svm", "selection_tau": 0.6, "wifi_neighbors": 7,
           "tag_idle_s": 42.0}


class PlainSource:
    """A ``SiteSource`` over plain data held in memory (what the database source returns)."""

    def __init__(self, doc: dict, wifi: list[dict], uwb: list[dict], *, method: str | None = None):
        self.doc, self.wifi, self.uwb, self.method, self.version_ = doc, wifi, uwb, method, 1

    def version(self, site_id):
        return self.version_ if site_id == self.doc["site"]["id"] else None

    def site(self, site_id):
        return {"version": self.version_, "deployment": self.doc, "method": self.method, "nlos_classifier": None}

    def survey(self, site_id):
        return self.wifi, self.uwb


def survey_rows(doc: dict, train: list[dict]) -> tuple[list[dict], list[dict]]:
    """Survey lines validated as an upload is, in the shape the database returns them."""
    from app.deployment.schemas import DeploymentDocument
    from app.survey.service import parse_lines

    wifi, uwb, errors = parse_lines(train, DeploymentDocument.model_validate(doc))
    assert not errors
    return ([{"floor": r["floor_id"], "x_m": r["x_m"], "y_m": r["y_m"], "rss": r["rss"], "rp_id": r["rp_id"]}
             for r in wifi],
            [{"zone": r["zone_id"], "distances_m": r["distances_m"], "x_m": r["x_m"], "y_m": r["y_m"],
              "ranges": r["ranges"]} for r in uwb])


@pytest.fixture(scope="module")
def lobby():
    doc = scenarios.nlos_lobby()
    channel = scenarios.CHANNELS["nlos_lobby"]
    train = scenarios.survey_lines(doc, density_per_m2=0.5, rng=np.random.default_rng(5), channel=channel,
                                   windows_per_rp=3, samples_per_range=10)
    return doc, train


def served_models(doc, train, settings: Settings, *, method: str | None = None):
    """The server's path: EngineSettings.from_settings, the site cache, background training."""
    wifi, uwb = survey_rows(doc, train)
    cache = SiteCache(PlainSource(doc, wifi, uwb, method=method), settings=EngineSettings.from_settings(settings))
    site_id = doc["site"]["id"]
    cache.wait_trained(site_id, timeout_s=120)
    status = cache.status(site_id)
    assert status["status"] == "ready", status
    cache.close()
    return cache.get(site_id).trained


def test_every_estimation_setting_reaches_the_engine_settings():
    engine = EngineSettings.from_settings(Settings(database_url="sqlite://", **CHANGED))
    for name, value in CHANGED.items():
        assert getattr(engine, name) == value, name


@pytest.mark.parametrize("estimator", sorted(ESTIMATORS))
def test_every_setting_an_estimator_takes_reaches_it(estimator):
    engine = dataclasses.replace(EngineSettings.from_settings(Settings(database_url="sqlite://", **CHANGED)))
    built = build(estimator, engine.estimator_settings())
    given = [p for p in settings_of(estimator) if p in engine.estimator_settings()]
    for param in given:
        assert getattr(built, param) == getattr(engine, param), (estimator, param)


def test_the_default_tag_height_reaches_faul_and_the_window_svm_labels(lobby):
    doc, train = lobby
    flat = scenarios.five_room_flat()
    flat_train = scenarios.survey_lines(flat, density_per_m2=2.0, rng=np.random.default_rng(1))
    low = served_models(flat, flat_train, Settings(database_url="sqlite://"))
    high = served_models(flat, flat_train, Settings(database_url="sqlite://", default_tag_height_m=1.6))
    faul_low, faul_high = low.estimators[("faul", "f0")].faul_, high.estimators[("faul", "f0")].faul_
    assert faul_low.tag_height_m_ == 1.0 and faul_high.tag_height_m_ == 1.6
    # The coarse positions of the zone DB are solved at the surveying tag's height.
    low_xy, high_xy = faul_low.zone_db_positions_m_, faul_high.zone_db_positions_m_
    assert low_xy.shape != high_xy.shape or not np.allclose(low_xy, high_xy)
    # The same through `locus eval`.
    _doc, model = build_site(flat, flat_train, settings=Settings(database_url="sqlite://", default_tag_height_m=1.6))
    assert model.trained.estimators[("faul", "f0")].faul_.tag_height_m_ == 1.6
    # Window labels: NLOS where the window's mean exceeds the true distance at that height.
    tall = Settings(database_url="sqlite://", default_tag_height_m=2.4)
    trained = served_models(doc, train, tall)
    _wifi, uwb = survey_rows(doc, train)
    samples, true_m = [], []
    for row in located_ranges(uwb):
        for r in row["ranges"]:
            anchor = next(a for a in doc["anchors"] if a["id"] == r["anchor_id"])
            samples.append(np.array(r["samples_m"]))
            true_m.append(np.linalg.norm(np.array([anchor["x_m"], anchor["y_m"], anchor["z_m"]])
                                         - [row["x_m"], row["y_m"], 2.4]))
    _, labels, _ = survey_windows(samples, np.array(true_m))
    assert trained.info["window_svm"]["nlos_share"] == round(float(labels.mean()), 3)
    assert trained.info["window_svm"]["nlos_share"] != served_models(
        doc, train, Settings(database_url="sqlite://")).info["window_svm"]["nlos_share"]


def test_the_range_sigma_reaches_faul(lobby):
    flat = scenarios.five_room_flat()
    train = scenarios.survey_lines(flat, density_per_m2=2.0, rng=np.random.default_rng(1))
    trained = served_models(flat, train, Settings(database_url="sqlite://", range_sigma_m=0.2))
    faul = trained.estimators[("faul", "f0")]
    assert faul.range_sigma_m == 0.2 and faul.faul_.range_sigma_m == 0.2


def test_an_explicit_wifi_neighbors_wins_over_cross_validation():
    flat = scenarios.five_room_flat()
    train = scenarios.survey_lines(flat, density_per_m2=2.0, rng=np.random.default_rng(1))
    assert sum(line["kind"] == "wifi_fingerprint" for line in train) >= 60  # enough to cross-validate
    chosen = served_models(flat, train, Settings(database_url="sqlite://"))
    fixed = served_models(flat, train, Settings(database_url="sqlite://", wifi_neighbors=7))
    assert chosen.estimators[("wifi", None)].knn_.n_neighbors != 7
    assert fixed.estimators[("wifi", None)].knn_.n_neighbors == 7
    assert fixed.info["wifi_selection"]["params"]["n_neighbors"] == 7
