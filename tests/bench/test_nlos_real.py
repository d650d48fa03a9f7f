"""bench/nlos_real.py: the leave-one-location-out NLOS figure runs and skips cleanly."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from tests.bench import ROOT, load_bench


def _bench():
    return load_bench("nlos_real")


def test_missing_data_prints_a_skip_note(tmp_path, capsys):
    assert _bench().main(["--json", "--data", str(tmp_path / "absent.csv")]) == 0
    assert "skipped" in json.loads(capsys.readouterr().out)


def test_real_data_folds_use_their_own_models():
    base = Path(os.environ.get("LOCUS_DATASETS_DIR", ROOT.parent / "shared" / "datasets"))
    path = base / "uwb-kolakowski-2018" / "ranges.csv"
    if not path.is_file():
        pytest.skip(f"real data set not found: {path} (set LOCUS_DATASETS_DIR)")
    out = _bench().run(path)
    v = out["variants"]
    assert {s["n"] for s in v.values()} == {762}
    assert all(s["n_fixed"] == s["n"] for s in v.values())
    # The injected fold models must change something, or the figure is the in-sample one.
    changed = [f for f in out["folds"] if f["epochs"]
               and f["mean_m"]["uwb_diagnostics_leave_location_out"]
               != f["mean_m"]["uwb_diagnostics_shipped_in_sample"]]
    assert changed
    assert sum(f["epochs"] for f in out["folds"]) == 762
    assert 0.5 < out["classifier_accuracy"]["fold_mean"] <= 1.0
    assert np.isfinite(v["uwb_diagnostics_leave_location_out"]["rmse_m"])
