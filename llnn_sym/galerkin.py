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
from collections.abc import Callable

import casadi as ca
import numpy as np

from .manifold import QuadraticManifold
from .mechanics import ConstantDamping, Expr, MechanicalSystem, _const
from .pod import PODBasis

#: how far Phi^T Phi may be from the identity
ORTHONORMAL_TOL = 1e-8


@dataclasses.dataclass(frozen=True)
class ProjectedDamping:
    """A damping law of the truth seen through q = D(z): J^T d(D(z), J zdot), J = dD/dz.

    Attributes
    ----------
    force_function : casadi.Function
        The truth's damping force ``(q, qdot) -> d`` (n,).
    matrix_function : casadi.Function
        The truth's damping matrix ``(q, qdot) -> C`` (n, n).
    decode : callable ``z -> q``
        The ROM's decoder (affine for a POD basis, quadratic on a manifold).
    """

    force_function: ca.Function
    matrix_function: ca.Function
    decode: Callable[[Expr], Expr]

    def _full(self, z: Expr, zdot: Expr) -> tuple[Expr, Expr, Expr]:
        q = self.decode(z)
        J = ca.jacobian(q, z)
        return q, ca.mtimes(J, zdot), J

    def matrix(self, system: MechanicalSystem, z: Expr, zdot: Expr) -> Expr:
        q, qdot, J = self._full(z, zdot)
        return ca.mtimes([J.T, self.matrix_function(q, qdot), J])

    def force(self, system: MechanicalSystem, z: Expr, zdot: Expr) -> Expr:
        q, qdot, J = self._full(z, zdot)
        return ca.mtimes(J.T, self.force_function(q, qdot))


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
        damping = ProjectedDamping(force, system.damping_function, full)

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


def manifold_galerkin_rom(system: MechanicalSystem, manifold: QuadraticManifold,
                          name: str | None = None) -> MechanicalSystem:
    """The Galerkin projection of ``system`` on a quadratic manifold q = D(z) (llnn_sym.manifold):
    T_r = T(D(z), J zdot), V_r = V(D(z)), damping J^T d(D(z), J zdot), input J^T, J = dD/dz.

    The nonlinear counterpart of :func:`galerkin_rom`: on a von Karman beam the manifold
    carries the slaved axial motion that a linear basis of the same size cannot (membrane
    locking), and its damping J^T C J grows with the amplitude as the truth's does.

    Parameters
    ----------
    system : MechanicalSystem
        The truth, in physical coordinates.
    manifold : QuadraticManifold
        Its modes (n, m), encoder (m, n), theta (n, p) and shift (n,).
    """
    if system.encoder is not None:
        raise ValueError(f"manifold_galerkin_rom: {system.name} has its own encoder/decoder")
    n, m = manifold.modes.shape
    if n != system.n:
        raise ValueError(f"manifold_galerkin_rom: manifold of n = {n} DOFs for {system.name} with n = {system.n}")
    decode = manifold.decode_expr

    def kinetic(z: Expr, zdot: Expr) -> Expr:
        return system.kinetic_function(decode(z), ca.jtimes(decode(z), z, zdot))

    q, qd = system.S.sym("q", n), system.S.sym("qdot", n)
    force = ca.Function("damping_force", [q, qd], [system.damping.force(system, q, qd)])
    return MechanicalSystem(
        name=name or f"{system.name}-qm-galerkin-{m}",
        m=m,
        n=n,
        potential=lambda z: system.potential_function(decode(z)),
        damping=ProjectedDamping(force, system.damping_function, decode),
        kinetic=kinetic,
        encoder=lambda y: ca.mtimes(_const(y, manifold.encoder), y - _const(y, manifold.shift)),
        decoder=decode,
        sym=system.sym,
        coordinate_names=tuple(f"z{i + 1}" for i in range(m)),
        physical_names=system.physical_names,
        params=dict(truth=system.name, r=m, manifold="quadratic"),
    )


def _constant_mass(system: MechanicalSystem) -> bool:
    q = system.S.sym("q", system.m)
    M = system.S(system.mass(q))
    return not ca.depends_on(M, q)
