"""Baselines an L-LNN at scale must beat, fitted on the same training series.

``linearized_system``  the full model linearized at q = 0 (a MechanicalSystem: M(0) qddot +
                       C(0) qdot + dV/dq(0) + K(0) q = f), simulated like the truth
``fit_opinf``          Operator Inference (``opinf``, optional: the ``bench`` extra) on the
                       POD coordinates of the state [q; qdot]
``fit_sindy``          SINDy with control (``pysindy``, optional: the ``bench`` extra) on the
                       same POD coordinates and input basis as OpInf

OpInf, as fitted here: POD of the training snapshots [q; qdot] (2n,) to r (= 2m, the
state dimension of an L-LNN with m latent coordinates, so "the same size"); the time
derivatives are the data's own [qdot; qddot] projected (exact, no finite differences);
the model is dx/dt = A x + H(x) + B u with H quadratic (x kron x) or cubic (x kron x kron
x), and u = U^T f the force in an orthonormal basis U (n, p) of the span of the training
forces (their left singular vectors above 1e-10 of the largest; a force on one DOF gives
U = that unit vector): directions outside the span have no data (Tikhonov regression would
set their columns to zero), so a held-out force enters through its projection U U^T f. The structure and the Tikhonov regularizer lambda (opinf's ``L2Solver``,
penalty lambda^2 ||O||_F^2, one factorization per structure, every lambda on the grid
``REGULARIZERS``) are chosen together by the lowest global q error of the ROM simulated
from the start of the validation series with their recorded force (cubic spline of the
samples, as opinf's ``predict`` does); the training series are used for nothing else.
Integration: opinf's ``predict`` (scipy ``solve_ivp``, DOP853 by default, BDF for stiff
ROMs, rtol 1e-8, atol 1e-10).

SINDy, as fitted here: the same POD state x (r,) and input u = U^T f (p,) as OpInf, the same
exact derivatives; the model is dx/dt = Xi theta(x, u) with theta the monomials of x up to
a degree d and u entering linearly (pysindy ``GeneralizedLibrary`` of a ``PolynomialLibrary``
on x and a degree-1 one on u: a mechanical force enters the equations of motion linearly;
products x u and powers of u are left out), fitted by sequentially thresholded ridge
regression (``STLSQ``, ridge alpha ``SINDY_ALPHA``, columns normalized and each target
scaled to unit norm, so a threshold tau drops a term whose share of its equation's
derivative is below tau). The degree on ``SINDY_DEGREES`` (libraries of at most
``SINDY_MAX_TERMS`` terms) and the threshold on ``SINDY_THRESHOLDS`` are chosen together
like OpInf's, by the validation series' global q error (a candidate whose coefficients
equal an earlier one's is not simulated again). Integration: scipy ``solve_ivp`` DOP853,
rtol 1e-8, atol 1e-10, with the same blow-up stop and a budget of
``SINDY_EVALUATIONS_PER_SAMPLE`` evaluations per sample; the library is evaluated as one product
of powers (checked against pysindy's own ``predict`` at fit time).
"""
from __future__ import annotations

import dataclasses
import math
import time
import warnings

import casadi as ca
import numpy as np

from llnn_sym.mechanics import ConstantDamping, MechanicalSystem
from llnn_sym.metrics import global_error
from llnn_sym.pod import PODBasis, pod_basis

#: Tikhonov regularizers tried by :func:`fit_opinf`
REGULARIZERS = tuple(10.0**k for k in range(-6, 3))
#: polynomial structures tried by :func:`fit_opinf` (opinf operator class names)
STRUCTURES = {"quadratic": "QuadraticOperator", "cubic": "CubicOperator"}
#: ROM integration (the L-LNN's, training/validate.py MODEL_TOLERANCES); the method is an argument
TOLERANCES = dict(rtol=1e-8, atol=1e-10)
#: relative singular value above which a training force direction is an input
INPUT_RANK_TOL = 1e-10
#: SINDy library degrees and STLSQ thresholds (on normalized columns) tried by :func:`fit_sindy`
SINDY_DEGREES = (1, 2, 3, 4, 5)
SINDY_THRESHOLDS = (0.0, 1e-3, 1e-2, 1e-1)
SINDY_ALPHA = 1e-8
#: libraries with more terms than this are skipped (memory: samples x terms doubles)
SINDY_MAX_TERMS = 300
#: right-hand-side evaluations per output sample before a SINDy rollout counts as failed
SINDY_EVALUATIONS_PER_SAMPLE = 60
#: a simulation whose POD state norm exceeds this multiple of the training maximum has blown up
BLOWUP = 1e3


def linearized_system(truth: MechanicalSystem) -> MechanicalSystem:
    """The truth linearized at q = qdot = 0, as a MechanicalSystem of the same size.

    Mass M(0, 0), potential g0^T q + 1/2 q^T K(0) q (g0 = dV/dq(0)), constant damping C(0, 0),
    with the truth's sparsity patterns (so an FE model's linearization stays banded).
    """
    n = truth.n
    zero = np.zeros(n)
    q = truth.S.sym("q", n)
    g0 = np.array(ca.Function("g", [q], [ca.gradient(truth.potential(q), q)])(zero), float).ravel()
    K0 = ca.DM(truth.stiffness_function(zero))
    M0 = ca.DM(truth.mass_function(zero, zero))
    C0 = ca.DM(truth.damping_function(zero, zero))
    return MechanicalSystem(
        name=f"{truth.name}-linear", m=n,
        potential=lambda q: ca.dot(q, g0) + 0.5 * ca.dot(q, ca.mtimes(K0, q)),
        mass=lambda q: M0, damping=ConstantDamping(C0), sym=truth.sym,
        coordinate_names=truth.coordinate_names, params=dict(truth=truth.name, linearized_at="q = 0"),
    )


@dataclasses.dataclass(frozen=True)
class OpInfROM:
    """A fitted OpInf ROM of the state [q; qdot].

    Attributes
    ----------
    basis : PODBasis
        Of the snapshots [q; qdot], modes (2n, r).
    model : opinf.models.ContinuousModel
    inputs : (n, p) ndarray
        Orthonormal input basis U: the ROM is driven by u = U^T f.
    structure : str
        ``"quadratic"`` or ``"cubic"``.
    regularizer : float
    bound : float
        POD-state norm beyond which a simulation counts as blown up.
    selection : list of dict
        ``{"structure", "regularizer", "validation_global_e_q"}`` of every candidate.
    method : str
        The solve_ivp method of :meth:`simulate`.
    """

    basis: PODBasis
    model: object
    inputs: np.ndarray
    structure: str
    regularizer: float
    bound: float
    selection: list
    method: str

    @property
    def r(self) -> int:
        return self.basis.r

    def input_dofs(self, limit: int = 10) -> list[int] | None:
        """The DOFs (1-based) the input directions touch, or None if more than ``limit``."""
        dofs = np.flatnonzero(np.abs(self.inputs).max(axis=1) > 0) + 1
        return dofs.tolist() if dofs.size <= limit else None

    def simulate(self, t, force, q0, qdot0) -> tuple[np.ndarray, np.ndarray]:
        """q, qdot (N, n) on the grid t (N,) under ``force`` (callable t -> (n,) or (N, n) samples).

        Non-finite (inf) where the ROM blew up or the integrator stopped early.
        """
        return _predict(self.model, self.basis, self.inputs, self.bound, t, force, q0, qdot0, self.method)


def fit_opinf(train, validation, r: int, regularizers=REGULARIZERS, structures=tuple(STRUCTURES),
              max_validation_series: int | None = None, method: str = "DOP853") -> OpInfROM:
    """Fit and select an OpInf ROM of size r (see the module docstring).

    Parameters
    ----------
    train, validation : training.datasets.Dataset
    r : int
        POD dimension of [q; qdot].
    regularizers : sequence of float
    structures : sequence of {"quadratic", "cubic"}
    max_validation_series : int, optional
        Use only the first this many validation series for selection (default all).
    method : str
        scipy ``solve_ivp`` method of the ROM simulations (``"BDF"`` for stiff ROMs).
    """
    import opinf

    n = train.n
    X = np.concatenate([train.q, train.qdot], axis=-1).reshape(-1, 2 * n)
    Xdot = np.concatenate([train.qdot, train.qddot], axis=-1).reshape(-1, 2 * n)
    basis = pod_basis(X, r)
    states, ddts = basis.project(X).T, (Xdot @ basis.modes).T
    force = train.f.reshape(-1, n)
    inputs = _input_basis(force)
    bound = BLOWUP * float(np.linalg.norm(states, axis=0).max())
    val = range(validation.series if max_validation_series is None else
                min(max_validation_series, validation.series))

    best, selection = None, []
    for structure in structures:
        operators = [opinf.operators.LinearOperator(), getattr(opinf.operators, STRUCTURES[structure])()]
        if inputs.size:
            operators.append(opinf.operators.InputOperator())
        model = opinf.models.ContinuousModel(operators, solver=opinf.lstsq.L2Solver(regularizers[0]))
        model.fit(states, ddts, (force @ inputs).T if inputs.size else None)
        for reg in regularizers:
            model.solver.regularizer = reg
            model.refit()
            q_pred = [_predict(model, basis, inputs, bound, validation.t[s], validation.f[s],
                               validation.q[s, 0], validation.qdot[s, 0], method)[0] for s in val]
            err = global_error(validation.q[list(val)], np.array(q_pred))
            selection.append(dict(structure=structure, regularizer=reg, validation_global_e_q=err))
            if best is None or err < best[0]:
                with warnings.catch_warnings():  # copying a fitted model warns that it has no solver
                    warnings.simplefilter("ignore")
                    best = (err, structure, reg, model.copy())
    _, structure, reg, model = best
    return OpInfROM(basis, model, inputs, structure, reg, bound, selection, method)


@dataclasses.dataclass(frozen=True)
class SINDyROM:
    """A fitted SINDy-with-control ROM of the state [q; qdot] (see the module docstring).

    Attributes
    ----------
    basis : PODBasis
        Of the snapshots [q; qdot], modes (2n, r).
    inputs : (n, p) ndarray
        Orthonormal input basis U: the ROM is driven by u = U^T f.
    coefficients : (r, k) ndarray
        Xi: dx/dt = Xi theta(x, u).
    powers : (k, r + p) int ndarray
        theta_j(x, u) = prod_i [x; u]_i ** powers[j, i].
    degree : int
    threshold : float
    bound : float
        POD-state norm beyond which a simulation counts as blown up.
    selection : list of dict
        ``{"degree", "threshold", "terms", "validation_global_e_q"}`` of every candidate.
    """

    basis: PODBasis
    inputs: np.ndarray
    coefficients: np.ndarray
    powers: np.ndarray
    degree: int
    threshold: float
    bound: float
    selection: list

    @property
    def r(self) -> int:
        return self.basis.r

    @property
    def terms(self) -> int:
        """Non-zero coefficients of Xi."""
        return int(np.count_nonzero(self.coefficients))

    def rhs(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """dx/dt (r,) at x (r,) and u (p,)."""
        return self.coefficients @ np.prod(np.concatenate([x, u]) ** self.powers, axis=1)

    def simulate(self, t, force, q0, qdot0) -> tuple[np.ndarray, np.ndarray]:
        """q, qdot (N, n) on the grid t (N,) under ``force`` (callable t -> (n,) or (N, n) samples).

        Non-finite (inf) where the ROM blew up or the integrator stopped early.
        """
        from scipy.integrate import solve_ivp
        from scipy.interpolate import CubicSpline

        n, t = self.basis.modes.shape[0] // 2, np.asarray(t, float)
        if callable(force):
            u_of = lambda tk: np.asarray(force(tk), float) @ self.inputs  # noqa: E731
        else:
            u_of = CubicSpline(t, np.asarray(force, float) @ self.inputs)
        blowup = lambda tk, x: np.linalg.norm(x) - self.bound  # noqa: E731
        blowup.terminal = True
        x0 = self.basis.project(np.concatenate([q0, qdot0]))
        budget, calls = SINDY_EVALUATIONS_PER_SAMPLE * t.size, 0
        failed = (np.full((t.size, n), np.inf), np.full((t.size, n), np.inf))

        def rhs(tk, x):
            nonlocal calls
            calls += 1
            if calls > budget:
                raise _Budget
            return self.rhs(x, u_of(tk))

        with warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore")
            try:
                sol = solve_ivp(rhs, (t[0], t[-1]), x0, t_eval=t, events=blowup, method="DOP853", **TOLERANCES)
            except _Budget:
                return failed
        if sol.y.shape[1] != t.size or not np.all(np.isfinite(sol.y)):
            return failed
        full = self.basis.reconstruct(sol.y.T)
        return full[:, :n], full[:, n:]


class _Budget(Exception):
    """A SINDy rollout spent its evaluation budget (a stiff or exploding ROM)."""


def fit_sindy(train, validation, r: int, degrees=SINDY_DEGREES, thresholds=SINDY_THRESHOLDS,
              max_validation_series: int | None = None) -> SINDyROM:
    """Fit and select a SINDy-with-control ROM of size r (see the module docstring).

    Parameters
    ----------
    train, validation : training.datasets.Dataset
    r : int
        POD dimension of [q; qdot].
    degrees : sequence of int
        Polynomial degrees of the state library.
    thresholds : sequence of float
        STLSQ thresholds (0: plain ridge regression).
    max_validation_series : int, optional
        Use only the first this many validation series for selection (default all).
    """
    import pysindy as ps

    n = train.n
    X = np.concatenate([train.q, train.qdot], axis=-1).reshape(-1, 2 * n)
    Xdot = np.concatenate([train.qdot, train.qddot], axis=-1).reshape(-1, 2 * n)
    basis = pod_basis(X, r)
    states, ddts = basis.project(X), Xdot @ basis.modes
    inputs = _input_basis(train.f.reshape(-1, n))
    u = train.f.reshape(-1, n) @ inputs
    p = inputs.shape[1]
    bound = BLOWUP * float(np.linalg.norm(states, axis=1).max())
    val = list(range(validation.series if max_validation_series is None else
                     min(max_validation_series, validation.series)))

    scale = np.linalg.norm(ddts, axis=0)
    best, selection, seen = None, [], []
    for degree in degrees:
        if math.comb(r + degree, degree) > SINDY_MAX_TERMS:
            continue
        for threshold in thresholds:
            parts, columns = [ps.PolynomialLibrary(degree=degree)], [list(range(r))]
            if p:
                parts.append(ps.PolynomialLibrary(degree=1, include_bias=False))
                columns.append(list(range(r, r + p)))
            library = ps.GeneralizedLibrary(parts, inputs_per_library=columns)
            model = ps.SINDy(optimizer=ps.STLSQ(threshold=threshold, alpha=SINDY_ALPHA, normalize_columns=True),
                             feature_library=library)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                model.fit(states, t=1.0, x_dot=ddts / scale, u=u if p else None)
            rom = SINDyROM(basis, inputs, np.asarray(model.coefficients()) * scale[:, None],
                           _library_powers(library, r + p), degree, threshold, bound, selection)
            every = max(1, len(states) // 7)
            _check_library(rom, model, scale, states[::every][:7], u[::every][:7])
            same = [e for c, e in seen if c.shape == rom.coefficients.shape and np.array_equal(c, rom.coefficients)]
            if same:
                err = same[0]
            else:
                q_pred = [rom.simulate(validation.t[s], validation.f[s], validation.q[s, 0],
                                       validation.qdot[s, 0])[0] for s in val]
                err = global_error(validation.q[val], np.array(q_pred))
                seen.append((rom.coefficients, err))
            selection.append(dict(degree=degree, threshold=threshold, terms=rom.terms, validation_global_e_q=err))
            if best is None or err < best[0]:
                best = (err, rom)
    return best[1]


def _library_powers(library, variables: int) -> np.ndarray:
    """Exponents (k, variables) of a fitted GeneralizedLibrary of PolynomialLibrary parts."""
    blocks = []
    for part, columns in zip(library.libraries, library.inputs_per_library):
        powers = np.zeros((part.powers_.shape[0], variables), dtype=int)
        powers[:, np.asarray(columns, int)] = part.powers_
        blocks.append(powers)
    return np.concatenate(blocks)


def _check_library(rom: SINDyROM, model, scale, states: np.ndarray, u: np.ndarray) -> None:
    """Raise unless :meth:`SINDyROM.rhs` equals pysindy's ``predict`` (times ``scale``) on a few samples."""
    expected = model.predict(states, u=u if u.shape[1] else None) * scale
    ours = np.array([rom.rhs(x, uk) for x, uk in zip(states, u)])
    if not np.allclose(ours, expected, rtol=1e-9, atol=1e-12 * max(1.0, float(np.abs(expected).max()))):
        raise RuntimeError("SINDy: the product-of-powers library does not reproduce pysindy's predict")


def _input_basis(force: np.ndarray) -> np.ndarray:
    """Orthonormal basis (n, p) of the span of force snapshots (k, n); unit vectors stay exact."""
    support = np.flatnonzero(np.abs(force).max(axis=0) > 0)
    n = force.shape[1]
    if support.size == 0:
        return np.zeros((n, 0))
    U, sigma, _ = np.linalg.svd(force[:, support].T, full_matrices=False)
    U = U[:, sigma > INPUT_RANK_TOL * sigma[0]]
    U = U * np.sign(U[np.abs(U).argmax(axis=0), np.arange(U.shape[1])])
    basis = np.zeros((n, U.shape[1]))
    basis[support] = U
    return basis


def _predict(model, basis: PODBasis, inputs, bound, t, force, q0, qdot0, method):
    n = basis.modes.shape[0] // 2
    t = np.asarray(t, float)
    x0 = basis.project(np.concatenate([q0, qdot0]))
    if callable(force):
        input_func = lambda tk: np.asarray(force(tk), float) @ inputs  # noqa: E731
    else:
        input_func = (np.asarray(force, float) @ inputs).T
    blowup = lambda tk, x, *_: np.linalg.norm(x) - bound  # noqa: E731
    blowup.terminal = True
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore")
        states = model.predict(x0, t, input_func if inputs.size else None, events=blowup, method=method,
                               **TOLERANCES)
    if states.shape[1] != t.size or not np.all(np.isfinite(states)):
        return np.full((t.size, n), np.inf), np.full((t.size, n), np.inf)
    full = basis.reconstruct(states.T)
    return full[:, :n], full[:, n:]


def timed(fn, *args, **kwargs):
    """``(fn(*args, **kwargs), seconds)``."""
    start = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - start
