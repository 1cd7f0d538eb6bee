"""The constant-mass second-order form of a structure: M q'' + C q' + f_int(q) = f(t).

Finite-element models (and the Duffing chains) have a constant mass matrix and a
constant damping matrix; an implicit integrator and a modal analysis need exactly
M, C as scipy sparse matrices and the internal force f_int = dV/dq with its sparse
tangent K(q) = d2V/dq2. :class:`ConstantMassForm` reads them off a
:class:`~llnn_sym.mechanics.MechanicalSystem` (nothing is re-derived: f_int and K
are the system's ``tangent_function``) and evaluates the tangent of many states at once.
"""
from __future__ import annotations

import dataclasses
import functools
import os

import casadi as ca
import numpy as np
import scipy.linalg
import scipy.sparse as sp
import scipy.sparse.linalg

from .buffered import BufferedFunction
from .mechanics import ConstantDamping, MechanicalSystem

#: Below this size the modes come from a dense eigensolver, above it from ARPACK.
_DENSE_MODES = 300


def to_scipy(matrix) -> sp.csc_matrix:
    """A CasADi DM (sparse or dense) or array as a scipy CSC matrix, structural zeros kept."""
    dm = ca.DM(matrix)
    sparsity = dm.sparsity()
    return sp.csc_matrix(
        (np.asarray(dm.nonzeros()), np.asarray(sparsity.row()), np.asarray(sparsity.colind())),
        shape=dm.shape,
    )


def to_casadi(matrix) -> ca.DM:
    """A scipy sparse matrix as a sparse CasADi DM (same pattern)."""
    csc = sp.csc_matrix(matrix)
    csc.sort_indices()
    pattern = ca.Sparsity(csc.shape[0], csc.shape[1], csc.indptr.tolist(), csc.indices.tolist())
    return ca.DM(pattern, csc.data.tolist())


def linear_modes(K, M, count: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``count`` lowest undamped modes of K phi = omega^2 M phi.

    Parameters
    ----------
    K, M : (n, n) scipy sparse or ndarray, symmetric, M positive definite
    count : int

    Returns
    -------
    omega : (count,) ndarray
        Natural frequencies (rad/s), ascending.
    phi : (n, count) ndarray
        Mass-normalized shapes (phi^T M phi = I), each signed so that its entry of
        largest magnitude is positive (reproducible across solvers).
    """
    n = K.shape[0]
    if not 1 <= count <= n:
        raise ValueError(f"count must be in [1, n = {n}], got {count}")
    if n <= _DENSE_MODES or count >= n - 1:
        Kd = K.toarray() if sp.issparse(K) else np.asarray(K)
        Md = M.toarray() if sp.issparse(M) else np.asarray(M)
        lam, phi = scipy.linalg.eigh(Kd, Md, subset_by_index=(0, count - 1))
    else:
        lam, phi = scipy.sparse.linalg.eigsh(sp.csc_matrix(K), count, sp.csc_matrix(M), sigma=0.0,
                                             v0=np.ones(n))
    order = np.argsort(lam)
    lam, phi = lam[order], phi[:, order]
    phi = phi / np.sqrt(np.einsum("ik,ik->k", phi, M @ phi))
    phi = phi * np.sign(phi[np.abs(phi).argmax(axis=0), np.arange(count)])
    return np.sqrt(np.maximum(lam, 0.0)), phi


@dataclasses.dataclass(frozen=True, eq=False)
class ConstantMassForm:
    """M q'' + C q' + f_int(q) = f of a system with constant M and C.

    Attributes
    ----------
    system : MechanicalSystem
    M, C : (n, n) scipy.sparse.csc_matrix
    """

    system: MechanicalSystem
    M: sp.csc_matrix
    C: sp.csc_matrix

    @classmethod
    def from_system(cls, system: MechanicalSystem) -> "ConstantMassForm":
        """Read M and C off ``system``.

        Raises
        ------
        ValueError
            If the system has a coordinate map (a ROM), a mass that depends on the
            state, or damping other than :class:`ConstantDamping`.
        """
        if system.encoder is not None:
            raise ValueError(f"{system.name}: the constant-mass form needs a system without an "
                             "encoder/decoder (a full-order model)")
        if not isinstance(system.damping, ConstantDamping):
            raise ValueError(f"{system.name}: the constant-mass form needs ConstantDamping, got "
                             f"{type(system.damping).__name__}")
        q, qd = ca.SX.sym("q", system.m), ca.SX.sym("qdot", system.m)
        if system.mass is None or ca.depends_on(ca.SX(system.mass(q)), q):
            raise ValueError(f"{system.name}: the constant-mass form needs a constant mass matrix")
        zero = np.zeros(system.m)
        M = to_scipy(system.mass_function(zero, zero))
        return cls(system=system, M=M, C=to_scipy(system.damping.C))

    @property
    def n(self) -> int:
        """Number of DOFs."""
        return self.system.m

    @functools.cached_property
    def linear_stiffness(self) -> sp.csc_matrix:
        """K(0) = d2V/dq2 at q = 0, (n, n)."""
        return to_scipy(self.system.tangent_function(np.zeros(self.n))[1])

    @functools.cached_property
    def tangent_sparsity(self) -> tuple[np.ndarray, np.ndarray]:
        """(row, col) of the structural nonzeros of K(q), in CasADi's column-major order."""
        pattern = self.system.tangent_function.sparsity_out(1)
        return np.asarray(pattern.get_triplet()[0]), np.asarray(pattern.get_triplet()[1])

    def modes(self, count: int) -> tuple[np.ndarray, np.ndarray]:
        """The ``count`` lowest linear modes at q = 0: omega (count,), phi (n, count); see
        :func:`linear_modes`."""
        return linear_modes(self.linear_stiffness, self.M, count)

    def batch_tangent(self, series: int) -> "BatchTangent":
        """An evaluator of f_int and K's nonzeros for ``series`` states at once."""
        return BatchTangent(self.system.tangent_function, series)


#: full-order constant-mass systems from this many DOFs take the sparse paths (linearize from
#: M, C, K(q); simulate by generalized-alpha) instead of CasADi's dense symbolic ode, whose
#: inverse of M costs O(n^3) to build (10 min at n = 1002)
STRUCTURAL_MIN_N = 100


def structural_form(system: MechanicalSystem) -> ConstantMassForm | None:
    """The constant-mass form of a large full-order structure (n >= :data:`STRUCTURAL_MIN_N`), else None."""
    if system.encoder is not None or system.m < STRUCTURAL_MIN_N:
        return None
    try:
        return ConstantMassForm.from_system(system)
    except ValueError:
        return None


class BatchTangent:
    """``tangent`` of up to S states at once: q (s, n) -> f_int (s, n), K nonzeros (s, nnz).

    :class:`~llnn_sym.buffered.BufferedFunction` s of ``tangent.map(size, "thread", cores)``:
    the states are shared among this process's cores (each state's evaluation is the serial one,
    so the result depends neither on the thread count nor on the other states: 1.47x on two idle
    cores for beam-335's 40 series, the larger part of its data generation). s states are
    evaluated by the map of the next multiple of the core count, at most S (made on first use;
    the pad rows are zero states), so that a Newton solver pays only for its unconverged series.
    Row-major (s, k) numpy arrays are column-major (k, s) CasADi matrices, read and written in
    place. The nonzeros of each K are in the order of :attr:`ConstantMassForm.tangent_sparsity`.
    """

    def __init__(self, tangent: ca.Function, series: int):
        self._tangent, self.series = tangent, series
        affinity = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
        self._cores = max(1, min(series, affinity))
        self._maps: dict[int, BufferedFunction] = {}

    def _mapped(self, size: int) -> BufferedFunction:
        if size not in self._maps:
            cores = min(size, self._cores)
            self._maps[size] = BufferedFunction(
                self._tangent.map(size, "thread", cores) if cores > 1 else self._tangent.map(size))
        return self._maps[size]

    def __call__(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = len(q)
        if not 1 <= s <= self.series:
            raise ValueError(f"BatchTangent takes 1 to {self.series} states, got {s}")
        mapped = self._mapped(min(self.series, -(-s // self._cores) * self._cores))
        (states,), (f_int, k) = mapped.inputs, mapped.outputs
        states[:s], states[s:] = q, 0.0
        mapped.evaluate()
        return f_int[:s].copy(), k.reshape(len(states), -1)[:s].copy()
