"""MechanicalSystem: derived quantities against finite differences and closed forms."""
import casadi as ca
import numpy as np
import pytest

from llnn_sym import ConstantDamping, MechanicalSystem, RayleighDamping, five_dof, two_dof
from llnn_sym.systems import chain_matrix

RNG = np.random.default_rng(0)


def fd_jacobian(f, x, h=1e-6):
    x = np.asarray(x, float)
    cols = []
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = h
        cols.append((np.asarray(f(x + e)).ravel() - np.asarray(f(x - e)).ravel()) / (2 * h))
    return np.stack(cols, axis=1)


@pytest.mark.parametrize("sym", ["SX", "MX"])
@pytest.mark.parametrize("make", [two_dof, five_dof])
def test_stiffness_is_hessian_of_potential_by_finite_differences(make, sym):
    s = make().with_sym(sym)
    q = RNG.uniform(-0.8, 0.8, s.m)
    grad = lambda q_: fd_jacobian(lambda p: s.potential_function(p), q_, 1e-5).ravel()
    K_fd = fd_jacobian(grad, q, 1e-4)
    np.testing.assert_allclose(np.array(s.stiffness_function(q)), K_fd, atol=1e-6)


def test_two_dof_force_is_equation_A1_A2():
    s = two_dof()
    q, qd, qdd = RNG.normal(size=(3, 2))
    grad_v = fd_jacobian(lambda p: s.potential_function(p), q).ravel()
    expected = qdd + grad_v + 0.1 * qd
    np.testing.assert_allclose(np.array(s.force_function(q, qd, qdd)).ravel(), expected, atol=1e-8)


def test_five_dof_force_is_equation_A9():
    s = five_dof()
    q, qd, qdd = RNG.normal(size=(3, 5))
    K, C = chain_matrix(5, 1.0), chain_matrix(5, 0.9)
    expected = qdd + C @ qd + K @ q + 0.5 * q**3
    np.testing.assert_allclose(np.array(s.force_function(q, qd, qdd)).ravel(), expected, atol=1e-12)


def _pendulum_like(sym):
    """A system with a configuration-dependent mass, general T and Rayleigh damping."""

    def kinetic(q, qd):
        M = ca.vertcat(ca.horzcat(2 + ca.cos(q[1]), 0.3), ca.horzcat(0.3, 1 + q[0] ** 2))
        return 0.5 * ca.dot(qd, ca.mtimes(M, qd)) + 0.1 * qd[0] ** 4

    return MechanicalSystem(
        name="test",
        m=2,
        kinetic=kinetic,
        potential=lambda q: ca.cos(q[0]) * q[1] ** 2 + q[0] ** 4,
        damping=RayleighDamping(0.2, 0.05),
        sym=sym,
    )


@pytest.mark.parametrize("sym", ["SX", "MX"])
def test_general_kinetic_energy_euler_lagrange_by_finite_differences(sym):
    """f = d/dt dT/dqdot - dT/dq + dV/dq + C qdot, with d/dt by finite differences along a motion."""
    s = _pendulum_like(sym)
    q0, qd0, qdd0 = RNG.normal(size=(3, 2)) * 0.5
    h = 1e-5
    q_at = lambda t: q0 + qd0 * t + 0.5 * qdd0 * t**2  # noqa: E731
    qd_at = lambda t: qd0 + qdd0 * t  # noqa: E731
    T = lambda q, qd: float(s.kinetic_function(q, qd))  # noqa: E731
    mom = lambda t: fd_jacobian(lambda v: T(q_at(t), v), qd_at(t), 1e-6).ravel()  # noqa: E731
    dmom_dt = (mom(h * 100) - mom(-h * 100)) / (2 * h * 100)
    dT_dq = fd_jacobian(lambda v: T(v, qd0), q0).ravel()
    dV_dq = fd_jacobian(lambda v: s.potential_function(v), q0).ravel()
    M = np.array(s.mass_function(q0, qd0))
    K = np.array(s.stiffness_function(q0))
    damping = (0.2 * M + 0.05 * K) @ qd0
    expected = dmom_dt - dT_dq + dV_dq + damping
    got = np.array(s.force_function(q0, qd0, qdd0)).ravel()
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.array(s.damping_function(q0, qd0)), 0.2 * M + 0.05 * K, atol=1e-12)
    # mass = d2T/dqdot2 by finite differences of the momentum
    M_fd = fd_jacobian(lambda v: fd_jacobian(lambda w: T(q0, w), v, 1e-5).ravel(), qd0, 1e-4)
    np.testing.assert_allclose(M, M_fd, atol=1e-5)


@pytest.mark.parametrize("sym", ["SX", "MX"])
@pytest.mark.parametrize("make", [two_dof, five_dof, _pendulum_like])
def test_ode_is_consistent_with_force_and_implicit_residual(make, sym):
    s = make(sym) if make is _pendulum_like else make().with_sym(sym)
    x = RNG.normal(size=2 * s.m) * 0.5
    u = RNG.normal(size=s.n)
    xdot = np.array(s.ode(x, u)).ravel()
    np.testing.assert_allclose(xdot[: s.m], x[s.m :])
    f = np.array(s.force_function(x[: s.m], x[s.m :], xdot[s.m :])).ravel()
    np.testing.assert_allclose(f, u, atol=1e-10)
    np.testing.assert_allclose(np.array(s.ode_implicit(xdot, x, u)).ravel(), 0, atol=1e-10)


def test_encoder_decoder_input_map_is_decoder_jacobian_transpose():
    """A linear change of coordinates y = A q: forces map by A^T, motions by A."""
    A = np.array([[2.0, 0.5], [0.0, 1.0]])
    Ainv = np.linalg.inv(A)
    base = two_dof()
    s = MechanicalSystem(
        name="mapped",
        m=2,
        n=2,
        potential=lambda q: base.potential(ca.mtimes(A, q)),
        mass=lambda q: ca.DM(A.T @ A),
        damping=ConstantDamping(A.T @ np.diag([0.1, 0.1]) @ A),
        encoder=lambda y: ca.mtimes(Ainv, y),
        decoder=lambda q: ca.mtimes(A, q),
    )
    y, yd, ydd = RNG.normal(size=(3, 2)) * 0.3
    # same physics in other coordinates: physical force of a physical motion agrees
    np.testing.assert_allclose(
        np.array(s.physical_force(y, yd, ydd)), np.array(base.force_function(y, yd, ydd)), atol=1e-12
    )
    np.testing.assert_allclose(np.array(s.input_map_function(y)), A.T, atol=1e-14)
    x = np.array(s.lift(y, yd)).ravel()
    np.testing.assert_allclose(np.array(s.output(x)).ravel(), np.r_[y, yd], atol=1e-14)
    u = RNG.normal(size=2)
    yddot = np.array(s.output(x + 1e-7 * np.array(s.ode(x, u)).ravel())).ravel()[2:]
    np.testing.assert_allclose((yddot - yd) / 1e-7, np.array(base.ode(np.r_[y, yd], u)).ravel()[2:], rtol=1e-5)


def test_bad_definitions_are_refused():
    with pytest.raises(ValueError, match="exactly one of"):
        MechanicalSystem(name="x", m=1, potential=lambda q: q**2, damping=ConstantDamping([[0]]))
    with pytest.raises(ValueError, match="sym must be"):
        two_dof().with_sym("DM")
