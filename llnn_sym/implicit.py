"""Implicit time integration of stiff constant-mass structures (generalized-alpha).

Solves M q'' + C q' + f_int(q) = f(t), f_int = dV/dq, for S series at once with the
generalized-alpha method of Chung & Hulbert (1993, "A time integration algorithm for
structural dynamics with improved numerical dissipation", J. Appl. Mech. 60), in the form
of Arnold & Bruls (2007, "Convergence of the generalized-alpha scheme for constrained
mechanical systems", Multibody Syst. Dyn. 18): the equation of motion holds exactly at
every step, for the true acceleration qdd, and an acceleration-like variable a drives
Newmark's updates,

    M qdd1 + C v1 + f_int(q1) = f(t1),
    (1 - am) a1 + am a0 = (1 - af) qdd1 + af qdd0,
    q1 = q0 + h v0 + h^2 ((1/2 - beta) a0 + beta a1),
    v1 = v0 + h ((1 - gamma) a0 + gamma a1),

with a = qdd at t = 0 and, from the spectral radius at infinity rho_inf in [0, 1],
am = (2 rho_inf - 1) / (rho_inf + 1), af = rho_inf / (rho_inf + 1),
gamma = 1/2 - am + af, beta = (1 - am + af)^2 / 4. For a linear structure this is Chung
& Hulbert's method: unconditionally stable, second order, the high modes (omega h -> inf)
damped by the factor rho_inf per step, the low ones barely (the least dissipation of
the family for a given rho_inf). rho_inf = 1 is Newmark's average-acceleration rule.

Why not an energy-conserving rule: the average-vector-field midpoint rule used before is
A-stable but not L-stable; the beam's axial modes (quasi-static, far above 1 / h) rang
with an amplification near -1 every step, and the sampled axial accelerations were ~37x
the transverse ones (rms) on ``beam-17 --recipe modal`` where a converged run gives 0.006x.
Here that ringing decays by rho_inf per step. The default rho_inf = 0.5
(:data:`DEFAULT_RHO_INF`): the high modes lose half their amplitude per step, while the
numerical damping ratio (spectral analysis) is 5e-6 at omega h = 0.063, 7e-4 at 0.35 and
3e-3 at 0.56 (a beam's modes 1, 3 and 4 at T1 / 100), against 2-5 % of Rayleigh damping
there. Measured on beam-17 modal at T1 / 100 against T1 / 3200, rho_inf 0.5 / 0.6 / 0.8 /
0.9 leave rms errors of the rotations' sampled accelerations of 24 / 41 / 91 / 139 %
(the undamped high bending modes), and of the displacements w of 18 / 16 / 15 / 14 %
(the upper modes' phase error; 5.7 % at T1 / 200, 1.7 % at T1 / 400 for rho_inf 0.5).

Each step is solved for q1 by Newton's method with the exact tangent
c_m M + c_c C + K(q1), c_m = (1 - am) / ((1 - af) beta h^2), c_c = gamma / (beta h), and a
backtracking line search on the 2-norm of each unconverged series' residual (halving the
step until it decreases, at most :data:`_REDUCTIONS` times; without it Newton fails from
8 thicknesses on beam-17 at steps of T1 / 100). The series not converged yet form one
block-diagonal banded matrix (bandwidth of the union of the M, C and K patterns: 5 for the
beam's node-major DOFs), solved by LAPACK's banded Cholesky (``dpbsv``; banded LU if a
matrix is not positive definite).

Convergence: a series' iterate at which its residual was last evaluated is accepted when the
Newton correction from it satisfies max_i |dq_i| <= atol + rtol max_i |q_i|, with max_i |q_i|
floored at the largest it has been in that series (a motion through q = 0 is not judged on
round-off); the series then leaves the step's iteration, whose residuals (the larger part of
the cost) are evaluated for the others only.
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

#: Spectral radius at infinity used when none is given.
DEFAULT_RHO_INF = 0.5
#: Most halvings of a Newton step in the line search.
_REDUCTIONS = 6


@dataclasses.dataclass(frozen=True, eq=False)
class ImplicitSolution:
    """Samples of S series on the output grid.

    Attributes
    ----------
    t : (N,) ndarray
    q, qdot, qddot : (S, N, n) ndarray
        qddot from the equation of motion at each sample.
    newton_iterations : int
        Residual evaluations over all steps (each of the series not converged yet).
    """

    t: np.ndarray
    q: np.ndarray
    qdot: np.ndarray
    qddot: np.ndarray
    newton_iterations: int


@dataclasses.dataclass(frozen=True)
class GeneralizedAlpha:
    """The parameters of the generalized-alpha method for a spectral radius at infinity.

    Attributes
    ----------
    am, af, gamma, beta : float
    """

    am: float
    af: float
    gamma: float
    beta: float

    @classmethod
    def from_rho_inf(cls, rho_inf: float) -> "GeneralizedAlpha":
        """Chung & Hulbert's second-order, least-dissipative member for ``rho_inf`` in [0, 1]."""
        if not 0.0 <= rho_inf <= 1.0:
            raise ValueError(f"rho_inf must be in [0, 1], got {rho_inf}")
        am, af = (2 * rho_inf - 1) / (rho_inf + 1), rho_inf / (rho_inf + 1)
        return cls(am=am, af=af, gamma=0.5 - am + af, beta=0.25 * (1 - am + af) ** 2)


class _Banded:
    """Block-diagonal banded systems: copies of one symmetric (n, n) pattern, one per series
    (M, C and K are symmetric: only their upper triangles are read).

    One block's upper band is an (n, bw + 1) array whose row j is column j of LAPACK's upper
    band storage (entry K[i, j], i <= j, at column bw + i - j): s blocks side by side are the
    Fortran-ordered (bw + 1, s n) band of their block-diagonal matrix, no copy.
    """

    def __init__(self, form: ConstantMassForm):
        n = form.n
        rows, cols = form.tangent_sparsity
        pattern = (abs(form.M) + abs(form.C) + sp.csc_matrix(
            (np.ones(rows.size), (rows, cols)), shape=(n, n))).tocoo()
        self.bw = int(np.max(np.abs(pattern.row - pattern.col), initial=0))
        self.n = n
        upper = rows <= cols
        self._upper = np.flatnonzero(upper)  # the K nonzeros of the upper triangle
        self._at = cols[upper] * (self.bw + 1) + self.bw + rows[upper] - cols[upper]

    def band(self, matrix: sp.spmatrix) -> np.ndarray:
        """(n, bw + 1): one block's upper band of the symmetric ``matrix`` (see the class)."""
        coo = sp.triu(matrix).tocoo()
        ab = np.zeros((self.n, self.bw + 1))
        np.add.at(ab, (coo.col, self.bw + coo.row - coo.col), coo.data)
        return ab

    def _upper_band(self, base: np.ndarray, k_values: np.ndarray) -> np.ndarray:
        """The Fortran-ordered (bw + 1, s n) upper band of blockdiag(base + K_s)."""
        s = k_values.shape[0]
        ab = np.empty((s, base.size))
        ab[:] = base.reshape(-1)
        ab[:, self._at] += k_values[:, self._upper]
        return ab.reshape(s * self.n, self.bw + 1).T

    def solve(self, base: np.ndarray, k_values: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        """Solve blockdiag(base + K_s) x = rhs for s series; K_s's nonzeros (s, nnz), rhs (s, n) -> (s, n)."""
        b = rhs.reshape(-1)
        _, x, info = scipy.linalg.lapack.dpbsv(self._upper_band(base, k_values), b, lower=0, overwrite_ab=1)
        if info != 0:  # not positive definite: banded LU on the full band
            upper, bw = self._upper_band(base, k_values), self.bw
            full = np.zeros((2 * bw + 1, upper.shape[1]))
            full[: bw + 1] = upper
            for d in range(1, bw + 1):  # A[j + d, j] = A[j, j + d]
                full[bw + d, :-d] = upper[bw - d, d:]
            x = scipy.linalg.solve_banded((bw, bw), full, b, check_finite=False)
        return x.reshape(rhs.shape)


def integrate_implicit(
    system: MechanicalSystem | ConstantMassForm,
    force: Callable[[float], np.ndarray],
    t: np.ndarray,
    q0: np.ndarray,
    qdot0: np.ndarray,
    *,
    substeps: int = 1,
    rho_inf: float = DEFAULT_RHO_INF,
    rtol: float = 1e-10,
    atol: float = 0.0,
    max_iterations: int = 25,
    progress: bool = False,
    desc: str = "generalized-alpha",
) -> ImplicitSolution:
    """Integrate M q'' + C q' + f_int(q) = force(t) for S series (generalized-alpha).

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
    rho_inf : float
        Spectral radius at infinity in [0, 1]: the factor by which the modes far above
        1 / h decay per step (0: at once; 1: never, Newmark's average acceleration).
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
    method = GeneralizedAlpha.from_rho_inf(rho_inf)
    t = np.asarray(t, float)
    q, v = np.array(q0, float), np.array(qdot0, float)
    n = form.n
    if q.ndim != 2 or q.shape[1] != n or v.shape != q.shape:
        raise ValueError(f"q0 and qdot0 must both be (S, {n}), got {q.shape} and {v.shape}")
    if t.ndim != 1 or t.size < 2 or not np.allclose(np.diff(t), t[1] - t[0], rtol=1e-9, atol=0):
        raise ValueError("t must be a uniform grid (N,) with N >= 2")
    if int(substeps) != substeps or substeps < 1:
        raise ValueError(f"substeps must be a positive integer, got {substeps}")
    if int(max_iterations) != max_iterations or max_iterations < 1:
        raise ValueError(f"max_iterations must be a positive integer, got {max_iterations}")
    S = q.shape[0]
    h = (t[1] - t[0]) / substeps
    am, af, gamma, beta = method.am, method.af, method.gamma, method.beta
    M, C = form.M, form.C
    tangent = form.batch_tangent(S)
    banded = _Banded(form)
    base = banded.band((1 - am) / ((1 - af) * beta * h**2) * M + gamma / (beta * h) * C)
    mass_band = banded.band(M).T  # (bw + 1, n) upper band

    def accelerate(f_ext, v_, f_int):
        """M^-1 (f - C v - f_int), (S, n)."""
        rhs = (f_ext - v_ @ C.T - f_int).T  # (n, S)
        return scipy.linalg.solveh_banded(mass_band, rhs, check_finite=False).T

    def checked_force(time):
        f_ext = np.asarray(force(time), float)
        if f_ext.shape != (S, n):
            raise ValueError(f"force(t) must return an (S, n) = ({S}, {n}) array, got {f_ext.shape}")
        return f_ext

    def check_finite(time, it, rows, *arrays):
        """Raise naming the first series ``rows[i]`` with a non-finite entry in any (s, ...) array."""
        finite = np.logical_and.reduce([np.isfinite(x).reshape(len(rows), -1).all(axis=1) for x in arrays])
        if not finite.all():
            raise SimulationError(
                f"{form.system.name}: non-finite state at t = {time:.6g} in series "
                f"{int(rows[np.flatnonzero(~finite)[0]])} (Newton iteration {it + 1}); reduce the "
                "step (substeps), the load or the initial amplitude")

    qdd = accelerate(checked_force(t[0]), v, tangent(q)[0])
    a = qdd.copy()
    out = {k: np.empty((t.size, S, n)) for k in ("q", "qdot", "qddot")}
    out["q"][0], out["qdot"][0], out["qddot"][0] = q, v, qdd
    iterations = 0
    peak = np.abs(q).max(axis=1)  # (S,) largest |q| so far: the relative test's floor, so that
    # a motion through q = 0 (all DOFs at once) is not judged on round-off
    for k in tqdm(range(t.size - 1), desc=desc, unit="sample", disable=not progress):
        for j in range(substeps):
            time = t[k + 1] if j == substeps - 1 else t[k] + (j + 1) * h
            f1 = checked_force(time)
            q_known = q + h * v + (0.5 - beta) * h**2 * a  # q1 = q_known + beta h^2 a1
            v_known = v + (1 - gamma) * h * a  # v1 = v_known + gamma h a1
            qdd_known = (am * a - af * qdd) / (1 - af)  # + (1 - am) / (1 - af) a1

            def residual(q1, rows):
                """(R, |R|, f_int, K nonzeros, a1, v1) of the series ``rows`` at their q1 (s, n)."""
                a1 = (q1 - q_known[rows]) / (beta * h**2)
                v1 = v_known[rows] + gamma * h * a1
                f_int, k_values = tangent(q1)
                qdd1 = qdd_known[rows] + (1 - am) / (1 - af) * a1
                r = qdd1 @ M.T + v1 @ C.T + f_int - f1[rows]
                return r, np.linalg.norm(r, axis=1), f_int, k_values, a1, v1

            # Newton on the series not yet converged (``live``); a converged series keeps the
            # iterate at which its residual was last evaluated
            live = np.arange(S)
            q1 = q + h * v + 0.5 * h**2 * a
            r, norm, f_int, k_live, a1, v1 = residual(q1, live)  # (S, n), then updated row by row
            iterations += 1
            for it in range(max_iterations):
                check_finite(time, it, live, q1[live], r)  # before the solve, which would spread it
                dq = -banded.solve(base, k_live, r)
                step = np.abs(dq).max(axis=1)
                check_finite(time, it, live, step)
                tolerance = atol + rtol * np.maximum(np.abs(q1[live]).max(axis=1), peak[live])
                going = step > tolerance
                if not going.any():
                    break
                if it == max_iterations - 1:
                    worst = int(np.argmax(step / (tolerance + 1e-300)))
                    raise SimulationError(
                        f"{form.system.name}: Newton did not converge in {max_iterations} iterations "
                        f"at t = {time:.6g} (series {live[worst]}: last correction {step[worst]:.3g} "
                        f"against atol {atol:g} + rtol {rtol:g} x max|q|); reduce the step (substeps), "
                        "the load or the initial amplitude")
                live, dq, norm = live[going], dq[going], norm[going]
                start = q1[live]
                # backtracking on the 2-norm of each series' residual: halve the step until it
                # decreases
                lam = np.ones(live.size)
                for reduction in range(_REDUCTIONS + 1):
                    trial = residual(start + lam[:, None] * dq, live)
                    iterations += 1
                    worse = ~(trial[1] < norm)  # or non-finite
                    if not worse.any() or reduction == _REDUCTIONS:
                        break
                    lam[worse] *= 0.5
                q1[live] = start + lam[:, None] * dq
                r, norm, f_int[live], k_live, a1[live], v1[live] = trial
            qdd = accelerate(f1, v1, f_int)
            q, v, a = q1, v1, a1
            peak = np.maximum(peak, np.abs(q).max(axis=1))
        out["q"][k + 1], out["qdot"][k + 1], out["qddot"][k + 1] = q, v, qdd
    arrays = {key: value.transpose(1, 0, 2) for key, value in out.items()}
    return ImplicitSolution(t=t, **arrays, newton_iterations=iterations)
