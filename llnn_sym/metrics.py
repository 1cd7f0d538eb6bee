"""Errors of a simulated response against the truth, meaningful at any size.

A per-DOF relative error ||q_i - q_hat_i|| / ||q_i|| is noise on a DOF that barely
moves (its denominator may be 1e-22), so at scale we report two numbers:

* the **global** relative error ||Q - Q_hat||_F / ||Q||_F over all DOFs and samples;
* per-DOF errors on the **active** DOFs only: those whose rms is at least
  ``ACTIVE_FRACTION`` (1 %) of the largest DOF rms; ``worst_active`` is their maximum.

Arrays are one series (N, n) or several stacked (S, N, n); all functions reduce over
every axis but the last (DOFs).
"""
from __future__ import annotations

import numpy as np

#: a DOF is active when its rms is at least this fraction of the largest DOF rms
ACTIVE_FRACTION = 0.01


def global_error(true: np.ndarray, pred: np.ndarray) -> float:
    """||true - pred||_F / ||true||_F over all entries; inf if pred is not finite."""
    true, pred = np.asarray(true, float), np.asarray(pred, float)
    if not np.all(np.isfinite(pred)):
        return float("inf")
    norm = np.linalg.norm(true)
    return float(np.linalg.norm(true - pred) / norm) if norm > 0 else float(np.linalg.norm(pred))


def active_dofs(true: np.ndarray, fraction: float = ACTIVE_FRACTION) -> np.ndarray:
    """Boolean mask (n,) of the DOFs whose rms is >= ``fraction`` x the largest rms."""
    rms = _rms(true)
    return rms >= fraction * rms.max() if rms.max() > 0 else np.zeros(rms.shape, bool)


def dof_errors(true: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """||true_i - pred_i|| / ||true_i|| per DOF (n,), over all other axes (nan where true_i = 0)."""
    true, pred = np.asarray(true, float), np.asarray(pred, float)
    axes = tuple(range(true.ndim - 1))
    norm = np.sqrt((true**2).sum(axis=axes))
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        err = np.sqrt(((true - pred) ** 2).sum(axis=axes)) / norm
    err[~np.isfinite(err) & (norm > 0)] = np.inf
    return err


def worst_active_error(true: np.ndarray, pred: np.ndarray, fraction: float = ACTIVE_FRACTION) -> float:
    """The largest per-DOF relative error over the active DOFs (see :func:`active_dofs`)."""
    mask = active_dofs(true, fraction)
    return float(dof_errors(true, pred)[mask].max()) if mask.any() else 0.0


def _rms(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, float)
    return np.sqrt((a**2).reshape(-1, a.shape[-1]).mean(axis=0))
