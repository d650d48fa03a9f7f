"""``locus survey`` against a running server and ``locus fingerprints import|export`` on the
database and over REST, including the real UJIIndoorLoc training set."""

from __future__ import annotations

import json
import threading
import time

import pytest

from app.cli import main
from tests.conftest import DATASETS_DIR
from tests.factories import ranges_for, square_room_deployment

UJI_ZIP = DATASETS_DIR / "ujiindoorloc" / "UJIIndoorLoc.zip"


@pytest.fixture
def site(client, site_id):
    doc = square_room_deployment(site_id)
    assert client.put(f"/api/v1/sites/{site_id}/deployment", json=doc).status_code == 200
    return doc


def test_a_survey_session_from_the_command_line(client, live_server, site, site_id, capsys):
    server = ["--url", live_server.base_url, "--key", live_server.admin_key]
    tag = f"{site_id}-cli"
    assert main(["survey", "start", site_id, "--kind", "zone", "--tag", tag, "--zone", "west", "--count", "6",
                 "--json", *server]) == 0
    session = json.loads(capsys.readouterr().out)
    assert (session["state"], session["count"], session["target_count"]) == ("active", 0, 6)

    def walk() -> None:
        for seq in range(8):
            report = {"tag_id": tag, "site_id": site_id, "timestamp": time.time(), "gateway_id": "gw", "seq": seq,
                      "ranges": ranges_for(site, 2.0, 5.0)}
            assert client.post("/api/v1/measurements/uwb", json=report).status_code == 202
            time.sleep(0.05)

    walker = threading.Thread(target=walk)
    walker.start()
    assert main(["survey", "status", site_id, str(session["id"]), "--watch", *server]) == 0
    walker.join()
    out, err = capsys.readouterr()
    assert f"session {session['id']}: zone survey of west by {tag}, stopped (count reached), 6/6 fingerprints" in out
    assert f"survey {session['id']}: 6/6 (100%" in err  # the progress bar
    read = ["--url", live_server.base_url, "--key", live_server.key("read")]
    assert main(["survey", "list", site_id, *read]) == 0
    assert "6/6 fingerprints" in capsys.readouterr().out
    assert main(["survey", "pause", site_id, str(session["id"]), *read]) == 2  # a read key only watches
    assert "403" in capsys.readouterr().err
    assert main(["survey", "stop", site_id, str(session["id"]), *server]) == 2  # already stopped
    assert "409" in capsys.readouterr().err


def test_survey_commands_name_what_is_wrong(live_server, site, site_id, capsys):
    server = ["--url", live_server.base_url, "--key", live_server.admin_key]
    assert main(["survey", "start", site_id, "--kind", "zone", "--tag", "t", "--zone", "north", *server]) == 2
    assert "north" in capsys.readouterr().err
    assert main(["survey", "status", site_id, "999", *server]) == 2
    assert "404" in capsys.readouterr().err
    assert main(["survey", "list", site_id, "--url", "http://127.0.0.1:9"]) == 2
    assert "127.0.0.1:9" in capsys.readouterr().err


def test_fingerprints_import_and_export_over_rest(live_server, site, site_id, tmp_path, capsys):
    path = tmp_path / "survey.csv"
    path.write_text("kind,floor,zone,x_m,y_m,rp_id,range_m:A1,range_m:A2,range_m:A3\n"
                    "uwb_fingerprint,,west,,,,3.0,4.0,5.0\n"
                    "uwb_fingerprint,,east,7.0,5.0,,6.0,4.0,3.0\n")
    admin = ["--url", live_server.base_url, "--key", live_server.admin_key]
    assert main(["fingerprints", "import", str(path), "--site", site_id, *admin]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["uwb_by_zone"] == {"west": 1, "east": 1}
    assert "upload survey.csv" in err
    exported = tmp_path / "back.jsonl"
    assert main(["fingerprints", "export", "--site", site_id, "-o", str(exported), "--url", live_server.base_url,
                 "--key", live_server.key("read")]) == 0
    assert [json.loads(line)["zone"] for line in exported.read_text().splitlines()] == ["west", "east"]


@pytest.mark.skipif(not UJI_ZIP.is_file(), reason=f"{UJI_ZIP} not present")
def test_the_ujiindoorloc_training_set_imports_from_its_zip(tmp_path, capsys):
    url = f"sqlite:///{tmp_path / 'uji.db'}"
    assert main(["dataset", "convert", "ujiindoorloc", str(UJI_ZIP), str(tmp_path / "uji")]) == 0
    assert main(["deploy", "import", str(tmp_path / "uji" / "deployment.json"), "--database-url", url]) == 0
    capsys.readouterr()
    assert main(["fingerprints", "import", str(UJI_ZIP), "--site", "ujiindoorloc", "--database-url", url]) == 0
    out, err = capsys.readouterr()
    summary = json.loads(out)
    assert (summary["added"], summary["skipped"]) == (19861, {"scans that heard no AP": 76})
    assert summary["wifi_by_floor"]["b2f3"] == 2709
    assert "import UJIIndoorLoc.zip: 19861/19861 (100%" in err
    exported = tmp_path / "uji.csv"
    assert main(["fingerprints", "export", "--site", "ujiindoorloc", "--format", "uji", "-o", str(exported),
                 "--database-url", url]) == 0
    original = {}
    for line in (tmp_path / "uji" / "train.jsonl").read_text().splitlines():
        row = json.loads(line)
        original.setdefault((row["rp_id"], row["x_m"], row["y_m"]), []).append(row["rss"])
    # The export is the data set's layout again: read back, it is the adapter's training set.
    from app.deployment.schemas import DeploymentDocument
    from app.survey import formats

    doc = DeploymentDocument.model_validate_json((tmp_path / "uji" / "deployment.json").read_bytes())
    back = formats.read_uji(exported.read_bytes(), doc)
    again = {}
    for row in back.lines:
        again.setdefault((row["rp_id"], row["x_m"], row["y_m"]), []).append(row["rss"])
    assert again == original
