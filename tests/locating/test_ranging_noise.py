"""Each site's ranging sigma from its own residuals, through the engine (issue 10 item 2):
on hardware with 10-20 cm of LOS noise and no channel diagnostics, with the 5 cm default
left as it is, ``uwb`` is as good as plain ``lss`` and ``accuracy_m`` holds 55-75 % of the
errors; the estimate is in the site's model status."""

from __future__ import annotations

import numpy as np
import pytest

from app.config import Settings
from app.evaluation.runner import _parse_test_line, build_site
from app.locating.engine import Engine, EngineSettings
from app.simulation import scenarios


def run(doc, lines, method, *, estimate=True, batch=64):
    # The simulated tags stand exactly at the default height: a known height, as lss assumes
    # (with the default's 0.3 m sigma uwb also solves z where the ranges see it better, 1.7 %
    # worse here at 10 cm noise, where no height is wrong; issue 10 (4)).
    settings = Settings(database_url="sqlite://", range_sigma_estimate=estimate, default_tag_height_sigma_m=0.0)
    _doc, model = build_site(doc, [], settings=settings, method=method)
    engine = Engine(lambda site_id: model, EngineSettings.from_settings(settings, method=method))
    reports = [_parse_test_line(i, line, model, settings) for i, line in enumerate(lines)]
    fixes = []
    for start in range(0, len(reports), batch):
        result = engine.locate(reports[start:start + batch])
        fixes += result.fixes
    truth = {(line["tag_id"], line["timestamp"]): line["truth"] for line in lines}
    errors = np.array([np.hypot(f.x_m - truth[(f.tag_id, f.timestamp)]["x_m"],
                                f.y_m - truth[(f.tag_id, f.timestamp)]["y_m"]) for f in fixes])
    claimed = np.array([f.accuracy_m for f in fixes])
    return errors, claimed, model


@pytest.fixture(scope="module", params=[0.10, 0.20])
def noisy(request):
    doc = scenarios.open_hall()
    lines = scenarios.test_lines(doc, rng=np.random.default_rng(31), n_points=250, wifi=False,
                                 channel=scenarios.noisy_ranging_channel(request.param))
    return request.param, doc, scenarios.without_diagnostics(lines)


def test_uwb_is_as_good_as_lss_and_accuracy_is_honest(noisy):
    sigma, doc, lines = noisy
    e_uwb, claimed, model = run(doc, lines, "uwb")
    e_lss, _, _ = run(doc, lines, "lss")
    assert len(e_uwb) == len(e_lss) == len(lines)
    # A floor's first block of reports (8) is screened with the configured 5 cm before any
    # residuals are in; from then on the estimate serves and uwb is as good as lss.
    warm = slice(8, None)
    assert e_uwb[warm].mean() <= 1.01 * e_lss[warm].mean()
    coverage = np.mean(e_uwb <= claimed)
    assert 0.55 <= coverage <= 0.75, coverage
    status = model.ranging_status()["f0"]
    assert status["source"] == "residuals" and status["sigma_m"] == pytest.approx(sigma, rel=0.1)


def test_the_fixed_default_was_what_went_wrong(noisy):
    """The same lines with the 5 cm setting and no estimate: the screen drops good ranges and
    the covariance claims too little (what the estimate fixes)."""
    sigma, doc, lines = noisy
    e_uwb, claimed, _ = run(doc, lines, "uwb", estimate=False)
    e_lss, _, _ = run(doc, lines, "lss", estimate=False)
    assert e_uwb.mean() > e_lss.mean()
    assert np.mean(e_uwb <= claimed) < 0.62


def test_a_located_survey_gives_the_first_estimate():
    doc = scenarios.open_hall()
    channel = scenarios.noisy_ranging_channel(0.15)
    train = scenarios.survey_lines(doc, density_per_m2=0.5, rng=np.random.default_rng(3), channel=channel,
                                   windows_per_rp=1,
                                   samples_per_range=scenarios.SEED001_SAMPLES_PER_RANGE)
    settings = Settings(database_url="sqlite://")
    _doc, model = build_site(doc, train, settings=settings, method="uwb")
    assert "range_residuals" in model.trained.info
    engine = Engine(lambda site_id: model, EngineSettings.from_settings(settings, method="uwb"))
    lines = scenarios.without_diagnostics(scenarios.test_lines(doc, rng=np.random.default_rng(4), n_points=4,
                                                               wifi=False, channel=channel))
    engine.locate([_parse_test_line(i, line, model, settings) for i, line in enumerate(lines)])
    status = model.ranging_status()["f0"]
    assert status["source"] == "survey" and status["sigma_m"] == pytest.approx(0.15, rel=0.15)
