"""bench/nlos_generalise.py: the leave-one-environment-out NLOS figures run (simulated part, small)."""

from __future__ import annotations

from tests.bench import load_bench


def _bench():
    return load_bench("nlos_generalise")


def test_simulated_cases_run_and_the_site_fit_beats_the_rule_on_offset_radios(tmp_path):
    out = _bench().run(tmp_path / "absent.csv", n_points=120)
    assert out["summary"]["real"].startswith("skipped")
    cases = out["cases"]
    assert len(cases) == 12 and all(set(c["scores"]) == set(_bench().METHODS) for c in cases.values())
    for name, case in cases.items():
        if name.endswith("/offset_3db"):
            assert case["scores"]["adaptive"]["accuracy"] > case["scores"]["rule"]["accuracy"] + 0.05, name
