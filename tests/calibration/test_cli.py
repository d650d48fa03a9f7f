"""`locus anchors calibrate` (offline) and `locus anchors simulate-ranges`: the proposal the
server would give, and one clear line with exit status 2 for bad input."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest

from app.calibration.service import anchors_basis
from app.cli import main
from app.deployment.schemas import DeploymentDocument
from app.simulation.scenarios import demo_deployment
from tests.calibration.factories import PINS, flat_site, positions, range_lines, rough


@pytest.fixture
def files(tmp_path):
    truth = flat_site("cli-cal")
    deployment = tmp_path / "d.json"
    deployment.write_text(json.dumps(rough(truth)))
    ranges = tmp_path / "ranges.jsonl"
    ranges.write_text("".join(json.dumps(line) + "\n" for line in range_lines(truth)))
    return truth, deployment, ranges


def run(*args):
    return main(["anchors", *map(str, args)])


def test_calibrate_prints_the_proposal(files, capsys, tmp_path):
    truth, deployment, ranges = files
    out = tmp_path / "calibrated.json"
    assert run("calibrate", "--deployment", deployment, "--ranges", ranges, "--pin", ",".join(PINS), "--json",
               "--write-deployment", out) == 0
    p = json.loads(capsys.readouterr().out)
    assert {"anchors", "links_rejected", "rmse_m"} <= set(p)
    want = positions(truth)
    assert all(math.dist((a["x_m"], a["y_m"], a["z_m"]), want[a["id"]]) < 0.05 for a in p["anchors"])
    # The basis is the server's for the same deployment, so the proposal can be applied there.
    assert p["basis"] == anchors_basis(DeploymentDocument.model_validate_json(deployment.read_bytes()))
    written = positions(json.loads(out.read_text()))
    assert all(written[a["id"]] == (a["x_m"], a["y_m"], a["z_m"]) for a in p["anchors"])


def test_calibrate_table(files, capsys):
    _, deployment, ranges = files
    assert run("calibrate", "--deployment", deployment, "--ranges", ranges, "--pin", "P4,P6:yz,P2:side") == 0
    out = capsys.readouterr().out
    assert "16 anchors placed" in out and "P2" in out and "pinned" in out


@pytest.mark.parametrize(
    ("change", "words"),
    [
        ({"pin": "P4"}, "pinned: too few pins"),
        ({"pin": "P1,ZZ,P6"}, "pinned[1]: unknown anchor 'ZZ'"),
        ({"pin": "P1,P4:north,P6"}, "pinned[1].fix"),
        ({"ranges_line": '{"from": "P1", "to": "P9", "distance_m": 3.0}'}, "ranges.jsonl:3: to: unknown anchor 'P9'"),
        ({"ranges_line": '{"from": "P1", "to": "P2", "distance_m": -3.0}'}, "ranges.jsonl:3: distance_m"),
        ({"ranges_line": "{not json"}, "ranges.jsonl:3: not JSON"),
        ({"deployment": "missing.json"}, "missing.json: No such file"),
        ({"deployment_text": '{"site": {"id": "x"}, "colour": 1}'}, "d.json: colour: unknown field"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(files, capsys, change, words):
    _, deployment, ranges = files
    if "ranges_line" in change:
        lines = ranges.read_text().splitlines()
        lines.insert(2, change["ranges_line"])
        ranges.write_text("\n".join(lines) + "\n")
    if "deployment_text" in change:
        deployment.write_text(change["deployment_text"])
    path = deployment.parent / change["deployment"] if "deployment" in change else deployment
    assert run("calibrate", "--deployment", path, "--ranges", ranges, "--pin", change.get("pin", "P1,P4,P6")) == 2
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert err.startswith("locus anchors calibrate: ") and words in err, err
    assert "\n" not in err and "Traceback" not in err and captured.out == ""


def test_simulate_ranges_for_the_demo_flat_then_calibrate(tmp_path, capsys):
    """The README's try-it: ranges for the demo flat, its anchors typed 0.5 m off, calibrated
    back from three pins (the flat's walls make most links NLOS)."""
    ranges, rough_doc = tmp_path / "demo-ranges.jsonl", tmp_path / "demo-rough.json"
    assert run("simulate-ranges", "--out", ranges, "--write-deployment", rough_doc, "--keep", "P1,P4,P6",
               "--seed", 3) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["samples"] > 2000 and summary["pairs"] == 119
    assert all(set(json.loads(line)) == {"from", "to", "distance_m", "timestamp", "rx_power_dbm", "fp_power_dbm"}
               for line in ranges.read_text().splitlines()[:5])
    assert run("calibrate", "--deployment", rough_doc, "--ranges", ranges, "--pin", "P1,P4,P6", "--json") == 0
    p = json.loads(capsys.readouterr().out)
    truth = positions(demo_deployment())
    for a in p["anchors"]:
        err = math.dist((a["x_m"], a["y_m"]), truth[a["id"]][:2])
        assert err < 0.3 and err <= 3 * a["sigma_xy_m"] + 1e-9, a
    assert len(p["links_rejected"]) > 30  # the walls


def test_simulate_ranges_refuses_a_floor_without_anchors(tmp_path, capsys):
    assert run("simulate-ranges", "--out", tmp_path / "r.jsonl", "--floor", "f9") == 2
    assert "floor 'f9' has 0 anchors" in capsys.readouterr().err


def test_the_locus_command_runs_it(files):
    """Through the installed entry point: no traceback, exit status 2, one line."""
    _, deployment, ranges = files
    r = subprocess.run([sys.executable, "-m", "app.cli", "anchors", "calibrate", "--deployment", str(deployment),
                        "--ranges", str(ranges), "--pin", "P1"], capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "too few pins" in r.stderr


def test_simulate_ranges_posts_to_a_server(live_server, client, site_id, tmp_path, capsys):
    truth = flat_site(site_id)
    assert client.put(f"/api/v1/sites/{site_id}/deployment", json=truth).status_code == 200
    deployment = tmp_path / "d.json"
    deployment.write_text(json.dumps(truth))
    key = ["--key", live_server.key("ingest", site_id=site_id)] if live_server.admin_key else []
    assert run("simulate-ranges", "--deployment", deployment, "--out", tmp_path / "r.jsonl", "--rounds", 3,
               "--url", live_server.base_url, *key) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["posted"] == summary["samples"] > 300
    assert client.get(f"/api/v1/sites/{site_id}/anchor-ranges").json()["samples"] == summary["samples"]
    r = client.post(f"/api/v1/sites/{site_id}/anchors/calibrate", json={"pinned": PINS})
    assert r.status_code == 200 and len(r.json()["anchors"]) == 16
