"""FAUL: fingerprinting-assisted UWB localisation (seed 000), batched over reports.

The deployment has primary anchor placeholders (permanent anchors) and secondary ones
(auxiliary anchors, present during the survey only). Each zone has a LOS-set of three
placeholders that see all of it; a zone is p-PLOS covered when p of the three are primary.

Offline (seed 000 §3.4), every survey distance vector becomes

- a distance-DB fingerprint (zone, full vector d), and
- a zone-DB fingerprint (zone, coarse 2D position c from least squares on the PRIMARY
  distances of d only; eq. 2).

Online (§3.5), per report:

1. zone identification: coarse position from least squares on ALL measured distances,
   zone = majority of the k = 3 nearest zone-DB positions (eq. 3);
2. virtual distance measurement (VDM): for each LOS-set member the report does not
   measure, weighted kNN regression over that zone's distance-DB fingerprints with
   ``delta(d_t, d_f) = sqrt(sum_{i: d_t(i) d_f(i) != 0} (d_t(i) - d_f(i))^2)`` (eq. 4) and
   weights ``1 / delta``; the paper does not state k, so by default it is chosen on the
   survey itself (leave-one-out, the auxiliary anchors' measured distances as targets);
3. weighted least squares on the three LOS-set distances, ``w_p`` for measured and ``w_s``
   for virtual ones (eq. 2'), 2D with the tag height known.

A LOS-set member that the report does measure is used as measured whatever its role, which
gives the paper's §4.3 behaviours for free: an auxiliary anchor put back in a secondary
placeholder replaces its virtual distance ("hot reconfiguration"), and a dead primary
anchor is replaced by its VDM estimate ("fault tolerance").

Distance vectors follow the paper's convention: element i is the anchor in placeholder i;
0 or NaN means "not measured".

Also here: :class:`DistanceFingerprintKnn`, the conventional kNN fingerprinting baseline
of seed 000 Table 4 (C-kNN, fingerprints labelled with positions), which with
``n_neighbors=1`` is seed 003's fingerprint estimation (FPE).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from app.estimation.checks import as_anchors, as_per_report
from app.estimation.contract import STATUS, Estimate, RangeBatch, Survey
from app.estimation.trilateration import RangeSolution, _RangingMethod, solve_ranges

__all__ = ["DistanceFingerprintKnn", "DistanceFingerprintLocator", "Faul", "FaulEstimate", "FaulLocator"]

# Reports x fingerprints held at once in the eq. 4 distance computation (32 MB of float64).
_CHUNK_ELEMENTS = 2**22
# Iteration cap of the final solve. Three distances, one or two of them virtual, are often
# mutually inconsistent by centimetres; Gauss-Newton then converges only linearly and
# solve_ranges' default of 25 iterations leaves ~0.2 % of fixes NOT_CONVERGED. Worst are
# tags almost under an anchor, with a distance shorter than the height difference: 100
# iterations still left 1 in 500 test reports a few um short of the optimum (seed 000
# bench, 25 f/m2, 2-PLOS). Only the stragglers keep iterating, so a high cap costs little.
_MAX_ITERATIONS = 1000
# VDM k when it cannot be chosen on the survey (an empty database); seed 000 uses k = 3 for
# its other two kNN steps (zone vote, C-kNN).
_DEFAULT_VDM_NEIGHBORS = 3
# Candidates of the leave-one-out choice of the VDM k: 1..this.
_AUTO_VDM_MAX_NEIGHBORS = 32
# Held-out fingerprints per zone in that choice (evenly spaced through the zone's rows):
# bounds the cost of a refit at high densities; the neighbours come from the whole zone.
_AUTO_VDM_MAX_QUERIES = 200
# Online updates (add_fingerprints) choose k again once the database is this much larger.
_AUTO_VDM_REGROWTH = 1.25


# --------------------------------------------------------------------------- validation


def _as_distances(distances_m, n_anchors: int | None, name: str = "distances_m") -> np.ndarray:
    """(n, m) float with NaN where not measured (0 and NaN in the input)."""
    d = np.asarray(distances_m, dtype=float)
    if d.ndim == 1:
        d = d[None, :]
    if d.ndim != 2 or (n_anchors is not None and d.shape[1] != n_anchors):
        want = "(n, m)" if n_anchors is None else f"(n, {n_anchors}) matching the anchors"
        raise ValueError(f"Expected {name} of shape {want}, got {d.shape}")
    if np.isinf(d).any():
        raise ValueError(f"Expected finite {name} (0 or NaN for 'not measured'), got inf")
    if (d < 0).any():
        raise ValueError(f"Expected non-negative {name}, got minimum {np.nanmin(d)}")
    return np.where(d > 0, d, np.nan)


def _as_zone_labels(zones, n: int, n_zones: int, *, allow_none: bool, name: str) -> np.ndarray:
    z = np.asarray(zones)
    if z.ndim == 0:
        z = np.full(n, z)
    if z.shape != (n,):
        raise ValueError(f"Expected {name} of shape ({n},), got {z.shape}")
    if z.size and not np.issubdtype(z.dtype, np.integer):
        if not (np.issubdtype(z.dtype, np.floating) and np.all(np.mod(z, 1) == 0)):
            raise ValueError(f"Expected integer zone indexes in {name}, got dtype {z.dtype}")
    z = z.astype(np.int64)
    low = -1 if allow_none else 0
    if z.size and (z.min() < low or z.max() >= n_zones):
        raise ValueError(
            f"Expected {name} in [{low}, {n_zones - 1}] (rows of los_sets), "
            f"got values in [{z.min()}, {z.max()}]"
        )
    return z


def _check_int(value, name: str, minimum: int) -> int:
    if isinstance(value, bool) or int(value) != value or int(value) < minimum:
        raise ValueError(f"Expected integer {name} >= {minimum}, got {value!r}")
    return int(value)


def _check_positive(value, name: str) -> float:
    v = float(value)
    if not np.isfinite(v) or v <= 0:
        raise ValueError(f"Expected {name} > 0, got {value!r}")
    return v


# --------------------------------------------------------------------------- eq. 4 kNN


def _common_distance_sq(Dt: np.ndarray, Mt: np.ndarray, Df: np.ndarray, Mf: np.ndarray,
                        Df_sq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Squared eq. 4 distances over the elements measured in both vectors, and how many.

    Dt, Mt : (c, m) distances (0 where missing) and float masks of the reports;
    Df, Mf, Df_sq : (f, m) the same for the fingerprints, and Df**2.
    Returns (c, f) squared distances (inf where nothing is shared) and (c, f) counts.
    """
    common = Mt @ Mf.T
    d2 = (Dt * Dt) @ Mf.T + Mt @ Df_sq.T - 2.0 * (Dt @ Df.T)
    d2 = np.maximum(d2, 0.0)  # rounding of the expanded square
    return np.where(common > 0, d2, np.inf), common


def _k_nearest(delta2: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The k smallest entries per row, nearest first: (c, k) column indexes and values.
    Ties go to the lower column index (a stable order, reproducible for duplicates)."""
    f = delta2.shape[1]
    k = min(k, f)
    if k < f:
        part = np.argpartition(delta2, k - 1, axis=1)[:, :k]
    else:
        part = np.broadcast_to(np.arange(f), delta2.shape).copy()
    vals = np.take_along_axis(delta2, part, axis=1)
    order = np.lexsort((part, vals), axis=1) if part.size else part
    return np.take_along_axis(part, order, axis=1), np.take_along_axis(vals, order, axis=1)


class _FingerprintBlock:
    """A set of distance fingerprints prepared for eq. 4 (zeros and float masks)."""

    def __init__(self, distances_m: np.ndarray):
        measured = np.isfinite(distances_m)
        self.measured = measured
        self.D = np.where(measured, distances_m, 0.0)
        self.M = measured.astype(float)
        self.D_sq = self.D * self.D

    @property
    def size(self) -> int:
        return self.D.shape[0]

    def chunks(self, n_reports: int):
        step = max(1, _CHUNK_ELEMENTS // max(self.size, 1))
        for start in range(0, n_reports, step):
            yield slice(start, min(start + step, n_reports))


def _vdm_loo_abs_errors(block: _FingerprintBlock, members: np.ndarray, is_primary: np.ndarray,
                       *, k_max: int, eps: float, max_queries: int) -> tuple[np.ndarray, int]:
    """Leave-one-out VDM errors of one zone's distance DB for k = 1..k_max (eq. 4, 1/delta).

    Each held-out fingerprint becomes an online report: its secondary placeholders emptied
    (online only permanent anchors range, seed 000 §3.5) and, in turn, none and every
    non-empty subset of the LOS-set's primaries failed as well (§4.3 fault tolerance; the
    paper's own p-PLOS test cases annul them too). The targets are the LOS-set members the
    report then lacks, measured by the fingerprint itself (auxiliary anchors in LOS, so no
    ground truth is needed), estimated from the zone's other fingerprints.

    Returns the (k_max,) sums of |estimate - measured| over all held-out targets and their
    number; k larger than the candidates means all of them, as in ``predict``.
    """
    n = block.size
    totals = np.zeros(k_max)
    count = 0
    if n < 2:
        return totals, count
    held = np.unique(np.linspace(0, n - 1, min(n, max_queries)).round().astype(np.int64))
    base = np.where(is_primary[None, :] & block.measured[held], block.D[held], np.nan)
    los_primaries = [int(j) for j in members if is_primary[j]]
    drops = [()] + [c for r in range(1, len(los_primaries) + 1)
                    for c in itertools.combinations(los_primaries, r)]
    for drop in drops:
        query = base.copy()
        query[:, list(drop)] = np.nan
        measured = np.isfinite(query)
        Dq, Mq = np.where(measured, query, 0.0), measured.astype(float)
        for sl in block.chunks(held.size):
            delta2, _ = _common_distance_sq(Dq[sl], Mq[sl], block.D, block.M, block.D_sq)
            delta2[np.arange(delta2.shape[0]), held[sl]] = np.inf  # leave the report out
            for j in members.tolist():
                target = np.where(block.measured[held[sl], j] & ~measured[sl, j],
                                  block.D[held[sl], j], np.nan)
                cand = np.flatnonzero(block.measured[:, j])
                if cand.size == 0 or not np.isfinite(target).any():
                    continue
                nn, d2 = _k_nearest(delta2[:, cand], k_max)
                delta = np.sqrt(d2)
                w = np.where(np.isfinite(delta), 1.0 / (delta + eps), 0.0)
                with np.errstate(invalid="ignore", divide="ignore"):
                    est = np.cumsum(w * block.D[cand[nn], j], axis=1) / np.cumsum(w, axis=1)
                if est.shape[1] < k_max:  # fewer candidates than k: all of them
                    est = np.pad(est, ((0, 0), (0, k_max - est.shape[1])), mode="edge")
                ok = np.isfinite(target) & np.isfinite(d2[:, 0])
                totals += np.abs(est[ok] - target[ok, None]).sum(axis=0)
                count += int(ok.sum())
    return totals, count


# --------------------------------------------------------------------------- FAUL


@dataclass(frozen=True)
class FaulEstimate:
    """Batch of FAUL fixes.

    Attributes
    ----------
    position_m : (n, 3) float
        x, y from the weighted trilateration, z = the tag height; NaN where status != OK.
    zone_index : (n,) int
        Identified zone (row of ``los_sets``); -1 where no coarse position could be
        computed (fewer than 3 measured distances) or the zone DB is empty.
    virtual_distances_m : (n, m) float
        The VDM estimates that entered the final solve; NaN elsewhere.
    used_mask : (n, m) bool
        Distances used in the final weighted least squares (the zone's LOS-set members
        that were measured or could be estimated).
    virtual_mask : (n, m) bool
        Which of the used distances are virtual.
    status : (n,) int8
        ``SolveStatus``: TOO_FEW_RANGES where there is no zone or fewer than three LOS-set
        distances (a member neither measured nor estimable: no fingerprint of the zone
        holds it, or none shares a measured element with the report); otherwise the
        trilateration's status.
    solution : RangeSolution
        The final weighted trilateration (covariance, accuracy_m, gdop, residuals, ...).
    """

    position_m: np.ndarray
    zone_index: np.ndarray
    virtual_distances_m: np.ndarray
    used_mask: np.ndarray
    virtual_mask: np.ndarray
    status: np.ndarray
    solution: RangeSolution


class Faul:
    """Fingerprinting-assisted UWB localisation (seed 000 §3), scikit-learn style.

    Parameters
    ----------
    zone_neighbors : int >= 1
        k of the zone-identification vote (eq. 3; the paper uses 3).
    vdm_neighbors : int >= 1 or "auto"
        k of the VDM regression (eq. 4). The paper does not state it; "auto" (default)
        chooses it on the survey at fit, and again after online updates have grown the
        database by a quarter (or filled an empty one): the k in 1..32 with the
        smallest leave-one-out VDM error (mean absolute, pooled over zones) when each
        fingerprint, stripped to what an online report holds (primaries only, and with
        each subset of its LOS-set primaries failed), is estimated from the rest of its
        zone against the auxiliary anchors' measured distances. 3 when the database is
        empty.
    w_primary, w_secondary : float > 0
        Weights of measured and virtual distances in the final solve (eq. 2'; 3 and 1).
        The paper weights by placeholder role; measured vs. virtual is the same thing
        online and extends to auxiliary anchors present online.
    eps_m : float > 0
        Added to delta in the VDM weights ``1 / (delta + eps_m)`` (an exact match does
        not divide by zero).
    range_sigma_m : float > 0
        Standard deviation of a unit-weight distance in the trilateration (its covariance
        floor; see ``solve_ranges``).

    Learned attributes (after ``fit``)
    ----------------------------------
    anchor_positions_m_ : (m, 3); is_primary_ : (m,) bool; los_sets_ : (z, 3) int;
    n_zones_ : int; plos_ : (z,) int, the p of each zone's p-PLOS coverage;
    distance_db_m_ : (f, m) float, NaN where not measured; distance_db_zones_ : (f,) int;
    zone_db_positions_m_ : (g, 2) coarse positions; zone_db_zones_ : (g,) int;
    vdm_neighbors_ : int, the k the VDM uses; vdm_cv_mde_m_ : (32,) float, the
    leave-one-out VDM error by k = 1..32 behind the "auto" choice (NaN when not computed).
    """

    def __init__(
        self,
        *,
        zone_neighbors: int = 3,
        vdm_neighbors: int | str = "auto",
        w_primary: float = 3.0,
        w_secondary: float = 1.0,
        eps_m: float = 1e-6,
        range_sigma_m: float = 0.05,
    ) -> None:
        self.zone_neighbors = zone_neighbors
        self.vdm_neighbors = vdm_neighbors
        self.w_primary = w_primary
        self.w_secondary = w_secondary
        self.eps_m = eps_m
        self.range_sigma_m = range_sigma_m

    def _check_settings(self) -> None:
        _check_int(self.zone_neighbors, "zone_neighbors", 1)
        if not (isinstance(self.vdm_neighbors, str) and self.vdm_neighbors == "auto"):
            if isinstance(self.vdm_neighbors, str):
                raise ValueError(f"Expected vdm_neighbors 'auto' or an integer >= 1, got "
                                 f"{self.vdm_neighbors!r}")
            _check_int(self.vdm_neighbors, "vdm_neighbors", 1)
        _check_positive(self.w_primary, "w_primary")
        _check_positive(self.w_secondary, "w_secondary")
        _check_positive(self.eps_m, "eps_m")
        _check_positive(self.range_sigma_m, "range_sigma_m")

    def _check_fitted(self) -> None:
        if not hasattr(self, "distance_db_m_"):
            raise ValueError("Expected a fitted Faul: call fit before using it")

    # ------------------------------------------------------------------ fit

    def fit(
        self,
        anchor_positions_m: np.ndarray,
        is_primary: np.ndarray,
        los_sets: np.ndarray,
        fingerprint_distances_m: np.ndarray,
        fingerprint_zones: np.ndarray,
        *,
        tag_height_m: float = 1.0,
    ) -> "Faul":
        """Build the distance DB and the zone DB from a survey (seed 000 §3.4).

        Parameters
        ----------
        anchor_positions_m : (m, 3) float, every placeholder (primary and secondary);
            column i of the distance vectors is placeholder i.
        is_primary : (m,) bool, True for permanent anchors (at least 3).
        los_sets : (z, 3) int, each zone's LOS-set as placeholder columns; zone index = row.
        fingerprint_distances_m : (f, m) float, survey vectors; 0 or NaN = not measured.
            f may be 0 (a database filled later by ``add_fingerprints``).
        fingerprint_zones : (f,) int, zone index of each vector.
        tag_height_m : float, the survey tag's height (2D coarse positions).

        Vectors with fewer than 3 measured primary distances (or degenerate geometry) have
        no coarse position and enter the distance DB only.
        """
        self._check_settings()
        anchors = as_anchors(anchor_positions_m)
        m = anchors.shape[0]
        primary = np.asarray(is_primary)
        if primary.shape != (m,) or not (primary.dtype == bool or np.isin(primary, (0, 1)).all()):
            raise ValueError(f"Expected is_primary as ({m},) bool matching the anchors, got "
                             f"shape {primary.shape}, dtype {primary.dtype}")
        primary = primary.astype(bool)
        if primary.sum() < 3:
            raise ValueError(f"Expected at least 3 primary anchors (coarse positions need 3 "
                             f"distances), got {int(primary.sum())}")
        los = np.asarray(los_sets)
        if los.ndim != 2 or los.shape[1] != 3 or los.shape[0] < 1:
            raise ValueError(f"Expected los_sets of shape (z, 3), got {los.shape}")
        if not np.issubdtype(los.dtype, np.integer):
            raise ValueError(f"Expected integer anchor columns in los_sets, got dtype {los.dtype}")
        if los.min() < 0 or los.max() >= m:
            raise ValueError(f"Expected los_sets columns in [0, {m - 1}], got values in "
                             f"[{los.min()}, {los.max()}]")
        sorted_los = np.sort(los, axis=1)
        if (np.diff(sorted_los, axis=1) == 0).any():
            bad = int(np.flatnonzero((np.diff(sorted_los, axis=1) == 0).any(axis=1))[0])
            raise ValueError(f"Expected three distinct anchors per LOS-set, got {los[bad].tolist()} "
                             f"for zone {bad}")
        raw = np.asarray(fingerprint_distances_m, dtype=float)
        if raw.size == 0 and raw.ndim <= 2:  # an empty survey: the DBs fill online
            raw = raw.reshape(0, m)
        elif raw.ndim != 2:
            raise ValueError(f"Expected fingerprint_distances_m of shape (f, {m}), got {raw.shape}")
        fp = _as_distances(raw, m, "fingerprint_distances_m")
        zones = _as_zone_labels(fingerprint_zones, fp.shape[0], los.shape[0], allow_none=False,
                                name="fingerprint_zones")
        self.tag_height_m_ = float(as_per_report(tag_height_m, 1, "tag_height_m")[0])

        self.anchor_positions_m_ = anchors
        self.is_primary_ = primary
        self.los_sets_ = los.astype(np.int64)
        self.n_zones_ = los.shape[0]
        self.plos_ = primary[self.los_sets_].sum(axis=1)
        self.distance_db_m_ = np.zeros((0, m))
        self.distance_db_zones_ = np.zeros(0, dtype=np.int64)
        self.zone_db_positions_m_ = np.zeros((0, 2))
        self.zone_db_zones_ = np.zeros(0, dtype=np.int64)
        self.vdm_cv_mde_m_ = np.full(_AUTO_VDM_MAX_NEIGHBORS, np.nan)  # no choice made yet
        self._append(fp, zones)
        return self

    def _append(self, distances: np.ndarray, zones: np.ndarray) -> None:
        """Add vectors (NaN = missing) to both databases and refresh the search structures."""
        if distances.shape[0]:
            primary_only = np.where(self.is_primary_[None, :], distances, np.nan)
            coarse = self._coarse(primary_only, self.tag_height_m_)
            ok = np.isfinite(coarse).all(axis=1)
            self.distance_db_m_ = np.vstack([self.distance_db_m_, distances])
            self.distance_db_zones_ = np.concatenate([self.distance_db_zones_, zones])
            self.zone_db_positions_m_ = np.vstack([self.zone_db_positions_m_, coarse[ok]])
            self.zone_db_zones_ = np.concatenate([self.zone_db_zones_, zones[ok]])
        self._tree = cKDTree(self.zone_db_positions_m_) if self.zone_db_zones_.size else None
        self._blocks = {
            z: _FingerprintBlock(self.distance_db_m_[self.distance_db_zones_ == z])
            for z in np.unique(self.distance_db_zones_).tolist()
        }
        # The choice costs ~0.2 s at 100 f/m2 over 80 m2 (one core): online updates redo it only
        # once the database has grown by a quarter (or when it had nothing to learn from).
        size = self.distance_db_m_.shape[0]
        if not np.isfinite(self.vdm_cv_mde_m_).any() or size >= _AUTO_VDM_REGROWTH * self._vdm_chosen_at:
            self._choose_vdm_neighbors()

    def _choose_vdm_neighbors(self) -> None:
        """Set ``vdm_neighbors_`` (and ``vdm_cv_mde_m_``): the setting, or the k with the
        smallest leave-one-out VDM error on the current database (see the class doc)."""
        k_max = _AUTO_VDM_MAX_NEIGHBORS
        self.vdm_cv_mde_m_ = np.full(k_max, np.nan)
        self._vdm_chosen_at = self.distance_db_m_.shape[0]
        if self.vdm_neighbors != "auto":
            self.vdm_neighbors_ = int(self.vdm_neighbors)
            return
        totals, count = np.zeros(k_max), 0
        for z, block in self._blocks.items():
            t, c = _vdm_loo_abs_errors(block, self.los_sets_[z], self.is_primary_, k_max=k_max,
                                       eps=float(self.eps_m), max_queries=_AUTO_VDM_MAX_QUERIES)
            totals, count = totals + t, count + c
        if count == 0:
            self.vdm_neighbors_ = _DEFAULT_VDM_NEIGHBORS
            return
        self.vdm_cv_mde_m_ = totals / count
        self.vdm_neighbors_ = int(np.argmin(self.vdm_cv_mde_m_)) + 1  # ties: the smaller k

    def _coarse(self, distances: np.ndarray, tag_height_m) -> np.ndarray:
        """(n, 2) least-squares positions (eq. 2) on the given distances; NaN if none."""
        sol = solve_ranges(self.anchor_positions_m_, distances, tag_height_m=tag_height_m,
                           dimension="2d", range_sigma_m=float(self.range_sigma_m))
        xy = sol.position_m[:, :2].copy()
        xy[sol.status != STATUS.OK] = np.nan
        return xy

    def add_fingerprints(self, distances_m: np.ndarray, zones: np.ndarray) -> None:
        """Online database update (seed 000 §4.3).

        Vectors that hold all three LOS-set distances of their zone go into the distance
        DB (and, with >= 3 primary distances, into the zone DB); the others, and zone -1
        ("no zone", as in ``FaulEstimate.zone_index``), are ignored.

        Parameters
        ----------
        distances_m : (n, m) float, 0 or NaN = not measured.
        zones : (n,) int, zone index of each vector (-1 = none).
        """
        self._check_fitted()
        d = _as_distances(distances_m, self.anchor_positions_m_.shape[0])
        z = _as_zone_labels(zones, d.shape[0], self.n_zones_, allow_none=True, name="zones")
        full = self.holds_los_set(d, z)
        if full.any():
            self._append(d[full], z[full])

    def holds_los_set(self, distances_m: np.ndarray, zones: np.ndarray) -> np.ndarray:
        """(n,) bool: the vector measures all three LOS-set distances of its zone (seed 000
        §4.3's condition for an online update); False for zone -1. ``distances_m``: (n, m),
        0 or NaN = not measured."""
        self._check_fitted()
        d = _as_distances(distances_m, self.anchor_positions_m_.shape[0])
        z = _as_zone_labels(zones, d.shape[0], self.n_zones_, allow_none=True, name="zones")
        full = np.zeros(d.shape[0], dtype=bool)
        rows = np.flatnonzero(z >= 0)
        full[rows] = np.isfinite(d[rows[:, None], self.los_sets_[z[rows]]]).all(axis=1)
        return full

    # ------------------------------------------------------------------ online steps

    def identify_zones(self, distances_m: np.ndarray, *, tag_height_m: float | np.ndarray = 1.0
                       ) -> np.ndarray:
        """Zone of each report (seed 000 §3.5.1, eq. 3).

        Coarse position by least squares on all measured distances, then the majority zone
        of the ``zone_neighbors`` nearest zone-DB coarse positions (ties: the zone whose
        members rank nearer).

        Parameters
        ----------
        distances_m : (n, m) float, 0 or NaN = not measured.
        tag_height_m : float or (n,) float.

        Returns
        -------
        zone_index : (n,) int, -1 where there is no coarse position or no zone DB.
        """
        self._check_fitted()
        d = _as_distances(distances_m, self.anchor_positions_m_.shape[0])
        height = as_per_report(tag_height_m, d.shape[0], "tag_height_m")
        return self._identify(d, height)

    def _identify(self, d: np.ndarray, height: np.ndarray) -> np.ndarray:
        n = d.shape[0]
        zone = np.full(n, -1, dtype=np.int64)
        if self._tree is None or n == 0:
            return zone
        coarse = self._coarse(d, height)
        ok = np.flatnonzero(np.isfinite(coarse).all(axis=1))
        if ok.size == 0:
            return zone
        k = min(int(self.zone_neighbors), self.zone_db_zones_.size)
        _, nn = self._tree.query(coarse[ok], k=k)
        nn = nn.reshape(ok.size, k)
        labels = self.zone_db_zones_[nn]  # (q, k), nearest first
        # One vote each; a rank bonus far below 1 only breaks ties (nearer members win).
        bonus = 1.0 + 1e-3 * (k - np.arange(k)) / k
        votes = np.zeros((ok.size, self.n_zones_))
        np.add.at(votes, (np.repeat(np.arange(ok.size), k), labels.ravel()),
                  np.tile(bonus, ok.size))
        zone[ok] = np.argmax(votes, axis=1)
        return zone

    def virtual_distances(self, distances_m: np.ndarray, zone_index: np.ndarray) -> np.ndarray:
        """VDM estimates to every LOS-set member of each report's zone (seed 000 §3.5.2).

        For report t in zone z and member j of LOS-set(z): among z's distance-DB
        fingerprints that hold j, the ``vdm_neighbors_`` nearest by eq. 4 (Euclidean over
        the elements measured in both vectors; fingerprints sharing none are skipped), and
        ``sum_f w_f d_f(j) / sum_f w_f`` with ``w_f = 1 / (delta_f + eps_m)``.

        Parameters
        ----------
        distances_m : (n, m) float, 0 or NaN = not measured.
        zone_index : (n,) int, -1 = no zone.

        Returns
        -------
        (n, m) float: estimates in the LOS-set columns of each report's zone (also where
        the report measures that member), NaN elsewhere and where not computable.
        """
        self._check_fitted()
        d = _as_distances(distances_m, self.anchor_positions_m_.shape[0])
        z = _as_zone_labels(zone_index, d.shape[0], self.n_zones_, allow_none=True,
                            name="zone_index")
        return self._vdm(d, z, np.ones(d.shape, dtype=bool))

    def _vdm(self, d: np.ndarray, zone: np.ndarray, wanted: np.ndarray) -> np.ndarray:
        """VDM where ``wanted`` (n, m) and the column is in the zone's LOS-set."""
        n, m = d.shape
        out = np.full((n, m), np.nan)
        k = int(self.vdm_neighbors_)
        eps = float(self.eps_m)
        measured = np.isfinite(d)
        Dt_all = np.where(measured, d, 0.0)
        Mt_all = measured.astype(float)
        for z in np.unique(zone[zone >= 0]).tolist():
            block = self._blocks.get(z)
            members = self.los_sets_[z]
            rows = np.flatnonzero((zone == z) & wanted[:, members].any(axis=1))
            if block is None or rows.size == 0:
                continue
            for sl in block.chunks(rows.size):
                r = rows[sl]
                delta2, _ = _common_distance_sq(Dt_all[r], Mt_all[r], block.D, block.M, block.D_sq)
                for j in members.tolist():
                    holds = block.measured[:, j]
                    need = wanted[r, j]
                    if not holds.any() or not need.any():
                        continue
                    cand = np.flatnonzero(holds)
                    nn, d2 = _k_nearest(delta2[np.ix_(need, cand)], k)
                    delta = np.sqrt(d2)
                    w = np.where(np.isfinite(delta), 1.0 / (delta + eps), 0.0)
                    total = w.sum(axis=1)
                    with np.errstate(invalid="ignore", divide="ignore"):
                        est = np.sum(w * block.D[cand[nn], j], axis=1) / total
                    out[r[need], j] = np.where(total > 0, est, np.nan)
        return out

    # ------------------------------------------------------------------ predict

    def predict(self, distances_m: np.ndarray, *, tag_height_m: float | np.ndarray = 1.0
                ) -> FaulEstimate:
        """Locate a batch of reports (seed 000 §3.5).

        Parameters
        ----------
        distances_m : (n, m) float, 0 or NaN = not measured (one report may be (m,)).
        tag_height_m : float or (n,) float, the tag heights (2D solve with z fixed).

        Returns
        -------
        FaulEstimate
        """
        self._check_fitted()
        m = self.anchor_positions_m_.shape[0]
        d = _as_distances(distances_m, m)
        n = d.shape[0]
        height = as_per_report(tag_height_m, n, "tag_height_m")
        zone = self._identify(d, height)

        has_zone = zone >= 0
        in_los = np.zeros((n, m), dtype=bool)
        rows = np.flatnonzero(has_zone)
        in_los[rows[:, None], self.los_sets_[zone[rows]]] = True
        measured = in_los & np.isfinite(d)
        vdm = self._vdm(d, zone, in_los & ~measured)
        virtual = in_los & ~measured & np.isfinite(vdm)
        used = measured | virtual

        ranges = np.where(measured, d, np.where(virtual, vdm, np.nan))
        weights = np.where(measured, float(self.w_primary), np.where(virtual, float(self.w_secondary), 0.0))
        solution = solve_ranges(self.anchor_positions_m_, ranges, weights=weights,
                                tag_height_m=height, dimension="2d",
                                range_sigma_m=float(self.range_sigma_m),
                                max_iterations=_MAX_ITERATIONS)
        status = solution.status.copy()
        status[used.sum(axis=1) < 3] = STATUS.TOO_FEW_RANGES
        position = solution.position_m.copy()
        position[status != STATUS.OK] = np.nan
        return FaulEstimate(
            position_m=position,
            zone_index=zone,
            virtual_distances_m=np.where(virtual, vdm, np.nan),
            used_mask=used,
            virtual_mask=virtual,
            status=status.astype(np.int8),
            solution=solution,
        )


# --------------------------------------------------------------------------- C-kNN / FPE


class DistanceFingerprintKnn:
    """Conventional kNN fingerprinting on distance vectors (seed 000 §4.2.4, C-kNN).

    Fingerprints are distance vectors labelled with positions; a report's position is the
    unweighted mean of the positions of its ``n_neighbors`` nearest fingerprints by eq. 4
    (Euclidean over the elements measured in both; fingerprints sharing none are never
    neighbours). ``n_neighbors=1`` is seed 003's fingerprint estimation (FPE).

    Learned attributes: ``fingerprint_distances_m_`` (f, m) NaN = missing,
    ``positions_m_`` (f, 2).
    """

    def __init__(self, *, n_neighbors: int = 3) -> None:
        self.n_neighbors = n_neighbors

    def fit(self, fingerprint_distances_m: np.ndarray, positions_m: np.ndarray
            ) -> "DistanceFingerprintKnn":
        """fingerprint_distances_m : (f, m) float, 0 or NaN = not measured;
        positions_m : (f, 2) float, the surveyed x, y in metres."""
        k = _check_int(self.n_neighbors, "n_neighbors", 1)
        fp = _as_distances(fingerprint_distances_m, None, "fingerprint_distances_m")
        f = fp.shape[0]
        pos = np.asarray(positions_m, dtype=float)
        if pos.shape != (f, 2) or not np.isfinite(pos).all():
            raise ValueError(f"Expected finite positions_m of shape ({f}, 2), got {pos.shape}")
        if k > f:
            raise ValueError(
                f"Expected n_neighbors <= n_samples_fit, but n_neighbors = {k}, n_samples_fit = {f}"
            )
        self.fingerprint_distances_m_ = fp
        self.positions_m_ = pos.copy()
        self._block = _FingerprintBlock(fp)
        return self

    def predict(self, distances_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """distances_m : (n, m) float, 0 or NaN = not measured.

        Returns
        -------
        position_m : (n, 2) float, NaN where status != OK.
        status : (n,) int8 ``SolveStatus``: OK, or TOO_FEW_RANGES where fewer than
            ``n_neighbors`` fingerprints share a measured element with the report.
        """
        if not hasattr(self, "positions_m_"):
            raise ValueError("Expected a fitted DistanceFingerprintKnn: call fit before predict")
        d = _as_distances(distances_m, self.fingerprint_distances_m_.shape[1])
        n = d.shape[0]
        k = int(self.n_neighbors)
        measured = np.isfinite(d)
        Dt, Mt = np.where(measured, d, 0.0), measured.astype(float)
        block = self._block
        position = np.full((n, 2), np.nan)
        status = np.full(n, STATUS.TOO_FEW_RANGES, dtype=np.int8)
        for sl in block.chunks(n):
            delta2, _ = _common_distance_sq(Dt[sl], Mt[sl], block.D, block.M, block.D_sq)
            nn, d2 = _k_nearest(delta2, k)
            ok = np.isfinite(d2).all(axis=1)
            position[sl] = np.where(ok[:, None], self.positions_m_[nn].mean(axis=1), np.nan)
            status[sl] = np.where(ok, STATUS.OK, STATUS.TOO_FEW_RANGES)
        return position, status


# --------------------------------------------------------------------------- the methods


class FaulLocator(_RangingMethod):
    """``faul``: :class:`Faul` fitted on one floor's zone-labelled survey vectors (seed 000).

    The covariance is the final weighted solve's with FAUL's relative weights scaled so a
    measured distance counts with ``range_sigma_m`` and a virtual one with
    ``sqrt(w_p / w_s)`` times it. Labels: "uwb" (all three LOS-set distances measured) or
    "uwb_vdm" (some virtual). Measured ranges outside the zone's LOS-set are NLOS by the
    survey's design. NOT_FITTED rows where the floor's survey holds no vector of a zone
    with a complete LOS-set (or fewer than 3 primary anchors).
    """

    requires_survey = True

    def __init__(self, *, range_sigma_m: float = 0.05, vdm_neighbors: int | str = "auto"):
        self.range_sigma_m = range_sigma_m
        self.vdm_neighbors = vdm_neighbors

    def fit(self, survey: Survey) -> "FaulLocator":
        super().fit(survey)
        self.faul_ = None
        keep = survey.zones >= 0
        if survey.anchor_is_primary.sum() >= 3 and len(survey.los_sets) and keep.any():
            self.faul_ = Faul(range_sigma_m=self.range_sigma_m, vdm_neighbors=self.vdm_neighbors).fit(
                survey.anchor_positions_m, survey.anchor_is_primary, survey.los_sets,
                np.nan_to_num(survey.ranges_m[keep], nan=0.0), survey.zones[keep],
                tag_height_m=survey.tag_height_m)
        return self

    def predict(self, batch: RangeBatch) -> Estimate:
        self._anchors(batch)  # checks the shape
        n, m = batch.ranges_m.shape
        if self.faul_ is None:
            return Estimate.failed(n, m, STATUS.NOT_FITTED, label="faul")
        estimate = self.faul_.predict(batch.ranges_m, tag_height_m=batch.tag_height_m)
        ok = estimate.status == STATUS.OK
        virtual = estimate.virtual_mask
        measured = estimate.used_mask & ~virtual
        outside = np.isfinite(batch.ranges_m) & ~estimate.used_mask
        covariance = estimate.solution.covariance_m2[:, :2, :2] * self.faul_.w_primary
        return Estimate(
            position_m=estimate.position_m, covariance_m2=np.where(ok[:, None, None], covariance, np.nan),
            status=estimate.status.astype(np.int8),
            method=np.where(virtual.any(axis=1), "uwb_vdm", "uwb").astype(object),
            used_mask=measured & ok[:, None], nlos_mask=outside & ok[:, None], los_only=~virtual.any(axis=1) & ok,
            quality={"gdop": estimate.solution.gdop, "virtual_distances": virtual.sum(axis=1).astype(float)},
        )


class DistanceFingerprintLocator(_RangingMethod):
    """``knn_distance`` (k = 3, seed 000's C-kNN) and ``fpe`` (k = 1, seed 003's FPE): the
    mean position of the nearest labelled survey vectors (:class:`DistanceFingerprintKnn`;
    no covariance). NOT_FITTED where fewer than 3 survey vectors carry a position."""

    requires_survey = True

    def __init__(self, *, n_neighbors: int = 3):
        self.n_neighbors = n_neighbors

    def fit(self, survey: Survey) -> "DistanceFingerprintLocator":
        super().fit(survey)
        labelled = np.isfinite(survey.positions_m).all(axis=1)
        self.knn_ = None
        if labelled.sum() >= max(3, int(self.n_neighbors)):
            self.knn_ = DistanceFingerprintKnn(n_neighbors=self.n_neighbors).fit(
                np.nan_to_num(survey.ranges_m[labelled], nan=0.0), survey.positions_m[labelled])
        return self

    def predict(self, batch: RangeBatch) -> Estimate:
        self._anchors(batch)
        n, m = batch.ranges_m.shape
        if self.knn_ is None:
            return Estimate.failed(n, m, STATUS.NOT_FITTED, label="uwb_fp")
        xy, status = self.knn_.predict(np.nan_to_num(batch.ranges_m, nan=0.0))
        ok = status == STATUS.OK
        valid = np.isfinite(batch.ranges_m)
        return Estimate(position_m=np.column_stack([xy, np.full(n, np.nan)]), covariance_m2=np.full((n, 2, 2), np.nan),
                        status=status.astype(np.int8), method=np.full(n, "uwb_fp", dtype=object),
                        used_mask=valid & ok[:, None], nlos_mask=np.zeros_like(valid), los_only=np.zeros(n, dtype=bool))
