"""simulate and discretize against scipy and against each other."""
import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from llnn_sym import ConstantDamping, MechanicalSystem, UserError, five_dof, two_dof
from llnn_sym.integrate import discretize, simulate, stable_steps
from llnn_sym.systems import chain_matrix

T = np.linspace(0.0, 10.0, 501)


def paper_force(t):
    """The paper's two-dof validation force (section 4.1)."""
    s = np.sin(2 * t) + np.sin(4 * t)
    return np.array([0.5 * s, s])


def two_dof_rhs(t, x, L0=1.0, c=0.1):
    """Equations (A.1)-(A.2) written out by hand, independent of the CasADi model."""
    q1, q2, v1, v2 = x
    Lx, Ly = np.hypot(L0 + q1, q2), np.hypot(q1, L0 + q2)
    gx = (Lx - L0) / Lx * np.array([L0 + q1, q2])
    gy = (Ly - L0) / Ly * np.array([q1, L0 + q2])
    acc = paper_force(t) - gx - gy - c * np.array([v1, v2])
    return [v1, v2, *acc]


@pytest.mark.parametrize("method", ["cvodes", "idas", "collocation"])
def test_simulate_two_dof_matches_solve_ivp(method):
    ref = solve_ivp(two_dof_rhs, (0, 10), [0.3, 0.4, 0, 0], t_eval=T, rtol=1e-11, atol=1e-12)
    traj = simulate(two_dof(), None, T, paper_force, y0=([0.3, 0.4], [0, 0]), method=method,
                    options={"number_of_finite_elements": 20} if method == "collocation" else None)
    np.testing.assert_allclose(traj.x, ref.y.T, atol=1e-6)
    np.testing.assert_allclose(traj.y, traj.x)  # identity coordinate map
    np.testing.assert_allclose(traj.u, paper_force(T).T)


def test_simulate_zero_order_hold_matches_piecewise_solve_ivp():
    s = five_dof()
    K, C = chain_matrix(5, 1.0), chain_matrix(5, 0.9)
    t = np.linspace(0, 3, 31)
    u = np.zeros((t.size, 5))
    u[:, 4] = np.sin(2 * t)
    x = np.r_[np.linspace(0.1, 0.5, 5), np.zeros(5)]
    expected = [x]
    for k in range(t.size - 1):
        rhs = lambda _, z, f=u[k]: np.r_[z[5:], f - K @ z[:5] - 0.5 * z[:5] ** 3 - C @ z[5:]]
        x = solve_ivp(rhs, (t[k], t[k + 1]), x, rtol=1e-11, atol=1e-12).y[:, -1]
        expected.append(x)
    traj = simulate(s, expected[0], t, u)
    np.testing.assert_allclose(traj.x, np.array(expected), atol=1e-7)


def _linear_rom(sym="SX"):
    """The two-dof system linearized at 0, in rotated and scaled coordinates z = A q."""
    A = np.array([[2.0, 1.0], [-0.5, 1.5]])
    Ainv = np.linalg.inv(A)
    K, C = np.eye(2), 0.1 * np.eye(2)
    # q = Ainv z: T = 1/2 zdot^T Ainv^T Ainv zdot, V = 1/2 z^T Ainv^T K Ainv z
    return MechanicalSystem(
        name="rotated",
        m=2,
        n=2,
        mass=lambda z: ca.DM(Ainv.T @ Ainv),
        potential=lambda z: 0.5 * ca.dot(z, ca.mtimes(ca.DM(Ainv.T @ K @ Ainv), z)),
        damping=ConstantDamping(Ainv.T @ C @ Ainv),
        encoder=lambda y: ca.mtimes(ca.DM(A), y),
        decoder=lambda z: ca.mtimes(ca.DM(Ainv), z),
        sym=sym,
    ), A


@pytest.mark.parametrize("sym", ["SX", "MX"])
def test_simulate_lifts_physical_initial_state_and_decodes(sym):
    rom, A = _linear_rom(sym)
    f = lambda t: np.array([np.sin(t), 0.0 * t])  # noqa: E731
    traj = simulate(rom, None, T, f, y0=([0.3, 0.4], [0.1, -0.2]))
    np.testing.assert_allclose(traj.x[0], np.r_[A @ [0.3, 0.4], A @ [0.1, -0.2]])
    K, C = np.eye(2), 0.1 * np.eye(2)
    rhs = lambda t, x: np.r_[x[2:], f(t) - K @ x[:2] - C @ x[2:]]  # noqa: E731
    ref = solve_ivp(rhs, (0, 10), [0.3, 0.4, 0.1, -0.2], t_eval=T, rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(traj.y, ref.y.T, atol=1e-6)
    np.testing.assert_allclose(traj.q, ref.y[:2].T, atol=1e-6)


def test_discretize_rk4_is_fourth_order_and_agrees_with_simulate():
    s = two_dof()
    x0, u0 = np.array([0.3, 0.4, 0.0, 0.0]), np.array([0.5, 1.0])
    exact = simulate(s, x0, [0.0, 0.4], u0, rtol=1e-12, atol=1e-13).x[-1]
    errors = []
    for steps in (2, 4, 8):
        F = discretize(s, 0.4, "rk4", steps=steps)
        assert F.name_in() == ["x", "u"] and F.name_out() == ["x_next"]
        errors.append(np.linalg.norm(np.array(F(x0, u0)).ravel() - exact))
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all(orders > 3.7) and np.all(orders < 4.3), orders
    F_cv = discretize(s, 0.4, "cvodes")
    np.testing.assert_allclose(np.array(F_cv(x0, u0)).ravel(), exact, atol=1e-6)


def test_bad_inputs_raise_user_errors():
    s = two_dof()
    with pytest.raises(UserError, match="exactly one of x0"):
        simulate(s, None, T)
    with pytest.raises(UserError, match="expected 2m = 4"):
        simulate(s, [0.0, 0.0], T)
    with pytest.raises(UserError, match="strictly increasing"):
        simulate(s, np.zeros(4), [0.0, 0.0, 1.0])
    with pytest.raises(UserError, match=r"u: expected"):
        simulate(s, np.zeros(4), T, np.zeros((3, 2)))
    with pytest.raises(UserError, match="method"):
        simulate(s, np.zeros(4), T, method="euler")


def test_large_structures_simulate_by_generalized_alpha_like_cvodes():
    from llnn_sym import get_system
    from llnn_sym.systems.beam import beam_of

    beam = get_system("beam-40")  # n = 117: method auto takes generalized-alpha
    load = 0.5 * beam_of(beam).point_load(0.5)
    t, rest = np.linspace(0.0, 0.4, 201), (np.zeros(beam.n), np.zeros(beam.n))
    smooth = lambda s: load * np.sin(30 * s)  # noqa: E731
    ref = simulate(beam, t=t, y0=rest, u=smooth, method="cvodes", rtol=1e-10, atol=1e-12)
    auto = simulate(beam, t=t, y0=rest, u=smooth)
    assert np.linalg.norm(auto.q - ref.q) / np.linalg.norm(ref.q) < 1e-4  # 1.7e-5 measured
    t = t[:41]
    held = np.outer(np.sin(30 * t), load)  # zero-order hold: u[k] on each interval
    ref = simulate(beam, t=t, y0=rest, u=held, method="cvodes", rtol=1e-10, atol=1e-12)
    ours = simulate(beam, t=t, y0=rest, u=held, method="generalized-alpha")
    # each jump of the held force costs the implicit step an O(h) error: 2e-3 over 200 jumps
    assert np.linalg.norm(ours.q - ref.q) / np.linalg.norm(ref.q) < 5e-3
    with pytest.raises(UserError, match="uniform"):
        simulate(beam, t=np.r_[0.0, 0.1, 0.3], y0=rest, method="generalized-alpha")


def test_stable_steps_are_the_rk4_and_euler_stability_limits():
    """RK4 holds an undamped mode up to omega h = 2 sqrt 2 = 2.83; Euler a decay up to |lambda| h = 2."""
    assert stable_steps([2.82j, -2.82j], 1.0) == 1
    assert stable_steps([2.84j], 1.0) == 2
    assert stable_steps([10.5j], 1.0) == 4  # 10.5 / 3 = 3.5 is past the limit, 10.5 / 4 inside
    assert stable_steps([-10.0], 0.3, "euler") == 2  # |1 - 3| > 1, |1 - 1.5| <= 1
    assert stable_steps([0.5, 1.0j], 1.0) == 1  # a mode that grows in the model itself is not the scheme's
    lam = [-0.147 + 2.934j]  # |R(lambda)| = 1.083: 4.9x over 20 periods
    assert stable_steps(lam, 1.0) == 2
    assert stable_steps(lam, 1.0, periods=20, max_growth=10.0) == 1
    assert stable_steps(lam, 1.0, periods=20, max_growth=4.0) == 2


def test_mpc_chooses_the_substeps_that_keep_a_stiff_mode_stable():
    """A 100 rad/s oscillator sampled at 0.05 s (omega h = 5): one RK4 step grows it 21x per
    period; the MPC's automatic substeps keep its prediction from growing over the horizon."""
    from llnn_sym.mpc import MPC, MPCSettings

    stiff = MechanicalSystem(name="stiff", m=1, potential=lambda q: 0.5 * 1e4 * q**2, mass=lambda q: ca.DM(1.0),
                             damping=ConstantDamping(np.array([[1.0]])))

    def growth_per_period(mpc):  # spectral radius of the (linear) one-period map
        x = ca.MX.sym("x", 2)
        A = np.array(ca.Function("J", [x], [ca.jacobian(mpc.discrete(x, 0.0), x)])(np.zeros(2)))
        return np.max(np.abs(np.linalg.eigvals(A)))

    auto = MPC(stiff, MPCSettings(horizon=10, period=0.05, method="rti", hessian="gauss-newton"), [0.0])
    told = MPC(stiff, MPCSettings(horizon=10, period=0.05, method="rti", hessian="gauss-newton", substeps=1), [0.0])
    assert auto.substeps == 2 and told.substeps == 1
    assert growth_per_period(told) > 20
    assert growth_per_period(auto) ** 10 <= 10 and growth_per_period(auto) < 1


def test_round_trip_is_the_orthogonal_projection_of_a_galerkin_rom():
    from llnn_sym.galerkin import galerkin_rom
    from llnn_sym.pod import pod_basis

    snapshots = np.random.default_rng(0).normal(size=(40, 5)) @ np.diag([3, 2, 1, 0.1, 0.01])
    basis = pod_basis(snapshots, 2)
    rom, q = galerkin_rom(five_dof(), basis), np.random.default_rng(1).normal(size=(7, 5))
    Phi = basis.modes  # orthonormal: q_s + Phi Phi^T (q - q_s), computed here without the ROM
    expected = basis.shift + (q - basis.shift) @ Phi @ Phi.T
    np.testing.assert_allclose(rom.round_trip(q), expected, atol=1e-12)
    np.testing.assert_allclose(rom.round_trip(q[3]), expected[3], atol=1e-12)  # one state (n,)
    assert np.array_equal(five_dof().round_trip(q), q)  # the full model: no coordinates to leave
