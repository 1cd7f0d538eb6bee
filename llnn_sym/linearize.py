"""Linearization from exact CasADi Jacobians, as python-control objects.

``linearize``   a ``control.StateSpace`` about an operating point, with names
``modes``       natural frequencies and damping ratios (``control.damp``)
``nlsys``       a ``control.NonlinearIOSystem`` whose ``linearize`` is exact

Inputs are physical forces, optionally through an input matrix (n, n_u) that
selects the actuated DOFs (u = u_eq + input_matrix v); outputs are the decoded
[q; qdot] (n physical positions and velocities), linearized through the decoder.
States are the generalized (latent, for a ROM) [q; qdot].
"""
from __future__ import annotations

import dataclasses

import casadi as ca
import control
import numpy as np
import scipy.sparse.linalg

from .errors import UserError
from .mechanics import MechanicalSystem
from .structural import ConstantMassForm, structural_form, to_scipy


@dataclasses.dataclass(frozen=True)
class OperatingPoint:
    """Where a linear model is taken: the state, force and output it is relative to.

    Attributes
    ----------
    x : (2m,) ndarray
        Generalized state.
    u : (n,) ndarray
        Physical force.
    y : (2n,) ndarray
        Decoded physical [q; qdot] at x.
    """

    x: np.ndarray
    u: np.ndarray
    y: np.ndarray


@dataclasses.dataclass(frozen=True)
class Modes:
    """Modal data of a linear model, one entry per oscillatory pair or real pole.

    Poles come from ``control.damp``; of each complex-conjugate pair only the
    one with positive imaginary part is kept. Sorted by natural frequency.

    Attributes
    ----------
    wn : (k,) ndarray
        Natural frequencies (rad/s).
    zeta : (k,) ndarray
        Damping ratios.
    poles : (k,) complex ndarray
    """

    wn: np.ndarray
    zeta: np.ndarray
    poles: np.ndarray


def input_matrix_for(system: MechanicalSystem, input_matrix=None) -> np.ndarray:
    """The actuation matrix (n, n_u), identity when omitted; UserError unless it has n rows."""
    if input_matrix is None:
        return np.eye(system.n)
    B = np.atleast_2d(np.asarray(input_matrix, dtype=float))
    if B.ndim != 2 or B.shape[0] != system.n or B.shape[1] < 1:
        raise UserError(f"input_matrix has shape {B.shape}; {system.name} needs (n, n_u) with n = {system.n}")
    return B


def jacobian_function(system: MechanicalSystem) -> ca.Function:
    """``jac(x, u) -> (A, B, C)`` = d ode/dx (2m, 2m), d ode/du (2m, n), d output/dx (2n, 2m)."""
    S = system.S
    x, u = S.sym("x", 2 * system.m), S.sym("u", system.n)
    f, y = system.ode(x, u), system.output(x)
    return ca.Function(
        "jacobians", [x, u], [ca.jacobian(f, x), ca.jacobian(f, u), ca.jacobian(y, x)],
        ["x", "u"], ["A", "B", "C"],
    )


def _input_names(system: MechanicalSystem, Bu: np.ndarray) -> list[str]:
    """``F_<dof>`` for a column that pushes one DOF with unit gain, ``v<k>`` otherwise."""
    names = []
    for k, col in enumerate(Bu.T):
        hit = np.flatnonzero(col)
        one = hit.size == 1 and col[hit[0]] == 1.0
        names.append(f"F_{system.physical_names[hit[0]]}" if one else f"v{k + 1}")
    return names


def state_space_matrices(system: MechanicalSystem):
    """``matrices(x, u, Bu) -> (A, B, C, D)`` of the linearization about (x, u) with inputs Bu (n, n_u).

    A large full-order structure (:func:`llnn_sym.structural.structural_form`) is linearized
    from its sparse matrices (:func:`_structural_matrices`); anything else through
    :func:`jacobian_function`, built once here.
    """
    form = structural_form(system)
    if form is not None:
        lu = scipy.sparse.linalg.splu(form.M.tocsc())  # factored once for every point
        return lambda x, u, Bu: _structural_matrices(form, lu, x, Bu)
    jac = jacobian_function(system)

    def matrices(x, u, Bu):
        A, B, C = (np.array(M, float) for M in jac(x, u))
        return A, B @ Bu, C, np.zeros((C.shape[0], Bu.shape[1]))

    return matrices


def _structural_matrices(form: ConstantMassForm, lu, x, Bu: np.ndarray):
    """A, B, C, D of M q'' + C q' + f_int(q) = u from sparse M (``lu``: its sparse LU), C and
    K(q) = d2V/dq2.

    The same matrices as :func:`jacobian_function`'s, without the symbolic inverse of M that
    makes that function cost O(n^3) to build (10 min at n = 1002).
    """
    n = form.n
    K = to_scipy(form.system.tangent_function(x[:n])[1])
    A = np.zeros((2 * n, 2 * n))
    A[:n, n:] = np.eye(n)
    A[n:, :n] = -lu.solve(K.toarray())
    A[n:, n:] = -lu.solve(form.C.toarray())
    B = np.vstack([np.zeros_like(Bu), lu.solve(Bu)])
    return A, B, np.eye(2 * n), np.zeros((2 * n, Bu.shape[1]))


def _point(system: MechanicalSystem, x_eq, u_eq) -> tuple[np.ndarray, np.ndarray]:
    x = np.asarray(x_eq, float).ravel()
    if x.size != 2 * system.m:
        raise UserError(f"x_eq has {x.size} entries, expected 2m = {2 * system.m}")
    u = np.zeros(system.n) if u_eq is None else np.asarray(u_eq, float).ravel()
    if u.size != system.n:
        raise UserError(f"u_eq has {u.size} entries, expected n = {system.n}")
    return x, u


def linearize(
    system: MechanicalSystem, x_eq, u_eq=None, input_matrix=None, *, name: str | None = None
) -> tuple[control.StateSpace, OperatingPoint]:
    """The linear model d(dx)/dt = A dx + B dv, dy = C dx about (x_eq, u_eq).

    Parameters
    ----------
    system : MechanicalSystem
    x_eq : (2m,) array_like
        Generalized state (need not be an equilibrium; then A, B are the
        Jacobians of a trajectory's tangent dynamics at that point).
    u_eq : (n,) array_like, optional
        Physical force at the operating point (default zero).
    input_matrix : (n, n_u) array_like, optional
        Actuated directions: the physical force is u_eq + input_matrix v.
        Default: the identity (every DOF actuated).
    name : str, optional
        Name of the StateSpace (default: ``<system>_lin``).

    Returns
    -------
    sys : control.StateSpace
        States ``system.state_names``, inputs ``F_<dof>`` (or ``v<k>``),
        outputs ``system.output_names``.
    point : OperatingPoint
    """
    x, u = _point(system, x_eq, u_eq)
    Bu = input_matrix_for(system, input_matrix)
    A, B, C, D = state_space_matrices(system)(x, u, Bu)
    ss = control.ss(
        A, B, C, D,
        states=list(system.state_names), inputs=_input_names(system, Bu),
        outputs=list(system.output_names), name=name or f"{system.name}_lin",
    )
    y = np.array(system.output(x), float).ravel()
    return ss, OperatingPoint(x=x, u=u, y=y)


def modes(ss: control.StateSpace) -> Modes:
    """Natural frequencies, damping ratios and poles of a linear model (``control.damp``)."""
    wn, zeta, poles = control.damp(ss, doprint=False)
    keep = np.imag(poles) >= 0
    order = np.argsort(wn[keep], kind="stable")
    return Modes(wn=wn[keep][order], zeta=zeta[keep][order], poles=poles[keep][order])


class CasadiIOSystem(control.NonlinearIOSystem):
    """A ``control.NonlinearIOSystem`` of a MechanicalSystem with exact linearization.

    States x = [q; qdot] (generalized), inputs v (physical force = input_matrix v),
    outputs the decoded [q; qdot]. Simulation (``control.input_output_response``)
    calls the CasADi ``ode`` and ``output``; ``linearize`` uses CasADi Jacobians
    instead of python-control's finite differences.
    """

    def __init__(self, system: MechanicalSystem, input_matrix=None, name: str | None = None):
        self.mechanical_system = system
        self.input_matrix = input_matrix_for(system, input_matrix)
        self._matrices = state_space_matrices(system)
        ode, out, Bu = system.ode, system.output, self.input_matrix
        super().__init__(
            lambda t, x, v, params: np.array(ode(x, Bu @ np.asarray(v, float)), float).ravel(),
            lambda t, x, v, params: np.array(out(x), float).ravel(),
            states=list(system.state_names), inputs=_input_names(system, Bu),
            outputs=list(system.output_names), name=name or system.name,
        )

    def linearize(self, x0, u0=None, t=0, params=None, eps=None, copy_names=False, **kwargs):
        """The exact linearization about (x0, u0), u0 in this system's inputs v.

        Same signature and naming behaviour as the base class; ``t``,
        ``params`` and ``eps`` are accepted for compatibility and not needed.
        """
        v0 = np.zeros(self.ninputs) if u0 is None else np.asarray(u0, float).ravel()
        x = np.asarray(x0, float).ravel()
        A, B, C, D = self._matrices(x, self.input_matrix @ v0, self.input_matrix)
        linsys = control.StateSpace(A, B, C, D, self.dt, remove_useless_states=False)
        if copy_names:
            linsys._copy_names(self, prefix_suffix_name="linearized")
        return control.StateSpace(linsys, **kwargs)


def nlsys(system: MechanicalSystem, input_matrix=None, name: str | None = None) -> CasadiIOSystem:
    """A python-control nonlinear I/O system of ``system`` with exact ``linearize``.

    Parameters
    ----------
    system : MechanicalSystem
    input_matrix : (n, n_u) array_like, optional
        The inputs v act as the physical force input_matrix v (identity if omitted).
    name : str, optional
    """
    return CasadiIOSystem(system, input_matrix, name)
