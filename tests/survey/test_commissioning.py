"""Issue 12's "done means", end to end over REST and the CLI: the flat from anchors typed
roughly to placed anchors (self-calibration), a survey uploaded in two parts, a model version
for each, the survey measured, and ``locus eval`` on the exported survey improving as it grows."""

from __future__ import annotations

import json

import numpy as np

from app.simulation import scenarios
from tests.calibration.factories import PINS, flat_site, range_lines, rough
from tests.conftest import wait_models_ready


def _eval(capsys, tmp_path, name: str, doc: dict, train_text: str, test: list[dict]) -> dict:
    from app.cli import main

    (tmp_path / f"{name}-deployment.json").write_text(json.dumps(doc))
    (tmp_path / f"{name}-train.jsonl").write_text(train_text)
    (tmp_path / f"{name}-test.jsonl").write_text("\n".join(json.dumps(line) for line in test))
    assert main(["eval", "--deployment", str(tmp_path / f"{name}-deployment.json"), "--train",
                 str(tmp_path / f"{name}-train.jsonl"), "--test", str(tmp_path / f"{name}-test.jsonl"),
                 "--method", "faul", "--json"]) == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_a_site_from_rough_anchors_to_a_surveyed_versioned_measured_site(client, site_id, live_server, tmp_path,
                                                                       capsys):
    truth = flat_site(site_id)
    # 1. Anchors typed ~0.5 m off; their ranges to each other place them.
    assert client.put(f"/api/v1/sites/{site_id}/deployment", json=rough(truth)).status_code == 200
    assert client.post(f"/api/v1/sites/{site_id}/anchor-ranges", json={"ranges": range_lines(truth)}).status_code == 202
    proposal = client.post(f"/api/v1/sites/{site_id}/anchors/calibrate", json={"pinned": PINS}).json()
    assert client.post(f"/api/v1/sites/{site_id}/anchors/calibrate/apply", json=proposal).status_code == 200
    placed = client.get(f"/api/v1/sites/{site_id}/deployment").json()
    true_xy = {a["id"]: (a["x_m"], a["y_m"]) for a in truth["anchors"]}
    worst_m = max(np.hypot(a["x_m"] - true_xy[a["id"]][0], a["y_m"] - true_xy[a["id"]][1]) for a in placed["anchors"])
    assert worst_m < 0.1

    # 2. The zone survey in two parts (2 and then 30 fingerprints per m2), a model version each.
    rng = np.random.default_rng(7)
    thin = scenarios.survey_lines(truth, density_per_m2=2.0, rng=rng, scans_per_rp=1)
    dense = [line for line in scenarios.survey_lines(truth, density_per_m2=28.0, rng=rng, scans_per_rp=1)
             if line["kind"] == "uwb_fingerprint"]
    test = [{**line, "site_id": site_id} for line in scenarios.test_lines(truth, rng=rng, n_points=150, wifi=False)]
    errors, versions = [], []
    for part in (thin, dense):
        body = "\n".join(json.dumps(line) for line in part)
        assert client.post(f"/api/v1/sites/{site_id}/fingerprints", content=body,
                           headers={"content-type": "application/x-ndjson"}).status_code == 200
        versions.append(wait_models_ready(client, site_id)["model_version"])
        # 3. What the server holds, exported, replayed by locus eval on the placed anchors.
        exported = client.get(f"/api/v1/sites/{site_id}/fingerprints/export", params={"format": "jsonl"}).text
        deployment = client.get(f"/api/v1/sites/{site_id}/deployment").json()
        errors.append(_eval(capsys, tmp_path, f"part{len(errors)}", deployment, exported, test))
    assert versions[1] > versions[0]
    listed = {v["number"]: v for v in client.get(f"/api/v1/sites/{site_id}/models/versions").json()}
    assert listed[versions[1]]["survey_lines"]["uwb"] > listed[versions[0]]["survey_lines"]["uwb"]
    # locus eval improves as the survey grows.
    assert errors[1]["mde_m"] < errors[0]["mde_m"], errors
    # 4. The survey measured: no zone below seed 000's density is left unflagged.
    figures = client.get(f"/api/v1/sites/{site_id}/efficacy", timeout=300).json()
    for zone in figures["zone_density"]:
        if zone["density_per_m2"] is not None and zone["density_per_m2"] < 50:
            assert zone["warning"], zone
