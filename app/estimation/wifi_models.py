"""Reference-point (RP) classifiers for WiFi fingerprinting and seed 001's WiFi/UWB selection.

Seed 001 (UWB trilateration + WiFi fingerprinting in mixed LOS/NLOS) classifies a scan to
the reference point it was most likely taken at, and uses the classifier's **accuracy per
reference point** (eq. 1: correct predictions / predictions at that RP, computed offline)
to decide online whether to trust the WiFi fix or the LOS-filtered UWB trilateration
(Algorithm 1): WiFi when ``accuracy(predicted RP) > tau`` or fewer than 3 LOS anchors.

Three classifiers share one interface, ``fit(rss_dbm, rp_ids, positions_m, floors)`` and
``predict_rp(rss_dbm) -> RpPrediction(rp_index, position_m, floor, confidence)``:

- :class:`MlpRpClassifier`: seed 001's 4-layer DNN (512-256-128-64, ReLU).
- :class:`KnnRpClassifier`: weighted kNN vote over RPs (seed 002 eq. 11 weights).
- :class:`GaussianRpClassifier`: seed 002 §7.3.2's probabilistic method (Horus-like):
  per-AP Gaussian at each RP, maximum-likelihood RP.

Pure numpy / scikit-learn, batch first; RSS in dBm with NaN for "not heard".
"""

from __future__ import annotations

from abc import ABC, abstractmethod

from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from app.estimation.checks import as_rss
from app.estimation.contract import STATUS, Estimate, ScanBatch, Survey
from app.estimation.wifi import WifiKnn, represent_rss

__all__ = [
    "RP_CLASSIFIERS",
    "RpLocator",
    "GaussianRpClassifier",
    "KnnRpClassifier",
    "MlpRpClassifier",
    "RpPrediction",
    "choose_tau",
    "cross_val_predict_rp",
    "rp_accuracy_by_cv",
    "select_wifi_or_uwb",
]

_LOG_2PI = float(np.log(2.0 * np.pi))


class RpPrediction(NamedTuple):
    """Batch of RP classifications (unpacks as ``index, position, floor, confidence``).

    rp_index : (q,) int, row of ``rp_ids_`` of the chosen RP.
    position_m : (q, 2) float, that RP's position (NaN if fitted without positions).
    floor : (q,) object, that RP's floor (None if fitted without floors).
    confidence : (q,) float in [0, 1], the classifier's score of the chosen RP (MLP class
        probability, kNN vote share, Gaussian posterior with a uniform prior).
    """

    rp_index: np.ndarray
    position_m: np.ndarray
    floor: np.ndarray
    confidence: np.ndarray


class _RpClassifier(ABC):
    """Shared fit/predict plumbing: the RP table and input checks.

    Learned attributes: ``rp_ids_`` (r,) object, in order of first appearance;
    ``rp_positions_m_`` (r, 2), the mean position of each RP's scans; ``rp_floors_`` (r,)
    object, the most common floor of its scans; ``n_aps_``.
    """

    def fit(
        self,
        rss_dbm: np.ndarray,
        rp_ids: np.ndarray,
        positions_m: np.ndarray | None = None,
        floors: np.ndarray | None = None,
    ):
        """Learn from a radio map: rss_dbm (n, a) dBm, NaN = not heard; rp_ids (n,) RP of
        each scan; positions_m (n, 2) m and floors (n,) optional (what predict_rp returns)."""
        rss = as_rss(rss_dbm, None)
        n = rss.shape[0]
        ids = np.asarray(rp_ids, dtype=object)
        if ids.shape != (n,):
            raise ValueError(f"Expected rp_ids of shape ({n},), got {ids.shape}")
        labels = list(dict.fromkeys(ids.tolist()))
        if len(labels) < 2:
            raise ValueError(f"Expected at least 2 reference points, got {len(labels)}")
        code_of = {label: i for i, label in enumerate(labels)}
        codes = np.array([code_of[v] for v in ids.tolist()], dtype=np.int64)
        r = len(labels)
        counts = np.bincount(codes, minlength=r)
        if positions_m is None:
            rp_pos = np.full((r, 2), np.nan)
        else:
            pos = np.asarray(positions_m, dtype=float)
            if pos.shape != (n, 2) or not np.isfinite(pos).all():
                raise ValueError(f"Expected finite positions_m of shape ({n}, 2), got {pos.shape}")
            rp_pos = np.zeros((r, 2))
            np.add.at(rp_pos, codes, pos)
            rp_pos /= counts[:, None]
        rp_floor = np.full(r, None, dtype=object)
        if floors is not None:
            fl = np.asarray(floors, dtype=object)
            if fl.shape != (n,):
                raise ValueError(f"Expected floors of shape ({n},), got {fl.shape}")
            tallies: list[dict] = [{} for _ in range(r)]
            for c, label in zip(codes.tolist(), fl.tolist()):
                tallies[c][label] = tallies[c].get(label, 0) + 1
            for c, tally in enumerate(tallies):
                rp_floor[c] = max(tally, key=tally.get)
        self.rp_ids_ = np.array(labels, dtype=object)
        self.rp_positions_m_ = rp_pos
        self.rp_floors_ = rp_floor
        self.n_aps_ = rss.shape[1]
        self._fit(rss, codes)
        return self

    def predict_rp(self, rss_dbm: np.ndarray) -> RpPrediction:
        """Classify scans (q, a) dBm, NaN = not heard, to reference points."""
        if not hasattr(self, "rp_ids_"):
            raise ValueError(f"Expected a fitted {type(self).__name__}: call fit before predict_rp")
        rss = as_rss(rss_dbm, self.n_aps_)
        index, confidence = self._predict(rss)
        return RpPrediction(
            rp_index=index,
            position_m=self.rp_positions_m_[index],
            floor=self.rp_floors_[index],
            confidence=confidence,
        )

    @abstractmethod
    def _fit(self, rss: np.ndarray, codes: np.ndarray) -> None:
        """Learn from scans (n, a) and their RP codes (n,) into rp_ids_."""

    @abstractmethod
    def _predict(self, rss: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(RP code (q,), confidence (q,)) of scans (q, a)."""


class MlpRpClassifier(_RpClassifier):
    """Seed 001's DNN: 4 hidden layers of 512, 256, 128 and 64 ReLU units, softmax over RPs,
    input the RSS of every AP in a Torres-Sospedra 2015 representation ("positive" by
    default: dB above ``not_heard_dbm``, 0 = not heard), standardised per AP with the
    radio map's mean and spread (on the 4-AP LOS hall, "powed" inputs squash the weak
    readings and the DNN fell from ~41 % to ~15 % RP hits).

    Substitution: seed 001 regularises with dropout 0.3, which scikit-learn's
    ``MLPClassifier`` lacks; L2 weight decay (``alpha``) and early stopping on a stratified
    ``validation_fraction`` of the radio map play its part (seed 001 §5.2 itself shows the
    DNN's result depends mostly on how long it is trained). Early stopping is turned off
    when some RP has fewer than 2 scans (the stratified split would fail).

    Learned: ``model_`` (the fitted ``MLPClassifier``), ``mean_`` and ``scale_`` (a,) of
    the input standardisation, plus the RP table.
    """

    def __init__(
        self,
        *,
        hidden_layer_sizes: tuple[int, ...] = (512, 256, 128, 64),
        representation: str = "positive",
        not_heard_dbm: float = -105.0,
        alpha: float = 1e-4,
        learning_rate_init: float = 1e-3,
        batch_size: int = 128,
        max_iter: int = 300,
        early_stopping: bool = True,
        validation_fraction: float = 0.1,
        n_iter_no_change: int = 20,
        random_state: int | None = 0,
    ) -> None:
        self.hidden_layer_sizes = hidden_layer_sizes
        self.representation = representation
        self.not_heard_dbm = not_heard_dbm
        self.alpha = alpha
        self.learning_rate_init = learning_rate_init
        self.batch_size = batch_size
        self.max_iter = max_iter
        self.early_stopping = early_stopping
        self.validation_fraction = validation_fraction
        self.n_iter_no_change = n_iter_no_change
        self.random_state = random_state

    def _features(self, rss: np.ndarray) -> np.ndarray:
        x = represent_rss(rss, self.representation, not_heard_dbm=self.not_heard_dbm)
        return (x - self.mean_) / self.scale_

    def _fit(self, rss: np.ndarray, codes: np.ndarray) -> None:
        import warnings

        from sklearn.exceptions import ConvergenceWarning
        from sklearn.neural_network import MLPClassifier

        counts = np.bincount(codes)
        early = bool(self.early_stopping) and counts.min() >= 2
        x = represent_rss(rss, self.representation, not_heard_dbm=self.not_heard_dbm)
        self.mean_ = x.mean(axis=0)
        spread = x.std(axis=0)
        self.scale_ = np.where(spread > 0, spread, 1.0)  # an AP never heard stays 0
        model = MLPClassifier(
            hidden_layer_sizes=tuple(self.hidden_layer_sizes),
            activation="relu",
            alpha=self.alpha,
            learning_rate_init=self.learning_rate_init,
            batch_size=min(int(self.batch_size), rss.shape[0]),
            max_iter=self.max_iter,
            early_stopping=early,
            validation_fraction=self.validation_fraction,
            n_iter_no_change=self.n_iter_no_change,
            random_state=self.random_state,
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            model.fit(self._features(rss), codes)
        self.model_ = model

    def _predict(self, rss: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        proba = np.zeros((rss.shape[0], self.rp_ids_.size))
        proba[:, self.model_.classes_] = self.model_.predict_proba(self._features(rss))
        index = np.argmax(proba, axis=1)
        return index, proba[np.arange(index.size), index]


class KnnRpClassifier(_RpClassifier):
    """Weighted kNN vote over reference points: the k nearest scans (``WifiKnn``'s batched
    search, same metric / representation options) vote for their RP with weights
    ``1 / (d + eps)^weight_power`` (seed 002 eq. 11); the RP with the largest vote wins
    (ties: the RP first seen in the radio map). confidence = its share of the vote.

    Learned: ``knn_`` (the fitted ``WifiKnn``), ``codes_`` (n,) RP of each scan.
    """

    def __init__(
        self,
        *,
        n_neighbors: int = 5,
        metric: str = "braycurtis",
        representation: str = "powed",
        not_heard_dbm: float = -105.0,
        eps: float = 1e-6,
        weight_power: float = 1.0,
    ) -> None:
        self.n_neighbors = n_neighbors
        self.metric = metric
        self.representation = representation
        self.not_heard_dbm = not_heard_dbm
        self.eps = eps
        self.weight_power = weight_power

    def _fit(self, rss: np.ndarray, codes: np.ndarray) -> None:
        self.knn_ = WifiKnn(
            n_neighbors=self.n_neighbors, metric=self.metric, representation=self.representation,
            not_heard_dbm=self.not_heard_dbm, eps=self.eps, weight_power=self.weight_power,
        ).fit(rss, np.zeros((rss.shape[0], 2)), np.zeros(rss.shape[0], dtype=object))
        self.codes_ = codes

    def _predict(self, rss: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        idx, dist = self.knn_.kneighbors(rss)
        w = self.knn_._weights(dist)
        w = np.where(np.isfinite(w), w, 0.0)
        q, k = idx.shape
        votes = np.zeros((q, self.rp_ids_.size))
        np.add.at(votes, (np.repeat(np.arange(q), k), self.codes_[idx].ravel()), w.ravel())
        index = np.argmax(votes, axis=1)
        total = votes.sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            confidence = np.where(total > 0, votes[np.arange(q), index] / total, 0.0)
        return index, confidence


class GaussianRpClassifier(_RpClassifier):
    """Probabilistic fingerprinting, seed 002 §7.3.2 (Horus, Youssef and Agrawala 2005).

    Offline, each AP a at each RP r gets a Gaussian N(mu_ra, sigma_ra^2) with the maximum-
    likelihood mean and variance of its scans there (eqs. 15 and 16). "Not heard" is not
    dropped: it is the value ``not_heard_dbm`` (readings below it are clipped to it), so an
    AP never heard at an RP has mean ``not_heard_dbm`` and the smallest spread, and a scan
    that hears it there is unlikely. sigma_ra is floored at ``min_std_db`` (few scans per
    RP give a zero or tiny variance). Online, the RP of maximum likelihood (eq. 17, the APs
    taken as independent) wins:

        log L(q, r) = sum_a [ -log sigma_ra - log(2 pi) / 2 - (x_qa - mu_ra)^2 / (2 sigma_ra^2) ]

    computed for all (scan, RP) pairs by matrix products. confidence = the posterior of the
    winner with a uniform prior (softmax of log L); with hundreds of independent APs it is
    close to 0 or 1, so read it as a ranking, not a calibrated probability.

    Learned: ``mean_db_`` (r, a) and ``std_db_`` (r, a), in dB above ``not_heard_dbm``.
    """

    def __init__(self, *, not_heard_dbm: float = -105.0, min_std_db: float = 2.0) -> None:
        self.not_heard_dbm = not_heard_dbm
        self.min_std_db = min_std_db

    def _db(self, rss: np.ndarray) -> np.ndarray:
        # dB above the "not heard" value: 0 = not heard; keeps the squares small.
        return represent_rss(rss, "positive", not_heard_dbm=self.not_heard_dbm)

    def _fit(self, rss: np.ndarray, codes: np.ndarray) -> None:
        if not self.min_std_db > 0:
            raise ValueError(f"Expected min_std_db > 0, got {self.min_std_db}")
        x = self._db(rss)
        r = self.rp_ids_.size
        counts = np.bincount(codes, minlength=r).astype(float)
        total = np.zeros((r, x.shape[1]))
        np.add.at(total, codes, x)
        mean = total / counts[:, None]  # eq. 15
        sq = np.zeros_like(total)
        np.add.at(sq, codes, (x - mean[codes]) ** 2)
        std = np.sqrt(sq / counts[:, None])  # eq. 16 (the ML estimate, 1/q)
        self.mean_db_ = mean
        self.std_db_ = np.maximum(std, float(self.min_std_db))

    def log_likelihood(self, rss_dbm: np.ndarray) -> np.ndarray:
        """(q, r) log-likelihood of each scan at each RP (eq. 17 summed over APs)."""
        if not hasattr(self, "mean_db_"):
            raise ValueError("Expected a fitted GaussianRpClassifier: call fit first")
        x = self._db(as_rss(rss_dbm, self.n_aps_))
        inv_var = 1.0 / self.std_db_**2  # (r, a)
        quad = (x**2) @ inv_var.T - 2.0 * x @ (self.mean_db_ * inv_var).T
        quad += np.einsum("ra,ra->r", self.mean_db_**2, inv_var)[None, :]
        const = -np.log(self.std_db_).sum(axis=1) - 0.5 * x.shape[1] * _LOG_2PI
        return const[None, :] - 0.5 * quad

    def _predict(self, rss: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ll = self.log_likelihood(rss)
        index = np.argmax(ll, axis=1)
        best = ll[np.arange(index.size), index]
        confidence = 1.0 / np.exp(ll - best[:, None]).sum(axis=1)
        return index, confidence


# ------------------------------------------------------------------ accuracy per RP (eq. 1)


def cross_val_predict_rp(
    classifier_factory: Callable[[], _RpClassifier],
    rss_dbm: np.ndarray,
    rp_ids: np.ndarray,
    *,
    folds: int = 5,
    rng: np.random.Generator | int | None = None,
    positions_m: np.ndarray | None = None,
    floors: np.ndarray | None = None,
) -> dict:
    """Out-of-fold RP predictions for every scan of a radio map.

    Folds are stratified by RP: each RP's scans are shuffled and dealt round-robin to the
    ``folds`` folds (from a random starting fold), so every RP stays in the training part
    (a classifier can only name RPs it was trained on) while no scan is ever predicted by a
    model that saw it. ``classifier_factory()`` returns a fresh, unfitted classifier.

    Returns a dict of (n,) arrays: ``predicted`` (RP ids, object), ``confidence``,
    ``position_m`` (n, 2), ``floor`` and ``fold``.
    """
    rng = np.random.default_rng(rng)
    rss = as_rss(rss_dbm, None)
    n = rss.shape[0]
    ids = np.asarray(rp_ids, dtype=object)
    if ids.shape != (n,):
        raise ValueError(f"Expected rp_ids of shape ({n},), got {ids.shape}")
    folds = int(folds)
    if folds < 2 or folds > n:
        raise ValueError(f"Expected 2 <= folds <= n_scans = {n}, got {folds}")
    fold = np.empty(n, dtype=np.int64)
    by_rp: dict = {}
    for i, label in enumerate(ids.tolist()):
        by_rp.setdefault(label, []).append(i)
    for rows in by_rp.values():
        rows = np.array(rows)[rng.permutation(len(rows))]
        fold[rows] = (np.arange(rows.size) + rng.integers(folds)) % folds
    pos = None if positions_m is None else np.asarray(positions_m, dtype=float)
    fl = None if floors is None else np.asarray(floors, dtype=object)
    predicted = np.empty(n, dtype=object)
    confidence = np.full(n, np.nan)
    position = np.full((n, 2), np.nan)
    floor_out = np.full(n, None, dtype=object)
    for j in range(folds):
        test = fold == j
        if not test.any():
            continue
        train = ~test
        model = classifier_factory().fit(
            rss[train], ids[train],
            None if pos is None else pos[train], None if fl is None else fl[train],
        )
        out = model.predict_rp(rss[test])
        predicted[test] = model.rp_ids_[out.rp_index]
        confidence[test] = out.confidence
        position[test] = out.position_m
        floor_out[test] = out.floor
    return {"predicted": predicted, "confidence": confidence, "position_m": position,
            "floor": floor_out, "fold": fold}


def rp_accuracy_by_cv(
    classifier_factory: Callable[[], _RpClassifier],
    rss_dbm: np.ndarray,
    rp_ids: np.ndarray,
    *,
    folds: int = 5,
    rng: np.random.Generator | int | None = None,
    by: str = "true",
    predictions: dict | None = None,
) -> dict:
    """Accuracy per reference point, seed 001 eq. 1, from out-of-fold predictions
    (:func:`cross_val_predict_rp`), so it is never the training accuracy.

    ``by="true"`` (eq. 1 as written): of the scans taken at RP r, the fraction classified
    as r. ``by="predicted"``: of the scans classified as r, the fraction taken at r (what
    the selection rule asks online: "is a prediction of r right?"); NaN for an RP never
    predicted. ``predictions``: reuse a :func:`cross_val_predict_rp` result.

    Returns {rp id: accuracy in [0, 1]} for every RP of ``rp_ids``.
    """
    if by not in ("true", "predicted"):
        raise ValueError(f"Expected by in ('true', 'predicted'), got {by!r}")
    ids = np.asarray(rp_ids, dtype=object)
    if predictions is None:
        predictions = cross_val_predict_rp(classifier_factory, rss_dbm, ids, folds=folds, rng=rng)
    predicted = np.asarray(predictions["predicted"], dtype=object)
    if predicted.shape != ids.shape:
        raise ValueError(f"Expected predictions for {ids.shape} scans, got {predicted.shape}")
    correct = predicted == ids
    out: dict = {}
    for label in dict.fromkeys(ids.tolist()):
        at = (ids == label) if by == "true" else (predicted == label)
        out[label] = float(correct[at].mean()) if at.any() else float("nan")
    return out


# ------------------------------------------------------------------ WiFi / UWB selection


def select_wifi_or_uwb(
    predicted_rp_accuracy: np.ndarray, los_count: np.ndarray, *, tau: float
) -> np.ndarray:
    """Seed 001 Algorithm 1's selection: use the WiFi fix when the accuracy (eq. 1) of the
    predicted RP exceeds ``tau`` **or** fewer than 3 anchors are LOS (no Filtered_LSS
    solution); otherwise the LOS-filtered UWB trilateration.

    predicted_rp_accuracy : (n,) float, accuracy of each report's predicted RP; NaN
        (unknown) never exceeds tau. los_count : (n,) int, LOS anchors of each report.
    Returns use_wifi : (n,) bool.
    """
    acc = np.asarray(predicted_rp_accuracy, dtype=float)
    los = np.asarray(los_count)
    if acc.ndim != 1 or los.shape != acc.shape:
        raise ValueError(
            f"Expected predicted_rp_accuracy and los_count of one shape (n,), got "
            f"{acc.shape} and {los.shape}"
        )
    if np.isnan(float(tau)):
        raise ValueError(f"Expected a number tau (inf allowed), got {tau}")
    with np.errstate(invalid="ignore"):
        return (acc > tau) | (los < 3)


def choose_tau(
    predicted_rp_accuracy: np.ndarray,
    los_count: np.ndarray,
    wifi_error_m: np.ndarray,
    uwb_error_m: np.ndarray,
    *,
    candidates: np.ndarray | None = None,
) -> tuple[float, dict]:
    """The tau of :func:`select_wifi_or_uwb` that minimises the mean error of the selected
    fixes on out-of-fold survey data.

    Inputs per survey report (n,): the accuracy of its out-of-fold predicted RP (from
    :func:`rp_accuracy_by_cv` on the training folds), its LOS anchor count, the error of
    the out-of-fold WiFi fix and of the Filtered_LSS fix (NaN allowed where fewer than 3
    anchors are LOS: WiFi is used there whatever tau). Candidates default to -inf ("always
    WiFi") and every distinct accuracy (tau = a: WiFi only above a), which covers every
    distinct split; ties go to the largest tau (trust WiFi least).

    Returns (tau, report) with ``mean_error_m``, ``wifi_fraction`` of the chosen tau and
    ``curve``: [(tau, mean_error_m), ...].
    """
    acc = np.asarray(predicted_rp_accuracy, dtype=float)
    los = np.asarray(los_count)
    e_wifi = np.asarray(wifi_error_m, dtype=float)
    e_uwb = np.asarray(uwb_error_m, dtype=float)
    n = acc.shape[0] if acc.ndim == 1 else -1
    if n < 1 or any(a.shape != (n,) for a in (los, e_wifi, e_uwb)):
        raise ValueError(
            f"Expected four arrays of one shape (n,), got {acc.shape}, {los.shape}, "
            f"{e_wifi.shape}, {e_uwb.shape}"
        )
    if not np.isfinite(e_wifi).all():
        raise ValueError("Expected finite wifi_error_m, got NaN or inf")
    if not np.isfinite(e_uwb[los >= 3]).all():
        raise ValueError("Expected finite uwb_error_m wherever los_count >= 3, got NaN or inf")
    if candidates is None:
        taus = np.concatenate([[-np.inf], np.unique(acc[np.isfinite(acc)])])
    else:
        taus = np.unique(np.asarray(candidates, dtype=float))
    curve = []
    for tau in taus:
        use = select_wifi_or_uwb(acc, los, tau=float(tau))
        curve.append((float(tau), float(np.where(use, e_wifi, e_uwb).mean())))
    errors = np.array([c[1] for c in curve])
    best = int(np.flatnonzero(errors == errors.min())[-1])
    tau = curve[best][0]
    return tau, {
        "tau": tau,
        "mean_error_m": curve[best][1],
        "wifi_fraction": float(select_wifi_or_uwb(acc, los, tau=tau).mean()),
        "curve": curve,
    }


def leave_one_out_rp_accuracy(predicted: np.ndarray, correct: np.ndarray) -> np.ndarray:
    """Each scan's predicted-RP accuracy (eq. 1 "by predicted") counted without the scan
    itself, NaN where no other scan was predicted as that RP: with a few scans per RP the
    accuracy counted with the scan rewards exactly the scans it was right on, and a tau chosen
    on it would trust WiFi too much.

    predicted : (n,) object RP ids (out-of-fold); correct : (n,) bool. Returns (n,) float.
    """
    totals: dict = {}
    for rp, ok in zip(predicted.tolist(), correct.tolist()):
        n, right = totals.get(rp, (0, 0))
        totals[rp] = (n + 1, right + int(ok))
    out = np.full(len(predicted), np.nan)
    for i, (rp, ok) in enumerate(zip(predicted.tolist(), correct.tolist())):
        n, right = totals[rp]
        if n > 1:
            out[i] = (right - int(ok)) / (n - 1)
    return out


# --------------------------------------------------------------------------- the methods

#: Reference-point classifiers by name (seed 001's DNN, a kNN vote, seed 002's Gaussian ML).
RP_CLASSIFIERS = {"dnn": MlpRpClassifier, "knn": KnnRpClassifier, "gauss": GaussianRpClassifier}


class RpLocator:
    """``wifi_dnn``, ``wifi_rp_knn``, ``wifi_gauss``: a scan classified to a reference point
    (seed 001), positioned there.

    classifier : "dnn", "knn" or "gauss" (:data:`RP_CLASSIFIERS`).
    min_accuracy_m : the spread of a point classifier that is always right (m).
    Covariance: isotropic with sigma = ``min_accuracy_m / max(acc, 0.1)`` where acc is the
    predicted RP's out-of-fold accuracy (eq. 1 by predicted; a point right 90 % of the time
    is believed within about a grid step), ``3 min_accuracy_m`` where unknown.
    Quality: ``rp_id``, ``rp_accuracy`` (what seed 001's selection compares with tau),
    ``confidence``. Learned: ``classifier_``, ``rp_accuracy_`` {rp: acc}, ``out_of_fold_``
    (:func:`cross_val_predict_rp` on the survey, 3 folds), ``scan_rp_ids_``.
    NO_SIGNAL where nothing was heard; NOT_FITTED with fewer than 2 reference points.
    """

    kind = "wifi"
    requires_survey = True

    def __init__(self, *, classifier: str = "dnn", min_accuracy_m: float = 1.0):
        self.classifier = classifier
        self.min_accuracy_m = min_accuracy_m

    def get_params(self) -> dict:
        return {"classifier": self.classifier, "min_accuracy_m": self.min_accuracy_m}

    def fit(self, survey: Survey) -> "RpLocator":
        from app.estimation.wifi import scan_groups

        if self.classifier not in RP_CLASSIFIERS:
            raise ValueError(f"Expected classifier in {sorted(RP_CLASSIFIERS)}, got {self.classifier!r}")
        self.n_aps_ = survey.rss_dbm.shape[1]
        self.classifier_ = None
        labels = scan_groups(survey)
        self.scan_rp_ids_ = labels
        self.scan_positions_m_ = survey.scan_positions_m
        if survey.n_scans == 0 or self.n_aps_ == 0 or len(set(labels.tolist())) < 2:
            return self
        factory = RP_CLASSIFIERS[self.classifier]
        self.classifier_ = factory().fit(survey.rss_dbm, labels, survey.scan_positions_m, survey.scan_floors)
        self.out_of_fold_ = cross_val_predict_rp(factory, survey.rss_dbm, labels, folds=3, rng=0,
                                                 positions_m=survey.scan_positions_m, floors=survey.scan_floors)
        self.rp_accuracy_ = rp_accuracy_by_cv(factory, survey.rss_dbm, labels, by="predicted",
                                              predictions=self.out_of_fold_)
        return self

    def predict(self, batch: ScanBatch) -> Estimate:
        from app.estimation.fusion import isotropic_covariance

        if not hasattr(self, "n_aps_"):
            raise ValueError("Expected a fitted RpLocator: call fit before predict")
        rss = as_rss(batch.rss_dbm, self.n_aps_)
        n, a = rss.shape
        if self.classifier_ is None:
            return Estimate.failed(n, a, STATUS.NOT_FITTED, label="wifi")
        heard = np.isfinite(rss)
        ok = heard.any(axis=1)
        prediction = self.classifier_.predict_rp(rss)
        rp = self.classifier_.rp_ids_[prediction.rp_index]
        accuracy = np.array([self.rp_accuracy_.get(r, np.nan) for r in rp.tolist()], dtype=float)
        spread = float(self.min_accuracy_m)
        sigma = np.where(np.isfinite(accuracy), spread / np.maximum(np.nan_to_num(accuracy), 0.1), 3.0 * spread)
        position = np.column_stack([prediction.position_m, np.full(n, np.nan)])
        return Estimate(
            position_m=np.where(ok[:, None], position, np.nan),
            covariance_m2=np.where(ok[:, None, None], isotropic_covariance(sigma), np.nan),
            status=np.where(ok, STATUS.OK, STATUS.NO_SIGNAL).astype(np.int8),
            method=np.full(n, "wifi", dtype=object), used_mask=heard, nlos_mask=np.zeros_like(heard),
            los_only=np.zeros(n, dtype=bool), floor=np.where(ok, prediction.floor, None).astype(object),
            quality={"rp_id": np.array([str(r) for r in rp.tolist()], dtype=object),
                     "rp_accuracy": accuracy, "confidence": prediction.confidence.astype(float)},
        )
