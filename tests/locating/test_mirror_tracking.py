"""Mirror geometry through the engine (issue 10 item 3): anchors nearly on one line in plan;
single fixes land on the mirror side now and then, flagged, with an accuracy_m that covers
the other branch; under ``auto`` the track keeps the branch it agrees with."""

from __future__ import annotations

import numpy as np

from app.locating.engine import Engine, EngineSettings
from app.locating.reports import RangeReading, UwbReport
from app.locating.site_model import SiteModel
from app.simulation import scenarios
from app.simulation.channel import UwbChannel


def walk_along_the_line(doc, *, y_m: float, seed: int, sigma_m: float = 0.1):
    """A tag walking at 1 m/s parallel to the anchors' line, a ranging round every 0.2 s,
    ``sigma_m`` of LOS ranging noise."""
    anchors = [a for a in doc["anchors"]]
    xyz = np.array([[a["x_m"], a["y_m"], a["z_m"]] for a in anchors])
    t = np.arange(0.0, 24.0, 0.2)
    truth = np.column_stack([3.0 + t, np.full(t.size, y_m), np.ones(t.size)])
    obs = UwbChannel(los_sigma_m=sigma_m, dropout_prob=0.0).simulate(truth, xyz, rng=np.random.default_rng(seed))
    reports = [UwbReport(doc["site"]["id"], "t1", 1000.0 + float(ti),
                         tuple(RangeReading(a["id"], float(obs.ranges_m[k, j])) for j, a in enumerate(anchors)))
               for k, ti in enumerate(t)]
    return reports, truth


def run(doc, reports, method):
    model = SiteModel.from_deployment(doc)
    engine = Engine(lambda site_id: model, EngineSettings(method=method))
    result = engine.locate(reports)
    assert len(result.fixes) == len(reports)
    return result.fixes


def test_the_track_keeps_the_branch_that_agrees_with_it():
    doc = scenarios.collinear_anchors()
    wrong_single, wrong_tracked, chose_other = 0, 0, 0
    covered, far, flagged = 0, 0, 0
    for seed, y in ((1, 5.2), (2, 2.8), (3, 5.5), (4, 6.5)):
        reports, truth = walk_along_the_line(doc, y_m=y, seed=seed)
        single = run(doc, reports, "uwb")
        tracked = run(doc, reports, "auto")
        side = np.sign(truth[:, 1] - 4.0)
        ys = np.array([f.y_m for f in single])
        yt = np.array([f.y_m for f in tracked])
        wrong_single += int(np.sum(np.sign(ys - 4.0) != side))
        wrong_tracked += int(np.sum(np.sign(yt - 4.0) != side))
        chose_other += sum(f.quality.get("mirror_branch") == "other" for f in tracked)
        for f, (x, yy, _) in zip(single, truth):
            e = np.hypot(f.x_m - x, f.y_m - yy)
            if e > 1.0:
                far += 1
                covered += e <= f.accuracy_m
                flagged += f.quality["mirror_ambiguous"] is True
    assert wrong_single >= 10  # the case exists: single fixes on the mirror side
    assert far and covered >= 0.7 * far and flagged >= 0.8 * far
    assert chose_other > 0
    assert wrong_tracked <= 0.2 * wrong_single
