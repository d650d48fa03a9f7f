"""bench/accuracy.py's issue 10 part runs and says what the README's rows say."""

from tests.bench import load_bench


def test_issue10_cases_reproduce_the_readme_claims():
    bench = load_bench("accuracy")
    out = bench.issue10(quick=True)
    for m in ("uwb", "lss", "llse", "auto"):
        wild = out["wild_range"][m]
        assert wild["n_fixed"] >= 0.98 * wild["n"] and wild["max_m"] < 0.5, (m, wild)
    for sigma, row in out["ranging_noise"].items():
        # Within 5 %: a floor's first block of reports is screened with the configured 5 cm
        # before the estimate is in (on the quick 150 points that block weighs twice as much).
        assert row["uwb"]["mde_m"] <= 1.05 * row["lss"]["mde_m"], sigma
        assert row["uwb_fixed_sigma"]["mde_m"] > row["lss_fixed_sigma"]["mde_m"], sigma
        for m in ("uwb", "lss", "llse"):
            # 0.67-0.73 on the full 300 points; on the quick 150 the first few fixes (the
            # configured 5 cm, before the first block of residuals) weigh twice as much.
            assert 0.55 <= row[m]["accuracy_coverage"] <= 0.8, (sigma, m)
    mirror = out["mirror"]
    assert mirror["uwb"]["far_covered"] >= 0.7
    assert mirror["walk_auto"]["wrong_side_share"] < 0.3 * mirror["walk_uwb"]["wrong_side_share"]
    assert "Issue 10 (3)" in bench.markdown_issue10(out)
