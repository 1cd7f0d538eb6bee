"""Quadratic manifolds (llnn_sym.manifold), their Galerkin ROM and the quadratic damping law."""
import casadi as ca
import numpy as np

from llnn_sym.galerkin import galerkin_rom, manifold_galerkin_rom
from llnn_sym.manifold import (QuadraticDamping, QuadraticManifold, feature_jacobian_np, features_np,
                               quadratic_features)
from llnn_sym.metrics import global_error
from llnn_sym.pod import pod_basis
from llnn_sym.systems import get_system


def test_features_and_jacobian_match_casadi():
    z = ca.SX.sym("z", 3)
    k = ca.Function("k", [z], [quadratic_features(z), ca.jacobian(quadratic_features(z), z)])
    Z = np.random.default_rng(0).normal(size=(4, 3))
    for row, K, G in zip(Z, features_np(Z), feature_jacobian_np(Z)):
        value, jac = k(row)
        np.testing.assert_allclose(np.ravel(value), K, rtol=1e-15)
        np.testing.assert_allclose(np.array(jac), G, rtol=1e-15)


def test_fit_holds_a_curved_manifold_with_a_consistent_encoder():
    """Snapshots on q = Phi z + Theta k(z): the POD subspace alone leaves the curvature, the
    quadratic correction takes it out; E(D(z)) = z exactly."""
    rng = np.random.default_rng(1)
    n, m = 12, 3
    Phi = np.linalg.qr(rng.normal(size=(n, m)))[0]
    Theta = 0.02 * (np.eye(n) - Phi @ Phi.T) @ rng.normal(size=(n, 6))
    Z = rng.normal(size=(500, m)) * [1.0, 0.5, 0.2]
    Q = Z @ Phi.T + features_np(Z) @ Theta.T
    mf = QuadraticManifold.fit(Q, m, ridge=0.0)
    linear = pod_basis(Q, m)
    assert global_error(Q, mf.reconstruct(mf.project(Q))) < 0.2 * global_error(Q, linear.reconstruct(linear.project(Q)))
    assert np.abs(mf.encoder @ mf.theta).max() < 1e-10
    np.testing.assert_allclose(mf.project(mf.reconstruct(Z[:5])), Z[:5], atol=1e-12)


def test_quadratic_damping_dissipates_and_grows_with_z():
    rng = np.random.default_rng(2)
    m, p = 2, 3
    A = rng.normal(size=(m + p, m + p))
    law = QuadraticDamping(np.eye(m) * 0.1, A @ A.T)
    z, zd = ca.SX.sym("z", m), ca.SX.sym("zd", m)
    C = ca.Function("C", [z, zd], [law.matrix(None, z, zd), law.force(None, z, zd)])
    for z0 in ([0.0, 0.0], [0.5, -1.0]):
        Cz, f = C(z0, [0.3, 0.7])
        np.testing.assert_allclose(np.array(Cz) @ [0.3, 0.7], np.ravel(f), rtol=1e-13)
        assert np.linalg.eigvalsh(np.array(Cz)).min() > 0
    assert np.abs(np.array(C([0.5, -1.0], [0, 0])[0]) - np.array(C([0, 0], [0, 0])[0])).max() > 0.1


def test_manifold_galerkin_beats_membrane_locking_on_a_beam():
    """beam-10 (n = 27): free decay from the first-mode shape at peak h (axial DOFs in balance), 3
    periods. The 2-mode POD-Galerkin ROM of the truth's own snapshots bends without the axial
    stretch relief and is 69 % off; on the quadratic manifold of the same snapshots, 0.9 %."""
    from llnn_sym.integrate import simulate
    from llnn_sym.systems.beam import beam_of

    truth = get_system("beam-10")
    beam = beam_of(truth)
    _, modes = beam.modes(2)
    w = modes[:, 0] / np.abs(modes[beam.dofs("w"), 0]).max() * beam.thickness
    (q0,), (v0,) = beam.condense_axial(w[None], np.zeros((1, truth.n)))
    t = np.linspace(0, 0.6, 121)
    ref = simulate(truth, t=t, y0=(q0, v0), rtol=1e-10, atol=1e-14)
    snapshots = ref.q
    errors = {}
    for name, rom in (("pod", galerkin_rom(truth, pod_basis(snapshots, 2))),
                      ("qm", manifold_galerkin_rom(truth, QuadraticManifold.fit(snapshots, 2)))):
        traj = simulate(rom, t=t, y0=(q0, v0), rtol=1e-10, atol=1e-14)
        errors[name] = global_error(ref.q, traj.q)
    assert errors["qm"] < 0.02 and errors["pod"] > 0.3, errors
