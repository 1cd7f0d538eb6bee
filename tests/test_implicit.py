"""The generalized-alpha integrator: accuracy against DOP853, its spectral analysis, energy,
ringing-free samples on a stiff beam, large amplitudes, failures."""
import dataclasses

import casadi as ca
import numpy as np
import pytest
import scipy.linalg
import scipy.sparse as sp
from scipy.integrate import solve_ivp

from llnn_sym import get_system
from llnn_sym.errors import SimulationError
from llnn_sym.implicit import DEFAULT_RHO_INF, GeneralizedAlpha, _Banded, integrate_implicit
from llnn_sym.mechanics import ConstantDamping, MechanicalSystem
from llnn_sym.structural import ConstantMassForm
from llnn_sym.systems import Beam
from llnn_sym.systems.beam import beam_of
from training.datasets import generate


def _energy(system, q, qdot):
    S, N, n = q.shape
    x = np.concatenate([q, qdot], axis=-1).reshape(-1, 2 * n).T
    return np.asarray(system.energy_function.map(S * N)(x)[0]).reshape(S, N)


def test_second_order_against_a_tight_explicit_reference():
    system = get_system("five-dof")
    S = 2
    rng = np.random.default_rng(0)
    A, W = rng.uniform(-1, 1, (S, 5)), rng.uniform(0, 5, (S, 5))
    q0 = rng.uniform(-0.5, 0.5, (S, 5))

    def force(t):
        return A * np.sin(W * t)

    t = np.linspace(0, 5, 501)
    ode = system.ode.map(S)
    ref = solve_ivp(lambda tt, y: np.asarray(ode(y.reshape(S, 10).T, force(tt).T)).T.ravel(),
                    (0, 5), np.concatenate([q0, np.zeros((S, 5))], 1).ravel(), method="DOP853",
                    t_eval=t, rtol=1e-12, atol=1e-13).y.reshape(S, 10, -1).transpose(0, 2, 1)
    errors = []
    for substeps in (1, 2):
        sol = integrate_implicit(system, force, t, q0, np.zeros((S, 5)), substeps=substeps)
        errors.append(np.abs(sol.q - ref[..., :5]).max())
    assert errors[1] < 2e-5 * np.abs(ref[..., :5]).max()
    assert 3.5 < errors[0] / errors[1] < 4.5  # second order
    x = np.concatenate([sol.q, sol.qdot], -1).reshape(-1, 10).T
    f = np.stack([force(tk) for tk in t], 1).reshape(-1, 5).T
    ode_acc = np.asarray(system.ode.map(x.shape[1])(x, f))[5:].T.reshape(S, -1, 5)
    assert np.allclose(sol.qddot, ode_acc, rtol=0, atol=1e-12)  # qddot is the EOM's


def _amplification(method: GeneralizedAlpha, omega_h: float, xi: float) -> np.ndarray:
    """(3, 3) map of (x, h x', h^2 a) over one step of x'' + 2 xi w x' + w^2 x = 0.

    The step's equations written out for one mode, the true acceleration eliminated by
    the equation of motion: q1 - beta a1 = ..., v1 - gamma a1 = ..., (1 - am) a1 +
    am a0 = (1 - af) qdd1 + af qdd0 (Arnold & Bruls 2007), all in units of h.
    """
    am, af, g, b = method.am, method.af, method.gamma, method.beta
    w2, c = omega_h**2, 2 * xi * omega_h
    new = np.array([[1.0, 0.0, -b], [0.0, 1.0, -g], [(1 - af) * w2, (1 - af) * c, 1 - am]])
    old = np.array([[1.0, 1.0, 0.5 - b], [0.0, 1.0, 1 - g], [-af * w2, -af * c, -am]])
    return np.linalg.solve(new, old)


@pytest.mark.parametrize("rho_inf", [0.0, 0.5, 1.0])
def test_spectral_radius_at_infinity_and_second_order_phase(rho_inf):
    method = GeneralizedAlpha.from_rho_inf(rho_inf)
    assert np.abs(np.linalg.eigvals(_amplification(method, 1e8, 0.0))).max() == pytest.approx(
        rho_inf, abs=1e-5)
    errors = []
    for omega_h in (0.02, 0.04):  # principal root exp(i w h) to O((w h)^3): second order
        lam = np.linalg.eigvals(_amplification(method, omega_h, 0.0))
        errors.append(abs(lam[np.argmax(lam.imag)] - np.exp(1j * omega_h)))
    assert 7.0 < errors[1] / errors[0] < 9.0


def _linear_chain(xi_stiff: float) -> tuple[MechanicalSystem, np.ndarray, np.ndarray]:
    """A 2-DOF linear system with Rayleigh damping C = b K; returns it, M and K."""
    M, K = np.diag([1.0, 2.0]), np.array([[30.0, -10.0], [-10.0, 10.0]])
    C = xi_stiff * K
    system = MechanicalSystem(name="linear-2", m=2, potential=lambda q: 0.5 * ca.bilin(K, q, q),
                              mass=lambda q: ca.DM(M), damping=ConstantDamping(C))
    return system, M, K


@pytest.mark.parametrize("rho_inf,b", [(0.0, 0.0), (DEFAULT_RHO_INF, 0.0), (DEFAULT_RHO_INF, 0.01),
                                       (1.0, 0.0)])
def test_linear_response_is_the_methods_amplification(rho_inf, b):
    """Mode by mode, the integrated states are powers of the method's amplification matrix:
    the numerical dissipation (and the energy decay it implies) is exactly the method's."""
    system, M, K = _linear_chain(b)
    lam, phi = scipy.linalg.eigh(K, M)
    omega = np.sqrt(lam)
    h = 2.0 / omega[-1]  # omega h = 0.6 and 2 (a low and a stiff mode)
    t = np.arange(40) * h
    q0, v0 = np.array([[0.3, -0.2]]), np.array([[0.5, 1.0]])
    sol = integrate_implicit(system, lambda tt: np.zeros((1, 2)), t, q0, v0, rho_inf=rho_inf)
    method = GeneralizedAlpha.from_rho_inf(rho_inf)
    eta, deta = phi.T @ M @ q0[0], phi.T @ M @ v0[0]  # modal coordinates
    expected = np.zeros((t.size, 2))
    for i, w in enumerate(omega):
        xi = 0.5 * b * w
        x = np.array([eta[i], h * deta[i], h**2 * (-w**2 * eta[i] - 2 * xi * w * deta[i])])
        A = _amplification(method, w * h, xi)
        for k in range(t.size):
            expected[k, i] = x[0]
            x = A @ x
    assert np.allclose(sol.q[0], expected @ phi.T, rtol=0, atol=1e-9)
    energy = 0.5 * (np.einsum("ni,ij,nj->n", sol.qdot[0], M, sol.qdot[0])
                    + np.einsum("ni,ij,nj->n", sol.q[0], K, sol.q[0]))
    if rho_inf == 1.0:  # Newmark's average acceleration: a linear structure's energy is kept
        assert np.abs(energy / energy[0] - 1).max() < 1e-10
    else:
        assert energy[-1] < (0.9 if rho_inf == 0.0 else 0.99) * energy[0]


def _beam_release(beam: Beam, S: int, peak: float, modes: int = 3):
    omega, phi = beam.modes(modes)
    shape = np.random.default_rng(1).standard_normal((S, modes)) @ phi.T
    shape *= peak / np.abs(shape[:, beam.dofs("w")]).max(axis=1, keepdims=True)
    q0, qdot0 = beam.condense_axial(shape, np.zeros_like(shape))
    return q0, qdot0, 2 * np.pi / omega[0]


def test_low_mode_energy_drift_is_small_without_damping():
    """Undamped free vibration in mode 1 at steps of T1 / 100, 10 periods: at a
    small amplitude E decays as the spectral analysis predicts (|lambda|^(2 steps), 6e-4
    at rho_inf 0.5); at a peak of one thickness (harmonics in the higher, damped modes) the
    drift stays below 1.5 % (measured 0.8 %)."""
    beam = Beam(elements=8, damping_ratios=(0.0, 0.0))
    omega, _ = beam.modes(1)
    drift = []
    for peak in (0.01, 1.0):
        q0, qdot0, T1 = _beam_release(beam, 1, peak * beam.thickness, modes=1)
        t = np.arange(501) * T1 / 50
        sol = integrate_implicit(beam.system, lambda tt: np.zeros((1, beam.n)), t, q0, qdot0,
                                 substeps=2)
        E = _energy(beam.system, sol.q, sol.qdot)[0]
        drift.append(1 - E[-1] / E[0])
        assert np.abs(sol.q[..., beam.dofs("w")]).max() > 0.9 * peak * beam.thickness
    lam = np.linalg.eigvals(_amplification(GeneralizedAlpha.from_rho_inf(DEFAULT_RHO_INF),
                                           omega[0] * T1 / 100, 0.0))
    predicted = 1 - np.abs(lam).max() ** (2 * 1000)
    assert drift[0] == pytest.approx(predicted, rel=0.05)
    assert 0 < drift[1] < 0.015


def test_energy_balance_with_damping_and_forcing():
    """E_k+1 - E_k against the work of the force and the damping (trapezoidal in time),
    at rho_inf = 1 (exact for a linear structure) on a beam in its nonlinear regime: the
    balance holds to the step's truncation error and converges at second order."""
    beam = Beam(elements=8)
    q0, qdot0, T1 = _beam_release(beam, 2, 0.5 * beam.thickness)
    load = beam.point_load(0.3)
    F = 0.5 * beam.thickness * 384 * beam.EI / beam.length**3
    form = ConstantMassForm.from_system(beam.system)

    def force(tt):
        return np.outer([1.0, -0.5], load) * F * np.sin(40.0 * tt)

    gaps = []
    for steps in (120, 240):
        t = np.arange(0, T1, T1 / steps)
        sol = integrate_implicit(beam.system, force, t, q0, qdot0, rho_inf=1.0)
        E = _energy(beam.system, sol.q, sol.qdot)
        f = np.stack([force(tk) for tk in t], 1)
        power = np.einsum("snk,snk->sn", sol.qdot, f - sol.qdot @ form.C.toarray().T)
        work = 0.5 * (t[1] - t[0]) * (power[:, 1:] + power[:, :-1])
        gaps.append(np.abs(np.cumsum(work - np.diff(E, axis=1), axis=1)).max()
                    / np.abs(np.cumsum(work, axis=1)).max())
    assert gaps[1] < 3e-3 and 3.5 < gaps[0] / gaps[1] < 5.0  # measured 9.6e-3, 2.3e-3


def test_beam_samples_are_free_of_axial_ringing():
    """beam-8 modal recipe at 2 steps per sample: the rms axial-to-transverse acceleration
    ratio within 2x of a 16-steps-per-sample run (measured 1.4x; the AVF midpoint rule used
    before: 12.1 against 0.007, its axial modes ringing with amplification -1 every step)."""
    from training import datasets

    runs = {}
    rec = datasets.RECIPES["beam-N"]["modal"]
    for substeps in (2, 16):
        datasets.RECIPES["beam-N"]["modal"] = dataclasses.replace(rec, substeps=substeps)
        try:
            runs[substeps] = generate("beam-8", recipe="modal", series=2, seed=0,
                                      duration=0.4, progress=False)
        finally:
            datasets.RECIPES["beam-N"]["modal"] = rec
    beam = beam_of(get_system("beam-8"))
    ratio = {k: np.sqrt((ds.qddot[..., beam.dofs("u")] ** 2).mean()
                        / (ds.qddot[..., beam.dofs("w")] ** 2).mean()) for k, ds in runs.items()}
    assert 0.5 < ratio[2] / ratio[16] < 2.0
    assert ratio[16] < 0.05


def test_large_amplitude_free_vibration_converges():
    """Released from 8 thicknesses (modes 1-3; Newton without the line search fails here at
    steps of T1 / 100, at t = 0.08 T1): integrates, the samples satisfy the equation of motion."""
    beam = Beam(elements=17)
    q0, qdot0, T1 = _beam_release(beam, 4, 8 * beam.thickness)
    t = np.arange(0, 0.2 * T1, T1 / 50)
    sol = integrate_implicit(beam.system, lambda tt: np.zeros((4, beam.n)), t, q0, qdot0,
                             substeps=2)
    form = ConstantMassForm.from_system(beam.system)
    f_int = np.stack([form.system.tangent_function(q)[0].full().ravel()
                      for q in sol.q.reshape(-1, beam.n)])
    residual = sol.qddot.reshape(-1, beam.n) @ form.M.T + sol.qdot.reshape(-1, beam.n) @ form.C.T + f_int
    assert np.abs(residual).max() < 1e-8 * np.abs(f_int).max()


def test_failures_are_clear_errors():
    system = get_system("five-dof")
    t = np.linspace(0, 1, 11)
    with pytest.raises(SimulationError, match="did not converge"):
        integrate_implicit(system, lambda tt: np.full((1, 5), 1e9), t, np.zeros((1, 5)),
                           np.zeros((1, 5)), max_iterations=2)
    for bad in (1, 2):  # the series named is the one that failed, not the first of the batch
        load = np.zeros((3, 5))
        load[bad] = 1e9 if bad == 1 else 1e300
        with pytest.raises(SimulationError, match=f"series {bad}"):
            integrate_implicit(system, lambda tt: load, t, np.zeros((3, 5)), np.zeros((3, 5)), max_iterations=3)
    with pytest.raises(ValueError, match="max_iterations must be a positive integer"):
        integrate_implicit(system, lambda tt: np.zeros((1, 5)), t, np.zeros((1, 5)), np.zeros((1, 5)),
                           max_iterations=0)
    with pytest.raises(ValueError, match=r"\(S, 5\)"):
        integrate_implicit(system, lambda tt: np.zeros((1, 5)), t, np.zeros(5), np.zeros(5))
    with pytest.raises(ValueError, match=r"rho_inf must be in \[0, 1\]"):
        integrate_implicit(system, lambda tt: np.zeros((1, 5)), t, np.zeros((1, 5)),
                           np.zeros((1, 5)), rho_inf=1.5)
    with pytest.raises(ValueError, match="ConstantDamping"):
        ConstantMassForm.from_system(get_system("five-dof").__class__(
            name="x", m=1, potential=lambda q: q**2, mass=lambda q: 1.0 + 0 * q,
            damping=type("D", (), {})()))


def test_batch_tangent_on_threads_equals_each_state_alone():
    """BatchTangent shares the states among the cores; every row is the one-state tangent, bit for bit."""
    system = get_system("beam-17")
    tangent = ConstantMassForm.from_system(system).batch_tangent(5)
    q = np.random.default_rng(0).normal(scale=1e-3, size=(5, system.n))
    f, k = tangent(q)
    for j in range(5):
        f_j, K_j = system.tangent_function(q[j])
        np.testing.assert_array_equal(f[j], np.array(f_j).ravel())
        np.testing.assert_array_equal(k[j], np.array(K_j.nonzeros()))
    for s in (1, 2, 3):  # fewer states: the same rows
        f_s, k_s = tangent(q[:s])
        np.testing.assert_array_equal(f_s, f[:s])
        np.testing.assert_array_equal(k_s, k[:s])
    with pytest.raises(ValueError, match="1 to 5 states"):
        tangent(np.zeros((6, system.n)))


@pytest.mark.parametrize("shift", [0.0, -1.5], ids=["positive definite", "indefinite (banded LU)"])
def test_banded_solve_against_a_dense_solve(shift):
    """_Banded.solve of two series equals numpy's dense solve of each block, also when a block
    is not positive definite (base + K with K's eigenvalues shifted below -base)."""
    system = get_system("beam-17")
    form = ConstantMassForm.from_system(system)
    banded = _Banded(form)
    rng = np.random.default_rng(1)
    _, k_values = form.batch_tangent(2)(rng.normal(scale=1e-3, size=(2, system.n)))
    K0 = form.linear_stiffness.toarray()
    scale = np.abs(K0).max()
    base_matrix = form.M * (scale / np.abs(form.M).max()) + sp.eye(system.n) * (shift * scale)
    rhs = rng.normal(size=(2, system.n))
    x = banded.solve(banded.band(base_matrix), k_values, rhs)
    rows, cols = form.tangent_sparsity
    for j in range(2):
        A = base_matrix.toarray()
        np.add.at(A, (rows, cols), k_values[j])
        if shift:
            assert np.linalg.eigvalsh(A).min() < 0
        np.testing.assert_allclose(x[j], np.linalg.solve(A, rhs[j]), rtol=1e-9, atol=1e-12 * np.abs(x[j]).max())
