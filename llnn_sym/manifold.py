"""Quadratic manifolds: a linear subspace with a quadratic correction, and the damping it carries.

A structure whose stiff DOFs follow the soft ones (the axial motion of a von Karman beam,
u ~ w'^2, slaved to the bending) is not held by any linear subspace of the size of its
bending motion: a POD-Galerkin ROM without the axial part bends far too stiffly
(membrane locking). On the quadratic manifold

    q = shift + Phi z + Theta k(z),       k(z) = [z_i z_j]_{i <= j}   (p = m(m+1)/2,)

(Jain, Tiso & Haller, JSV 2017; fitted to data as in Geelen, Wright & Willcox, CMAME 2023),
the bending amplitudes z carry the slaved motion with them. With the encoder
z = E (q - shift) linear and Theta fitted to the part of the snapshots that E's subspace
leaves (E Phi = I, E Theta = 0), E(D(z)) = z and J_enc J_dec = I hold exactly.

The damping such a manifold carries is not Rayleigh in z: a truth's constant damping matrix
C seen on the manifold is J(z)^T C J(z) with J = Phi + Theta dk/dz, so stiffness-proportional
damping of the slaved motion grows with the amplitude. In the features x = [z; k(z)] it is
exactly G(z)^T P G(z) with G = dx/dz and the constant P = [Phi, Theta]^T C [Phi, Theta];
:class:`QuadraticDamping` is that law with P learned (positive semidefinite: it dissipates).

Torch-free (numpy, casadi); the torch side of the same maps is in training/model.py.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import casadi as ca
import numpy as np

from .pod import weighted_pod

Expr = Any


def feature_count(m: int) -> int:
    """p = m(m+1)/2 quadratic features of m coordinates."""
    return m * (m + 1) // 2


def quadratic_features(z: Expr) -> Expr:
    """k(z) = [z_i z_j for i <= j] (``numpy.triu_indices`` order), (m,) -> (p,) CasADi."""
    rows, cols = np.triu_indices(z.shape[0])
    return ca.vertcat(*[z[int(i)] * z[int(j)] for i, j in zip(rows, cols)])


def features_np(Z: np.ndarray) -> np.ndarray:
    """k(z) of samples, (N, m) -> (N, p)."""
    rows, cols = np.triu_indices(Z.shape[-1])
    return Z[..., rows] * Z[..., cols]


def feature_jacobian_np(Z: np.ndarray) -> np.ndarray:
    """dk/dz of samples, (N, m) -> (N, p, m)."""
    N, m = Z.shape
    rows, cols = np.triu_indices(m)
    G = np.zeros((N, rows.size, m))
    a = np.arange(rows.size)
    np.add.at(G, (slice(None), a, rows), Z[:, cols])
    np.add.at(G, (slice(None), a, cols), Z[:, rows])
    return G


def fit_quadratic_correction(residual: np.ndarray, z: np.ndarray, ridge: float = 1e-8) -> np.ndarray:
    """Theta (n, p) minimizing ||residual - k(z) Theta^T||^2 + ridge N ||Theta (scaled)||^2.

    Parameters
    ----------
    residual : (N, n) ndarray
        The snapshots minus their linear reconstruction (in the complement of the encoder's
        subspace: then E Theta = 0 holds to round-off).
    z : (N, m) ndarray
        The snapshots' coordinates.
    ridge : float
        Tikhonov weight, relative (the features are scaled to unit rms first).
    """
    K = features_np(np.asarray(z, float))
    scale = np.sqrt(np.mean(K**2, axis=0))
    scale[scale == 0] = 1.0
    Ks = K / scale
    A = Ks.T @ Ks + ridge * len(K) * np.eye(K.shape[1])
    return np.linalg.solve(A, Ks.T @ np.asarray(residual, float)).T / scale


@dataclasses.dataclass(frozen=True)
class QuadraticDamping:
    """C(z) = C0 + G(z)^T P G(z), G = d[z; k(z)]/dz: constant damping plus the damping of a
    quadratic manifold (module docstring).

    Attributes
    ----------
    C0 : (m, m) array_like
        Constant part (Rayleigh at the reference configuration).
    P : (m + p, m + p) array_like
        Symmetric positive semidefinite, on the features [z; k(z)].
    """

    C0: Any
    P: Any

    def _G(self, z: Expr) -> Expr:
        return ca.jacobian(ca.vertcat(z, quadratic_features(z)), z)

    def matrix(self, system, z: Expr, zdot: Expr) -> Expr:
        G = self._G(z)
        return ca.DM(self.C0) + ca.mtimes([G.T, ca.DM(self.P), G])

    def force(self, system, z: Expr, zdot: Expr) -> Expr:
        G = self._G(z)
        return ca.mtimes(ca.DM(self.C0), zdot) + ca.mtimes(G.T, ca.mtimes(ca.DM(self.P), ca.mtimes(G, zdot)))


@dataclasses.dataclass(frozen=True)
class QuadraticManifold:
    """q = shift + Phi z + Theta k(z), z = E (q - shift), with E Phi = I and E Theta = 0.

    Attributes
    ----------
    modes : (n, m) ndarray
        Phi.
    encoder : (m, n) ndarray
        E.
    theta : (n, p) ndarray
    shift : (n,) ndarray
    """

    modes: np.ndarray
    encoder: np.ndarray
    theta: np.ndarray
    shift: np.ndarray

    @classmethod
    def fit(cls, snapshots: np.ndarray, m: int, mass=None, ridge: float = 1e-8) -> "QuadraticManifold":
        """POD of the snapshots (..., n) to m modes (mass-orthonormal with ``mass``, (n, n):
        Phi^T M Phi = I and E = Phi^T M), uncentered, then Theta by least squares."""
        X = np.asarray(snapshots, float).reshape(-1, np.shape(snapshots)[-1])
        _, Phi, E = weighted_pod(X, m, mass)
        Z = X @ E.T
        theta = fit_quadratic_correction(X - Z @ Phi.T, Z, ridge)
        return cls(Phi, E, theta, np.zeros(X.shape[1]))

    def project(self, q: np.ndarray) -> np.ndarray:
        """z = E (q - shift), (..., n) -> (..., m)."""
        return (np.asarray(q) - self.shift) @ self.encoder.T

    def reconstruct(self, z: np.ndarray) -> np.ndarray:
        """q = shift + Phi z + Theta k(z), (..., m) -> (..., n)."""
        z = np.asarray(z, float)
        return self.shift + z @ self.modes.T + features_np(z) @ self.theta.T

    def decode_expr(self, z: Expr) -> Expr:
        return ca.DM(self.shift) + ca.mtimes(ca.DM(self.modes), z) + ca.mtimes(ca.DM(self.theta),
                                                                             quadratic_features(z))
