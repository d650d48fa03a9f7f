"""Covariance-weighted fusion of two independent 2D position estimates (beyond the papers).

Seed 001 switches hard between the UWB and the WiFi position. With both estimates and their
covariances at hand, the minimum-variance combination of independent estimates is

    P = (P1^-1 + P2^-1)^-1,    x = P (P1^-1 x1 + P2^-1 x2)

(the information form of the Kalman update). When the two disagree beyond what their
covariances allow (Mahalanobis distance of x1 - x2 under P1 + P2 above a chi-square gate),
they are not estimates of the same point — one is wrong, typically a WiFi fix in the
neighbouring room — and the tighter estimate is kept alone.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.stats import chi2

__all__ = ["FusedEstimate", "fuse_positions", "isotropic_covariance"]


@dataclass(frozen=True)
class FusedEstimate:
    """position_m (n, 2); covariance_m2 (n, 2, 2); fused (n,) bool: both estimates were
    combined (False: they were inconsistent and the tighter one was kept, or one was
    missing); mahalanobis (n,) of x1 - x2."""

    position_m: np.ndarray
    covariance_m2: np.ndarray
    fused: np.ndarray
    mahalanobis: np.ndarray


@lru_cache(maxsize=8)
def _gate(probability: float) -> float:
    """The chi-square (2 dof) quantile of the consistency gate (scipy's ppf costs ~1 ms)."""
    return float(chi2.ppf(probability, 2))


def isotropic_covariance(accuracy_m: np.ndarray) -> np.ndarray:
    """(n, 2, 2) covariance of a 1-sigma horizontal radius (DRMS): sigma_x^2 = sigma_y^2 = r^2 / 2."""
    r = np.asarray(accuracy_m, dtype=float).reshape(-1)
    out = np.zeros((r.size, 2, 2))
    out[:, 0, 0] = out[:, 1, 1] = r**2 / 2.0
    return out


def fuse_positions(x1_m, P1_m2, x2_m, P2_m2, *, gate_probability: float = 0.999) -> FusedEstimate:
    """Fuse estimate 1 and estimate 2, row by row.

    Parameters
    ----------
    x1_m, x2_m : (n, 2) float, NaN rows where an estimate is missing.
    P1_m2, P2_m2 : (n, 2, 2) float, symmetric positive definite where present.
    gate_probability : chi-square (2 dof) quantile of the consistency gate.
    """
    x1 = np.atleast_2d(np.asarray(x1_m, dtype=float))
    x2 = np.atleast_2d(np.asarray(x2_m, dtype=float))
    P1 = np.asarray(P1_m2, dtype=float).reshape(-1, 2, 2)
    P2 = np.asarray(P2_m2, dtype=float).reshape(-1, 2, 2)
    n = x1.shape[0]
    if x1.shape != (n, 2) or x2.shape != (n, 2) or P1.shape[0] != n or P2.shape[0] != n:
        raise ValueError(
            f"Expected x1 (n, 2), P1 (n, 2, 2), x2 (n, 2), P2 (n, 2, 2) with one n, got "
            f"{x1.shape}, {P1.shape}, {x2.shape}, {P2.shape}"
        )
    if not (0.0 < gate_probability < 1.0):
        raise ValueError(f"Expected 0 < gate_probability < 1, got {gate_probability}")
    has1 = np.isfinite(x1).all(axis=1) & np.isfinite(P1).all(axis=(1, 2))
    has2 = np.isfinite(x2).all(axis=1) & np.isfinite(P2).all(axis=(1, 2))
    both = has1 & has2

    position = np.where(has1[:, None], x1, x2)
    covariance = np.where(has1[:, None, None], P1, P2)
    d2 = np.full(n, np.nan)
    fused = np.zeros(n, dtype=bool)
    if both.any():
        a, b = x1[both], x2[both]
        Pa, Pb = P1[both], P2[both]
        diff = a - b
        d2[both] = np.einsum("ni,nij,nj->n", diff, np.linalg.inv(Pa + Pb), diff)
        consistent = d2[both] <= _gate(float(gate_probability))
        Ia, Ib = np.linalg.inv(Pa), np.linalg.inv(Pb)
        P = np.linalg.inv(Ia + Ib)
        x = np.einsum("nij,nj->ni", P, np.einsum("nij,nj->ni", Ia, a) + np.einsum("nij,nj->ni", Ib, b))
        tighter_is_a = np.trace(Pa, axis1=1, axis2=2) <= np.trace(Pb, axis1=1, axis2=2)
        keep_x = np.where(tighter_is_a[:, None], a, b)
        keep_P = np.where(tighter_is_a[:, None, None], Pa, Pb)
        position[both] = np.where(consistent[:, None], x, keep_x)
        covariance[both] = np.where(consistent[:, None, None], P, keep_P)
        fused[both] = consistent
    return FusedEstimate(position_m=position, covariance_m2=covariance, fused=fused, mahalanobis=d2)
