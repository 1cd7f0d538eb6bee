"""POD-Galerkin reduced-order models with the true physics: the ideal linear projection.

For a truth in physical coordinates q (n,) and an orthonormal basis Phi (n, r) with
shift q_s (a :class:`~llnn_sym.pod.PODBasis`), the ROM lives in z (r,) with

    q = q_s + Phi z,                       z = Phi^T (q - q_s)
    T_r(z, zdot) = T(q_s + Phi z, Phi zdot)   (M_r = Phi^T M Phi, in closed form when M is constant)
    V_r(z) = V(q_s + Phi z)
    damping force Phi^T d(q_s + Phi z, Phi zdot)   (C_r = Phi^T C Phi for constant C)

and the physical force enters through J_dec^T = Phi^T. It is a
:class:`~llnn_sym.mechanics.MechanicalSystem` with the basis as encoder and
decoder, so its ODE, lift, output, linearization and integration are the same
code as every other model's. With r = n it is the truth in rotated coordinates.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import casadi as ca
import numpy as np

from .mechanics import ConstantDamping, Expr, MechanicalSystem, _const
from .pod import PODBasis

#: how far Phi^T Phi may be from the identity
ORTHONORMAL_TOL = 1e-8


@dataclasses.dataclass(frozen=True)
class ProjectedDamping:
    """A damping law of the truth seen through q = shift + Phi z: Phi^T d(q, Phi zdot).

    Attributes
    ----------
    force_function : casadi.Function
        The truth's damping force ``(q, qdot) -> d`` (n,).
    matrix_function : casadi.Function
        The truth's damping matrix ``(q, qdot) -> C`` (n, n).
    modes : (n, r) ndarray
    shift : (n,) ndarray
    """

    force_function: ca.Function
    matrix_function: ca.Function
    modes: Any
    shift: Any

    def _full(self, z: Expr, zdot: Expr) -> tuple[Expr, Expr, Expr]:
        Phi = _const(z, self.modes)
        return _const(z, self.shift) + ca.mtimes(Phi, z), ca.mtimes(Phi, zdot), Phi

    def matrix(self, system: MechanicalSystem, z: Expr, zdot: Expr) -> Expr:
        q, qdot, Phi = self._full(z, zdot)
        return ca.mtimes([Phi.T, self.matrix_function(q, qdot), Phi])

    def force(self, system: MechanicalSystem, z: Expr, zdot: Expr) -> Expr:
        q, qdot, Phi = self._full(z, zdot)
        return ca.mtimes(Phi.T, self.force_function(q, qdot))


def galerkin_rom(system: MechanicalSystem, basis: PODBasis, name: str | None = None) -> MechanicalSystem:
    """The Galerkin projection of ``system`` on ``basis`` (see the module docstring).

    Parameters
    ----------
    system : MechanicalSystem
        The truth, in physical coordinates (no encoder/decoder of its own).
    basis : PODBasis
        Orthonormal ``modes`` (n, r) and ``shift`` (n,).
    name : str, optional
        Default ``"<system>-galerkin-<r>"``.

    Returns
    -------
    MechanicalSystem
        m = r latent coordinates, n = system.n physical ones, the truth's symbol type.

    Raises
    ------
    ValueError
        If the system has its own coordinate map, the basis has the wrong number
        of rows, or its columns are not orthonormal.
    """
    if system.encoder is not None:
        raise ValueError(f"galerkin_rom: {system.name} has its own encoder/decoder; project the "
                         "truth in its physical coordinates")
    Phi, shift = np.asarray(basis.modes, float), np.asarray(basis.shift, float)
    n, r = Phi.shape
    if n != system.n or shift.shape != (n,):
        raise ValueError(f"galerkin_rom: basis modes {Phi.shape} and shift {shift.shape} do not fit "
                         f"{system.name} with n = {system.n}")
    gap = np.abs(Phi.T @ Phi - np.eye(r)).max()
    if gap > ORTHONORMAL_TOL:
        raise ValueError(f"galerkin_rom: the basis columns are not orthonormal (|Phi^T Phi - I| = {gap:.2e})")

    def full(z: Expr) -> Expr:
        return _const(z, shift) + ca.mtimes(_const(z, Phi), z)

    def tangent(z: Expr, zdot: Expr) -> Expr:
        return ca.mtimes(_const(z, Phi), zdot)

    kinetic = mass = None
    if system.mass is not None and _constant_mass(system):
        M = np.array(system.mass_function(np.zeros(n), np.zeros(n)), float)
        M_r = Phi.T @ M @ Phi
        mass = lambda z: _const(z, M_r)  # noqa: E731
    elif system.mass is not None:
        mass = lambda z: ca.mtimes([_const(z, Phi).T, system.mass_function(full(z), 0 * full(z)),  # noqa: E731
                                    _const(z, Phi)])
    else:
        kinetic = lambda z, zdot: system.kinetic_function(full(z), tangent(z, zdot))  # noqa: E731

    if isinstance(system.damping, ConstantDamping):
        damping = ConstantDamping(Phi.T @ np.asarray(system.damping.C, float) @ Phi)
    else:
        q, qd = system.S.sym("q", n), system.S.sym("qdot", n)
        force = ca.Function("damping_force", [q, qd], [system.damping.force(system, q, qd)])
        damping = ProjectedDamping(force, system.damping_function, Phi, shift)

    return MechanicalSystem(
        name=name or f"{system.name}-galerkin-{r}",
        m=r,
        n=n,
        potential=lambda z: system.potential_function(full(z)),
        damping=damping,
        kinetic=kinetic,
        mass=mass,
        encoder=lambda q: ca.mtimes(_const(q, Phi).T, q - _const(q, shift)),
        decoder=full,
        sym=system.sym,
        coordinate_names=tuple(f"z{i + 1}" for i in range(r)),
        physical_names=system.physical_names,
        params=dict(truth=system.name, r=r),
    )


def _constant_mass(system: MechanicalSystem) -> bool:
    q = system.S.sym("q", system.m)
    M = system.S(system.mass(q))
    return not ca.depends_on(M, q)
