"""A non-editable install works: the wheel carries the dashboard and the migrations.

The wheel is built from this checkout and installed (without dependencies, which the test's
own environment already has) into a folder of its own; the server then runs from there, in a
directory far from the checkout, so nothing can be found through the source tree.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
import zipfile

import httpx
import pytest

from tests.conftest import REPO_ROOT, free_port


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(out),
                    str(REPO_ROOT)], check=True, capture_output=True, timeout=300)
    return next(out.glob("locus-*.whl"))


def test_the_wheel_carries_dashboard_migrations_and_type_marker(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    assert {"app/static/index.html", "app/static/app.js", "app/migrations/env.py", "app/migrations/script.py.mako",
            "app/py.typed", "app/estimation/data/nlos_diagnostics.json"} <= names
    migrations = {p.name for p in (REPO_ROOT / "migrations" / "versions").glob("*.py")}
    assert {f"app/migrations/versions/{m}" for m in migrations} <= names


def test_an_installed_wheel_migrates_and_serves_the_dashboard(wheel, tmp_path):
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(site), str(wheel)],
                   check=True, capture_output=True, timeout=300)
    port = free_port()
    env = {**os.environ, "PYTHONPATH": str(site), "LOCUS_AUTH": "off"}
    run_dir = tmp_path / "elsewhere"
    run_dir.mkdir()
    where = subprocess.run([sys.executable, "-c", "import app; print(app.__file__)"], env=env, cwd=run_dir,
                           capture_output=True, text=True, check=True).stdout
    assert where.startswith(str(site))  # the installed copy, not the checkout
    server = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--port", str(port)], env=env, cwd=run_dir,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        base = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{base}/api/v1/health", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.2)
        else:
            raise AssertionError(server.stdout.read() if server.poll() is not None else "server did not start")
        page = httpx.get(f"{base}/")
        assert page.status_code == 200 and "Locus" in page.text
        assert httpx.get(f"{base}/static/app.js").status_code == 200
        assert httpx.get(f"{base}/api/v1/sites").json() == []  # the schema was migrated
        assert (run_dir / "locus.db").exists()
    finally:
        server.terminate()
        server.wait(timeout=20)
