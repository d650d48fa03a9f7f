"""The OpenAPI schema is complete, and a fuzzer driven by it finds no 5xx and no answer outside it."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys

import httpx
import pytest

from tests.factories import square_room_deployment


def _resolve(schema: dict, ref: str) -> dict:
    node = schema
    for part in ref.removeprefix("#/").split("/"):
        node = node[part]
    return node


def _refs(node):
    if isinstance(node, dict):
        if "$ref" in node:
            yield node["$ref"]
        for value in node.values():
            yield from _refs(value)
    elif isinstance(node, list):
        for value in node:
            yield from _refs(value)


def test_every_body_answer_and_error_is_in_the_schema(client):
    schema = client.get("/openapi.json").json()
    components = schema["components"]["schemas"]
    for name in ("UwbReportIn", "WifiScanIn", "DeploymentDocument", "ErrorBody", "WifiFingerprintIn",
                 "UwbFingerprintIn", "KeyCreate"):
        assert name in components, name
    for ref in set(_refs(schema)):
        _resolve(schema, ref)  # every reference resolves
    assert "HTTPValidationError" not in components  # Locus' own 422 shape replaces FastAPI's
    for path, operations in schema["paths"].items():
        for method, operation in operations.items():
            where = f"{method.upper()} {path}"
            responses = operation["responses"]
            if method in ("post", "put", "patch") and not path.endswith(("/pause", "/resume", "/stop", "/restore")):
                assert "requestBody" in operation, where
                assert {"400", "413", "415", "422"} <= set(responses), where
            assert "500" in responses, where
            for status, answer in responses.items():
                if status.startswith("4") or (status == "503" and path != "/api/v1/ready"):
                    assert answer["content"]["application/json"]["schema"] == {"$ref": "#/components/schemas/ErrorBody"}, \
                        (where, status)
            if path.startswith("/api/v1/") and path not in ("/api/v1/health", "/api/v1/ready"):
                assert {"401", "403", "503"} <= set(responses), where
                assert "Retry-After" in responses["503"]["headers"], where


@pytest.mark.skipif(importlib.util.find_spec("schemathesis") is None,
                    reason="schemathesis is not installed (pip install '.[test]')")
def test_schemathesis_finds_no_server_error_and_no_answer_outside_the_schema(live_server, tmp_path):
    """Bounded to ~75 s per dialect. The stateful phase would revoke the fuzzer's own key
    through DELETE /api/v1/keys/{name}, so that one route is left to the keys tests. The seed
    is fixed so that a failure can be replayed (LOCUS_SCHEMATHESIS_SEED picks another)."""
    site = "fuzzed"
    with httpx.Client(base_url=live_server.base_url, headers=live_server.headers, timeout=30) as c:
        assert c.put(f"/api/v1/sites/{site}/deployment", json=square_room_deployment(site)).status_code == 200
    # The fuzzer's strategies for nested schemas can recurse past Python's default limit while
    # it describes them: it runs with a deeper limit. Describing a filter, Hypothesis parses the
    # lambda's source with ast.parse deep in that recursion, where CPython 3.11.7 raises
    # "SystemError: AST constructor recursion depth mismatch" (gh-106905, fixed in 3.11.8): the
    # description (only ever a repr) is the lambda's name instead.
    launcher = ("import sys; sys.setrecursionlimit(20000); "
                "import hypothesis.strategies._internal.lazy as lazy; "
                "lazy.get_pretty_function_description = lambda f: getattr(f, '__qualname__', 'f'); "
                "from schemathesis.cli import schemathesis as cli; cli()")
    command = [
        sys.executable, "-c", launcher, "run", f"{live_server.base_url}/openapi.json",
        "-H", f"Authorization: Bearer {live_server.admin_key}",
        "--checks", "not_a_server_error,status_code_conformance,content_type_conformance,"
                    "response_schema_conformance,response_headers_conformance",
        "--max-time", os.environ.get("LOCUS_SCHEMATHESIS_MAX_TIME_S", "75"), "--workers", "2",
        "--request-timeout", "30", "--exclude-path-regex", "^/api/v1/keys/", "--seed", os.environ.get("LOCUS_SCHEMATHESIS_SEED", "1"),
    ]
    run = subprocess.run(command, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    summary = run.stdout[-4000:]
    print(summary)
    assert run.returncode == 0, summary
    assert " passed" in summary and "failed" not in summary.split("SUMMARY")[-1]
