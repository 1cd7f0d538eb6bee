"""The von Karman FE beam: frequencies, static hardening, derivatives, loads, names."""
import dataclasses

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_bvp

from llnn_sym import get_system
from llnn_sym.structural import ConstantMassForm, to_scipy
from llnn_sym.systems import Beam

#: beta_k L of a clamped-clamped (cos cosh = 1) and a clamped-free (cos cosh = -1) beam.
BETA_L = {"clamped-clamped": [4.7300, 7.8532, 10.9956, 14.1372, 17.2788],
          "clamped-free": [1.8751, 4.6941, 7.8548, 10.9955, 14.1372]}


@pytest.mark.parametrize("support", sorted(BETA_L))
def test_linear_frequencies_match_euler_bernoulli(support):
    """First 5 bending frequencies within 0.5 % of (beta_k L)^2 sqrt(EI / (rho A L^4))."""
    beam = Beam(elements=60, support=support)
    omega, phi = beam.modes(5)
    exact = np.array(BETA_L[support]) ** 2 * np.sqrt(beam.EI / (beam.rhoA * beam.length**4))
    assert np.abs(omega / exact - 1).max() < 5e-3
    assert np.allclose(phi.T @ beam.mass_matrix @ phi, np.eye(5), atol=1e-9)
    assert np.abs(phi[beam.dofs("u")]).max() < 1e-9 * np.abs(phi).max()  # bending modes: no u


def _static_fe(beam: Beam, load: np.ndarray, steps: int = 10) -> np.ndarray:
    """Solve f_int(q) = load by Newton with load stepping."""
    import scipy.sparse.linalg

    tangent = beam.system.tangent_function
    q = np.zeros(beam.n)
    for lam in np.linspace(0, 1, steps + 1)[1:]:
        for _ in range(30):
            f_int, K = tangent(q)
            r = np.asarray(f_int).ravel() - lam * load
            dq = scipy.sparse.linalg.spsolve(to_scipy(K).tocsc(), -r)
            q += dq
            if np.abs(dq).max() < 1e-13:
                break
    return q


def _static_reference(beam: Beam, p: float) -> float:
    """Midspan deflection of the clamped-clamped von Karman beam under a uniform load p (N/m).

    Immovable ends make the axial force N constant, N = EA/L int_0^L w'^2/2 dx, and
    EI w'''' - N w'' = p (Woinowsky-Krieger, J. Appl. Mech. 17, 1950; Nayfeh & Mook,
    Nonlinear Oscillations, 1979, ch. 7): solved by scipy's solve_bvp with N as unknown.
    """
    L, EI, EA = beam.length, beam.EI, beam.EA

    def rhs(x, y, N):
        return np.vstack([y[1], y[2], y[3], (p + N[0] * y[2]) / EI, 0.5 * y[1] ** 2])

    def bc(ya, yb, N):
        return np.array([ya[0], ya[1], yb[0], yb[1], ya[4], yb[4] - N[0] * L / EA])

    x = np.linspace(0, L, 201)
    w_lin = p * x**2 * (L - x) ** 2 / (24 * EI)
    guess = np.vstack([w_lin, np.gradient(w_lin, x), np.zeros_like(x), np.zeros_like(x),
                       np.zeros_like(x)])
    sol = solve_bvp(rhs, bc, x, guess, p=[EA / L * 1e-6], tol=1e-10, max_nodes=100000)
    assert sol.success, sol.message
    return float(sol.sol(L / 2)[0])


def test_static_deflection_hardens_like_the_von_karman_beam_equation():
    """Uniform load with a linear midspan deflection of 3 h: FE within 0.5 % of the BVP."""
    beam = Beam(elements=40)
    p = 3 * beam.thickness * 384 * beam.EI / beam.length**4
    q = _static_fe(beam, p * beam.distributed_load())
    w_mid = beam.field(q, "w")[beam.elements // 2]
    reference = _static_reference(beam, p)
    assert abs(w_mid / reference - 1) < 5e-3
    assert w_mid < 0.6 * 3 * beam.thickness  # strongly hardening: well below the linear 3 h


@pytest.mark.parametrize("sym", ["SX", "MX"])
def test_tangent_matches_finite_differences_of_the_potential(sym):
    beam = Beam(elements=5, support="clamped-free", sym=sym)
    system = beam.system
    q = np.random.default_rng(0).standard_normal(beam.n) * 1e-3
    f_int, K = (np.asarray(a) for a in system.tangent_function(q))
    V = system.potential_function
    eps = 1e-7
    fd_f = np.array([(float(V(q + eps * e)) - float(V(q - eps * e))) / (2 * eps)
                     for e in np.eye(beam.n)])
    fd_K = np.stack([(np.asarray(system.tangent_function(q + 1e-9 * e)[0])
                      - np.asarray(system.tangent_function(q - 1e-9 * e)[0])).ravel() / 2e-9
                     for e in np.eye(beam.n)], axis=1)
    assert np.allclose(f_int.ravel(), fd_f, rtol=1e-5, atol=1e-6 * np.abs(fd_f).max())
    assert np.allclose(K, fd_K, rtol=1e-5, atol=1e-6 * np.abs(K).max())
    assert np.allclose(to_scipy(system.tangent_function(np.zeros(beam.n))[1]).toarray(),
                       beam.linear_stiffness.toarray())


def test_potential_graph_grows_linearly_with_elements():
    """No O(N^2) graph: SX instructions of V per element stay constant."""
    counts = []
    for N in (20, 80):
        beam = Beam(elements=N)
        q = ca.SX.sym("q", beam.n)
        counts.append(ca.Function("V", [q], [beam.potential(q)]).n_instructions() / N)
    assert counts[1] < 1.1 * counts[0]


def test_rayleigh_damping_gives_the_modal_ratios():
    beam = Beam(elements=30, damping_ratios=(0.01, 0.03))
    omega, phi = beam.modes(2)
    zeta = np.diag(phi.T @ beam.damping_matrix @ phi) / (2 * omega)
    assert np.allclose(zeta, [0.01, 0.03], rtol=1e-9)
    form = ConstantMassForm.from_system(beam.system)
    assert abs(form.C - beam.damping_matrix).max() == 0 and abs(form.M - beam.mass_matrix).max() == 0


def test_loads_are_consistent_nodal_forces():
    beam = Beam(elements=10, support="clamped-free")
    w = beam.dofs("w")
    at_node = beam.point_load(0.3 * beam.length)  # node 3
    assert at_node[w][2] == pytest.approx(1.0) and np.abs(at_node).sum() == pytest.approx(1.0)
    uniform = beam.distributed_load()  # 1 N/m over 1 m; half an element's share sits on the clamp
    assert uniform[w].sum() == pytest.approx(beam.length - beam.element_length / 2)
    linear = beam.distributed_load(lambda x: x)  # int x dx = 1/2, minus the clamp's (tiny) share
    assert linear[w].sum() == pytest.approx(0.5 - 0.15 * beam.element_length**2)  # int s N1 = 3/20


def test_names_sizes_and_errors():
    assert get_system("beam-335").m == 1002 and get_system("cantilever-4").m == 12
    assert get_system("beam-3").coordinate_names[:3] == ("u1", "w1", "theta1")
    for bad in ("beam-1", "cantilever-0"):
        with pytest.raises(ValueError, match="elements"):
            get_system(bad)
    with pytest.raises(ValueError, match="beam-N"):
        get_system("beam")


@pytest.mark.parametrize("elements", [6, 7])  # a node at midspan (its own image) or none
def test_the_clamped_clamped_mirror_is_a_symmetry_of_the_nonlinear_beam(elements):
    """R M R = M, R C R = C and V(R q) = V(q), f_int(R q) = R f_int(q) far in the nonlinear range;
    a cantilever has no mirror."""
    beam = Beam(elements=elements)
    mirror, system = beam.mirror, beam.system
    assert system.mirror is mirror and Beam(elements=4, support="clamped-free").mirror is None
    R = np.zeros((beam.n, beam.n))
    R[np.arange(beam.n), mirror.perm] = mirror.sign
    np.testing.assert_allclose(R @ R, np.eye(beam.n))
    for A in (beam.mass_matrix.toarray(), beam.damping_matrix.toarray()):
        np.testing.assert_allclose(R @ A @ R, A, atol=1e-12 * np.abs(A).max())
    q = np.random.default_rng(1).standard_normal(beam.n) * 5 * beam.thickness
    V = system.potential_function
    assert float(V(mirror(q))) == pytest.approx(float(V(q)), rel=1e-12)
    f = np.asarray(system.tangent_function(q)[0]).ravel()
    np.testing.assert_allclose(np.asarray(system.tangent_function(mirror(q))[0]).ravel(), mirror(f),
                               atol=1e-10 * np.abs(f).max())
    # the w DOF of node 1 is that of node N - 1, the rotations change sign
    w, theta = beam.dofs("w"), beam.dofs("theta")
    assert mirror(q)[w[0]] == q[w[-1]] and mirror(q)[theta[0]] == -q[theta[-1]]


def test_a_mirror_must_be_a_signed_permutation_that_is_its_own_inverse():
    from llnn_sym.mechanics import Mirror

    Mirror([1, 0, 2], [1, 1, -1])
    for perm, sign in (([1, 2, 0], [1, 1, 1]), ([1, 0, 2], [1, -1, 1]), ([0, 0, 2], [1, 1, 1]), ([1, 0], [2, 2]),
                       ([0.7, 0.2, 2], [1, 1, 1])):
        with pytest.raises(ValueError, match="mirror"):
            Mirror(perm, sign)
    beam = Beam(elements=3)
    with pytest.raises(ValueError, match="mirror must be a Mirror of the n = 6"):
        dataclasses.replace(beam.system, mirror=Mirror([1, 0, 2], [1, 1, 1]))
