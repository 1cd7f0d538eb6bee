"""benchmarks/five_dof_limits.py: its Galerkin ROMs and damping-law rows, checked independently."""
from __future__ import annotations

import dataclasses

import numpy as np
from scipy.integrate import solve_ivp

from llnn_sym.compare import paper_case, relative_errors
from llnn_sym.integrate import simulate
from llnn_sym.mechanics import RayleighDamping
from llnn_sym.systems import chain_matrix, get_system

import five_dof_limits as limits  # noqa: E402 -- benchmarks/ is on the path (tests/conftest.py)

CASE = paper_case(5, duration=4.0)
K = chain_matrix(5, 1.0)


def run(system):
    return simulate(system, t=CASE.t, u=CASE.force, y0=(CASE.q0, CASE.qdot0), rtol=1e-10, atol=1e-12)


def numpy_galerkin(B, beta_hessian=None):
    """q = B r, B orthonormal; constant C = 0.9 K, or C(q) = beta H_V(q) with B = I; scipy."""
    def rhs(t, x):
        k = B.shape[1]
        q, v = B @ x[:k], B @ x[k:]
        C = 0.9 * K if beta_hessian is None else beta_hessian * (K + 1.5 * np.diag(q**2))
        return np.r_[x[k:], B.T @ (CASE.force(t) - K @ q - 0.5 * q**3 - C @ v)]
    r0 = B.T @ CASE.q0
    sol = solve_ivp(rhs, (0, CASE.t[-1]), np.r_[r0, 0 * r0], t_eval=CASE.t, rtol=1e-11, atol=1e-12,
                    method="DOP853")
    k = B.shape[1]
    return np.c_[(B @ sol.y[:k]).T, (B @ sol.y[k:]).T]


def test_galerkin_rom_is_the_projection_and_exact_with_all_modes():
    truth = get_system("five-dof")
    modes = np.linalg.eigh(K)[1]
    reference = run(truth)
    e_q, e_v = relative_errors(run(limits.galerkin(truth, modes, "all")), reference)
    assert max(e_q.max(), e_v.max()) < 1e-7
    rom = run(limits.galerkin(truth, modes[:, :4], "four"))
    np.testing.assert_allclose(rom.y, numpy_galerkin(modes[:, :4]), atol=1e-7)
    assert relative_errors(rom, reference)[1][0] > 0.1  # dropping mode 5 costs DOF 1's velocity


def test_hessian_damping_law_row_is_that_law():
    truth = get_system("five-dof")
    hessian = run(dataclasses.replace(truth, damping=RayleighDamping(0.0, 0.9)))
    np.testing.assert_allclose(hessian.y, numpy_galerkin(np.eye(5), beta_hessian=0.9), atol=1e-7)
    assert relative_errors(hessian, run(truth))[0].min() > 0.01
