"""The dashboard's browser tests run against one server on SQLite: what they check is the page,
which is the same on either database (the REST and websocket tests cover both dialects), and
a second browser pass would double the slowest tests of the suite."""

from __future__ import annotations

import pytest

from tests.conftest import start_server


@pytest.fixture(scope="module")
def live_server(tmp_path_factory):
    server, thread, live = start_server(f"sqlite:///{tmp_path_factory.mktemp('dashdb') / 'locus.db'}")
    yield live
    server.should_exit = True
    thread.join(timeout=10)
