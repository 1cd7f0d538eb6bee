"""A polynomial potential in Taylor form and the least-squares fit of a Lagrangian to data.

The polynomial part of an L-LNN potential (``model.potential_degree = D``) is

    V_poly(z) = sum_{d=1}^{D} T_d[z, ..., z] / d!,

T_d a symmetric tensor of order d (T_1 (m,), T_2 (m, m), ...), so T_2 is the Hessian at
z = 0. It is exact for the structures reduced at scale: the potential of a Duffing chain
and the (axially condensed) strain energy of a von Karman beam are quartic in the
coordinates of any linear subspace. A network P(z) on top of it catches the rest.

:func:`fit_lagrangian` solves for a constant mass M, a damping matrix D and the tensors
T_1..T_D by linear least squares on latent samples,

    M zddot + D zdot + grad V_poly(z) = f_z,

the starting point of training with ``train.init = "fit"``. Torch-free (numpy, casadi).
"""
from __future__ import annotations

import itertools
import math
from typing import Any

import casadi as ca
import numpy as np

Expr = Any


def array_name(d: int) -> str:
    """The saved array of T_d: ``potential.polynomial.{d}``."""
    return f"potential.polynomial.{d}"


def symmetrize(T: np.ndarray) -> np.ndarray:
    """The mean of T over all permutations of its axes."""
    perms = list(itertools.permutations(range(T.ndim)))
    return sum(np.transpose(T, p) for p in perms) / len(perms)


def polynomial_expr(tensors: list[np.ndarray], z: Expr) -> Expr:
    """V_poly(z) as a CasADi expression; ``tensors[d - 1]`` is T_d (symmetric)."""
    m = z.shape[0]
    zz = ca.kron(z, z)
    out = 0
    for d, T in enumerate(tensors, start=1):
        if d == 1:
            out += ca.dot(ca.DM(T), z)
        elif d == 2:
            out += 0.5 * ca.dot(z, ca.mtimes(ca.DM(T), z))
        elif d == 3:  # row i m + j, column k: T_ijk z_i z_j z_k
            out += ca.dot(zz, ca.mtimes(ca.DM(T.reshape(m * m, m)), z)) / 6
        elif d == 4:
            out += ca.dot(zz, ca.mtimes(ca.DM(T.reshape(m * m, m * m)), zz)) / 24
        else:
            raise ValueError(f"polynomial degree {d} > 4 is not supported")
    return out


def polynomial_hessian(tensors: list[np.ndarray], z: np.ndarray) -> np.ndarray:
    """The Hessian of V_poly at z, (m, m): sum_{d>=2} T_d[z, ..., z, :, :] / (d - 2)!."""
    out = np.zeros((z.size, z.size))
    for d, T in enumerate(tensors, start=1):
        for _ in range(d - 2):
            T = T @ z
        if d >= 2:
            out += T / math.factorial(d - 2)
    return out


def _monomials(m: int, degree: int) -> list[tuple[int, ...]]:
    """Every multiset of 1..degree latent indices (sorted tuples)."""
    return [a for d in range(1, degree + 1) for a in itertools.combinations_with_replacement(range(m), d)]


def _gradient_features(z: np.ndarray, monomials) -> np.ndarray:
    """d z^a / d z_i for every sample, coordinate and monomial, (N, m, P)."""
    N, m = z.shape
    G = np.zeros((N, m, len(monomials)))
    for p, a in enumerate(monomials):
        for i in set(a):
            rest = list(a)
            rest.remove(i)
            G[:, i, p] = a.count(i) * np.prod(z[:, rest], axis=1) if rest else a.count(i)
    return G


def _symmetric_features(x: np.ndarray) -> np.ndarray:
    """Features of a symmetric matrix A's upper triangle in A x, (N, m, m(m+1)/2)."""
    N, m = x.shape
    rows, cols = np.triu_indices(m)
    F = np.zeros((N, m, rows.size))
    for p, (i, j) in enumerate(zip(rows, cols)):
        F[:, i, p] = x[:, j]
        if i != j:
            F[:, j, p] = x[:, i]
    return F


def _symmetric_matrix(values: np.ndarray, m: int) -> np.ndarray:
    A = np.zeros((m, m))
    A[np.triu_indices(m)] = values
    return A + np.triu(A, 1).T


def fit_lagrangian(z, zdot, zddot, force, degree: int, samples: int = 5000, seed: int = 0,
                   ridge: float = 0.0) -> dict:
    """Least-squares M (m, m), D (m, m) and T_1..T_degree of M zddot + D zdot + grad V_poly = force.

    Parameters
    ----------
    z, zdot, zddot, force : (N, m) ndarray
        Latent samples and the generalized force on them.
    degree : int
        Highest order of V_poly, 2 to 4.
    samples : int
        At most this many samples (a seeded random subset) enter the fit.
    ridge : float
        Tikhonov weight on the potential's coefficients (columns scaled to unit norm first),
        0 for plain least squares; it keeps poorly excited directions of V from extrapolating.

    Returns
    -------
    dict with ``M``, ``D``, ``tensors`` (list of T_d) and ``residual`` (relative, on the
    samples used).
    """
    if not 2 <= degree <= 4:
        raise ValueError(f"the polynomial degree must be 2 to 4, got {degree}")
    z, zdot, zddot, force = (np.asarray(a, float) for a in (z, zdot, zddot, force))
    N, m = z.shape
    if N > samples:
        pick = np.random.default_rng(seed).choice(N, samples, replace=False)
        z, zdot, zddot, force = z[pick], zdot[pick], zddot[pick], force[pick]
        N = samples
    monomials = _monomials(m, degree)
    A = np.concatenate([_symmetric_features(zddot), _symmetric_features(zdot),
                        _gradient_features(z, monomials)], axis=2).reshape(N * m, -1)
    b = force.reshape(-1)
    norms = np.linalg.norm(A, axis=0)
    norms[norms == 0] = 1.0
    k = m * (m + 1) // 2
    scaled, rhs = A / norms, b
    if ridge > 0:
        penalty = np.zeros((A.shape[1] - 2 * k, A.shape[1]))
        penalty[:, 2 * k:] = np.sqrt(ridge) * np.eye(A.shape[1] - 2 * k)
        scaled, rhs = np.vstack([scaled, penalty]), np.concatenate([b, np.zeros(penalty.shape[0])])
    coef = np.linalg.lstsq(scaled, rhs, rcond=1e-12)[0] / norms
    tensors = [np.zeros((m,) * d) for d in range(1, degree + 1)]
    for c, a in zip(coef[2 * k:], monomials):
        value = c * math.prod(math.factorial(a.count(i)) for i in set(a))
        for perm in set(itertools.permutations(a)):
            tensors[len(a) - 1][perm] = value
    residual = float(np.linalg.norm(b - A @ coef) / max(np.linalg.norm(b), 1e-300))
    return dict(M=_symmetric_matrix(coef[:k], m), D=_symmetric_matrix(coef[k:2 * k], m),
                tensors=tensors, residual=residual)
