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

from .manifold import feature_jacobian_np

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


def polynomial_gradient_and_hvp(tensors: list[np.ndarray], Z: Expr, V: Expr | None = None):
    """grad V_poly and its Hessian times V, column by column, in closed form.

    For Z, V (m, B) (B states as columns; B = 1 for one state): column j of the gradient is
    sum_d T_d[z_j, ..., z_j, :] / (d - 1)! and of the product sum_d T_d[z_j, ..., v_j, :] / (d - 2)!,
    each order one matrix product with the columnwise Khatri-Rao powers of Z.

    Returns
    -------
    (G (m, B), H (m, B) or None without V)
    """
    m, B = Z.shape
    grad, hvp, zz = 0, None if V is None else 0, None
    for d, T in enumerate(tensors, start=1):
        if d == 1:
            grad = grad + ca.repmat(ca.DM(T), 1, B)
            continue
        rows = ca.DM(T.reshape(m ** (d - 1), m).T)  # (m, m^(d-1)): column i..k, row l = T[i, .., k, l]
        if d == 2:
            grad = grad + ca.mtimes(rows, Z)
            hvp = None if V is None else hvp + ca.mtimes(rows, V)
        elif d == 3:
            zz = _columnwise_kron(Z, Z)
            grad = grad + ca.mtimes(rows, zz) / 2
            hvp = None if V is None else hvp + ca.mtimes(rows, _columnwise_kron(Z, V))
        elif d == 4:
            zz = _columnwise_kron(Z, Z) if zz is None else zz
            grad = grad + ca.mtimes(rows, _columnwise_kron(zz, Z)) / 6
            hvp = None if V is None else hvp + ca.mtimes(rows, _columnwise_kron(zz, V)) / 2
        else:
            raise ValueError(f"polynomial degree {d} > 4 is not supported")
    return grad, hvp


def polynomial_tangents(tensors: list[np.ndarray], Z: Expr, V: Expr | None = None):
    """grad V_poly, K V and their tangents along each z_k (K = Hessian of V_poly), column by
    column in closed form: ``(G, KV, [K e_k], [(dK/dz_k) V])``, (m, B) each, KV and the last
    None without V (the form of :meth:`llnn_sym.nets.MLP.hessian_tangents`)."""
    m, B = Z.shape
    grad, hvp = polynomial_gradient_and_hvp(tensors, Z, V)
    K_e, dK_V = [0] * m, [0] * m
    zz = _columnwise_kron(Z, Z) if len(tensors) >= 4 else None
    zv = _columnwise_kron(Z, V) if len(tensors) >= 4 and V is not None else None
    for d, T in enumerate(tensors, start=1):
        for k in range(m):
            Tk = np.take(T, k, axis=0) if d >= 2 else None  # T[k, ...]: (m,) * (d - 1), symmetric
            if d == 2:
                K_e[k] = K_e[k] + ca.repmat(ca.DM(Tk), 1, B)
            elif d == 3:  # T[z, e_k, :] and T[e_k, v, :]
                K_e[k] = K_e[k] + ca.mtimes(ca.DM(Tk), Z)
                dK_V[k] = None if V is None else dK_V[k] + ca.mtimes(ca.DM(Tk), V)
            elif d == 4:  # T[z, z, e_k, :] / 2 and T[z, v, e_k, :]
                rows = ca.DM(Tk.reshape(m * m, m).T)
                K_e[k] = K_e[k] + ca.mtimes(rows, zz) / 2
                dK_V[k] = None if V is None else dK_V[k] + ca.mtimes(rows, zv)
    zero = ca.DM.zeros(m, B)
    dK_V = None if V is None else [zero if isinstance(t, int) else t for t in dK_V]
    return grad, hvp, [zero if isinstance(t, int) else t for t in K_e], dK_V


def _columnwise_kron(A: Expr, B: Expr) -> Expr:
    """Row i q + j is A_i * B_j, for A (p, n) and B (q, n): the Kronecker product of each column
    pair, as one elementwise product of A's rows repeated and B's rows tiled (two sparse
    selection products: a few large operations rather than p small ones)."""
    p, q = A.shape[0], B.shape[0]
    repeat = ca.DM(ca.Sparsity.triplet(p * q, p, list(range(p * q)), [i for i in range(p) for _ in range(q)]), 1.0)
    tile = ca.DM(ca.Sparsity.triplet(p * q, q, list(range(p * q)), [j for _ in range(p) for j in range(q)]), 1.0)
    return ca.mtimes(repeat, A) * ca.mtimes(tile, B)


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


def _upper(matrix, size: int, name: str) -> np.ndarray:
    """The upper triangle (``numpy.triu_indices`` order) of a symmetric (size, size) matrix."""
    matrix = np.asarray(matrix, float)
    if matrix.shape != (size, size):
        raise ValueError(f"{name} must be ({size}, {size}), got {matrix.shape}")
    return matrix[np.triu_indices(size)]


def _quadratic_damping_features(z: np.ndarray, zdot: np.ndarray) -> np.ndarray:
    """Features of a symmetric P's upper triangle in G^T P G zdot, G = d[z; k(z)]/dz,
    (N, m) each -> (N, m, (m+p)(m+p+1)/2)."""
    N, m = z.shape
    G = np.concatenate([np.broadcast_to(np.eye(m), (N, m, m)), feature_jacobian_np(z)], axis=1)
    y = np.einsum("nai,ni->na", G, zdot)  # G zdot, (N, m+p)
    rows, cols = np.triu_indices(G.shape[1])
    F = G[:, rows, :].transpose(0, 2, 1) * y[:, None, cols]
    return F + (rows != cols) * G[:, cols, :].transpose(0, 2, 1) * y[:, None, rows]


#: samples per block of :func:`fit_lagrangian`'s equations (its memory is one block's, ~8 m P
#: bytes per sample for P unknowns, not the whole N m x P system)
_FIT_BLOCK = 2048


def _stacked_qr(blocks) -> tuple[np.ndarray, np.ndarray]:
    """R and Q^T b of the QR factorization of A = [A_1; A_2; ...], b = [b_1; b_2; ...] given as
    row blocks (A_i (r_i, P), b_i (r_i,)), one block at a time: min ||A x - b|| = min ||R x - Q^T b||
    (plus a constant); R is (min(rows, P), P) with the singular values of A."""
    R, y = None, None
    for A, b in blocks:
        if R is not None:
            A, b = np.vstack([R, A]), np.concatenate([y, b])
        Q, R = np.linalg.qr(A)
        y = Q.T @ b
    return R, y


def fit_lagrangian(z, zdot, zddot, force, degree: int, samples: int = 5000, seed: int = 0,
                   ridge: float = 0.0, damping: str = "constant", damping_ridge: float = 1e-3,
                   balance: bool = False, known_mass=None, known_damping=None, trim: float = 0.0) -> dict:
    """Least-squares M (m, m), D (m, m) and T_1..T_degree of M zddot + D zdot + grad V_poly = force.

    With ``damping = "quadratic"`` the damping term is G(z)^T P G(z) zdot (llnn_sym.manifold,
    :class:`~llnn_sym.manifold.QuadraticDamping` with C0 = 0) with a symmetric P
    (m+p, m+p) in place of D, its coefficients under a Tikhonov weight ``damping_ridge``
    (scaled columns): damping forces are small next to the inertia and stiffness, so the
    many entries of P are poorly determined by the data alone.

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
    damping : {"constant", "quadratic"}
        The damping term (see above).
    balance : bool
        Divide the equation of coordinate i by the rms of force_i (less the known terms), so
        that every coordinate's residual counts relative to its own force (else the stiff
        high modes dominate).
    known_mass : (m, m) array_like, optional
        Hold M at this matrix (its term moves to the right-hand side) instead of fitting it.
    known_damping : array_like, optional
        Hold the damping at this matrix: D (m, m), or P (m+p, m+p) with ``damping =
        "quadratic"``. Known terms are not fitted; the rest is fitted to what they leave.
    trim : float
        Trimmed least squares, 0 <= trim < 1: after the fit, drop this fraction of the samples
        (those whose m equations have the largest residual norm, in the fit's own weighting)
        and fit again on the rest. For data that do not satisfy the model's equations with a
        heavy-tailed misfit (a beam on a quadratic manifold: 5 % of the samples hold 69 % of
        the squared residual), a few samples otherwise set the potential.

    Returns
    -------
    dict with ``M``, ``D`` (for quadratic damping the constant part P[:m, :m]), ``P``
    (quadratic damping only), ``tensors`` (list of T_d) and ``residual`` (relative, on the
    samples used).
    """
    if not 2 <= degree <= 4:
        raise ValueError(f"the polynomial degree must be 2 to 4, got {degree}")
    if not 0.0 <= trim < 1.0:
        raise ValueError(f"trim must be in [0, 1), got {trim}")
    z, zdot, zddot, force = (np.asarray(a, float) for a in (z, zdot, zddot, force))
    N, m = z.shape
    if N == 0:
        raise ValueError("fit_lagrangian needs at least one sample")
    if N > samples:
        pick = np.random.default_rng(seed).choice(N, samples, replace=False)
        z, zdot, zddot, force = z[pick], zdot[pick], zddot[pick], force[pick]
        N = samples
    if damping not in ("constant", "quadratic"):
        raise ValueError(f"damping must be 'constant' or 'quadratic', got {damping!r}")
    monomials = _monomials(m, degree)
    kd_size = m + m * (m + 1) // 2 if damping == "quadratic" else m  # the damping matrix's size
    k, kd = m * (m + 1) // 2, kd_size * (kd_size + 1) // 2
    known = np.zeros((N, m))
    if known_mass is not None:
        known += zddot @ _symmetric_matrix(_upper(known_mass, m, "known_mass"), m)
    if known_damping is not None:  # its force directly: the (N, m, kd) features of P are large
        Dk = np.asarray(known_damping, float)
        _upper(Dk, kd_size, "known_damping")
        if damping == "quadratic":
            G = np.concatenate([np.broadcast_to(np.eye(m), (N, m, m)), feature_jacobian_np(z)], axis=1)
            known += np.einsum("nai,na->ni", G, np.einsum("nai,ni->na", G, zdot) @ Dk)
            del G
        else:
            known += zdot @ Dk
    w = np.ones(m)
    if balance:  # by what the fitted terms balance: the force less the known terms
        rms = np.sqrt(np.mean((force - known)**2, axis=0))
        w = 1.0 / np.where(rms > 0, rms, 1.0)

    def rows(part):
        """The weighted equations of the samples ``part``: A (len * m, columns), b - known."""
        features = [] if known_mass is not None else [_symmetric_features(zddot[part])]
        if known_damping is None:
            features.append(_symmetric_features(zdot[part]) if damping == "constant"
                            else _quadratic_damping_features(z[part], zdot[part]))
        features.append(_gradient_features(z[part], monomials))
        A = np.concatenate(features, axis=2) * w[None, :, None]
        return A.reshape(-1, A.shape[2]), ((force[part] - known[part]) * w).reshape(-1)

    k_fit = 0 if known_mass is not None else k
    kd_fit = 0 if known_damping is not None else kd
    weights = np.zeros(k_fit + kd_fit + len(monomials))
    weights[k_fit + kd_fit:] = ridge
    weights[k_fit:k_fit + kd_fit] = damping_ridge if damping == "quadratic" else 0.0
    parts = [slice(i, i + _FIT_BLOCK) for i in range(0, N, _FIT_BLOCK)]
    R, y = _stacked_qr(rows(part) for part in parts)
    norms = np.linalg.norm(R, axis=0)  # those of A's columns (A = Q R)
    norms[norms == 0] = 1.0
    scaled, rhs = R / norms, y
    if weights.any():
        penalty = np.diag(np.sqrt(weights))[weights > 0]
        scaled, rhs = np.vstack([scaled, penalty]), np.concatenate([rhs, np.zeros(penalty.shape[0])])
    coef = np.linalg.lstsq(scaled, rhs, rcond=1e-12)[0] / norms
    misfit = np.concatenate([np.linalg.norm((b - A @ coef).reshape(-1, m), axis=1)
                             for A, b in (rows(part) for part in parts)])
    if trim > 0:
        keep = misfit <= np.quantile(misfit, 1.0 - trim)
        return fit_lagrangian(z[keep], zdot[keep], zddot[keep], force[keep], degree, samples=N, ridge=ridge,
                              damping=damping, damping_ridge=damping_ridge, balance=balance,
                              known_mass=known_mass, known_damping=known_damping)
    residual = float(np.linalg.norm(misfit) / max(np.linalg.norm(force * w), 1e-300))
    mass_values = _upper(known_mass, m, "known_mass") if known_mass is not None else coef[:k_fit]
    damping_values = (_upper(known_damping, kd_size, "known_damping") if known_damping is not None
                      else coef[k_fit:k_fit + kd_fit])
    coef = np.concatenate([mass_values, damping_values, coef[k_fit + kd_fit:]])
    tensors = [np.zeros((m,) * d) for d in range(1, degree + 1)]
    for c, a in zip(coef[k + kd:], monomials):
        value = c * math.prod(math.factorial(a.count(i)) for i in set(a))
        for perm in set(itertools.permutations(a)):
            tensors[len(a) - 1][perm] = value
    out = dict(M=_symmetric_matrix(coef[:k], m), tensors=tensors, residual=residual)
    if damping == "quadratic":
        out["P"] = _symmetric_matrix(coef[k:k + kd], m + m * (m + 1) // 2)
        out["D"] = out["P"][:m, :m]
    else:
        out["D"] = _symmetric_matrix(coef[k:k + kd], m)
    return out
