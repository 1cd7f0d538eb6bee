"""Implicit, energy-conserving time integration of stiff constant-mass structures.

Solves M q'' + C q' + f_int(q) = f(t), f_int = dV/dq, for S series at once with the
average-vector-field (AVF) midpoint rule, the energy-conserving member of the
implicit midpoint family (Gonzalez 2000, "Exact energy and momentum conserving
algorithms for general models in nonlinear elasticity", CMAME 190; Simo & Tarnow 1992):

    q1 - q0 = h (v0 + v1) / 2,
    M (v1 - v0) / h + C (v0 + v1) / 2 + int_0^1 f_int(q0 + s (q1 - q0)) ds = (f(t0) + f(t1)) / 2.

For a linear structure it is Newmark's average-acceleration (trapezoidal) rule. The
force integral is a 2-point Gauss-Legendre rule on [0, 1], exact when f_int is a cubic
polynomial along the step (von Karman beams and Duffing chains: V is quartic). Then the
discrete energy balance is exact, E1 - E0 = h vbar . (fbar - C vbar), vbar = (v0 + v1) / 2:
without damping and forcing the energy is conserved to the Newton tolerance, at any step
size, which keeps the stiff high modes of a fine mesh bounded. (Measured: Newmark's
average-acceleration rule, which evaluates f_int at the step's end, is unstable on the
undamped von Karman beam: energy grows, then Newton fails.) Second order in h.

Each step is solved for q1 by Newton's method with the exact tangent
2 M / h^2 + C / h + sum_g w_g s_g K(q_g). The S systems form one block-diagonal banded
matrix (bandwidth of the union of the M, C and K patterns: 5 for the beam's node-major
DOFs), factored by LAPACK's banded Cholesky (``scipy.linalg.solveh_banded``; banded LU
if a matrix is not positive definite).

Convergence: the iterate at which the residual was last evaluated is accepted when the
Newton correction from it satisfies max_i |dq_i| <= atol + rtol max_i |q_i| in every series.
The returned accelerations are those of the equation of motion at each sample's state
and force, q'' = M^-1 (f - C q' - f_int(q)) (the datasets' convention).
"""
from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
import scipy.linalg
import scipy.sparse as sp
from tqdm.auto import tqdm

from .errors import SimulationError
from .mechanics import MechanicalSystem
from .structural import ConstantMassForm


@dataclasses.dataclass(frozen=True, eq=False)
class ImplicitSolution:
    """Samples of S series on the output grid.

    Attributes
    ----------
    t : (N,) ndarray
    q, qdot, qddot : (S, N, n) ndarray
        qddot from the equation of motion at each sample.
    newton_iterations : int
        Residual evaluations (of all S series at once) over all steps.
    """

    t: np.ndarray
    q: np.ndarray
    qdot: np.ndarray
    qddot: np.ndarray
    newton_iterations: int


#: Gauss-Legendre points and weights on [0, 1] of the averaged internal force (exact for cubics).
_AVF_S = np.array([0.5 - 0.5 / np.sqrt(3.0), 0.5 + 0.5 / np.sqrt(3.0)])
_AVF_W = np.array([0.5, 0.5])


class _Banded:
    """Block-diagonal banded matrices of S copies of an (n, n) symmetric pattern."""

    def __init__(self, form: ConstantMassForm, series: int):
        n = form.n
        rows, cols = form.tangent_sparsity
        pattern = (abs(form.M) + abs(form.C) + sp.csc_matrix(
            (np.ones(rows.size), (rows, cols)), shape=(n, n))).tocoo()
        self.bw = int(np.max(np.abs(pattern.row - pattern.col), initial=0))
        self.n, self.series = n, series
        width = series * n
        global_cols = (np.arange(series) * n)[:, None] + cols[None, :]  # (S, nnz)
        self._flat = ((self.bw + rows - cols)[None, :] * width + global_cols).ravel()

    def band(self, matrix: sp.spmatrix) -> np.ndarray:
        """(2 bw + 1, S n) LAPACK band storage of blockdiag(matrix, ..., matrix)."""
        coo = sp.coo_matrix(matrix)
        ab = np.zeros((2 * self.bw + 1, self.n))
        np.add.at(ab, (self.bw + coo.row - coo.col, coo.col), coo.data)
        return np.tile(ab, (1, self.series))

    def solve(self, base: np.ndarray, k_values: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        """Solve blockdiag(base + K_s) x = rhs; K_s's nonzeros (S, nnz), rhs (S, n) -> (S, n)."""
        ab = base.copy()
        ab.reshape(-1)[self._flat] += k_values.reshape(-1)
        b = rhs.reshape(-1)
        try:
            x = scipy.linalg.solveh_banded(ab[: self.bw + 1], b, check_finite=False)
        except np.linalg.LinAlgError:  # not positive definite: banded LU
            x = scipy.linalg.solve_banded((self.bw, self.bw), ab, b, check_finite=False)
        return x.reshape(rhs.shape)


def integrate_implicit(
    system: MechanicalSystem | ConstantMassForm,
    force: Callable[[float], np.ndarray],
    t: np.ndarray,
    q0: np.ndarray,
    qdot0: np.ndarray,
    *,
    substeps: int = 1,
    rtol: float = 1e-10,
    atol: float = 0.0,
    max_iterations: int = 25,
    progress: bool = False,
    desc: str = "AVF",
) -> ImplicitSolution:
    """Integrate M q'' + C q' + f_int(q) = force(t) for S series (energy-conserving AVF rule).

    Parameters
    ----------
    system : MechanicalSystem or ConstantMassForm
        Constant mass and constant damping (see :meth:`ConstantMassForm.from_system`).
    force : callable ``force(t) -> (S, n) ndarray``
        The applied generalized force of every series at time t.
    t : (N,) ndarray
        Uniform output grid, t[0] the initial time.
    q0, qdot0 : (S, n) ndarray
        Initial state of every series.
    substeps : int
        Integration steps per output interval (step h = (t[1] - t[0]) / substeps).
    rtol, atol : float
        Newton tolerance on the correction (in the units of q), see the module docstring.
    max_iterations : int
        Newton iterations per step before giving up.
    progress : bool
        Show a progress bar over the output samples.

    Returns
    -------
    ImplicitSolution

    Raises
    ------
    SimulationError
        If Newton does not converge in ``max_iterations`` or a state becomes non-finite
        (the message gives the time, the series and the last correction).
    ValueError
        For inconsistent arguments.
    """
    form = system if isinstance(system, ConstantMassForm) else ConstantMassForm.from_system(system)
    t = np.asarray(t, float)
    q, v = np.array(q0, float), np.array(qdot0, float)
    n = form.n
    if q.ndim != 2 or q.shape[1] != n or v.shape != q.shape:
        raise ValueError(f"q0 and qdot0 must both be (S, {n}), got {q.shape} and {v.shape}")
    if t.ndim != 1 or t.size < 2 or not np.allclose(np.diff(t), t[1] - t[0], rtol=1e-9, atol=0):
        raise ValueError("t must be a uniform grid (N,) with N >= 2")
    if int(substeps) != substeps or substeps < 1:
        raise ValueError(f"substeps must be a positive integer, got {substeps}")
    S = q.shape[0]
    h = (t[1] - t[0]) / substeps
    M, C = form.M, form.C
    tangent = form.batch_tangent(len(_AVF_S) * S)
    banded = _Banded(form, S)
    base = banded.band(2.0 * M / h**2 + C / h)
    mass_band = banded.band(M)[: banded.bw + 1, :n]  # upper band of one block

    def accelerate(f_ext, v_, f_int):
        """M^-1 (f - C v - f_int), (S, n)."""
        rhs = (f_ext - v_ @ C.T - f_int).T  # (n, S)
        return scipy.linalg.solveh_banded(mass_band, rhs, check_finite=False).T

    def checked_force(time):
        f_ext = np.asarray(force(time), float)
        if f_ext.shape != (S, n):
            raise ValueError(f"force(t) must return an (S, n) = ({S}, {n}) array, got {f_ext.shape}")
        return f_ext

    f0 = checked_force(t[0])
    f_int = tangent(np.concatenate([q] * len(_AVF_S)))[0][:S]
    a = accelerate(f0, v, f_int)
    out = {k: np.empty((t.size, S, n)) for k in ("q", "qdot", "qddot")}
    out["q"][0], out["qdot"][0], out["qddot"][0] = q, v, a
    iterations = 0
    for k in tqdm(range(t.size - 1), desc=desc, unit="sample", disable=not progress):
        for j in range(substeps):
            time = t[k + 1] if j == substeps - 1 else t[k] + (j + 1) * h
            f1 = checked_force(time)
            known = 0.5 * (f0 + f1) + (2.0 / h) * (v @ M.T)  # (S, n)
            q1 = q + h * v
            for it in range(max_iterations):
                dq_step = q1 - q
                points = np.concatenate([q + s_g * dq_step for s_g in _AVF_S])  # (2S, n)
                f_pts, k_pts = tangent(points)
                f_avg = sum(w_g * f_pts[g * S:(g + 1) * S] for g, w_g in enumerate(_AVF_W))
                k_avg = sum(w_g * s_g * k_pts[g * S:(g + 1) * S]
                            for g, (w_g, s_g) in enumerate(zip(_AVF_W, _AVF_S)))
                residual = dq_step @ (2.0 / h**2 * M + C / h).T + f_avg - known
                dq = -banded.solve(base, k_avg, residual)
                iterations += 1
                step = np.abs(dq).max(axis=1)
                finite = np.isfinite(step) & np.isfinite(q1).all(axis=1)
                if not finite.all():
                    raise SimulationError(
                        f"{form.system.name}: non-finite state at t = {time:.6g} in series "
                        f"{int(np.flatnonzero(~finite)[0])} (Newton iteration {it + 1}); reduce the "
                        "step (substeps), the load or the initial amplitude")
                if (step <= atol + rtol * np.abs(q1).max(axis=1)).all():
                    break
                q1 = q1 + dq
            else:
                worst = int(np.argmax(step / (atol + rtol * np.abs(q1).max(axis=1) + 1e-300)))
                raise SimulationError(
                    f"{form.system.name}: Newton did not converge in {max_iterations} iterations "
                    f"at t = {time:.6g} (series {worst}: last correction {step[worst]:.3g} against "
                    f"atol {atol:g} + rtol {rtol:g} x max|q|); reduce the step (substeps), the load "
                    "or the initial amplitude")
            v1 = 2.0 * (q1 - q) / h - v
            q, v, f0 = q1, v1, f1
        f_int = tangent(np.concatenate([q] * len(_AVF_S)))[0][:S]
        out["q"][k + 1], out["qdot"][k + 1] = q, v
        out["qddot"][k + 1] = accelerate(f0, v, f_int)
    arrays = {key: value.transpose(1, 0, 2) for key, value in out.items()}
    return ImplicitSolution(t=t, **arrays, newton_iterations=iterations)
