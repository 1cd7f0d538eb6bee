"""llnn_sym.galerkin: the POD-Galerkin ROM against independent numpy projections."""
from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from llnn_sym.compare import paper_case, relative_errors
from llnn_sym.galerkin import galerkin_rom
from llnn_sym.integrate import simulate
from llnn_sym.mechanics import MechanicalSystem, RayleighDamping
from llnn_sym.pod import PODBasis
from llnn_sym.systems import chain_matrix, duffing_chain

RNG = np.random.default_rng(7)


def random_basis(n, r, shift=True):
    Phi = np.linalg.qr(RNG.standard_normal((n, n)))[0][:, :r]
    return PODBasis(Phi, np.ones(min(n, r)), 0.1 * RNG.standard_normal(n) if shift else np.zeros(n))


def chain_residual(q, qdot, u, C_of_q, alpha=0.5):
    """f - K q - alpha q^3 - C(q) qdot of a unit-mass Duffing chain (numpy)."""
    return u - chain_matrix(q.size, 1.0) @ q - alpha * q**3 - C_of_q(q) @ qdot


def test_ode_is_the_projected_duffing_force():
    n, r = 7, 3
    truth, basis = duffing_chain(n), random_basis(n, r)
    rom = galerkin_rom(truth, basis)
    Phi, s = basis.modes, basis.shift
    for _ in range(3):
        z, zd, u = RNG.standard_normal(r), RNG.standard_normal(r), RNG.standard_normal(n)
        q, qd = s + Phi @ z, Phi @ zd
        zdd = Phi.T @ chain_residual(q, qd, u, lambda q: chain_matrix(n, 0.9))  # M_r = Phi^T I Phi = I
        np.testing.assert_allclose(np.array(rom.ode(np.r_[z, zd], u)).ravel(), np.r_[zd, zdd], atol=1e-12)
    np.testing.assert_allclose(np.array(rom.input_map_function(np.zeros(r))), Phi.T, atol=1e-14)
    np.testing.assert_allclose(np.array(rom.lift(s + Phi @ z, Phi @ zd)).ravel(), np.r_[z, zd], atol=1e-12)


def test_other_damping_laws_are_projected():
    n, r = 5, 2
    truth = duffing_chain(n)
    truth = MechanicalSystem(**{**truth.__dict__, "damping": RayleighDamping(0.1, 0.9)})
    basis = random_basis(n, r)
    rom = galerkin_rom(truth, basis)
    Phi, s = basis.modes, basis.shift
    z, zd, u = RNG.standard_normal(r), RNG.standard_normal(r), RNG.standard_normal(n)
    q, qd = s + Phi @ z, Phi @ zd
    C = lambda q: 0.1 * np.eye(n) + 0.9 * (chain_matrix(n, 1.0) + 1.5 * np.diag(q**2))  # noqa: E731
    np.testing.assert_allclose(np.array(rom.ode(np.r_[z, zd], u)).ravel()[r:],
                               Phi.T @ chain_residual(q, qd, u, C), atol=1e-12)
    np.testing.assert_allclose(np.array(rom.damping_function(z, zd)), Phi.T @ C(q) @ Phi, atol=1e-12)


def test_full_basis_reproduces_the_truth():
    truth, case = duffing_chain(5), paper_case(5, duration=4.0)
    rom = galerkin_rom(truth, random_basis(5, 5, shift=True))
    run = lambda s: simulate(s, t=case.t, u=case.force, y0=(case.q0, case.qdot0), rtol=1e-10, atol=1e-12)  # noqa: E731
    e_q, e_v = relative_errors(run(rom), run(truth))
    assert max(e_q.max(), e_v.max()) < 1e-7


@pytest.mark.parametrize("inertia", ["kinetic", "mass"])
def test_state_dependent_inertia_full_basis_is_a_rotation(inertia):
    n = 3
    if inertia == "kinetic":
        energy = dict(kinetic=lambda q, qd: 0.5 * ca.dot(qd, (1 + q**2) * qd) + 0.1 * q[0] * qd[1] ** 2)
    else:
        energy = dict(mass=lambda q: ca.diag(1 + q**2 + 0.5 * q[0]))
    truth = MechanicalSystem(name="toy", m=n, potential=lambda q: ca.sumsqr(q) + ca.sum1(q**4),
                             damping=duffing_chain(n).damping, **energy)
    basis = random_basis(n, n, shift=False)
    rom, Phi = galerkin_rom(truth, basis), basis.modes
    q, qd, u = RNG.standard_normal(n), RNG.standard_normal(n), RNG.standard_normal(n)
    full = np.array(truth.ode(np.r_[q, qd], u)).ravel()
    reduced = np.array(rom.ode(np.r_[Phi.T @ q, Phi.T @ qd], u)).ravel()
    np.testing.assert_allclose(reduced, np.r_[Phi.T @ full[:n], Phi.T @ full[n:]], atol=1e-12)


def test_rejects_a_basis_that_is_not_orthonormal_or_misfits():
    truth = duffing_chain(4)
    with pytest.raises(ValueError, match="orthonormal"):
        galerkin_rom(truth, PODBasis(np.ones((4, 2)), np.ones(2), np.zeros(4)))
    with pytest.raises(ValueError, match="n = 4"):
        galerkin_rom(truth, random_basis(5, 2))
