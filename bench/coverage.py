"""Is ``accuracy_m`` honest? Coverage of the covariance on simulated and real UWB fixes.

    .venv/bin/python bench/coverage.py            # JSON on stdout

Coverage is the fraction of fixes whose horizontal error is within ``accuracy_m`` (the DRMS
``sqrt(cov_xx + cov_yy)``), as ``locus eval`` reports it (``accuracy_coverage``). For a
Gaussian error with the stated covariance it is 1 - 1/e = 63.2 % when the covariance is
isotropic, up to 68.3 % as it flattens to a line.

Three covariance scales, measured in the same run on the same fixes (positions do not
depend on them):

- ``prior``: ``sigma^2 (J^T W J)^-1`` with the assumed ranging sigma (the CRLB at the fix);
- ``classic``: the previous scale, ``max(1, S0^2 / sigma^2)``, S0^2 the a-posteriori
  variance of unit weight;
- ``posterior``: ``trilateration.variance_factor``, ``max(1, c(nu) S0^2 / sigma^2)`` with
  c(nu) the F(2, nu) quantile at 1 - 1/e (the shipped one).

Simulated: 8 anchors at 2 m round a 10 x 8 m room, tags at 1 m, 2D solves, assumed sigma
3.5 cm (DW1000 LOS), true noise 1x and 10x that, with all 8 ranges and with 3 or 4 random
ones. Real: the Kolakowski et al. 2018 epochs (mostly NLOS) through ``locus eval``
(methods lss, uwb, auto, server default sigma 5 cm); skipped when the data set is absent
(set LOCUS_DATASETS_DIR to its parent directory).
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.estimation import trilateration  # noqa: E402
from app.estimation.trilateration import solve_ranges  # noqa: E402

DATASETS = Path(os.environ.get("LOCUS_DATASETS_DIR", ROOT.parent / "shared" / "datasets"))
KOLAKOWSKI = DATASETS / "uwb-kolakowski-2018"

ROOM_ANCHORS_M = np.array(
    [[0, 0, 2], [10, 0, 2], [10, 8, 2], [0, 8, 2], [5, 0, 2], [10, 4, 2], [5, 8, 2], [0, 4, 2]],
    dtype=float,
)
LOS_SIGMA_M = 0.035
N_SIM = 20_000


def _classic(weighted_ss_m2, dof, *, range_sigma_m):
    """The scale before ``variance_factor``: max(1, S0^2 / sigma^2), 1 without redundancy."""
    nu = np.asarray(dof, dtype=float)
    s0 = np.where(nu > 0, np.asarray(weighted_ss_m2) / np.maximum(nu, 1.0), 0.0)
    return np.maximum(1.0, s0 / range_sigma_m**2)


def _prior(weighted_ss_m2, dof, *, range_sigma_m):
    return np.where(np.isnan(weighted_ss_m2), np.nan, 1.0)


SCALES = {"prior": _prior, "classic": _classic, "posterior": trilateration.variance_factor}


@contextlib.contextmanager
def covariance_scale(name: str):
    """Solve with one of SCALES in place of ``variance_factor`` (engine runs included)."""
    shipped = trilateration.variance_factor
    trilateration.variance_factor = SCALES[name]
    try:
        yield
    finally:
        trilateration.variance_factor = shipped


def simulated() -> list[dict]:
    rng = np.random.default_rng(2024)
    tags = np.column_stack([rng.uniform(1, 9, N_SIM), rng.uniform(1, 7, N_SIM), np.ones(N_SIM)])
    true = np.linalg.norm(tags[:, None, :] - ROOM_ANCHORS_M[None], axis=2)
    rows = []
    for n_ranges in (8, 4, 3):
        keep = np.argsort(rng.random((N_SIM, 8)), axis=1) < n_ranges  # random subsets
        for noise in (1, 10):
            ranges = true + rng.normal(0.0, noise * LOS_SIGMA_M, true.shape)
            ranges[~keep] = np.nan
            row = {"n_ranges": n_ranges, "noise_over_sigma": noise}
            for name in SCALES:
                with covariance_scale(name):
                    sol = solve_ranges(ROOM_ANCHORS_M, ranges, dimension="2d",
                                       range_sigma_m=LOS_SIGMA_M)
                err = np.linalg.norm(sol.position_m[:, :2] - tags[:, :2], axis=1)
                ok = sol.ok
                row[name] = round(float(np.mean(err[ok] <= sol.accuracy_m[ok])), 4)
                if name == "posterior":
                    row["posterior_factor_median"] = round(float(np.median(sol.variance_factor[ok])), 3)
                    row["posterior_factor_mean"] = round(float(np.mean(sol.variance_factor[ok])), 3)
            rows.append(row)
    return rows


def real() -> dict:
    if not (KOLAKOWSKI / "ranges.csv").exists():
        return {"skipped": f"data set not found: {KOLAKOWSKI} (set LOCUS_DATASETS_DIR)"}
    from app.config import Settings
    from app.datasets import convert
    from app.evaluation.runner import evaluate
    from app.jsonl import read_jsonl

    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        convert("uwb-kolakowski-2018", KOLAKOWSKI, Path(tmp))
        doc = json.loads((Path(tmp) / "deployment.json").read_text())
        test = list(read_jsonl(Path(tmp) / "test.jsonl"))
        for method in ("lss", "uwb", "auto"):
            row = {}
            for name in SCALES:
                with covariance_scale(name):
                    summary = evaluate(doc, [], test, method=method,
                                       settings=Settings(database_url="sqlite://")).summary
                row[name] = summary["accuracy_coverage"]
                row[f"{name}_mde_m"] = summary["mde_m"]
            row["n_fixed"] = summary["n_fixed"]
            out[method] = row
    return out


def main() -> int:
    print(json.dumps({
        "gaussian_expectation": {"isotropic": round(1 - np.exp(-1), 4), "flat": 0.6827},
        "simulated": simulated(),
        "kolakowski_2018": real(),
    }, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
