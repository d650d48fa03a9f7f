"""The tag's height through the engine (issue 10 item 4): a tag that gives no height is solved
in 3D where the anchors observe z, its fixes state z and its sigma, a given height is used as
known, and a tag's 3D heights stand in for the default while the anchors cannot see z."""

from __future__ import annotations

import numpy as np
import pytest

from app.config import Settings
from app.evaluation.runner import _parse_test_line, build_site
from app.locating.engine import Engine, EngineSettings
from app.simulation import scenarios
from app.simulation.channel import UwbChannel


def engine_for(doc, method="uwb", **settings):
    s = Settings(database_url="sqlite://", **settings)
    _doc, model = build_site(doc, [], settings=s, method=method)
    return Engine(lambda site_id: model, EngineSettings.from_settings(s, method=method)), model, s


def locate(doc, lines, *, method="uwb", batch=64, **settings):
    engine, model, s = engine_for(doc, method, **settings)
    reports = [_parse_test_line(i, line, model, s) for i, line in enumerate(lines)]
    fixes = []
    for start in range(0, len(reports), batch):
        fixes += engine.locate(reports[start:start + batch]).fixes
    truth = {(line["tag_id"], line["timestamp"]): line["truth"] for line in lines}
    t = [truth[(f.tag_id, f.timestamp)] for f in fixes]
    e = np.array([np.hypot(f.x_m - g["x_m"], f.y_m - g["y_m"]) for f, g in zip(fixes, t)])
    ez = np.array([f.z_m - g["z_m"] for f, g in zip(fixes, t)])
    return fixes, e, ez


@pytest.fixture(scope="module")
def one_height():
    doc = scenarios.height_hall(anchor_z_m=2.8)
    return doc, scenarios.flying_lines(doc, rng=np.random.default_rng(61), n_points=200)


def test_a_flying_tag_under_anchors_at_one_height_is_located_in_3d(one_height):
    doc, lines = one_height
    fixes, e, ez = locate(doc, lines)
    assert len(fixes) == len(lines)
    _, e_old, ez_old = locate(doc, lines, default_tag_height_sigma_m=0.0)  # the default height as known
    _, e_llse, _ = locate(doc, lines, method="llse")
    assert e.mean() < 0.5 * e_old.mean()
    assert e.mean() <= 1.05 * e_llse.mean()
    assert np.sqrt(np.mean(ez**2)) < 0.1 < np.sqrt(np.mean(ez_old**2))
    z_sigma = np.array([f.quality.get("z_sigma_m", np.nan) for f in fixes])
    assert np.isfinite(z_sigma).all() and 0.5 <= np.mean(np.abs(ez) <= z_sigma) <= 0.9
    claimed = np.array([f.accuracy_m for f in fixes])
    assert 0.55 <= np.mean(e <= claimed) <= 0.9


def test_a_reported_height_is_used_as_known(one_height):
    doc, lines = one_height
    given = [{**line, "height_m": line["truth"]["z_m"]} for line in lines]
    fixes, e, ez = locate(doc, given)
    assert np.abs(ez).max() < 1e-3  # z is the reported height
    assert all(f.quality.get("z_sigma_m", 0.0) == 0.0 for f in fixes)
    _, e_3d, _ = locate(doc, lines)
    assert e.mean() <= e_3d.mean()


def test_a_tags_3d_heights_stand_in_for_the_default():
    """A drone at 0.3 m: while all 8 anchors range it, its fixes are 3D; then only 3 range it
    (no z from them), and its 2D fixes take its tracked height instead of the 1.0 m default."""
    doc = scenarios.height_hall(anchor_z_m=2.8)
    anchors = np.array([[a["x_m"], a["y_m"], a["z_m"]] for a in doc["anchors"]])
    rng = np.random.default_rng(7)
    channel = UwbChannel(los_sigma_m=0.02, dropout_prob=0.0)
    site = doc["site"]["id"]

    def line(t, xy, keep):
        truth = np.array([[*xy, 0.3]])
        obs = channel.simulate(truth, anchors, rng=rng)
        ranges = [{"anchor_id": a["id"], "distance_m": round(float(obs.ranges_m[0, j]), 4)}
                  for j, a in enumerate(doc["anchors"]) if j in keep]
        return {"kind": "uwb", "tag_id": "drone", "site_id": site, "timestamp": 1765704000.0 + t,
                "ranges": ranges, "truth": {"x_m": xy[0], "y_m": xy[1], "z_m": 0.3, "floor": "f0"}}

    seen = [line(0.2 * k, (3.0 + 0.05 * k, 4.0), range(8)) for k in range(10)]
    short = [line(2.0 + 0.2 * k, (3.5 + 0.05 * k, 4.0), (0, 1, 7)) for k in range(5)]
    fixes, e, ez = locate(doc, seen + short, batch=1)
    assert np.abs(ez[:10]).max() < 0.15  # the 3D fixes see the 0.3 m
    assert np.abs(ez[10:]).max() < 0.15  # ... and the 2D ones use it
    _, e_default, ez_default = locate(doc, short, batch=1)  # the same short reports, no history
    assert np.abs(ez_default).min() > 0.6 and e[10:].mean() < 0.5 * e_default.mean()
