"""bench/accuracy.py's height part (issue 10 item 4) runs and says what the README's rows say."""

from tests.bench import load_bench


def test_height_cases_reproduce_the_readme_claims():
    bench = load_bench("accuracy")
    out = bench.height(quick=True)
    one = out["one_height"]
    # Anchors at one height: uwb near the unknown-height bound, no longer behind plain LLSE,
    # far ahead of plain LSS at the default height; z solved.
    assert one["uwb"]["rmse_m"] <= 1.1 * one["crlb_unknown_height_m"]
    assert one["uwb"]["mde_m"] <= one["llse"]["mde_m"] and one["uwb"]["mde_m"] < 0.5 * one["lss"]["mde_m"]
    assert one["uwb"]["z_rmse_m"] < 0.1 < one["lss"]["z_rmse_m"]
    assert 0.55 <= one["uwb"]["accuracy_coverage"] <= 0.9
    assert one["uwb_height_m_given"]["z_rmse_m"] == 0.0
    spread = out["half_low_half_high"]
    assert spread["uwb"]["rmse_m"] <= 1.1 * spread["crlb_unknown_height_m"]
    flight = out["flight"]
    # Reports that reach 3 anchors take the tag's tracked height, not the 1.0 m default.
    assert flight["uwb"]["short_mde_m"] < 0.5 * flight["lss"]["short_mde_m"]
    assert flight["auto"]["z_rmse_m"] < 0.1
    assert "Issue 10 (4)" in bench.markdown_height(out)
