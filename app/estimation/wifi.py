"""WiFi fingerprinting: weighted k-nearest neighbours with floor vote, batched.

Weighted kNN (WkNN, seed 002: weights ``1 / (d + eps)``, k about 3) on an RSS
representation of Torres-Sospedra et al. 2015 ("Comprehensive analysis of distance and
similarity measures for Wi-Fi fingerprinting indoor positioning systems"): with
``min = not_heard_dbm`` and x the RSS in dBm (not heard, or weaker than min, -> min),

- raw:         ``x``
- positive:    ``x - min`` (0 for not heard)
- exponential: ``exp(positive / alpha) / exp(-min / alpha)``, alpha = 24
- powed:       ``positive^beta / (-min)^beta``, beta = e

Missing APs are never a strong signal (METHODS.md). On UJIIndoorLoc, 13-NN Bray-Curtis on
"powed" gave 6.54 m / 95.2 % floors (METHODS.md); the site should choose k and the metric
by cross-validation on its survey.

Speed: fingerprints are sparse (a scan hears ~20 of 520 APs). Every representation is
stored shifted so "not heard" is 0 (Euclidean and Manhattan distances do not change under
a common shift; Bray-Curtis is corrected for it), so distances only touch the APs a query
hears: Euclidean by a matrix product over those columns, Manhattan and Bray-Curtis through
``|u - v| = u + v - 2 min(u, v)`` over the APs both hear. Queries are processed in chunks so
a (1111 x 19937 x 520) problem stays within a few hundred MB; Euclidean chunks gather
queries heard in the same part of the site, so they hear few APs between them.

Euclidean neighbours are exact although ranked in float32: every fingerprint whose ranking
lies within twice a bound of its rounding error of the k-th smallest is a candidate
(found from block minima, without partitioning whole rows), ranked again in float64, and
the k nearest by the exact distance are kept, ties to the lower training row.

Hierarchy (optional): ``floor_neighbors`` neighbours vote the floor (and, with
``groups_of_floor``, first the building, then the floor inside it); the position is the
WkNN of the ``n_neighbors`` nearest fingerprints *on that floor* among them.

Model selection: :func:`select_wifi_knn` picks k, metric, representation and weighting
for one site by a test-like validation on its survey (METHODS.md: "choose them per site
from the survey"): validation scans meet the survey only beyond a buffer, carry another
device's offset, and their errors are read at the distances live scans stand from the
survey (issue 10 item 5; grouped K-fold by cells, reference points and walks remains as
``validation="folds"``). :func:`score_wifi_grid` scores every fixed setting on a test set.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from scipy import sparse

from app.estimation.checks import as_rss
from app.estimation.contract import STATUS, Estimate, ScanBatch, Survey

__all__ = [
    "DEFAULT_SELECTION_GRID",
    "WifiLocator",
    "WifiEstimate",
    "WifiKnn",
    "cv_groups",
    "live_distances_m",
    "represent_rss",
    "score_wifi_grid",
    "select_wifi_knn",
]

_METRICS = ("euclidean", "manhattan", "braycurtis")
_REPRESENTATIONS = ("raw", "positive", "exponential", "powed")
_ALPHA = 24.0  # exponential representation (Torres-Sospedra et al. 2015)
_BETA = np.e  # powed representation
_CHUNK_ELEMENTS = 2**23  # query chunk x fingerprints held at once (64 MB of float64)
_CHUNK_QUERIES = 128  # at most: a chunk's queries hear fewer APs, its ranking stays in cache
_RANK_BLOCKS = 64  # Euclidean candidates: a row's ranking is cut in this many blocks
_PAIR_CHUNK = 4096  # (query, candidate) pairs whose exact distances are computed at once


def represent_rss(
    rss_dbm: np.ndarray, representation: str = "powed", *, not_heard_dbm: float = -105.0
) -> np.ndarray:
    """RSS representation of Torres-Sospedra et al. 2015 (module docstring), elementwise.

    rss_dbm : array of dBm, NaN where not heard; readings below ``not_heard_dbm`` are
    clipped to it. Returns an array of the same shape ("not heard" -> the representation of
    ``not_heard_dbm``: 0 except for "raw").
    """
    if representation not in _REPRESENTATIONS:
        raise ValueError(f"Expected representation in {_REPRESENTATIONS}, got {representation!r}")
    low = float(not_heard_dbm)
    rss = np.asarray(rss_dbm, dtype=float)
    x = np.where(np.isfinite(rss), np.maximum(rss, low), low)
    if representation == "raw":
        return x
    positive = x - low
    if representation == "positive":
        return positive
    if representation == "exponential":
        return np.exp(positive / _ALPHA) / np.exp(-low / _ALPHA)
    return positive**_BETA / (-low) ** _BETA


@dataclass(frozen=True)
class WifiEstimate:
    """Batch of WiFi fixes.

    Attributes
    ----------
    position_m : (q, 2) float, NaN where status != 0.
    floor : (q,) object, floor labels as given to ``fit``; None where status != 0.
    accuracy_m : (q,) float
        Weighted RMS distance of the chosen floor's neighbours from the estimate, at least
        ``min_accuracy_m``; NaN where status != 0.
    neighbor_indices : (q, K) int, training rows, nearest first;
        K = max(n_neighbors, floor_neighbors).
    neighbor_distances : (q, K) float, in the representation's units.
    status : (q,) int8, 0 ok, 1 nothing heard or no AP heard in common with a neighbour.
    """

    position_m: np.ndarray
    floor: np.ndarray
    accuracy_m: np.ndarray
    neighbor_indices: np.ndarray
    neighbor_distances: np.ndarray
    status: np.ndarray


class WifiKnn:
    """Weighted kNN fingerprint estimator with a weighted floor vote (scikit-learn style).

    Parameters
    ----------
    n_neighbors : int >= 1
    metric : "euclidean", "manhattan" or "braycurtis"
    representation : "raw", "positive", "exponential" or "powed" (see the module docstring)
    not_heard_dbm : float, the RSS given to APs not heard (and the floor of weaker readings).
    weighted : bool, weights ``1 / (d + eps)^weight_power`` (True) or uniform (False).
    eps : float >= 0. With 0 the weights are scikit-learn's ``weights="distance"``: a query
        at distance 0 of some neighbours takes the mean of those.
    min_accuracy_m : float >= 0, the floor of ``accuracy_m``.
    floor_neighbors : int >= 1 or None. How many neighbours vote the floor (None: the
        ``n_neighbors`` ones, the plain WkNN floor vote). The position is then the WkNN of
        the ``n_neighbors`` nearest of those neighbours that lie on the chosen floor.
    weight_power : float > 0, the power p of inverse-distance weights (seed 002 eq. 11 is
        p = 1; larger p leans on the nearest fingerprints, which lets a larger k average
        more of them without pulling the estimate to far ones).
    groups_of_floor : mapping floor label -> building (any hashable), or None. When given,
        the building is voted first (sum of its floors' votes) and the floor inside it;
        floors missing from the mapping form a building of their own. Floor labels are
        never parsed.

    Learned attributes: ``n_aps_``, ``positions_m_`` (f, 2), ``floors_`` (f,) object,
    ``floor_labels_``, ``features_`` (f, a), the shifted representation,
    ``building_of_floor_`` (n_floor_labels,) int codes.
    """

    def __init__(
        self,
        *,
        n_neighbors: int = 3,
        metric: str = "euclidean",
        representation: str = "powed",
        not_heard_dbm: float = -105.0,
        weighted: bool = True,
        eps: float = 1e-6,
        min_accuracy_m: float = 1.0,
        floor_neighbors: int | None = None,
        groups_of_floor: Mapping | None = None,
        weight_power: float = 1.0,
    ) -> None:
        self.n_neighbors = n_neighbors
        self.metric = metric
        self.representation = representation
        self.not_heard_dbm = not_heard_dbm
        self.weighted = weighted
        self.eps = eps
        self.min_accuracy_m = min_accuracy_m
        self.floor_neighbors = floor_neighbors
        self.groups_of_floor = groups_of_floor
        self.weight_power = weight_power

    def get_params(self) -> dict:
        """The settings, as keyword arguments of ``WifiKnn``."""
        return {name: getattr(self, name) for name in (
            "n_neighbors", "metric", "representation", "not_heard_dbm", "weighted", "eps",
            "min_accuracy_m", "floor_neighbors", "groups_of_floor", "weight_power")}

    @property
    def n_candidates(self) -> int:
        """K: how many neighbours a query needs (max of n_neighbors and floor_neighbors)."""
        kf = self.floor_neighbors
        return max(int(self.n_neighbors), int(kf) if kf is not None else 0)

    # ------------------------------------------------------------------ representation

    def _check_settings(self) -> None:
        if self.metric not in _METRICS:
            raise ValueError(f"Expected metric in {_METRICS}, got {self.metric!r}")
        if self.representation not in _REPRESENTATIONS:
            raise ValueError(
                f"Expected representation in {_REPRESENTATIONS}, got {self.representation!r}"
            )
        if int(self.n_neighbors) < 1:
            raise ValueError(f"Expected n_neighbors >= 1, got {self.n_neighbors}")
        if not np.isfinite(self.not_heard_dbm) or self.not_heard_dbm >= 0:
            raise ValueError(f"Expected not_heard_dbm < 0, got {self.not_heard_dbm}")
        if not self.eps >= 0:
            raise ValueError(f"Expected eps >= 0, got {self.eps}")
        if not self.min_accuracy_m >= 0:
            raise ValueError(f"Expected min_accuracy_m >= 0, got {self.min_accuracy_m}")
        if not (np.isfinite(self.weight_power) and self.weight_power > 0):
            raise ValueError(f"Expected weight_power > 0, got {self.weight_power}")
        if self.floor_neighbors is not None and int(self.floor_neighbors) < 1:
            raise ValueError(f"Expected floor_neighbors >= 1 or None, got {self.floor_neighbors}")
        if self.groups_of_floor is not None and not isinstance(self.groups_of_floor, Mapping):
            raise ValueError(
                f"Expected groups_of_floor a mapping floor -> building, got "
                f"{type(self.groups_of_floor).__name__}"
            )

    def _base(self) -> float:
        """The representation of "not heard"."""
        return float(self._represent(np.array([self.not_heard_dbm]))[0])

    def _represent(self, rss_dbm: np.ndarray) -> np.ndarray:
        return represent_rss(rss_dbm, self.representation, not_heard_dbm=self.not_heard_dbm)

    def transform(self, rss_dbm: np.ndarray) -> np.ndarray:
        """The representation of scans, (q, a) RSS in dBm (NaN = not heard) -> (q, a).

        What a peer estimator (for example scikit-learn's) should be given to reproduce
        this one's distances.
        """
        self._check_settings()
        rss = as_rss(rss_dbm, getattr(self, "n_aps_", None))
        return self._represent(rss)

    # ------------------------------------------------------------------ fit / predict

    def fit(self, rss_dbm: np.ndarray, positions_m: np.ndarray, floors: np.ndarray) -> "WifiKnn":
        """Store the survey.

        Parameters
        ----------
        rss_dbm : (f, a) float, NaN where an AP was not heard.
        positions_m : (f, 2) float, x, y of each fingerprint in metres.
        floors : (f,) labels (str or int), the floor of each fingerprint.
        """
        self._check_settings()
        rss = as_rss(rss_dbm, None)
        f = rss.shape[0]
        pos = np.asarray(positions_m, dtype=float)
        if pos.shape != (f, 2) or not np.isfinite(pos).all():
            raise ValueError(f"Expected finite positions_m of shape ({f}, 2), got {pos.shape}")
        floors_arr = np.asarray(floors, dtype=object)
        if floors_arr.shape != (f,):
            raise ValueError(f"Expected floors of shape ({f},), got {floors_arr.shape}")
        k = int(self.n_neighbors)
        if k > f:
            raise ValueError(
                f"Expected n_neighbors <= n_samples_fit, but n_neighbors = {k}, n_samples_fit = {f}"
            )
        if self.n_candidates > f:
            raise ValueError(
                f"Expected floor_neighbors <= n_samples_fit, but floor_neighbors = "
                f"{self.floor_neighbors}, n_samples_fit = {f}"
            )
        labels = list(dict.fromkeys(floors_arr.tolist()))
        code_of = {label: i for i, label in enumerate(labels)}
        groups = self.groups_of_floor or {}
        building = [groups.get(label, ("__floor__", label)) for label in labels]
        building_code = {b: i for i, b in enumerate(dict.fromkeys(building))}
        self.building_of_floor_ = np.array([building_code[b] for b in building], dtype=np.int64)
        features = self._represent(rss) - self._base()  # >= 0, 0 = not heard
        self.n_aps_ = rss.shape[1]
        self.positions_m_ = pos.copy()
        self.floors_ = floors_arr.copy()
        self.floor_labels_ = np.array(labels, dtype=object)
        self.floor_codes_ = np.array([code_of[v] for v in floors_arr.tolist()], dtype=np.int64)
        self.features_ = features
        self.sq_norm_ = np.einsum("fa,fa->f", features, features)
        self.sum_ = features.sum(axis=1)
        # Column-compressed: per AP, which fingerprints hear it; its transpose is CSR.
        self.by_ap_ = sparse.csc_matrix(features)
        # Euclidean candidates are ranked in float32 (half the memory traffic), AP-major so
        # a chunk's product reads only the rows of the APs its queries hear.
        self.features32_t_ = np.ascontiguousarray(features.T, dtype=np.float32)
        self.half_sq_norm_ = self.sq_norm_ / 2.0
        self.half_sq_norm32_ = self.half_sq_norm_.astype(np.float32)
        self.max_norm_ = float(np.sqrt(self.sq_norm_.max(initial=0.0)))
        # Where each AP is heard: its fingerprints' mean position (weighted by the signal)
        # along the survey's principal axis; the order in which queries are chunked.
        weight = features.sum(axis=0)
        centre = pos - pos.mean(axis=0)
        axis = np.linalg.svd(centre, full_matrices=False)[2][0]
        with np.errstate(invalid="ignore", divide="ignore"):
            self.ap_key_ = np.nan_to_num((features.T @ (centre @ axis)) / weight)
        return self

    def predict(self, rss_dbm: np.ndarray) -> WifiEstimate:
        """Estimate position and floor of scans, (q, a) RSS in dBm (NaN = not heard)."""
        if not hasattr(self, "features_"):
            raise ValueError("Expected a fitted WifiKnn: call fit before predict")
        rss = as_rss(rss_dbm, self.n_aps_)
        q_all = self._represent(rss) - self._base()
        idx, dist = self._neighbors_batched(q_all, self.n_candidates)
        return self._vote(q_all, idx, dist)

    def kneighbors(
        self, rss_dbm: np.ndarray, n_neighbors: int | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """(indices (q, n) int, distances (q, n) float) of the nearest fingerprints, nearest
        first, ties by training row (scikit-learn's brute-force order). n defaults to K."""
        if not hasattr(self, "features_"):
            raise ValueError("Expected a fitted WifiKnn: call fit before kneighbors")
        n = self.n_candidates if n_neighbors is None else int(n_neighbors)
        if not 1 <= n <= self.features_.shape[0]:
            raise ValueError(
                f"Expected 1 <= n_neighbors <= n_samples_fit = {self.features_.shape[0]}, got {n}"
            )
        rss = as_rss(rss_dbm, self.n_aps_)
        return self._neighbors_batched(self._represent(rss) - self._base(), n)

    def _neighbors_batched(
        self,
        q_all: np.ndarray,
        k: int,
        *,
        query_folds: np.ndarray | None = None,
        fit_folds: np.ndarray | None = None,
        exclude_of=None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """k nearest fingerprints of shifted queries, in chunks. With folds, a query never
        sees the fingerprints of its own fold (cross-validation on the fitted survey); with
        ``exclude_of`` (query rows (c,) -> (c, f) bool), never the ones it marks."""
        f = self.features_.shape[0]
        chunk = max(1, min(_CHUNK_ELEMENTS // f, _CHUNK_QUERIES))
        # Queries heard near each other share APs: chunking them together keeps the APs a
        # chunk hears (the Euclidean product's inner dimension) few. Order only; every
        # query's answer is independent of its chunk.
        order = np.argsort(self.ap_key_[np.argmax(q_all, axis=1)], kind="stable")
        idx = np.empty((q_all.shape[0], k), dtype=np.int64)
        dist = np.empty((q_all.shape[0], k))
        for start in range(0, q_all.shape[0], chunk):
            rows = order[start : start + chunk]
            exclude = None
            if query_folds is not None:
                exclude = query_folds[rows, None] == fit_folds[None, :]
            if exclude_of is not None:
                mask = exclude_of(rows)
                exclude = mask if exclude is None else exclude | mask
            idx[rows], dist[rows] = self._kneighbors(q_all[rows], k, exclude=exclude)
        return idx, dist

    # ------------------------------------------------------------------ internals

    def _euclidean_ranking(self, Q: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
        """(c, width) values ``|x|^2 / 2 - q.x`` that order a query's fingerprints like
        ``|q - x|^2 = |q|^2 - 2 q.x + |x|^2`` does, inf beyond the f fingerprints, and (c,)
        bounds of their rounding error."""
        c, f = Q.shape[0], self.features_.shape[0]
        rank = np.empty((c, width), dtype=np.float32)
        rank[:, f:] = np.inf
        # A float32 BLAS product over the APs the chunk hears only (q.x has no other terms);
        # for one query it is a product of ~20 rows, cheaper than a sparse product's setup.
        heard = np.flatnonzero((Q > 0).any(axis=0))
        n_terms = heard.size
        np.matmul(np.asarray(Q[:, heard], dtype=np.float32), self.features32_t_[heard],
                  out=rank[:, :f])
        np.subtract(self.half_sq_norm32_[None, :], rank[:, :f], out=rank[:, :f])
        # Every term of q.x is >= 0, so a sum of n products of rounded inputs is within
        # (n + 3) u q.x of the exact one (any summation order), q.x <= |q| max|x|; rounding
        # |x|^2 / 2 and the difference add u (|x|^2 / 2 + q.x) each. A margin on top.
        u = np.finfo(np.float32).eps / 2.0
        q_norm = np.sqrt(np.einsum("ca,ca->c", Q, Q))
        tol = (n_terms + 8) * u * (self.max_norm_**2 / 2.0 + q_norm * self.max_norm_)
        return rank, tol

    def _ranking(self, Q: np.ndarray) -> np.ndarray:
        """(c, f) values that order the fingerprints like the metric does (Manhattan and
        Bray-Curtis)."""
        heard_cols = np.flatnonzero((Q > 0).any(axis=0))
        q_sum = Q.sum(axis=1)
        # Manhattan numerator: u + v - 2 sum(min(u, v)) over the APs both hear.
        both_min = np.zeros((Q.shape[0], self.features_.shape[0]))
        Qc = sparse.csc_matrix(Q)
        X = self.by_ap_
        for j in heard_cols:
            q_rows = Qc.indices[Qc.indptr[j] : Qc.indptr[j + 1]]
            q_vals = Qc.data[Qc.indptr[j] : Qc.indptr[j + 1]]
            x_rows = X.indices[X.indptr[j] : X.indptr[j + 1]]
            if x_rows.size == 0:
                continue
            x_vals = X.data[X.indptr[j] : X.indptr[j + 1]]
            both_min[np.ix_(q_rows, x_rows)] += np.minimum(q_vals[:, None], x_vals[None, :])
        total = q_sum[:, None] + self.sum_[None, :]
        manhattan = total - 2.0 * both_min
        if self.metric == "manhattan":
            return manhattan
        # Bray-Curtis: sum|u - v| / sum|u + v| on the unshifted representation u = U + base.
        base = self._base()
        denominator = total + 2.0 * Q.shape[1] * base
        if base < 0:  # raw dBm: every value is <= 0, so |u + v| = -(u + v)
            denominator = -denominator
        with np.errstate(divide="ignore", invalid="ignore"):
            return manhattan / denominator

    def _exact_distances(self, Q: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """Distances from each query to its selected fingerprints, computed directly."""
        base = self._base()
        X = self.features_[idx]  # (c, k, a)
        diff = Q[:, None, :] - X
        if self.metric == "euclidean":
            return np.sqrt(np.einsum("cka,cka->ck", diff, diff))
        manhattan = np.abs(diff).sum(axis=2)
        if self.metric == "manhattan":
            return manhattan
        denominator = np.abs(Q[:, None, :] + X + 2.0 * base).sum(axis=2)
        with np.errstate(divide="ignore", invalid="ignore"):
            return manhattan / denominator

    def _kneighbors(
        self, Q: np.ndarray, k: int, *, exclude: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        f = self.features_.shape[0]
        if k >= f:  # every fingerprint (as before: a fold exclusion cannot leave k of them)
            part = np.broadcast_to(np.arange(f), (Q.shape[0], f)).copy()
        elif self.metric == "euclidean":
            blocks = max(_RANK_BLOCKS, k)
            rank, tol = self._euclidean_ranking(Q, blocks * -(-f // blocks))
            if exclude is not None:
                rank[:, :f][exclude] = np.inf
            rows, cols = _candidates_of_k_nearest(rank, k, tol, blocks=blocks)
            return self._nearest_candidates(Q, rows, cols, k)
        else:
            rank = self._ranking(Q)
            rank[np.isnan(rank)] = np.inf  # only ratios (Bray-Curtis) can be 0/0
            if exclude is not None:
                rank[exclude] = np.inf
            part = _k_smallest_lowest_index(rank, k)
        dist = self._exact_distances(Q, part)
        order = _sort_rows(dist, part)
        rows = np.arange(Q.shape[0])[:, None]
        return part[rows, order], dist[rows, order]

    def _nearest_candidates(
        self, Q: np.ndarray, rows: np.ndarray, cols: np.ndarray, k: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """Per query row, the k candidates (rows[i], cols[i]) nearest by the exact distance,
        ties by fingerprint index: (c, k) indices and distances, nearest first.

        The candidates are first ranked again in float64 over the APs each query hears
        (as ``_candidates_of_k_nearest`` does, with float64's rounding), so the exact
        distances (all APs) are computed for little more than the k nearest.
        """
        heard = Q > 0
        m = max(1, int(heard.sum(axis=1).max()))
        ap = np.argsort(~heard, axis=1, kind="stable")[:, :m]  # heard APs first
        q_ap = np.take_along_axis(Q, ap, axis=1)  # 0 past the heard ones
        dot = np.einsum("pm,pm->p", q_ap[rows], self.features_[cols[:, None], ap[rows]])
        rank = self.half_sq_norm_[cols] - dot
        u = np.finfo(float).eps / 2.0
        q_norm = np.sqrt(np.einsum("ca,ca->c", Q, Q))
        tol = (m + 8) * u * (self.max_norm_**2 / 2.0 + q_norm * self.max_norm_)
        order = np.lexsort((rank, rows))
        counts = np.bincount(rows, minlength=Q.shape[0])
        first = np.cumsum(counts) - counts
        kth = rank[order[first + k - 1]]
        keep = rank <= kth[rows] + 2.0 * tol[rows]
        rows, cols = rows[keep], cols[keep]
        dist = np.empty(rows.size)
        for start in range(0, rows.size, _PAIR_CHUNK):
            sl = slice(start, start + _PAIR_CHUNK)
            diff = Q[rows[sl]] - self.features_[cols[sl]]
            dist[sl] = np.sqrt(np.einsum("na,na->n", diff, diff))
        order = np.lexsort((cols, dist, rows))
        counts = np.bincount(rows, minlength=Q.shape[0])
        first = np.cumsum(counts) - counts
        pick = order[first[:, None] + np.arange(k)[None, :]]
        return cols[pick], dist[pick]

    def _weights(self, dist: np.ndarray) -> np.ndarray:
        if not self.weighted:
            return np.ones_like(dist)
        eps = float(self.eps)
        p = float(self.weight_power)
        if eps > 0:
            return 1.0 / (dist + eps) ** p
        zero = dist == 0
        with np.errstate(divide="ignore"):
            w = 1.0 / dist**p
        return np.where(zero.any(axis=1, keepdims=True), zero.astype(float), w)

    def _vote(self, Q: np.ndarray, idx: np.ndarray, dist: np.ndarray) -> WifiEstimate:
        kf = self.floor_neighbors
        w = self._weights(dist)
        return _vote_arrays(
            Q,
            idx,
            dist,
            w=np.where(np.isfinite(w), w, 0.0),
            k=int(self.n_neighbors),
            floor_k=int(kf) if kf is not None else int(self.n_neighbors),
            features=self.features_,
            positions_m=self.positions_m_,
            floor_codes=self.floor_codes_,
            floor_labels=self.floor_labels_,
            building_of_floor=self.building_of_floor_ if self.groups_of_floor else None,
            min_accuracy_m=float(self.min_accuracy_m),
        )


def _vote_arrays(
    Q, idx, dist, *, w, k, floor_k, features, positions_m, floor_codes, floor_labels,
    building_of_floor, min_accuracy_m, with_accuracy=True, shares=None,
) -> WifiEstimate:
    """Floor (and building) vote and on-floor WkNN position from sorted neighbour lists.

    idx, dist, w : (q, K) with K >= max(k, floor_k), nearest first. The floor is the
    weighted vote of the first ``floor_k`` (inside the voted building when
    ``building_of_floor`` is given); the position the weighted mean of the first ``k``
    neighbours on that floor (WkNN, seed 002 eq. 11 with ``W = 1 / (D + eps)``).
    shares : optional (q, K) bool, whether neighbour j hears an AP the query hears
    (precomputed when many settings are voted from one neighbour list).
    """
    n_q = idx.shape[0]
    codes = floor_codes[idx]
    votes = np.zeros((n_q, floor_labels.size))
    np.add.at(
        votes,
        (np.repeat(np.arange(n_q), floor_k), codes[:, :floor_k].ravel()),
        w[:, :floor_k].ravel(),
    )
    if building_of_floor is not None:
        n_b = int(building_of_floor.max()) + 1
        b_votes = votes @ (building_of_floor[:, None] == np.arange(n_b)[None, :])
        building = np.argmax(b_votes, axis=1)
        votes = np.where(building_of_floor[None, :] == building[:, None], votes, -1.0)
    chosen = np.argmax(votes, axis=1)
    on = codes == chosen[:, None]
    use = on & (np.cumsum(on, axis=1) <= k)
    w_floor = w * use
    total = w_floor.sum(axis=1)
    pos = positions_m[idx]  # (q, K, 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        est = np.einsum("qk,qkd->qd", w_floor, pos) / total[:, None]
        if with_accuracy:
            spread = np.einsum("qk,qk->q", w_floor, np.sum((pos - est[:, None, :]) ** 2, axis=2))
            accuracy = np.maximum(np.sqrt(spread / total), min_accuracy_m)
        else:
            accuracy = np.full(n_q, np.nan)

    heard = Q > 0
    if shares is None:
        shares = _shares(Q, features, idx[:, :k])
    status = np.where(heard.any(axis=1) & shares[:, :k].any(axis=1) & (total > 0), 0, 1)
    bad = status != 0
    est[bad] = np.nan
    accuracy[bad] = np.nan
    floor = floor_labels[chosen].astype(object)
    floor[bad] = None
    return WifiEstimate(
        position_m=est,
        floor=floor,
        accuracy_m=accuracy,
        neighbor_indices=idx,
        neighbor_distances=dist,
        status=status.astype(np.int8),
    )


def _shares(Q: np.ndarray, features: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """(q, n) bool: whether fingerprint idx[i, j] hears some AP that query i hears."""
    heard = (Q > 0).astype(np.float64)
    return np.einsum("qa,qka->qk", heard, (features[idx] > 0)) > 0


def _candidates_of_k_nearest(
    rank: np.ndarray, k: int, tol: np.ndarray, *, blocks: int
) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of every entry that may be among its row's k smallest exact values.

    rank : (c, s * blocks), each entry within ``tol`` (c,) of the exact value, inf where
    there is no candidate. Column j belongs to block j % blocks (strided, so that runs of
    similar fingerprints, such as a survey's repeated scans, spread over many blocks). The
    k-th smallest of a row's block minima, t, has k entries <= t, so the k-th smallest
    exact value is <= t + tol, and each of the k smallest (and everything tied with them)
    is <= t + 2 tol in ``rank``: those are kept. Only the blocks whose minimum passes are
    looked at; a reduction and a small partition replace a partition of the whole row.
    """
    c, width = rank.shape
    by_block = rank.reshape(c, width // blocks, blocks)
    minima = by_block.min(axis=1)
    t = np.partition(minima, k - 1, axis=1)[:, k - 1]
    limit = (t + 2.0 * tol).astype(rank.dtype)
    # Rounding the limit to the rank's type may lower it by an ulp: step up once.
    limit = np.nextafter(limit, np.inf)
    b_row, b_col = np.nonzero(minima <= limit[:, None])
    values = by_block[b_row, :, b_col]
    hit, offset = np.nonzero((values <= limit[b_row, None]) & (values < np.inf))
    return b_row[hit], offset * blocks + b_col[hit]


def _k_smallest_lowest_index(rank: np.ndarray, k: int) -> np.ndarray:
    """Per row, the k columns of smallest rank; ties at the k-th value go to the lowest
    column index (as scikit-learn's brute-force search does), so the neighbours of
    duplicated fingerprints are reproducible. rank : (c, f) -> (c, k) int.

    Works on a window of the k + 32 smallest; rows whose ties reach past the window (many
    identical fingerprints) are redone on the whole row.
    """
    c, f = rank.shape
    kk = min(f, k + 32)
    cand = np.argpartition(rank, kk - 1, axis=1)[:, :kk]
    r_c = np.take_along_axis(rank, cand, axis=1)
    chosen, inside = _pick_with_ties(r_c, cand, k)
    if kk < f and not inside.all():
        redo = np.flatnonzero(~inside)
        full = np.broadcast_to(np.arange(f), (redo.size, f))
        chosen[redo], _ = _pick_with_ties(rank[redo], full, k)
    return chosen


def _pick_with_ties(r_c: np.ndarray, cand: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """k of the candidates (c, w): all below the k-th value, then the tied ones by index.
    Also returns whether some candidate lies beyond the ties (so none is missing)."""
    kth = np.partition(r_c, k - 1, axis=1)[:, k - 1 : k]
    # Values within rounding of the k-th one are ties (the products behind them may round
    # differently for equal fingerprints).
    slack = 1e-12 * np.abs(kth)
    below = r_c < kth - slack
    beyond = r_c > kth + slack
    group = np.where(below, 0, np.where(beyond, 2, 1))
    key = group * (cand.max(initial=0) + 1) + np.where(group == 1, cand, 0)
    order = np.argsort(key, axis=1, kind="stable")[:, :k]
    return np.take_along_axis(cand, order, axis=1), beyond.any(axis=1)


def _sort_rows(dist: np.ndarray, index: np.ndarray) -> np.ndarray:
    """Per-row order by distance, ties by fingerprint index (stable and reproducible)."""
    order = np.argsort(index, axis=1, kind="stable")
    rows = np.arange(dist.shape[0])[:, None]
    by_dist = np.argsort(dist[rows, order], axis=1, kind="stable")
    return order[rows, by_dist]


# ---------------------------------------------------------------------- model selection

#: Candidate settings of :func:`select_wifi_knn` (a grid: every combination is scored).
#: "raw" is only tried with Bray-Curtis: Euclidean and Manhattan distances on "raw" equal
#: those on "positive" (a common shift), so the pair would be scored twice.
DEFAULT_SELECTION_GRID: dict[str, tuple] = {
    "metric": ("euclidean", "manhattan", "braycurtis"),
    "representation": ("powed", "exponential"),
    "n_neighbors": (1, 2, 3, 4, 5, 7, 9, 11, 13, 15, 20),
    "weighted": (True, False),
    "weight_power": (1.0, 2.0, 3.0),
    "floor_neighbors": (None,),
}
#: A floor miss counts like this many metres of horizontal error in the selection score.
FLOOR_MISS_PENALTY_M = 20.0
#: Side of the square cells (m) whose scans stay in one cross-validation fold (CV_CELL_M).
CV_CELL_M = 4.0
#: Live devices read several dB off the surveyor's: each validation scan gets an offset of
#: N(0, this^2) dB. 3 dB (the simulated devices' spread) left UJIIndoorLoc's building 2
#: choosing a gain-sensitive model (Manhattan on "exponential") 39 % worse on its phones
#: than the best; 6 dB picks within 0.5 % there and moves no other set much (bench/wifi_selection.py).
LIVE_DEVICE_OFFSET_SIGMA_DB = 3.0
#: Share of the buffered validation scans with no buffer (only the scan itself left out).
BUFFER_NONE_SHARE = 0.25


def cv_groups(
    positions_m: np.ndarray,
    floors: np.ndarray,
    *,
    cell_m: float = 4.0,
    rp_ids: np.ndarray | None = None,
    walks: np.ndarray | None = None,
) -> np.ndarray:
    """(f,) int group of each survey scan for grouped K-fold: scans that must stay together.

    A live scan is taken somewhere the survey did not stand, later, often with another
    device; a validation scan that meets near-duplicates of itself (the other scans of its
    reference point, or the scans a metre away on the same walk) is placed far better than
    any live scan will be, and the selection then picks a small k for it (issue 10 item 5:
    5.9 m predicted, 13.4 m measured). So scans are joined (connected components) when
    they share a floor and a square cell of side ``cell_m`` (the floor's grid, origin at
    0), a reference point (``rp_ids``, None entries join nothing) or a walk (``walks``, a
    survey session or walk id; None entries join nothing). Codes are 0..g-1 in order of
    first appearance.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    pos = np.asarray(positions_m, dtype=float)
    f = pos.shape[0]
    floors_arr = np.asarray(floors, dtype=object)
    if pos.shape != (f, 2) or floors_arr.shape != (f,):
        raise ValueError(f"Expected positions_m (f, 2) and floors (f,), got {pos.shape}, {floors_arr.shape}")
    if not (np.isfinite(cell_m) and cell_m > 0):
        raise ValueError(f"Expected cell_m > 0, got {cell_m}")
    cells = np.floor(pos / float(cell_m)).astype(np.int64)
    keys: list[list] = [[("cell", fl, cx, cy) for fl, (cx, cy) in zip(floors_arr.tolist(), cells.tolist())]]
    for name, values in (("rp", rp_ids), ("walk", walks)):
        if values is None:
            continue
        arr = np.asarray(values, dtype=object)
        if arr.shape != (f,):
            raise ValueError(f"Expected {name} ids of shape ({f},), got {arr.shape}")
        keys.append([None if v is None else (name, v) for v in arr.tolist()])
    code: dict = {}
    scan, node = [], []
    for column in keys:
        for i, key in enumerate(column):
            if key is not None:
                scan.append(i)
                node.append(f + code.setdefault(key, len(code)))
    n = f + len(code)
    graph = coo_matrix((np.ones(len(scan)), (scan, node)), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    first = {}
    return np.array([first.setdefault(lab, len(first)) for lab in labels[:f].tolist()], dtype=np.int64)


def _device_offsets_db(sigma_db: float, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """((n, 1) RSS offsets of live devices, (n,) bool nominal): N(0, s^2) with s = sigma_db
    for half of them (nominal) and 2 sigma_db for the other half (most phones read within a
    few dB of the surveyor's, some much further: a heavy-tailed scale mixture)."""
    nominal = rng.random(n) < 0.5
    scale = np.where(nominal, 1.0, 2.0) * float(sigma_db)
    return (scale * rng.standard_normal(n))[:, None], nominal


def live_distances_m(
    positions_m: np.ndarray,
    floors: np.ndarray,
    *,
    rng: np.random.Generator | int | None = None,
    n_points: int = 4000,
    reach: float = 1.5,
) -> np.ndarray:
    """A sample of how far a live scan stands from the nearest surveyed position (m).

    Live scans come from anywhere on the surveyed floors, not from the survey's points.
    Per floor, ``n_points`` x (its share of the scans) points are drawn uniformly in the
    bounding box of its surveyed positions; those within ``reach`` x the median spacing
    (distance from a surveyed position to the nearest other one) of some surveyed position
    are kept as the floor's walkable area (room interiors away from the surveyed doors,
    courtyards and unsurveyed wings fall out), and their distances to the nearest surveyed
    position are returned, (n,) float. With 1.5 the mean is within 5 % of the test
    points' on the simulated sites and 0.9-1.6x it on UJIIndoorLoc's buildings (1.8 / 4.6 /
    2.8 m against 1.2 / 2.8 / 2.5 m).
    """
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(rng)
    pos = np.asarray(positions_m, dtype=float)
    floors_arr = np.asarray(floors, dtype=object)
    out = []
    labels = list(dict.fromkeys(floors_arr.tolist()))
    for label in labels:
        on = floors_arr == label
        points = np.unique(np.round(pos[on], 2), axis=0)
        if points.shape[0] < 2:
            continue
        tree = cKDTree(points)
        spacing = float(np.median(tree.query(points, k=2)[0][:, 1]))
        n = max(100, int(round(n_points * on.mean())))
        low, high = points.min(axis=0), points.max(axis=0)
        sample = low + rng.random((n, 2)) * (high - low)
        d = tree.query(sample)[0]
        out.append(d[d <= reach * spacing])
    return np.concatenate(out) if out else np.zeros(0)


def _buffer_exclusion(pos, floors_arr, q_rows, radius_m, *, rp_ids=None, walks=None):
    """(exclude_of, fewest left): the buffered leave-one-out of :func:`select_wifi_knn`.
    Validation scan i (survey row ``q_rows[i]``) never meets itself, the scans of its
    floor closer than ``radius_m[i]``, nor those of its reference point or walk."""
    floor_codes = np.unique(floors_arr.astype(str), return_inverse=True)[1]

    def codes(values):
        if values is None:
            return None
        arr = np.asarray(values, dtype=object)
        if arr.shape != floors_arr.shape:
            raise ValueError(f"Expected ids of shape {floors_arr.shape}, got {arr.shape}")
        lookup: dict = {}
        return np.array([-1 - i if v is None else lookup.setdefault(v, len(lookup))
                         for i, v in enumerate(arr.tolist())], dtype=np.int64)

    rp, walk = codes(rp_ids), codes(walks)
    r2 = np.asarray(radius_m, dtype=float) ** 2

    def exclude_of(rows: np.ndarray) -> np.ndarray:
        q = q_rows[rows]
        d2 = ((pos[q, None, :] - pos[None, :, :]) ** 2).sum(axis=2)
        out = (floor_codes[q, None] == floor_codes[None, :]) & (d2 < r2[rows, None])
        out[np.arange(q.size), q] = True
        for c in (rp, walk):
            if c is not None:
                out |= c[q, None] == c[None, :]
        return out

    fewest = pos.shape[0]
    nearest_m = np.full(q_rows.size, np.inf)
    for start in range(0, q_rows.size, 256):
        rows = np.arange(start, min(start + 256, q_rows.size))
        allowed = ~exclude_of(rows)
        fewest = min(fewest, int(allowed.sum(axis=1).min()))
        q = q_rows[rows]
        same = allowed & (floor_codes[q, None] == floor_codes[None, :])
        d2 = ((pos[q, None, :] - pos[None, :, :]) ** 2).sum(axis=2)
        nearest_m[rows] = np.sqrt(np.where(same, d2, np.inf).min(axis=1))
    return exclude_of, fewest, nearest_m


def score_wifi_grid(
    rss_dbm: np.ndarray,
    positions_m: np.ndarray,
    floors: np.ndarray,
    test_rss_dbm: np.ndarray,
    test_positions_m: np.ndarray,
    test_floors: np.ndarray,
    *,
    candidates: Mapping[str, tuple] | None = None,
    floor_miss_penalty_m: float = FLOOR_MISS_PENALTY_M,
    groups_of_floor: Mapping | None = None,
    not_heard_dbm: float = -105.0,
    eps: float = 1e-6,
) -> list[dict]:
    """Every fixed setting of the selection grid fitted on the survey and scored on a test
    set, with the selection's score (MDE + penalty x floor miss rate): the reference a
    selection is measured against ("the best fixed setting of the grid on the test set").
    One dict per combination (``params``, ``score``, ``mde_m``, ``floor_hit_rate``,
    ``failed_rate``), in grid order."""
    grid = _selection_grid(candidates)
    rss = as_rss(rss_dbm, None)
    pos = np.asarray(positions_m, dtype=float)
    floors_arr = np.asarray(floors, dtype=object)
    k_max = max([int(k) for k in grid["n_neighbors"]]
                + [int(kf) for kf in grid["floor_neighbors"] if kf is not None])
    return _grid_rows(
        grid, rss, pos, floors_arr, None, np.asarray(test_positions_m, dtype=float),
        np.asarray(test_floors, dtype=object), query_folds=None, fit_folds=None, k_max=k_max,
        floor_miss_penalty_m=floor_miss_penalty_m, groups_of_floor=groups_of_floor,
        not_heard_dbm=not_heard_dbm, eps=eps, min_accuracy_m=0.0, queries_rss=test_rss_dbm)


def _selection_grid(candidates: Mapping[str, tuple] | None) -> dict[str, tuple]:
    grid = dict(DEFAULT_SELECTION_GRID)
    if candidates is not None:
        unknown = set(candidates) - set(grid)
        if unknown:
            raise ValueError(f"Expected candidate keys among {sorted(grid)}, got {sorted(unknown)}")
        grid.update({key: tuple(value) for key, value in candidates.items()})
    for key, values in grid.items():
        if len(values) == 0:
            raise ValueError(f"Expected at least one candidate {key}, got none")
    return grid


def select_wifi_knn(
    rss_dbm: np.ndarray,
    positions_m: np.ndarray,
    floors: np.ndarray,
    *,
    groups: np.ndarray | None = None,
    walks: np.ndarray | None = None,
    validation: str = "buffer",
    cell_m: float | None = None,
    device_offset_sigma_db: float = LIVE_DEVICE_OFFSET_SIGMA_DB,
    candidates: Mapping[str, tuple] | None = None,
    folds: int = 5,
    rng: np.random.Generator | int | None = None,
    max_queries: int | None = 2000,
    floor_miss_penalty_m: float = FLOOR_MISS_PENALTY_M,
    groups_of_floor: Mapping | None = None,
    not_heard_dbm: float = -105.0,
    eps: float = 1e-6,
    min_accuracy_m: float = 1.0,
) -> tuple[WifiKnn, dict]:
    """Choose WkNN settings for one site by a test-like validation on its survey, then fit
    them on the whole survey.

    METHODS.md ("WiFi fingerprinting"): no single k / metric wins on every building, so the
    site chooses them from its own survey. Every combination of ``candidates`` (a grid over
    "metric", "representation", "n_neighbors", "weighted", "weight_power",
    "floor_neighbors"; missing keys
    take :data:`DEFAULT_SELECTION_GRID`) is scored on validation scans of the survey, each
    matched against the fingerprints it is allowed to meet:

    - **validation="buffer"** (default; issue 10 item 5). A live scan stands somewhere the
      survey did not, typically a metre or two from the nearest surveyed point, and comes
      from another device. Testing a survey scan against the rest of its survey instead
      meets near-duplicates (its reference point's other scans, its walk's neighbours a
      metre away) and picked k = 3-5 with 5.9 m predicted where the real test gave 13.4 m.
      So: (1) :func:`live_distances_m` samples how far live scans stand from the survey
      (uniform over each floor's surveyed area); (2) each validation scan gets a buffer of
      random radius (none for ``BUFFER_NONE_SHARE`` of them, else uniform up to twice the
      95th percentile of the live distances) inside which it meets no fingerprint of its
      floor, nor any of its walk (``walks``), and an RSS offset of
      ``device_offset_sigma_db`` x N(0, 1) dB on every AP it hears (another device), or
      twice that for half of them (phones far off the surveyor's: what is minimised guards
      against them; ``expected_*``, the estimate of the live error, leaves them out);
      (3) every figure is read at the live distances (:func:`_at_live_distances`: the
      per-scan score as a function of the distance to the nearest fingerprint met, averaged
      over the live sample), a covariate-shift correction of the estimate.
    - **validation="folds"**: grouped K-fold. Groups are connected components of scans that
      share a ``cell_m`` cell of one floor, a reference point (``groups``) or a walk
      (:func:`cv_groups`); with ``cell_m`` ~0 and no walks this is the old grouping by
      reference point, whose estimate was overconfident on one-scan-per-point surveys.
    - **Score** = mean over the validation scans of (2D error in m + ``floor_miss_penalty_m``
      if the floor is wrong) = MDE + penalty x floor miss rate. A scan the model cannot
      place (status 1) counts as a floor miss with a horizontal error of the penalty.
      The lowest score wins; ties go to the earlier combination of the grid.
    - **Speed.** The survey is represented and indexed once per (metric, representation);
      the K = max k nearest out-of-fold neighbours of each validation scan are found once
      and every (k, weighting, floor_neighbors) is voted from that sorted list. Only
      ``max_queries`` scans (uniform random without replacement; None = all) are used as
      validation scans, each still matched against all other-fold fingerprints: on
      UJIIndoorLoc (19,861 scans, 520 APs) 2000 scans keep the whole search to a few tens of
      seconds on 2 cores, and MDE differences between the best settings exceed the
      subsampling noise (~0.1 m).

    Parameters
    ----------
    rss_dbm : (f, a) float, NaN where not heard. positions_m : (f, 2) m. floors : (f,) labels.
    groups : (f,) hashable, reference-point id of each scan, or None (folds only).
    walks : (f,) hashable, the survey walk or session of each scan, or None.
    validation : "buffer" or "folds"; cell_m : the folds' cell side (default ``CV_CELL_M``).
    device_offset_sigma_db : float >= 0, the validation scans' device offset (buffer only).
    folds : int >= 2, at most the number of groups (folds only).
    rng : numpy Generator or seed (fold assignment and query subsample).
    groups_of_floor, not_heard_dbm, eps, min_accuracy_m : fixed settings of every candidate
        (see :class:`WifiKnn`).

    Returns
    -------
    (model, report) : ``WifiKnn`` with the best settings fitted on all scans, and a dict
    with ``params`` (the chosen settings), ``score``, ``mde_m``, ``floor_hit_rate``,
    ``failed_rate`` of the winner, ``expected_score`` / ``expected_mde_m`` /
    ``expected_floor_hit_rate`` (the estimate of the live figures; the same as the plain
    ones for folds), ``validation``, ``live_distance_m``, ``n_scans``, ``n_groups``, ``n_queries``, ``folds``,
    ``floor_miss_penalty_m`` and ``candidates`` (one dict per combination, best first).
    """
    rng = np.random.default_rng(rng)
    grid = _selection_grid(candidates)
    if not floor_miss_penalty_m >= 0:
        raise ValueError(f"Expected floor_miss_penalty_m >= 0, got {floor_miss_penalty_m}")

    rss = as_rss(rss_dbm, None)
    f = rss.shape[0]
    pos = np.asarray(positions_m, dtype=float)
    floors_arr = np.asarray(floors, dtype=object)
    if pos.shape != (f, 2):
        raise ValueError(f"Expected positions_m of shape ({f}, 2), got {pos.shape}")
    if floors_arr.shape != (f,):
        raise ValueError(f"Expected floors of shape ({f},), got {floors_arr.shape}")
    folds = int(folds)
    if validation not in ("buffer", "folds"):
        raise ValueError(f"Expected validation 'buffer' or 'folds', got {validation!r}")
    k_values = [int(k) for k in grid["n_neighbors"]]
    kf_values = [None if kf is None else int(kf) for kf in grid["floor_neighbors"]]
    k_max = max(k_values + [kf for kf in kf_values if kf is not None])
    if max_queries is not None and f > int(max_queries):
        q_rows = np.sort(rng.choice(f, int(max_queries), replace=False))
    else:
        q_rows = np.arange(f)
    truth_pos = pos[q_rows]
    truth_floor = floors_arr[q_rows]
    walks_used = walks is not None
    query_folds = fit_folds = exclude_of = None
    live = None
    if validation == "folds":
        if cell_m is None:
            cell_m = CV_CELL_M
        group_of_scan = cv_groups(pos, floors_arr, cell_m=cell_m, rp_ids=groups, walks=walks)
        if walks_used and group_of_scan.max() + 1 < folds:
            # Fewer walks than folds: folds by place only (a walk then spans several folds).
            group_of_scan = cv_groups(pos, floors_arr, cell_m=cell_m, rp_ids=groups)
            walks_used = False
        n_groups = int(group_of_scan.max()) + 1 if f else 0
        if not 2 <= folds <= n_groups:
            raise ValueError(f"Expected 2 <= folds <= n_groups = {n_groups}, got {folds}")
        fold_of_group = np.empty(n_groups, dtype=np.int64)
        fold_of_group[rng.permutation(n_groups)] = np.arange(n_groups) % folds
        fit_folds = fold_of_group[group_of_scan]
        query_folds = fit_folds[q_rows]
        smallest_outside = f - np.bincount(fit_folds, minlength=folds).max()
    else:
        live = live_distances_m(pos, floors_arr, rng=rng)
        # Buffers of every size, from none (the scan's reference-point twins stay) to twice
        # the far end of the live distances, so errors are seen at every distance a live
        # scan may stand from the survey.
        top = 2.0 * float(np.quantile(live, 0.95)) if live.size else 0.0
        radius_m = np.where(rng.random(q_rows.size) < BUFFER_NONE_SHARE, 0.0,
                            rng.uniform(0.0, top, q_rows.size))
        exclude_of, smallest_outside, nearest_m = _buffer_exclusion(
            pos, floors_arr, q_rows, radius_m, rp_ids=None, walks=walks)
        n_groups = int(q_rows.size)
    if k_max > smallest_outside:
        raise ValueError(
            f"Expected every candidate k <= the scans a validation scan may meet "
            f"({smallest_outside}), got k = {k_max}"
        )

    queries_rss = nominal = None
    if validation == "buffer" and device_offset_sigma_db:
        offsets_db, nominal = _device_offsets_db(device_offset_sigma_db, q_rows.size, rng)
        queries_rss = rss[q_rows] + offsets_db
    rows = _grid_rows(
        grid, rss, pos, floors_arr, q_rows, truth_pos, truth_floor, query_folds=query_folds,
        fit_folds=fit_folds, k_max=k_max, floor_miss_penalty_m=floor_miss_penalty_m,
        groups_of_floor=groups_of_floor, not_heard_dbm=not_heard_dbm, eps=eps,
        min_accuracy_m=min_accuracy_m, exclude_of=exclude_of,
        expected_at=None if live is None else (nearest_m, live),
        queries_rss=queries_rss, nominal=nominal)
    scores = np.array([row["score"] for row in rows])
    best = rows[int(np.argmin(scores))]
    order = np.argsort(scores, kind="stable")
    model = WifiKnn(
        **best["params"], not_heard_dbm=not_heard_dbm, eps=eps, min_accuracy_m=min_accuracy_m,
        groups_of_floor=groups_of_floor,
    ).fit(rss, pos, floors_arr)
    report = {
        "params": dict(best["params"]),
        "score": best["score"],
        "mde_m": best["mde_m"],
        "floor_hit_rate": best["floor_hit_rate"],
        "failed_rate": best["failed_rate"],
        # The estimate of the live error: devices within device_offset_sigma_db only.
        "expected_score": best.get("expected_score", best["score"]),
        "expected_mde_m": best.get("expected_mde_m", best["mde_m"]),
        "expected_floor_hit_rate": best.get("expected_floor_hit_rate", best["floor_hit_rate"]),
        "n_scans": int(f),
        "n_groups": int(n_groups),
        "validation": validation,
        "cell_m": None if cell_m is None else float(cell_m),
        "live_distance_m": None if live is None or not live.size else
            {"mean": float(live.mean()), "p50": float(np.median(live)), "p95": float(np.quantile(live, 0.95))},
        "walks_used": bool(walks_used),
        "n_queries": int(q_rows.size),
        "folds": folds,
        "floor_miss_penalty_m": float(floor_miss_penalty_m),
        "candidates": [rows[i] for i in order],
    }
    return model, report


def _grid_rows(grid, rss, pos, floors_arr, q_rows, truth_pos, truth_floor, *, query_folds, fit_folds, k_max,
               floor_miss_penalty_m, groups_of_floor, not_heard_dbm, eps, min_accuracy_m,
               queries_rss=None, exclude_of=None, expected_at=None, nominal=None) -> list[dict]:
    """One score row per combination of ``grid``: each query (survey rows ``q_rows``, or
    the scans ``queries_rss`` when given) voted from its ``k_max`` nearest fingerprints,
    out of its own fold when folds are given."""
    k_values = [int(k) for k in grid["n_neighbors"]]
    kf_values = [None if kf is None else int(kf) for kf in grid["floor_neighbors"]]
    rows: list[dict] = []
    for metric, representation in itertools.product(grid["metric"], grid["representation"]):
        if representation == "raw" and metric != "braycurtis":
            continue
        model = WifiKnn(
            n_neighbors=1, metric=metric, representation=representation,
            not_heard_dbm=not_heard_dbm, eps=eps, min_accuracy_m=min_accuracy_m,
            groups_of_floor=groups_of_floor,
        ).fit(rss, pos, floors_arr)
        if queries_rss is None:
            Q = model.features_[q_rows]
        else:
            Q = model._represent(as_rss(queries_rss, model.n_aps_)) - model._base()
        idx, dist = model._neighbors_batched(Q, k_max, query_folds=query_folds, fit_folds=fit_folds,
                                             exclude_of=exclude_of)
        shares = _shares(Q, model.features_, idx)
        weightings = [(False, 1.0)] if False in grid["weighted"] else []
        if True in grid["weighted"]:
            weightings = [(True, float(p)) for p in grid["weight_power"]] + weightings
        for weighted, power in weightings:
            model.weighted, model.weight_power = weighted, power
            w = model._weights(dist)
            w = np.where(np.isfinite(w), w, 0.0)
            for k, kf in itertools.product(k_values, kf_values):
                if kf is not None and (kf == k or (kf < k and None in kf_values)):
                    continue  # the same vote as floor_neighbors=None, or a smaller floor vote
                est = _vote_arrays(
                    Q, idx, dist, w=w, k=k, floor_k=k if kf is None else kf,
                    features=model.features_, positions_m=model.positions_m_,
                    floor_codes=model.floor_codes_, floor_labels=model.floor_labels_,
                    building_of_floor=model.building_of_floor_ if groups_of_floor else None,
                    min_accuracy_m=0.0, with_accuracy=False, shares=shares,
                )
                rows.append(_score_row(
                    est, truth_pos, truth_floor, floor_miss_penalty_m, expected_at=expected_at, nominal=nominal,
                    params=
                    {"n_neighbors": k, "metric": metric, "representation": representation,
                     "weighted": weighted, "weight_power": power, "floor_neighbors": kf},
                ))
    return rows


def _score_row(est: WifiEstimate, truth_pos, truth_floor, penalty_m: float, *, params: dict,
               expected_at=None, nominal=None) -> dict:
    """Scores of one setting. With ``expected_at = (nearest_m, live_m)`` every figure is
    its expectation at live distances (:func:`_at_live_distances`), else the plain mean.
    With ``nominal`` (q,) bool, ``expected_*`` are the same figures over those scans only
    (the estimate of the test error), while ``score`` (what is minimised) uses all."""
    ok = est.status == 0
    err = np.linalg.norm(est.position_m - truth_pos, axis=1)
    miss = ~ok | (est.floor != truth_floor)
    per_scan = np.where(ok, err, penalty_m) + penalty_m * miss
    if expected_at is None:
        def mean(v, where=None):
            v = v if where is None else v[where]
            return float(v.mean()) if v.size else float("nan")
    else:
        def mean(v, where=None):
            return _at_live_distances(v, *expected_at, where=where)
    row = {
        "params": params,
        "score": mean(per_scan),
        "mde_m": mean(err, ok),
        "floor_hit_rate": 1.0 - mean(miss.astype(float)),
        "failed_rate": 1.0 - mean(ok.astype(float)),
    }
    if nominal is not None:
        row.update({
            "expected_score": mean(per_scan, nominal),
            "expected_mde_m": mean(err, ok & nominal),
            "expected_floor_hit_rate": 1.0 - mean(miss.astype(float), nominal),
        })
    return row


def _at_live_distances(values, nearest_m, live_m, *, where=None, bins: int = 8) -> float:
    """E[value] at a live scan's distance from the survey.

    values : (q,) per validation scan; nearest_m : (q,) distance from each validation scan
    to the nearest surveyed position it was allowed to meet; live_m : a sample of live
    distances (:func:`live_distances_m`). The validation scans are binned by ``nearest_m``
    (quantiles), each bin's mean value placed at its mean distance, and the curve read by
    linear interpolation (flat past its ends) at every live distance: the covariate-shift
    correction of a regression on the one feature that differs (Sugiyama et al. 2007,
    importance-weighted cross-validation, with the weights replaced by the curve)."""
    v = np.asarray(values, dtype=float)
    d = np.asarray(nearest_m, dtype=float)
    keep = np.isfinite(d) if where is None else (np.isfinite(d) & where)
    v, d = v[keep], d[keep]
    if v.size == 0:
        return float("nan")
    order = np.argsort(d, kind="stable")
    parts = [p for p in np.array_split(order, min(bins, v.size)) if p.size]
    centre = np.array([d[p].mean() for p in parts])
    level = np.array([v[p].mean() for p in parts])
    centre, first = np.unique(centre, return_index=True)
    return float(np.interp(live_m, centre, level[first]).mean())


# --------------------------------------------------------------------------- the method

#: Below this many scans a cross-validated choice of k / metric / representation is noise.
MIN_SCANS_TO_SELECT = 60
#: k where the survey is too small to choose one and none is set.
DEFAULT_NEIGHBORS = 3


def scan_groups(survey: Survey) -> np.ndarray:
    """Each survey scan's reference point: its rp_id, else its floor and position."""
    return np.array([rp if rp is not None else f"{floor}:{x:.2f}:{y:.2f}"
                     for rp, floor, (x, y) in zip(survey.scan_rp_ids.tolist(), survey.scan_floors.tolist(),
                                                  survey.scan_positions_m.tolist())], dtype=object)


class WifiLocator:
    """``wifi``: weighted kNN on the site's survey scans with a floor vote (:class:`WifiKnn`).

    wifi_neighbors : int or None. None: with at least ``MIN_SCANS_TO_SELECT`` scans, k,
        metric, representation and weighting are chosen by grouped cross-validation on the
        survey (:func:`select_wifi_knn`); with fewer, k = 3 on the defaults. An int fixes k
        (the cross-validation still chooses the rest).
    Covariance: isotropic from the neighbours' weighted spread (``WifiEstimate.accuracy_m``).
    NO_SIGNAL where nothing in common was heard; NOT_FITTED without scans or APs.
    """

    kind = "wifi"
    requires_survey = True

    def __init__(self, *, wifi_neighbors: int | None = None):
        self.wifi_neighbors = wifi_neighbors

    def get_params(self) -> dict:
        return {"wifi_neighbors": self.wifi_neighbors}

    def fit(self, survey: Survey) -> "WifiLocator":
        k = self.wifi_neighbors
        if k is not None and int(k) < 1:
            raise ValueError(f"Expected wifi_neighbors >= 1 or None, got {k}")
        self.n_aps_ = survey.rss_dbm.shape[1]
        self.knn_, self.selection_ = None, None
        f = survey.n_scans
        if f == 0 or self.n_aps_ == 0:
            return self
        buildings = dict(survey.floor_buildings or {})
        # Building, then floor, then position where the site has several buildings.
        groups_of_floor = buildings if len(set(buildings.values())) > 1 else None
        if f >= MIN_SCANS_TO_SELECT:
            # Scans of one reference point stay together in the folds.
            candidates = None if k is None else {"n_neighbors": (int(k),)}
            # Buffered validation (select_wifi_knn): validation scans meet the survey only
            # beyond a buffer, and their errors are read at live scans' distances.
            self.knn_, self.selection_ = select_wifi_knn(
                survey.rss_dbm, survey.scan_positions_m, survey.scan_floors, groups=scan_groups(survey),
                candidates=candidates, groups_of_floor=groups_of_floor, rng=0)
        else:
            self.knn_ = WifiKnn(n_neighbors=min(int(k or DEFAULT_NEIGHBORS), f),
                                groups_of_floor=groups_of_floor).fit(
                survey.rss_dbm, survey.scan_positions_m, survey.scan_floors)
        return self

    def predict(self, batch: ScanBatch) -> Estimate:
        from app.estimation.fusion import isotropic_covariance

        if not hasattr(self, "n_aps_"):
            raise ValueError("Expected a fitted WifiLocator: call fit before predict")
        rss = as_rss(batch.rss_dbm, self.n_aps_)
        n, a = rss.shape
        if self.knn_ is None:
            return Estimate.failed(n, a, STATUS.NOT_FITTED, label="wifi")
        estimate = self.knn_.predict(rss)
        ok = estimate.status == 0
        heard = np.isfinite(rss)
        position = np.column_stack([estimate.position_m, np.full(n, np.nan)])
        return Estimate(
            position_m=np.where(ok[:, None], position, np.nan),
            covariance_m2=np.where(ok[:, None, None], isotropic_covariance(estimate.accuracy_m), np.nan),
            status=np.where(ok, STATUS.OK, STATUS.NO_SIGNAL).astype(np.int8),
            method=np.full(n, "wifi", dtype=object), used_mask=heard & ok[:, None], nlos_mask=np.zeros_like(heard),
            los_only=np.zeros(n, dtype=bool), floor=np.where(ok, estimate.floor, None).astype(object),
            quality={"aps_heard": heard.sum(axis=1).astype(float)},
        )
