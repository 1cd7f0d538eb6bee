"""Baselines an L-LNN at scale must beat, fitted on the same training series.

``linearized_system``  the full model linearized at q = 0 (a MechanicalSystem: M(0) qddot +
                       C(0) qdot + dV/dq(0) + K(0) q = f), simulated like the truth
``fit_opinf``          Operator Inference (``opinf``, optional: the ``bench`` extra) on the
                       POD coordinates of the state [q; qdot]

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
"""
from __future__ import annotations

import dataclasses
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
