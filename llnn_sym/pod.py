"""Proper orthogonal decomposition of snapshots: the linear subspace a ROM lives in.

The basis is what an ideal linear projection keeps, so it is both a baseline
(POD-Galerkin, :mod:`llnn_sym.galerkin`) and the linear part of an L-LNN
autoencoder at scale.
"""
from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class PODBasis:
    """An orthonormal basis of the leading POD directions.

    Attributes
    ----------
    modes : (n, r) ndarray
        Orthonormal columns, ordered by energy.
    singular_values : (k,) ndarray
        All singular values of the snapshot matrix (k = min(n, snapshots)), so the
        energy left out of any truncation can be read off.
    shift : (n,) ndarray
        The snapshot mean removed before the decomposition (zeros if not centered).
    """

    modes: np.ndarray
    singular_values: np.ndarray
    shift: np.ndarray

    @property
    def r(self) -> int:
        return self.modes.shape[1]

    def captured(self) -> float:
        """Fraction of the snapshot energy (sum of sigma^2) the r modes keep."""
        s2 = self.singular_values**2
        return float(s2[: self.r].sum() / s2.sum()) if s2.sum() > 0 else 1.0

    def project(self, q: np.ndarray) -> np.ndarray:
        """Coordinates z = Phi^T (q - shift), (..., n) -> (..., r)."""
        return (np.asarray(q) - self.shift) @ self.modes

    def reconstruct(self, z: np.ndarray) -> np.ndarray:
        """q = shift + Phi z, (..., r) -> (..., n)."""
        return self.shift + np.asarray(z) @ self.modes.T


def pod_basis(snapshots: np.ndarray, r: int, center: bool = False) -> PODBasis:
    """Leading ``r`` POD modes of snapshots (..., n) (all leading axes are samples).

    Signs are fixed so that each mode's largest-magnitude entry is positive, which
    makes the basis a deterministic function of the data.
    """
    X = np.asarray(snapshots, dtype=float).reshape(-1, np.shape(snapshots)[-1])
    n = X.shape[1]
    if not 1 <= r <= min(n, X.shape[0]):
        raise ValueError(f"POD rank r = {r} must be between 1 and min(n, samples) = {min(n, X.shape[0])}")
    shift = X.mean(axis=0) if center else np.zeros(n)
    _, s, vt = np.linalg.svd(X - shift, full_matrices=False)
    modes = vt[:r].T.copy()
    pivot = np.abs(modes).argmax(axis=0)
    modes *= np.sign(modes[pivot, np.arange(r)])
    return PODBasis(modes, s, shift)


def weighted_pod(snapshots: np.ndarray, r: int, weight=None) -> tuple[PODBasis, np.ndarray, np.ndarray]:
    """Leading ``r`` POD modes in the inner product of ``weight`` W (n, n), e.g. a mass matrix.

    With W = R R^T (Cholesky), it is the Euclidean POD of R^T x; the modes Phi are
    W-orthonormal (Phi^T W Phi = I) and the encoder E = Phi^T W, so E Phi = I. Without
    ``weight``, W = I: Phi = E^T = the Euclidean POD (uncentered).

    Returns
    -------
    basis : PODBasis
        The Euclidean POD of R^T x (its singular values are those of the weighted snapshots).
    modes : (n, r) ndarray
        Phi.
    encoder : (r, n) ndarray
        E.
    """
    X = np.asarray(snapshots, dtype=float).reshape(-1, np.shape(snapshots)[-1])
    if weight is None:
        basis = pod_basis(X, r)
        return basis, basis.modes, basis.modes.T
    R = np.linalg.cholesky(np.asarray(weight, float))
    basis = pod_basis(X @ R, r)
    return basis, np.linalg.solve(R.T, basis.modes), (R @ basis.modes).T
