"""Estimation core: measurements in, positions out.

Pure numpy / scipy / scikit-learn and batch first: every function takes arrays of many
reports and returns arrays. No web, ORM, clock, environment or logging code here.

Every locating method is an estimator with one contract (:mod:`app.estimation.contract`:
``fit(Survey)``, ``predict(RangeBatch | ScanBatch) -> Estimate``), registered by name in
:mod:`app.estimation.methods`.
"""

from app.estimation.contract import Estimate, RangeBatch, ScanBatch, Survey

from app.estimation.nlos import (
    DEFAULT_POWER_THRESHOLD_DB,
    UwbFix,
    locate_uwb,
    nlos_from_power,
    nlos_from_residuals,
)
from app.estimation.trilateration import (
    RangeSolution,
    SolveStatus,
    crlb_rmse_2d,
    llse,
    solve_ranges,
    weighted_centroid,
)
from app.estimation.wifi import WifiEstimate, WifiKnn

__all__ = [
    "DEFAULT_POWER_THRESHOLD_DB",
    "Estimate",
    "RangeBatch",
    "ScanBatch",
    "Survey",
    "RangeSolution",
    "SolveStatus",
    "UwbFix",
    "WifiEstimate",
    "WifiKnn",
    "crlb_rmse_2d",
    "llse",
    "locate_uwb",
    "nlos_from_power",
    "nlos_from_residuals",
    "solve_ranges",
    "weighted_centroid",
]
