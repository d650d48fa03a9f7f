"""The answer never depends on how reports are batched: the same lines give the same fixes in
batches of 1, 7, 256 and 2,048, and `locus eval` gives the fixes a live server gives."""

from __future__ import annotations


import httpx
import numpy as np
import pytest

from app.config import Settings
from app.evaluation.runner import _parse_test_line, build_site, evaluate
from app.locating.engine import Engine, EngineSettings
from app.locating.reports import RangeReading, UwbReport
from app.simulation import scenarios
from tests.conftest import drain, wait_models_ready


def walk(doc: dict, *, duration_s: float, n_tags: int, seed: int, prefix: str = "") -> list[dict]:
    """Tags walking the flat: full ranging rounds, every fifth report cut to two ranges
    (too few for a fix: the range-only EKF's input), WiFi scans between."""
    lines = scenarios.walk_lines(doc, duration_s=duration_s, rng=np.random.default_rng(seed), n_tags=n_tags)
    out = []
    for k, line in enumerate(lines):
        line = {**line, "tag_id": prefix + line["tag_id"]}
        if line["kind"] == "uwb" and k % 5 == 0:
            line["ranges"] = line["ranges"][:2]
        out.append(line)
    return out


@pytest.fixture(scope="module")
def flat():
    doc = scenarios.five_room_flat()
    train = scenarios.survey_lines(doc, density_per_m2=2.0, rng=np.random.default_rng(1))
    return doc, train


def replay(model, reports, batch: int, method: str = "auto"):
    engine = Engine(lambda site_id: model, EngineSettings(method=method))
    fixes, reasons = [None] * len(reports), [None] * len(reports)
    for start in range(0, len(reports), batch):
        result = engine.locate(reports[start:start + batch])
        for fix, i in zip(result.fixes, result.report_indices):
            fixes[start + i] = fix
        reasons[start:start + batch] = result.reasons
    return fixes, reasons


def comparable(fix):
    """A fix as served (CONTRACT §4: positions to 0.1 mm) without its wall-clock time."""
    if fix is None:
        return None
    d = fix.to_dict()
    d.pop("computed_at")
    return d


def same_quality(a, b) -> bool:
    """Quality figures equal to 6 significant digits: FAUL's virtual distances come from a
    BLAS product whose blocking follows the batch's size, so they differ in the last bits
    (1e-16 relative), which the tracker and fusion carry on to ~1e-9."""
    if (a is None) != (b is None):
        return False
    if a is None:
        return True
    def close(v, w):
        if v is None or isinstance(v, (bool, str)):
            return v == w
        return np.allclose(np.asarray(v, dtype=float), np.asarray(w, dtype=float), rtol=1e-6, atol=1e-12)

    return a.quality.keys() == b.quality.keys() and all(close(v, b.quality[k]) for k, v in a.quality.items())


@pytest.mark.parametrize("method", ["auto"])
def test_the_same_lines_give_the_same_fixes_in_any_batch_size(flat, method):
    doc, train = flat
    lines = walk(doc, duration_s=90.0, n_tags=5, seed=2)
    settings = Settings(database_url="sqlite://")
    _doc, model = build_site(doc, train, settings=settings, method=method)
    reports = [_parse_test_line(i, line, model, settings) for i, line in enumerate(lines)]
    assert len(reports) > 2048
    one, reasons = replay(model, reports, 1, method)
    assert sum(f is not None for f in one) > 0.8 * len(reports)
    if method == "auto":
        assert sum(f is not None and f.method == "uwb_ekf" for f in one) > 100  # range-only updates ran
    for batch in (7, 256, 2048):
        fixes, batch_reasons = replay(model, reports, batch, method)
        assert batch_reasons == reasons, batch
        assert [comparable(f) for f in fixes] == [comparable(f) for f in one], batch
        assert all(same_quality(f, g) for f, g in zip(fixes, one)), batch


@pytest.mark.parametrize("method", ["uwb", "auto"])
def test_tracked_heights_do_not_depend_on_the_batch(method):
    """Tags that give no height, under anchors that observe z: each report's prior height is
    its tag's tracked height after the tag's earlier reports, however many of them share its
    batch (they used to start from the height before the batch: up to 34 cm apart in z)."""
    doc = scenarios.height_hall(anchor_z_m=(0.5, 2.8))
    lines = scenarios.flying_lines(doc, rng=np.random.default_rng(8), n_points=400, z_range_m=(0.8, 1.4), dt_s=0.05)
    for k, line in enumerate(lines):
        line["tag_id"] = f"drone-{k % 3}"
        if k % 5 == 4:
            line["ranges"] = line["ranges"][:2]  # a range-only update, at the tag's tracked height
    settings = Settings(database_url="sqlite://")
    _doc, model = build_site(doc, [], settings=settings, method=method)
    reports = [_parse_test_line(i, line, model, settings) for i, line in enumerate(lines)]
    one, reasons = replay(model, reports, 1, method)
    fixed = [f for f in one if f is not None and f.method != "uwb_ekf"]
    three_d = [f for f in fixed if "z_sigma_m" in f.quality and f.quality["z_sigma_m"] < 0.3]
    assert len(three_d) > 0.5 * len(fixed) > 100  # 3D fixes: the tags' heights are tracked
    if method == "auto":
        assert sum(f is not None and f.method == "uwb_ekf" for f in one) > 20
    for batch in (7, 64, 400):
        fixes, batch_reasons = replay(model, reports, batch, method)
        assert batch_reasons == reasons, batch
        assert [comparable(f) for f in fixes] == [comparable(f) for f in one], batch


def test_a_fix_before_a_range_in_one_batch_is_not_out_of_order():
    """The issue's case: a fix at t=1 and a single range at t=2 in one batch. The tracker
    takes the fix first; it used to see the range first and gate the fix as stale."""
    from tests.factories import ranges_for, square_room_deployment
    from app.locating.site_model import SiteModel

    doc = square_room_deployment("order")
    model = SiteModel.from_deployment(doc)
    fix = UwbReport("order", "t", 1.0, tuple(RangeReading(r["anchor_id"], r["distance_m"])
                                             for r in ranges_for(doc, 3.0, 4.0)))
    single = UwbReport("order", "t", 2.0, tuple(RangeReading(r["anchor_id"], r["distance_m"])
                                                for r in ranges_for(doc, 3.0, 4.0, anchors={"A2"})))
    together = Engine(lambda s: model).locate([fix, single])
    apart = Engine(lambda s: model)
    first, second = apart.locate([fix]), apart.locate([single])
    assert together.fixes[0].quality["gated"] is False
    assert (together.fixes[0].x_m, together.fixes[0].y_m) == pytest.approx((3.0, 4.0), abs=1e-6)
    assert [comparable(f) for f in together.fixes] == [comparable(f) for f in first.fixes + second.fixes]


def post_in_time_order(client: httpx.Client, lines: list[dict], rng: np.random.Generator) -> None:
    """Consecutive lines of one kind go in one request of a random size (1 to 40), in order."""
    k = 0
    while k < len(lines):
        kind = lines[k]["kind"]
        size = int(rng.integers(1, 41))
        chunk = []
        while k < len(lines) and lines[k]["kind"] == kind and len(chunk) < size:
            chunk.append({key: v for key, v in lines[k].items() if key not in ("kind", "truth")})
            k += 1
        r = client.post(f"/api/v1/measurements/{kind}", json=chunk if len(chunk) > 1 else chunk[0])
        assert r.status_code == 202, r.text




def test_locus_eval_and_a_live_server_give_the_same_fixes(live_server, client, site_id):
    doc = scenarios.five_room_flat()
    doc["site"]["id"] = site_id
    doc["tags"] = []
    train = [{**line, "site_id": site_id} for line in
             scenarios.survey_lines(doc, density_per_m2=2.0, rng=np.random.default_rng(1))]
    # Gateway sequence numbers are deduplicated server-wide: this site's gateway is its own.
    lines = [{**line, "site_id": site_id, **({"gateway_id": site_id} if "gateway_id" in line else {})}
             for line in walk(doc, duration_s=30.0, n_tags=3, seed=5, prefix=site_id)]
    assert client.put(f"/api/v1/sites/{site_id}/deployment", json=doc).status_code == 200
    body = "\n".join(__import__("json").dumps(line) for line in train)
    r = client.post(f"/api/v1/sites/{site_id}/fingerprints", content=body,
                    headers={"content-type": "application/x-ndjson"})
    assert r.status_code == 200, r.text
    status = wait_models_ready(client, site_id)
    assert status["survey_lines"]["uwb"] + status["survey_lines"]["wifi"] == len(train)
    post_in_time_order(client, lines, np.random.default_rng(6))
    drain(live_server)
    # The floor's ranging sigma, estimated from the walk's redundant fixes (issue 10 item 2).
    ranging = client.get(f"/api/v1/sites/{site_id}/models").json()["ranging"]
    assert ranging["f0"]["source"] == "residuals" and 0.01 <= ranging["f0"]["sigma_m"] < 0.2, ranging
    served = {}
    for tag in sorted({line["tag_id"] for line in lines}):
        page = client.get("/api/v1/positions", params={"tag_id": tag, "limit": 10_000}).json()["positions"]
        served[tag] = [(p["timestamp"], p["x_m"], p["y_m"], p["method"], p["zone_id"]) for p in page]
    expected: dict[str, list] = {}
    result = evaluate(doc, train, lines, method="auto")
    for fix in result.fixes:
        if fix is not None:
            expected.setdefault(fix.tag_id, []).append((fix.timestamp, fix.x_m, fix.y_m, fix.method, fix.zone_id))
    assert set(served) == set(expected)
    for tag, fixes in expected.items():
        got = served[tag]
        assert len(got) == len(fixes), tag
        for (t, x, y, m, z), (t2, x2, y2, m2, z2) in zip(fixes, got):
            assert (m, z) == (m2, z2)
            assert (x2, y2) == pytest.approx((x, y), abs=1e-4)
