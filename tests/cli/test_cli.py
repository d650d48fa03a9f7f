"""The `locus` command: deploy import/export, fingerprints, eval, dataset convert, demo."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import httpx
import pytest

from app.cli import main
from app.simulation.scenarios import write_scenario
from tests.conftest import free_port
from tests.factories import png_floorplan, square_room_deployment

CONTRACT_KEYS = {"n", "n_fixed", "mde_m", "rmse_m", "p50_m", "p75_m", "p95_m", "max_m", "floor_hit_rate",
                 "zone_hit_rate", "by_method"}


def test_deploy_import_export_round_trip(tmp_path, capsys):
    url = f"sqlite:///{tmp_path / 'cli.db'}"
    doc = square_room_deployment("cli-site")
    doc["floors"][0]["floorplan"]["image"] = "plan.png"
    (tmp_path / "plan.png").write_bytes(png_floorplan(30, 20))
    path = tmp_path / "d.json"
    path.write_text(json.dumps(doc))
    assert main(["deploy", "import", str(path), "--database-url", url]) == 0
    assert json.loads(capsys.readouterr().out)["changed"] is True
    assert main(["deploy", "import", str(path), "--database-url", url]) == 0
    assert json.loads(capsys.readouterr().out)["changed"] is False
    out = tmp_path / "out.json"
    assert main(["deploy", "export", "cli-site", "-o", str(out), "--database-url", url]) == 0
    exported = json.loads(out.read_text())
    assert exported["floors"][0]["floorplan"]["image"] == "plan.png"
    assert {a["id"] for a in exported["anchors"]} == {"A1", "A2", "A3", "A4"}


@pytest.mark.parametrize(("image", "words"), [
    ("../secret.png", "relative to the deployment file"),
    ("/etc/passwd", "relative to the deployment file"),
    ("link.png", "outside the deployment file's folder"),
    ("fake.png", "not a valid image/png image"),
    ("drawing.svg", "not a PNG, JPEG or WebP"),
])
def test_deploy_import_reads_only_images_beside_the_file(tmp_path, capsys, image, words):
    """`floorplan.image` may name only a PNG, JPEG or WebP in the deployment file's folder: a
    path out of it (``..``, absolute, a symbolic link) would let a file serve any file."""
    folder = tmp_path / "deploy"
    folder.mkdir()
    (tmp_path / "secret.png").write_bytes(png_floorplan(8, 8))
    (folder / "link.png").symlink_to(tmp_path / "secret.png")
    (folder / "fake.png").write_bytes(b"\x89PNG\r\n\x1a\nfake")
    (folder / "drawing.svg").write_text("<svg xmlns='http://www.w3.org/2000/svg'><script>alert(1)</script></svg>")
    doc = square_room_deployment("cli-img")
    doc["floors"][0]["floorplan"]["image"] = image
    path = folder / "d.json"
    path.write_text(json.dumps(doc))
    url = f"sqlite:///{tmp_path / 'img.db'}"
    assert main(["deploy", "import", str(path), "--database-url", url]) == 2
    err = capsys.readouterr().err
    assert "floors[0].floorplan.image" in err and words in err
    assert main(["deploy", "export", "cli-img", "--database-url", url]) == 2  # nothing was stored


def test_deploy_import_names_the_problem(tmp_path, capsys):
    doc = square_room_deployment("cli-bad")
    doc["zones"][0]["los_set"] = ["A1", "nope", "A2"]
    path = tmp_path / "d.json"
    path.write_text(json.dumps(doc))
    assert main(["deploy", "import", str(path), "--database-url", f"sqlite:///{tmp_path / 'x.db'}"]) == 2
    assert "zones[0].los_set[1]" in capsys.readouterr().err


@pytest.fixture(scope="module")
def hall(tmp_path_factory):
    out = tmp_path_factory.mktemp("hall")
    write_scenario("los_hall", out, seed=3, n_per_rp=3)
    return out


def test_eval_json_follows_the_contract(hall, capsys):
    args = ["eval", "--deployment", str(hall / "deployment.json"), "--train", str(hall / "train.jsonl"),
            "--test", str(hall / "test.jsonl")]
    assert main([*args, "--method", "uwb", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert CONTRACT_KEYS <= set(summary)
    assert summary["n"] > 0 and summary["n_fixed"] == summary["n"]
    assert summary["mde_m"] < 0.15  # LOS hall, 8 anchors, DW1000-like noise
    assert set(summary["by_method"]) <= {"uwb", "uwb_nlos"}
    assert main([*args, "--method", "wifi", "--json"]) == 0
    wifi = json.loads(capsys.readouterr().out)
    assert set(wifi["by_method"]) == {"wifi"} and wifi["mde_m"] > summary["mde_m"]


def test_eval_nlos_classifier_flag_uses_seed001s_window_svms(hall, capsys):
    """The hall's scenario files carry seed 001's survey windows and test windows."""
    args = ["eval", "--deployment", str(hall / "deployment.json"), "--train", str(hall / "train.jsonl"),
            "--test", str(hall / "test.jsonl"), "--method", "filtered_lss", "--json"]
    assert main([*args, "--nlos-classifier", "rule"]) == 0
    rule = json.loads(capsys.readouterr().out)
    assert main([*args, "--nlos-classifier", "window_svm"]) == 0
    svm = json.loads(capsys.readouterr().out)
    assert svm["n_fixed"] == rule["n_fixed"] > 0 and svm["mde_m"] != rule["mde_m"]
    assert svm["mde_m"] < 0.2  # LOS hall: the SVMs keep Filtered_LSS near the rule's accuracy
    with pytest.raises(SystemExit):
        main([*args, "--nlos-classifier", "magic"])


def test_eval_table_and_report(hall, tmp_path, capsys):
    report = tmp_path / "report"
    args = ["eval", "--deployment", str(hall / "deployment.json"), "--train", str(hall / "train.jsonl"),
            "--test", str(hall / "test.jsonl"), "--report", str(report)]
    assert main(args) == 0
    table = capsys.readouterr().out
    assert "mean error" in table and "per point (seed 001)" in table
    assert (report / "error_cdf.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = (report / "fixes.csv").read_text().splitlines()
    assert rows[0].startswith("i,tag_id") and len(rows) > 10
    assert (report / "per_point.csv").exists()


def test_eval_refuses_unknown_method_and_bad_lines(hall, tmp_path, capsys):
    assert main(["eval", "--deployment", str(hall / "deployment.json"), "--test", str(hall / "test.jsonl"),
                 "--method", "magic"]) == 2
    assert "unknown --method" in capsys.readouterr().err
    bad = tmp_path / "bad.jsonl"
    bad.write_text(json.dumps({"kind": "uwb", "tag_id": "t", "ranges": [{"anchor_id": "nope", "distance_m": 1.0}]}) + "\n")
    assert main(["eval", "--deployment", str(hall / "deployment.json"), "--test", str(bad)]) == 2
    assert "unknown anchor" in capsys.readouterr().err


def test_fingerprints_import(tmp_path, capsys, hall):
    url = f"sqlite:///{tmp_path / 'fp.db'}"
    assert main(["deploy", "import", str(hall / "deployment.json"), "--database-url", url]) == 0
    capsys.readouterr()
    site = json.loads((hall / "deployment.json").read_text())["site"]["id"]
    assert main(["fingerprints", "import", str(hall / "train.jsonl"), "--site", site, "--database-url", url]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["wifi_fingerprints"] > 0


def test_dataset_convert_unknown_name(tmp_path, capsys):
    assert main(["dataset", "convert", "nope", str(tmp_path), str(tmp_path / "out")]) == 2
    assert "nope" in capsys.readouterr().err


def test_demo_serves_moving_tags(tmp_path):
    """The Quick start's first command, end to end: server, seeded flat, simulated tags."""
    port = free_port()
    process = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "demo", "--port", str(port), "--duration-s", "20",
         "--database-url", f"sqlite:///{tmp_path / 'demo.db'}"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 40
        tags = {}
        while time.monotonic() < deadline and len(tags) < 3:
            time.sleep(0.5)
            try:
                latest = httpx.get(f"{base}/api/v1/sites/demo/positions/latest", timeout=2).json()
            except (httpx.HTTPError, ValueError):
                continue
            tags = {p["tag_id"]: p for p in latest.get("positions", [])}
        assert len(tags) == 3, tags
        # UWB fixes them (fused with WiFi where fewer than 3 ranges are LOS).
        assert all(p["method"] in {"uwb", "uwb_nlos", "uwb_vdm", "fused"} for p in tags.values()), tags
        assert httpx.get(f"{base}/", timeout=2).status_code == 200
        first = {t: (p["x_m"], p["y_m"]) for t, p in tags.items()}
        time.sleep(2.0)
        later = httpx.get(f"{base}/api/v1/sites/demo/positions/latest", timeout=2).json()["positions"]
        assert any((p["x_m"], p["y_m"]) != first[p["tag_id"]] for p in later)  # they walk
    finally:
        process.terminate()
        output, _ = process.communicate(timeout=20)
    assert f"open {base}/" in output


def run_locus(*argv: str, env: dict | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
    import os

    return subprocess.run([sys.executable, "-m", "app.cli", *argv], capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, **(env or {})})


def test_failures_are_one_clear_line_and_a_non_zero_exit(tmp_path):
    from tests.conftest import POSTGRES_URL, postgres_reachable

    cases = [
        (["deploy", "import", str(tmp_path / "nope.json"), "--database-url", f"sqlite:///{tmp_path / 'a.db'}"],
         "nope.json: no such file"),
        (["deploy", "export", "x", "--database-url", "mongodb://localhost/x"], "is not a database URL"),
        (["auth", "list", "--database-url", "postgresql+psycopg://postgres@127.0.0.1:1/none"], "cannot use the database"),
    ]
    if postgres_reachable():
        missing = POSTGRES_URL.rsplit("/", 1)[0] + "/locus_no_such_database"
        cases.append((["serve", "--port", "1", "--database-url", missing], 'database "locus_no_such_database" does not'))
    for argv, words in cases:
        run = run_locus(*argv)
        assert run.returncode == 2, (argv, run.stdout, run.stderr)
        lines = [line for line in run.stderr.splitlines() if line.strip()]
        assert len(lines) == 1 and words in lines[0], (argv, run.stderr)
        assert "Traceback" not in run.stderr
    debug = run_locus("--debug", "deploy", "import", str(tmp_path / "nope.json"))
    assert debug.returncode != 0 and "Traceback" in debug.stderr


def test_database_urls_as_people_paste_them(tmp_path):
    """A plain file path is SQLite; postgres:// and postgresql:// are PostgreSQL (psycopg 3)."""
    from tests.conftest import POSTGRES_URL, postgres_reachable

    urls = [str(tmp_path / "plain.db")]
    if postgres_reachable():
        urls.append(POSTGRES_URL.replace("postgresql+psycopg://", "postgres://"))
    for url in urls:
        run = run_locus("auth", "list", "--json", "--database-url", url)
        assert run.returncode == 0, run.stderr
        assert "alembic" not in run.stderr.lower()  # migrations are quiet unless --debug
    assert (tmp_path / "plain.db").exists()


def test_simulate_exits_non_zero_when_posts_fail(tmp_path, live_server):
    doc = square_room_deployment("sim-refused")
    path = tmp_path / "d.json"
    path.write_text(json.dumps(doc))
    run = run_locus("simulate", "--deployment", str(path), "--url", live_server.base_url, "--duration-s", "1",
                    "--key", "locus_wrong")
    assert run.returncode == 1 and "posts failed" in run.stderr and "401" in run.stderr
    key = live_server.key("admin")
    run = run_locus("simulate", "--deployment", str(path), "--url", live_server.base_url, "--duration-s", "1",
                    "--put-deployment", env={"LOCUS_API_KEY": key})
    assert run.returncode == 0, run.stderr
    assert json.loads(run.stdout.strip().splitlines()[-1])["posts_failed"] == 0
