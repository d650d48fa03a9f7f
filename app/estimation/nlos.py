"""LOS/NLOS screening of UWB ranges and the v1 UWB pipeline, on batches of reports.

Two kinds of evidence (METHODS.md "LOS/NLOS handling"):

- channel diagnostics: ``rx_power_dbm - fp_power_dbm`` large means the first path is weak
  against the total, i.e. no (or a blocked) direct path. On the real DW1000 ranges of
  Kolakowski et al. 2018 (``datasets/uwb-kolakowski-2018``, 5,425 ranges, 75 % NLOS) the
  rule "difference > 4 dB => NLOS" is right on 83.2 % of the ranges (in-sample optimum
  84.5 % at 3.5 dB; 82.2 % when the threshold is chosen leaving each tag location out).
  4 dB sits mid-plateau (3.5-4.5 dB all give 83-84.5 %) and keeps more LOS ranges than
  3.5 dB does (LOS recall 65 % vs 56 %); 6 dB would be worse than calling everything NLOS.
  Those figures hold on that radio in that flat: on simulated sites with other radios and
  materials the rule is right on 51-97 % (``bench/nlos_generalise.py``), and
  :mod:`app.estimation.nlos_calibration` fits a site's own threshold without labels.
- residual consistency: NLOS ranges are biased long (seed 000), so a report whose ranges do
  not fit one position within the noise has an outlier; the range whose removal restores
  consistency best (preferring the ones measured too long) is the NLOS one.

``locate_uwb`` is Filtered_LSS (seed 001): trilateration on LOS ranges only when >= 3
remain, otherwise all ranges with the NLOS ones down-weighted.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from app.estimation.checks import as_anchors, as_ranges, check_positive
from app.estimation.consensus import consistent_ranges
from app.estimation.contract import STATUS, Estimate, RangeBatch
from app.estimation.mirror import check_mirror
from app.estimation.trilateration import (
    RangeSolution,
    _RangingMethod,
    estimate_from_solution,
    solve_ranges,
)

__all__ = [
    "DEFAULT_POWER_THRESHOLD_DB",
    "ScreenedUwb",
    "UwbFix",
    "nlos_from_power",
    "nlos_from_residuals",
    "locate_uwb",
]

#: rx - fp power difference above which a range is NLOS; chosen on Kolakowski et al. 2018.
DEFAULT_POWER_THRESHOLD_DB = 4.0


@dataclass(frozen=True)
class UwbFix:
    """Result of ``locate_uwb``.

    Attributes
    ----------
    solution : RangeSolution
        The trilateration of the ranges in ``used_mask`` (NLOS ones down-weighted where
        ``los_only`` is False). Its covariance carries the a-posteriori variance factor of
        that solve (``trilateration.variance_factor``): the residuals of the ranges it used,
        weighted as they were used. Ranges screened out do not enter it, and the residual
        screen keeps the subset that fits best, so the factor errs low after a screen.
    used_mask : (n, m) bool
        Ranges that entered the solve.
    nlos_mask : (n, m) bool
        Ranges judged NLOS (by power where the range has diagnostics, else by residuals).
    los_only : (n,) bool
        True where the solve used LOS ranges only (>= 3 of them).
    mirror : :class:`app.estimation.mirror.MirrorCheck` or None, the mirror-branch check
        of the fixes (``solution`` is already its widened one).
    """

    solution: RangeSolution
    used_mask: np.ndarray
    nlos_mask: np.ndarray
    los_only: np.ndarray
    mirror: object | None = None


def nlos_from_power(
    rx_power_dbm: np.ndarray,
    fp_power_dbm: np.ndarray,
    *,
    threshold_db: float = DEFAULT_POWER_THRESHOLD_DB,
) -> tuple[np.ndarray, np.ndarray]:
    """NLOS from the DW1000 channel diagnostics: ``rx - fp > threshold_db``.

    Parameters
    ----------
    rx_power_dbm, fp_power_dbm : (n, m) float
        Total received and first-path power, NaN where the range has no diagnostics.
    threshold_db : float
        Default 4 dB, chosen on Kolakowski et al. 2018 (83.2 % of ranges right; see the
        module docstring).

    Returns
    -------
    is_nlos : (n, m) bool, False where there are no diagnostics.
    has_diagnostics : (n, m) bool, both powers finite.
    """
    rx = np.atleast_2d(np.asarray(rx_power_dbm, dtype=float))
    fp = np.atleast_2d(np.asarray(fp_power_dbm, dtype=float))
    if rx.shape != fp.shape or rx.ndim != 2:
        raise ValueError(
            f"Expected rx_power_dbm and fp_power_dbm of the same shape (n, m), "
            f"got {rx.shape} and {fp.shape}"
        )
    threshold = float(threshold_db)
    if not np.isfinite(threshold):
        raise ValueError(f"Expected a finite threshold_db, got {threshold_db}")
    has = np.isfinite(rx) & np.isfinite(fp)
    with np.errstate(invalid="ignore"):
        is_nlos = has & (rx - fp > threshold)
    return is_nlos, has


def _normalised_rms(sol: RangeSolution, range_sigma_m: float) -> np.ndarray:
    """sqrt(SS / (n_ranges - 2)) / sigma; inf where the fit failed, 0 without redundancy (a
    3D fix with a height prior has n_ranges + 1 observations of 3 unknowns: n_ranges - 2 too)."""
    n_r = sol.n_ranges
    ss = sol.residual_rms_m**2 * n_r
    dof = n_r - 2
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(dof > 0, np.sqrt(ss / np.maximum(dof, 1)) / range_sigma_m, 0.0)
    return np.where(sol.status == STATUS.OK, out, np.inf)


def nlos_from_residuals(
    anchor_positions_m: np.ndarray,
    ranges_m: np.ndarray,
    *,
    tag_height_m: float | np.ndarray = 1.0,
    range_sigma_m: float = 0.05,
    threshold_sigma: float = 3.0,
    min_ranges: int = 4,
    tag_height_sigma_m: np.ndarray | None = None,
    prefit: RangeSolution | None = None,
    prefit_rows: np.ndarray | None = None,
) -> np.ndarray:
    """NLOS ranges by residual consistency, for reports without channel diagnostics.

    Fits all ranges of each report (2D, z = tag height; with ``tag_height_sigma_m``, 3D
    where the ranges observe z better than that, as ``solve_ranges`` decides, so a wrong
    assumed height does not read as NLOS); while the normalised residual RMS
    ``sqrt(SS / (n - 2)) / range_sigma_m`` exceeds ``threshold_sigma`` and more than 3
    ranges remain, drops the range whose removal best restores consistency. All
    leave-one-out fits of a round (every inconsistent report x every remaining range) are
    one batched ``solve_ranges`` call. NLOS bias is positive (seed 000), so a range measured
    longer than its leave-one-out fit predicts is preferred: candidates rank by (restores
    consistency, positive left-out residual, normalised RMS).

    Parameters
    ----------
    anchor_positions_m : (m, 3) float
    ranges_m : (n, m) float, NaN where not measured.
    tag_height_m : float or (n,) float
    range_sigma_m : float > 0, LOS ranging noise.
    threshold_sigma : float > 0
    min_ranges : int >= 4, reports with fewer ranges are not tested (no redundancy to
        tell which range is wrong).
    tag_height_sigma_m : (n,) float >= 0 or None, the 1-sigma of ``tag_height_m``.
    prefit, prefit_rows : a :class:`RangeSolution` of the n reports and (n,) bool, the rows
        of it that are this function's first fit (all of the row's ranges, solved as here:
        2D without ``tag_height_sigma_m``, "auto" with it, ``range_sigma_m``, linear loss);
        those rows are not solved again.

    Returns
    -------
    is_nlos : (n, m) bool
    """
    anchors = as_anchors(anchor_positions_m)
    ranges = as_ranges(ranges_m, anchors.shape[0])
    sigma = check_positive(range_sigma_m, "range_sigma_m")
    threshold = check_positive(threshold_sigma, "threshold_sigma")
    if int(min_ranges) < 4:
        raise ValueError(f"Expected min_ranges >= 4, got {min_ranges}")
    n, m = ranges.shape
    height = np.broadcast_to(np.asarray(tag_height_m, dtype=float), (n,)).copy()
    spread = None if tag_height_sigma_m is None else np.broadcast_to(
        np.asarray(tag_height_sigma_m, dtype=float), (n,)).copy()
    current = np.isfinite(ranges)
    is_nlos = np.zeros((n, m), dtype=bool)
    rows = np.flatnonzero(current.sum(axis=1) >= int(min_ranges))
    if rows.size == 0:
        return is_nlos

    def fit(rr: np.ndarray, mask: np.ndarray, h: np.ndarray, start=None, s=None) -> RangeSolution:
        return solve_ranges(
            anchors, np.where(mask, rr, np.nan), tag_height_m=h, dimension="2d" if s is None else "auto",
            tag_height_sigma_m=s, range_sigma_m=sigma, initial_position_m=start,
        )

    given = np.zeros(rows.size, dtype=bool) if prefit_rows is None else np.asarray(prefit_rows, dtype=bool)[rows]
    if given.all():
        sol = prefit.take(rows)
    else:
        todo = rows[~given]
        sol = fit(ranges[todo], current[todo], height[todo], s=None if spread is None else spread[todo])
        if given.any():
            sol = prefit.take(rows).where(~given, sol)
    score = _normalised_rms(sol, sigma)
    position = sol.position_m
    while True:
        test = (score > threshold) & np.isfinite(score) & (current[rows].sum(axis=1) > 3)
        if not test.any():
            break
        rows, position = rows[test], position[test]
        # Leave-one-out candidates: (report, range) pairs of the remaining ranges.
        pair_row, pair_j = np.nonzero(current[rows])
        loo_mask = current[rows][pair_row]
        loo_mask[np.arange(pair_row.size), pair_j] = False
        loo = fit(ranges[rows][pair_row], loo_mask, height[rows][pair_row], position[pair_row],
                  None if spread is None else spread[rows][pair_row])
        loo_score = _normalised_rms(loo, sigma)
        predicted = np.linalg.norm(loo.position_m - anchors[pair_j], axis=1)
        left_out = ranges[rows[pair_row], pair_j] - predicted
        tier = 2.0 * (loo_score > threshold) + 1.0 * ~(left_out > 0)
        key = np.full((rows.size, m), np.inf)
        key[pair_row, pair_j] = np.where(np.isfinite(loo_score), tier * 1e12 + loo_score, np.inf)
        best = np.argmin(key, axis=1)
        has_choice = np.isfinite(key[np.arange(rows.size), best])
        drop_rows, drop_j = rows[has_choice], best[has_choice]
        is_nlos[drop_rows, drop_j] = True
        current[drop_rows, drop_j] = False
        # Carry the chosen leave-one-out fit forward as the report's new fit.
        pick = np.full((rows.size, m), -1)
        pick[pair_row, pair_j] = np.arange(pair_row.size)
        chosen = pick[np.arange(rows.size), best][has_choice]
        rows = drop_rows
        position = loo.position_m[chosen]
        score = loo_score[chosen]
    return is_nlos


def locate_uwb(
    anchor_positions_m: np.ndarray,
    ranges_m: np.ndarray,
    *,
    rx_power_dbm: np.ndarray | None = None,
    fp_power_dbm: np.ndarray | None = None,
    tag_height_m: float | np.ndarray = 1.0,
    range_sigma_m: float = 0.05,
    power_threshold_db: float = DEFAULT_POWER_THRESHOLD_DB,
    nlos_weight: float = 0.1,
    loss: Literal["linear", "huber", "soft_l1"] = "linear",
    dimension: Literal["auto", "2d", "3d"] = "auto",
    nlos_probability: np.ndarray | None = None,
    fallback_ranges_m: np.ndarray | None = None,
    fallback_weights: np.ndarray | None = None,
    tag_height_sigma_m: np.ndarray | None = None,
) -> UwbFix:
    """The v1 UWB pipeline: NLOS screen, then Filtered_LSS (seed 001) with a fallback.

    0. Wild ranges: ranges outside the report's consistent subset
       (:func:`app.estimation.consensus.consistent_ranges`) are dropped and reported NLOS;
       a report with no consistent subset gets INCONSISTENT_RANGES.
    1. NLOS screen: ``nlos_from_power`` where a range has diagnostics; for the other ranges,
       ``nlos_from_residuals`` on the ranges not already judged NLOS by power.
    2. Where >= 3 LOS ranges remain: trilateration on them only (``los_only``).
       Otherwise: trilateration on all ranges, NLOS ones with weight ``nlos_weight``.
    One batched ``solve_ranges`` call serves both cases.
    3. The mirror check of fixes from nearly collinear anchors (:mod:`app.estimation.mirror`).
    With ``tag_height_sigma_m`` the final solve decides 2D or 3D by the height's
    observability (``solve_ranges``); the screens before it are 2D at ``tag_height_m``.

    Parameters
    ----------
    anchor_positions_m : (m, 3) float
    ranges_m : (n, m) float, NaN where not measured.
    rx_power_dbm, fp_power_dbm : (n, m) float or None, NaN where a range has none.
    tag_height_m : float or (n,) float
    range_sigma_m : float > 0
    power_threshold_db : float, see ``nlos_from_power``.
    nlos_weight : float in (0, 1], weight of NLOS ranges in the fallback solve.
    loss : robust loss of the final solve (see ``solve_ranges``).
    dimension : "auto", "2d" or "3d" (see ``solve_ranges``).
    nlos_probability : (n, m) float or None. P(NLOS) from a classifier (for example
        ``los_classifiers.DiagnosticsClassifier``); where finite it decides (>= 0.5 is NLOS)
        instead of the power rule, and the residual test covers only the NaN entries.
    fallback_ranges_m, fallback_weights : (n, m) or None. Mitigated NLOS ranges and their
        weights for the solve on all ranges (for example from
        ``los_classifiers.nlos_bias_correction``); by default the measured ranges with NLOS
        ones weighted ``nlos_weight``.
    tag_height_sigma_m : (n,) float >= 0 or None, the 1-sigma of ``tag_height_m``
        (``solve_ranges``); None: the heights are known.

    Returns
    -------
    UwbFix
    """
    anchors = as_anchors(anchor_positions_m)
    ranges = as_ranges(ranges_m, anchors.shape[0])
    n, m = ranges.shape
    weight = float(nlos_weight)
    if not (0.0 < weight <= 1.0):
        raise ValueError(f"Expected 0 < nlos_weight <= 1, got {nlos_weight}")
    valid = np.isfinite(ranges)
    if (rx_power_dbm is None) != (fp_power_dbm is None):
        raise ValueError("Expected both rx_power_dbm and fp_power_dbm, or neither")
    if rx_power_dbm is None:
        power_nlos = np.zeros((n, m), dtype=bool)
        has_diag = np.zeros((n, m), dtype=bool)
    else:
        rx = np.atleast_2d(np.asarray(rx_power_dbm, dtype=float))
        if rx.shape != (n, m):
            raise ValueError(f"Expected rx_power_dbm of shape ({n}, {m}), got {rx.shape}")
        power_nlos, has_diag = nlos_from_power(rx, fp_power_dbm, threshold_db=power_threshold_db)
    if nlos_probability is not None:
        p = np.atleast_2d(np.asarray(nlos_probability, dtype=float))
        if p.shape != (n, m):
            raise ValueError(f"Expected nlos_probability of shape ({n}, {m}), got {p.shape}")
        judged = np.isfinite(p)
        power_nlos = np.where(judged, np.nan_to_num(p) >= 0.5, power_nlos)
        has_diag = has_diag | judged
    has_diag &= valid
    power_nlos &= valid

    # One fit of every report's ranges, solved as the final solve solves (``full``): it is
    # the consensus check's full fit, the residual screen's first fit where the screen sees
    # every range, and the final fix of a report where nothing is dropped (most reports),
    # so a clean report costs one solve, not three.
    height = np.broadcast_to(np.asarray(tag_height_m, dtype=float), (n,))
    spread = None if tag_height_sigma_m is None else np.broadcast_to(
        np.asarray(tag_height_sigma_m, dtype=float), (n,))
    full = solve_ranges(anchors, ranges, tag_height_m=height, dimension=dimension, range_sigma_m=range_sigma_m,
                        loss=loss, tag_height_sigma_m=spread)
    fine = (full.status == STATUS.OK) | (full.status == STATUS.NOT_CONVERGED)

    # Wild ranges first (app.estimation.consensus): a range tens of metres off is no NLOS
    # excess to down-weight, and a fit pulled by it leaves the residual screen nothing to
    # start from. Ranges outside the consistent subset are dropped (and reported NLOS).
    consensus = consistent_ranges(anchors, ranges, tag_height_m=height,
                                  position_m=np.where(fine[:, None], full.position_m, np.nan),
                                  converged_mask=full.status == STATUS.OK)
    wild = valid & ~consensus.used_mask
    valid = valid & consensus.used_mask
    ranges = np.where(valid, ranges, np.nan)
    has_diag &= valid
    power_nlos &= valid
    # Reports whose every range is still in: ``full`` is their fit of all ranges.
    whole = ~wild.any(axis=1)

    nlos = power_nlos.copy()
    need = np.flatnonzero((valid & ~has_diag).any(axis=1))
    if need.size:
        screened = np.where(power_nlos[need], np.nan, ranges[need])
        # The screen solves 2D without a height sigma and "auto" with one, linear loss.
        same_fit = loss == "linear" and dimension == ("2d" if spread is None else "auto")
        resid_nlos = nlos_from_residuals(
            anchors, screened, tag_height_m=height[need], range_sigma_m=range_sigma_m,
            tag_height_sigma_m=None if spread is None else spread[need],
            prefit=full.take(need) if same_fit else None,
            prefit_rows=(whole & ~power_nlos.any(axis=1))[need] if same_fit else None,
        )
        nlos[need] |= resid_nlos & ~has_diag[need]

    los = valid & ~nlos
    los_only = los.sum(axis=1) >= 3
    fallback_w = np.where(nlos, weight, 1.0) * valid
    solve_with = ranges
    if fallback_ranges_m is not None or fallback_weights is not None:
        if fallback_ranges_m is None or fallback_weights is None:
            raise ValueError("Expected both fallback_ranges_m and fallback_weights, or neither")
        mitigated = np.asarray(fallback_ranges_m, dtype=float).reshape(n, m)
        fallback_w = np.where(valid, np.asarray(fallback_weights, dtype=float).reshape(n, m), 0.0)
        solve_with = np.where(los_only[:, None], ranges, np.where(valid, mitigated, np.nan))
    weights = np.where(los_only[:, None], los.astype(float), fallback_w)
    # Every range in and LOS: the final solve is ``full``'s (the same ranges, unit weights).
    again = np.flatnonzero(~(whole & los_only & ~nlos.any(axis=1)))
    solution = full
    if again.size:
        solution = full.where(again, solve_ranges(
            anchors, solve_with[again], weights=weights[again], tag_height_m=height[again], dimension=dimension,
            range_sigma_m=range_sigma_m, loss=loss, tag_height_sigma_m=None if spread is None else spread[again],
        ))
    if consensus.inconsistent.any():
        status = solution.status.copy()
        status[consensus.inconsistent] = STATUS.INCONSISTENT_RANGES
        solution = replace(solution, status=status)
    mirror = check_mirror(anchors, solve_with, weights, solution, tag_height_m=height,
                          range_sigma_m=range_sigma_m, loss=loss, tag_height_sigma_m=tag_height_sigma_m)
    return UwbFix(
        solution=mirror.solution, used_mask=weights > 0, nlos_mask=nlos | wild,
        los_only=los_only & ~consensus.inconsistent, mirror=mirror,
    )


# --------------------------------------------------------------------------- the methods

NLOS_CLASSIFIERS = ("rule", "diagnostics", "window_svm", "adaptive", "diagnostics_site")


class ScreenedUwb(_RangingMethod):
    """LOS-screened trilateration by :func:`locate_uwb`: ``uwb`` (the ladder's mitigated
    screen) and, with ``rule_only``, seed 001's ``filtered_lss``.

    Parameters
    ----------
    range_sigma_m : float > 0, unit-weight range sigma (m).
    nlos_power_threshold_db : the rx - fp rule's threshold (:func:`nlos_from_power`).
    nlos_weight : weight of NLOS ranges when fewer than 3 are LOS (``rule_only``: 1, all
        ranges alike, as Filtered_LSS falls back to LSS).
    nlos_classifier : "rule" (the power rule, residuals where a range has no powers),
        "diagnostics" (the logistic model on the powers and its learned NLOS excess
        subtracted; ``los_classifiers``) or "window_svm" (seed 001's SVMs: their P(NLOS)
        arrives in ``RangeBatch.nlos_probability`` and decides where finite, the rule
        elsewhere) or "adaptive" (the rule with the site's own threshold,
        :mod:`app.estimation.nlos_calibration`: the engine fits it per floor on the ranges
        it has seen and passes its 0/1 decisions in ``RangeBatch.nlos_probability``; without
        them, the fixed rule) or "diagnostics_site" (the shipped
        ``nlos_calibration.SiteDiagnosticsClassifier`` on the floor's own diagnostics scale,
        passed the same way). ``rule_only`` ignores "diagnostics".
    nlos_model : the document ``locus model train-nlos`` writes (``classifier`` and
        ``bias_correction``) for "diagnostics"; None = the shipped model.
    rule_only : Filtered_LSS: no down-weighting, labels "uwb" (LOS only) or "lss".
    """

    screens_los = True

    def __init__(self, *, range_sigma_m: float = 0.05, nlos_power_threshold_db: float = DEFAULT_POWER_THRESHOLD_DB,
                 nlos_weight: float = 0.1, nlos_classifier: str = "rule", nlos_model: dict | None = None,
                 rule_only: bool = False):
        self.range_sigma_m = range_sigma_m
        self.nlos_power_threshold_db = nlos_power_threshold_db
        self.nlos_weight = nlos_weight
        self.nlos_classifier = nlos_classifier
        self.nlos_model = nlos_model
        self.rule_only = rule_only

    def fit(self, survey):
        if self.nlos_classifier not in NLOS_CLASSIFIERS:
            raise ValueError(f"Expected nlos_classifier in {NLOS_CLASSIFIERS}, got {self.nlos_classifier!r}")
        super().fit(survey)
        if self.nlos_classifier == "diagnostics" and not self.rule_only:
            from app.estimation.los_classifiers import DiagnosticsClassifier, NlosBiasModel

            model = self.nlos_model
            self.classifier_ = (DiagnosticsClassifier.from_dict(model["classifier"]) if model
                                else DiagnosticsClassifier.default())
            self.bias_model_ = (NlosBiasModel.from_dict(model["bias_correction"]) if model
                                else NlosBiasModel.default())
        return self

    def predict(self, batch: RangeBatch) -> Estimate:
        anchors = self._anchors(batch)
        ranges, rx, fp = batch.ranges_m, batch.rx_power_dbm, batch.fp_power_dbm
        window = batch.nlos_probability if np.isfinite(batch.nlos_probability).any() else None
        common = dict(rx_power_dbm=rx, fp_power_dbm=fp, tag_height_m=batch.tag_height_m,
                      tag_height_sigma_m=batch.tag_height_sigma_m,
                      range_sigma_m=batch.sigma_or(self.range_sigma_m),
                      power_threshold_db=self.nlos_power_threshold_db)
        if self.rule_only:
            fix = locate_uwb(anchors, ranges, nlos_weight=1.0, nlos_probability=window, **common)
        elif self.nlos_classifier != "diagnostics":
            # The rule, then NLOS ranges down-weighted: no assumption about this hardware's excess.
            fix = locate_uwb(anchors, ranges, nlos_weight=self.nlos_weight, nlos_probability=window, **common)
        else:
            # The model trained on real labelled ranges, and its learned NLOS excess subtracted
            # (both from the Kolakowski hardware: choose this where the anchors are alike).
            from app.estimation.los_classifiers import nlos_bias_correction

            p_nlos = self.classifier_.predict_proba(rx, fp, ranges)
            corrected, weights = nlos_bias_correction(ranges, p_nlos, rx_power_dbm=rx, fp_power_dbm=fp,
                                                      model=self.bias_model_)
            fix = locate_uwb(anchors, ranges, nlos_weight=self.nlos_weight, nlos_probability=p_nlos,
                             fallback_ranges_m=corrected,
                             fallback_weights=np.where(np.isfinite(p_nlos), weights, 1.0), **common)
        weak = "lss" if self.rule_only else "uwb_nlos"
        labels = np.where(fix.los_only, "uwb", weak).astype(object)
        return estimate_from_solution(fix.solution, fix.used_mask, fix.nlos_mask, labels, los_only=fix.los_only,
                                      extra_quality=fix.mirror.quality())
