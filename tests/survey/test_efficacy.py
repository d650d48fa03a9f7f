"""Survey efficacy (issue 12 item 4): hold-out accuracy, seed 001 eq. 1 per reference point,
seed 000 Fig. 7 zone identification against density, density per zone with its warning."""

from __future__ import annotations

import numpy as np
import pytest

from app.config import Settings
from app.simulation import scenarios
from app.survey.efficacy import FAUL_DENSITY_PER_M2, holdout_split, site_efficacy
from app.survey.efficacy_plots import PLOTS, plot


def _rows(lines: list[dict], doc: dict | None = None) -> tuple[list[dict], list[dict]]:
    """Survey lines as the database gives them back (a ranges-form line also as its distance
    vector, element i = the anchor with index i, as the import stores it)."""
    index = {a["id"]: a["index"] for a in (doc or scenarios.five_room_flat())["anchors"]}

    def vector(line: dict) -> list[float]:
        if line.get("distances_m") is not None:
            return line["distances_m"]
        out = [0.0] * (max(index.values()) + 1)
        for r in line["ranges"]:
            out[index[r["anchor_id"]]] = r["distance_m"]
        return out

    wifi = [{"floor": l["floor"], "x_m": l["x_m"], "y_m": l["y_m"], "rp_id": l.get("rp_id"), "rss": l["rss"]}
            for l in lines if l["kind"] == "wifi_fingerprint"]
    uwb = [{"zone": l.get("zone"), "distances_m": vector(l), "x_m": l.get("x_m"), "y_m": l.get("y_m"),
            "ranges": l.get("ranges")} for l in lines if l["kind"] == "uwb_fingerprint"]
    return wifi, uwb


@pytest.fixture(scope="module")
def flat():
    doc = scenarios.five_room_flat()
    lines = scenarios.survey_lines(doc, density_per_m2=80.0, rng=np.random.default_rng(0), scans_per_rp=4)
    wifi, uwb = _rows(lines)
    return doc, wifi, uwb, site_efficacy(doc, wifi, uwb, settings=Settings(database_url="sqlite://"))


def test_a_held_out_position_is_never_trained_on():
    keys = [f"p{i // 3}" for i in range(90)]  # 30 positions, 3 scans each
    held = holdout_split(keys, seed=4)
    held_keys = {k for k, h in zip(keys, held) if h}
    assert len(held_keys) == 6  # a fifth of the positions
    assert not held_keys & {k for k, h in zip(keys, held) if not h}


def test_the_flat_survey_is_measured_as_seed_000_and_001_describe(flat):
    doc, wifi, uwb, figures = flat
    holdout = figures["wifi_holdout"]
    assert holdout["scans_held_out"] == 4 * holdout["positions_held_out"]  # whole positions, 4 scans each
    assert 0 < holdout["positions_held_out"] < holdout["positions"]
    assert holdout["n_fixed"] == holdout["scans_held_out"] and 0 < holdout["mean_error_m"] < 5.0
    # eq. 1 per surveyed point, every point of the radio map, out-of-fold (never all 1.0).
    points = figures["rp_accuracy"]["points"]
    assert len(points) == len({r["rp_id"] or (r["x_m"], r["y_m"]) for r in wifi})
    known = [p["accuracy"] for p in points if p["accuracy"] is not None]
    assert all(0.0 <= a <= 1.0 for a in known) and 0.2 < np.mean(known) < 1.0
    # Zone identification improves with the zone database's density (seed 000 Fig. 7) ...
    curve = figures["zone_identification"]
    assert [c["density_per_m2"] for c in curve] == [1.0, 2.0, 5.0, 10.0, 20.0, 50.0]  # 80/m2 surveyed, 4/5 pooled: 64
    assert curve[-1]["accuracy"] >= 0.9 and curve[-1]["accuracy"] > curve[0]["accuracy"]
    # ... and the density per zone is what was surveyed, with no FAUL warning at 80/m2.
    zones = {z["zone"]: z for z in figures["zone_density"]}
    surveyed = {z["id"] for z in doc["zones"] if z.get("los_set")}
    for zone_id in surveyed:
        assert zones[zone_id]["density_per_m2"] == pytest.approx(80.0, rel=0.1)
        assert zones[zone_id]["warning"] is None


def test_a_thin_survey_is_warned_about_per_zone():
    doc = scenarios.five_room_flat()
    wifi, uwb = _rows(scenarios.survey_lines(doc, density_per_m2=8.0, rng=np.random.default_rng(1), scans_per_rp=2))
    figures = site_efficacy(doc, wifi, uwb, settings=Settings(database_url="sqlite://"))
    thin = [z for z in figures["zone_density"] if z["warning"] and "below" in z["warning"]]
    assert {z["zone"] for z in thin} == {z["id"] for z in doc["zones"] if z.get("los_set")}
    assert all(z["density_per_m2"] < FAUL_DENSITY_PER_M2 for z in thin)
    assert len([w for w in figures["warnings"] if "below" in w]) == len(thin)
    # The curve stops where the survey cannot supply the density.
    assert max(c["density_per_m2"] for c in figures["zone_identification"]) <= 10.0


def test_every_plot_is_a_png(flat, tmp_path):
    for name in PLOTS:
        png = plot(flat[3], name)
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5_000, name
        (tmp_path / f"{name}.png").write_bytes(png)
    with pytest.raises(ValueError, match="plot among"):
        plot(flat[3], "pie")


def _surveyed_flat(client, site_id: str, *, density_per_m2: float, seed: int, scans_per_rp: int) -> list[dict]:
    """The flat deployed as ``site_id`` and its simulated survey uploaded; the survey lines."""
    doc = scenarios.five_room_flat()
    doc["site"]["id"] = site_id
    doc["tags"] = []  # tag ids are global: another test's site holds the scenario's
    lines = scenarios.survey_lines(doc, density_per_m2=density_per_m2, rng=np.random.default_rng(seed),
                                   scans_per_rp=scans_per_rp)
    assert client.put(f"/api/v1/sites/{site_id}/deployment", json=doc).status_code == 200
    body = "\n".join(__import__("json").dumps(line) for line in lines)
    assert client.post(f"/api/v1/sites/{site_id}/fingerprints", content=body,
                       headers={"content-type": "application/x-ndjson"}).status_code == 200
    return lines


def test_efficacy_over_rest(client, site_id):
    lines = _surveyed_flat(client, site_id, density_per_m2=20.0, seed=2, scans_per_rp=3)
    figures = client.get(f"/api/v1/sites/{site_id}/efficacy", timeout=120).json()
    assert figures["survey_lines"]["uwb"] == sum(1 for l in lines if l["kind"] == "uwb_fingerprint")
    assert figures["wifi_holdout"]["mean_error_m"] > 0 and figures["warnings"]
    png = client.get(f"/api/v1/sites/{site_id}/efficacy/zone_density.png", timeout=120)
    assert png.status_code == 200 and png.headers["content-type"] == "image/png" and png.content[:4] == b"\x89PNG"
    assert client.get(f"/api/v1/sites/{site_id}/efficacy/pie.png").status_code == 422
    assert client.get("/api/v1/sites/no-such-site/efficacy").status_code == 404


def test_locus_survey_efficacy_prints_the_figures_and_writes_the_plots(client, site_id, live_server, tmp_path, capsys):
    from app.cli import main

    _surveyed_flat(client, site_id, density_per_m2=10.0, seed=5, scans_per_rp=2)
    key = ["--key", live_server.admin_key] if live_server.admin_key else []
    assert main(["survey", "efficacy", site_id, "--url", live_server.base_url, "--plots", str(tmp_path), *key]) == 0
    out = capsys.readouterr().out
    assert "WiFi hold-out" in out and "zone identification by density" in out and "warning: zone Z1" in out
    assert sorted(p.name for p in tmp_path.glob("*.png")) == sorted(f"{site_id}-{name}.png" for name in PLOTS)
    assert main(["survey", "efficacy", "no-such-site", "--url", live_server.base_url, *key]) == 2


def test_one_scan_per_point_leaves_eq_1_unmeasured_and_says_so():
    doc = scenarios.five_room_flat()
    wifi, uwb = _rows(scenarios.survey_lines(doc, density_per_m2=5.0, rng=np.random.default_rng(3), scans_per_rp=1))
    figures = site_efficacy(doc, wifi, uwb, settings=Settings(database_url="sqlite://"))
    assert figures["rp_accuracy"]["points"] and all(p["accuracy"] is None for p in figures["rp_accuracy"]["points"])
    assert figures["rp_accuracy"]["mean"] is None
    assert any("one WiFi scan per reference point" in w for w in figures["warnings"])


def test_every_method_is_scored_on_held_out_positions_of_its_own_kind():
    doc = scenarios.five_room_flat()
    lines = scenarios.survey_lines(doc, density_per_m2=2.0, rng=np.random.default_rng(4), scans_per_rp=2,
                                   windows_per_rp=1, samples_per_range=3)
    wifi, uwb = _rows(lines)
    assert sum(1 for r in uwb if r["ranges"] and r["x_m"] is not None) >= 20  # labelled UWB points
    figures = site_efficacy(doc, wifi, uwb, settings=Settings(database_url="sqlite://"))
    table = {(m["method"], m["tested_on"]): m for m in figures["methods"]}
    assert set(table) == {("wifi", "wifi"), ("lss", "uwb"), ("uwb", "uwb"), ("auto", "uwb")}
    for row in table.values():
        assert 0 < row["n_fixed"] <= row["n"] and row["mean_error_m"] is not None
    # Ranging beats fingerprinting in the flat, and the held-out WiFi figure is the hold-out's.
    assert table[("uwb", "uwb")]["mean_error_m"] < table[("wifi", "wifi")]["mean_error_m"]
    assert table[("wifi", "wifi")]["n"] == figures["wifi_holdout"]["scans_held_out"]
