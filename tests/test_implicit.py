"""The implicit AVF integrator: accuracy against DOP853, energy, equations of motion, failures."""
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from llnn_sym import get_system
from llnn_sym.errors import SimulationError
from llnn_sym.implicit import integrate_implicit
from llnn_sym.structural import ConstantMassForm
from llnn_sym.systems import Beam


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


def _beam_release(beam: Beam, S: int, peak: float):
    omega, phi = beam.modes(3)
    shape = np.random.default_rng(1).standard_normal((S, 3)) @ phi.T
    shape *= peak / np.abs(shape[:, beam.dofs("w")]).max(axis=1, keepdims=True)
    q0, qdot0 = beam.condense_axial(shape, np.zeros_like(shape))
    return q0, qdot0, 2 * np.pi / omega[0]


def test_energy_is_conserved_without_damping():
    """Free vibration at a peak of one thickness: E constant to the Newton tolerance."""
    beam = Beam(elements=8, damping_ratios=(0.0, 0.0))
    q0, qdot0, T1 = _beam_release(beam, 2, beam.thickness)
    t = np.arange(0, 2 * T1, T1 / 40)
    sol = integrate_implicit(beam.system, lambda tt: np.zeros((2, beam.n)), t, q0, qdot0,
                             substeps=2)
    E = _energy(beam.system, sol.q, sol.qdot)
    assert np.abs(E / E[:, :1] - 1).max() < 1e-8
    assert np.abs(sol.q[..., beam.dofs("w")]).max() > 0.5 * beam.thickness  # it did move


def test_energy_balance_with_damping_and_forcing():
    """E_k+1 - E_k = h vbar . (fbar - C vbar) per step (substeps = 1), to round-off."""
    beam = Beam(elements=8)
    q0, qdot0, T1 = _beam_release(beam, 2, 0.5 * beam.thickness)
    load = beam.point_load(0.3)
    F = 0.5 * beam.thickness * 384 * beam.EI / beam.length**3

    def force(tt):
        return np.outer([1.0, -0.5], load) * F * np.sin(40.0 * tt)

    t = np.arange(0, T1, T1 / 60)
    sol = integrate_implicit(beam.system, force, t, q0, qdot0)
    form = ConstantMassForm.from_system(beam.system)
    E = _energy(beam.system, sol.q, sol.qdot)
    f = np.stack([force(tk) for tk in t], 1)
    vbar, fbar = 0.5 * (sol.qdot[:, 1:] + sol.qdot[:, :-1]), 0.5 * (f[:, 1:] + f[:, :-1])
    work = (t[1] - t[0]) * np.einsum("snk,snk->sn", vbar, fbar - vbar @ form.C.toarray().T)
    assert np.allclose(np.diff(E, axis=1), work, rtol=0, atol=1e-9 * np.abs(E).max())
    assert (np.abs(work) > 1e-6 * np.abs(E).max()).any()


def test_failures_are_clear_errors():
    system = get_system("five-dof")
    t = np.linspace(0, 1, 11)
    with pytest.raises(SimulationError, match="did not converge"):
        integrate_implicit(system, lambda tt: np.full((1, 5), 1e9), t, np.zeros((1, 5)),
                           np.zeros((1, 5)), max_iterations=2)
    with pytest.raises(ValueError, match=r"\(S, 5\)"):
        integrate_implicit(system, lambda tt: np.zeros((1, 5)), t, np.zeros(5), np.zeros(5))
    with pytest.raises(ValueError, match="ConstantDamping"):
        ConstantMassForm.from_system(get_system("five-dof").__class__(
            name="x", m=1, potential=lambda q: q**2, mass=lambda q: 1.0 + 0 * q,
            damping=type("D", (), {})()))
