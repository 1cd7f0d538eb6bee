"""Baselines an L-LNN at scale must beat, fitted on the same training series.

``linearized_system``  the full model linearized at q = 0 (a MechanicalSystem: M(0) qddot +
                       C(0) qdot + dV/dq(0) + K(0) q = f), simulated like the truth
``fit_opinf``          Operator Inference (``opinf``, optional: the ``bench`` extra) on the
                       POD coordinates of the state [q; qdot]

OpInf, as fitted here: POD of the training snapshots [q; qdot] (2n,) to r (= 2m, the
state dimension of an L-LNN with m latent coordinates, so "the same size"); the time
derivatives are the data's own [qdot; qddot] projected (exact, no finite differences);
the model is dx/dt = A x + H(x) + B u with H quadratic (x kron x) or cubic (x kron x kron
x), and u the force components that are nonzero somewhere in the training data (the
others have no data; Tikhonov regression would set their columns to zero, so they are
left out). The structure and the Tikhonov regularizer lambda (opinf's ``L2Solver``,
penalty lambda^2 ||O||_F^2, one factorization per structure, every lambda on the grid
``REGULARIZERS``) are chosen together by the lowest global q error of the ROM simulated
from the start of the validation series with their recorded force (cubic spline of the
samples, as opinf's ``predict`` does); the training series are used for nothing else.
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
#: ROM integration (the L-LNN's, training/validate.py MODEL_TOLERANCES)
TOLERANCES = dict(method="DOP853", rtol=1e-8, atol=1e-10)
#: a simulation whose POD state norm exceeds this multiple of the training maximum has blown up
BLOWUP = 1e3


def linearized_system(truth: MechanicalSystem) -> MechanicalSystem:
    """The truth linearized at q = qdot = 0, as a MechanicalSystem of the same size.

    Mass M(0, 0), potential g0^T q + 1/2 q^T K(0) q (g0 = dV/dq(0)), constant damping C(0, 0).
    """
    n = truth.n
    zero = np.zeros(n)
    q = truth.S.sym("q", n)
    g0 = np.array(ca.Function("g", [q], [ca.gradient(truth.potential(q), q)])(zero), float).ravel()
    K0 = np.array(truth.stiffness_function(zero), float)
    M0 = np.array(truth.mass_function(zero, zero), float)
    C0 = np.array(truth.damping_function(zero, zero), float)
    return MechanicalSystem(
        name=f"{truth.name}-linear", m=n,
        potential=lambda q: ca.dot(q, g0) + 0.5 * ca.dot(q, ca.mtimes(ca.DM(K0), q)),
        mass=lambda q: ca.DM(M0), damping=ConstantDamping(C0), sym=truth.sym,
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
    inputs : (p,) int ndarray
        The force components that drive the ROM.
    structure : str
        ``"quadratic"`` or ``"cubic"``.
    regularizer : float
    bound : float
        POD-state norm beyond which a simulation counts as blown up.
    selection : list of dict
        ``{"structure", "regularizer", "validation_global_e_q"}`` of every candidate.
    """

    basis: PODBasis
    model: object
    inputs: np.ndarray
    structure: str
    regularizer: float
    bound: float
    selection: list

    @property
    def r(self) -> int:
        return self.basis.r

    def simulate(self, t, force, q0, qdot0) -> tuple[np.ndarray, np.ndarray]:
        """q, qdot (N, n) on the grid t (N,) under ``force`` (callable t -> (n,) or (N, n) samples).

        Non-finite (inf) where the ROM blew up or the integrator stopped early.
        """
        return _predict(self.model, self.basis, self.inputs, self.bound, t, force, q0, qdot0)


def fit_opinf(train, validation, r: int, regularizers=REGULARIZERS, structures=tuple(STRUCTURES),
              max_validation_series: int | None = None) -> OpInfROM:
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
    """
    import opinf

    n = train.n
    X = np.concatenate([train.q, train.qdot], axis=-1).reshape(-1, 2 * n)
    Xdot = np.concatenate([train.qdot, train.qddot], axis=-1).reshape(-1, 2 * n)
    basis = pod_basis(X, r)
    states, ddts = basis.project(X).T, (Xdot @ basis.modes).T
    force = train.f.reshape(-1, n)
    inputs = np.flatnonzero(np.abs(force).max(axis=0) > 0)
    bound = BLOWUP * float(np.linalg.norm(states, axis=0).max())
    val = range(validation.series if max_validation_series is None else
                min(max_validation_series, validation.series))

    best, selection = None, []
    for structure in structures:
        operators = [opinf.operators.LinearOperator(), getattr(opinf.operators, STRUCTURES[structure])()]
        if inputs.size:
            operators.append(opinf.operators.InputOperator())
        model = opinf.models.ContinuousModel(operators, solver=opinf.lstsq.L2Solver(regularizers[0]))
        model.fit(states, ddts, force[:, inputs].T if inputs.size else None)
        for reg in regularizers:
            model.solver.regularizer = reg
            model.refit()
            q_pred = [_predict(model, basis, inputs, bound, validation.t[s], validation.f[s],
                               validation.q[s, 0], validation.qdot[s, 0])[0] for s in val]
            err = global_error(validation.q[list(val)], np.array(q_pred))
            selection.append(dict(structure=structure, regularizer=reg, validation_global_e_q=err))
            if best is None or err < best[0]:
                with warnings.catch_warnings():  # copying a fitted model warns that it has no solver
                    warnings.simplefilter("ignore")
                    best = (err, structure, reg, model.copy())
    _, structure, reg, model = best
    return OpInfROM(basis, model, inputs, structure, reg, bound, selection)


def _predict(model, basis: PODBasis, inputs, bound, t, force, q0, qdot0):
    n = basis.modes.shape[0] // 2
    t = np.asarray(t, float)
    x0 = basis.project(np.concatenate([q0, qdot0]))
    if callable(force):
        input_func = lambda tk: np.asarray(force(tk), float)[inputs]  # noqa: E731
    else:
        input_func = np.asarray(force, float)[:, inputs].T
    blowup = lambda tk, x, *_: np.linalg.norm(x) - bound  # noqa: E731
    blowup.terminal = True
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore")
        states = model.predict(x0, t, input_func if inputs.size else None, events=blowup, **TOLERANCES)
    if states.shape[1] != t.size or not np.all(np.isfinite(states)):
        return np.full((t.size, n), np.inf), np.full((t.size, n), np.inf)
    full = basis.reconstruct(states.T)
    return full[:, :n], full[:, n:]


def timed(fn, *args, **kwargs):
    """``(fn(*args, **kwargs), seconds)``."""
    start = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - start
