"""The polynomial part of the potential (model.potential_degree) and the least-squares Lagrangian
that train.init = "fit" starts from: exact recovery, torch = literal = CasADi, a fitted start."""
import dataclasses

import casadi as ca
import numpy as np
import pytest
import torch

from llnn_sym.architecture import ModelConfig
from llnn_sym.errors import ConfigError
from llnn_sym.polynomial import fit_lagrangian, polynomial_expr, symmetrize
from llnn_sym.rom import rom_from_arrays
from training.config import RunConfig, TrainConfig
from training.datasets import generate
from training.loss import physical_force, physical_force_literal
from training.model import LLNN, weight_arrays
from training.trainer import train


def random_lagrangian(m, rng):
    T = [rng.normal(size=(m,) * d) for d in range(1, 5)]
    return [T[0]] + [symmetrize(t) for t in T[1:]], np.eye(m) + 0.1 * np.ones((m, m)), 0.05 * np.eye(m)


def exact_samples(tensors, M, D, count: int, rng):
    """``count`` random states (z, zdot, zddot) and the exact force of the Lagrangian
    M zddot + D zdot + grad V(z) at each, (count, m) each."""
    z = ca.SX.sym("z", M.shape[0])
    grad = ca.Function("g", [z], [ca.gradient(polynomial_expr(tensors, z), z)])
    Z, Zd, Zdd = (rng.normal(size=(count, M.shape[0])) for _ in range(3))
    return Z, Zd, Zdd, Zdd @ M + Zd @ D + np.array(grad.map(count)(Z.T)).T


def test_the_blockwise_fit_solves_the_whole_least_squares_problem(monkeypatch):
    """fit_lagrangian factors its equations a block of samples at a time (llnn_sym.polynomial._stacked_qr):
    R and Q^T b give numpy's least-squares solution of the stacked system, and the fit with blocks of
    7 samples is the fit with one block, trimmed, balanced and with a ridge."""
    import llnn_sym.polynomial as polynomial

    rng = np.random.default_rng(3)
    A, b = rng.normal(size=(500, 30)), rng.normal(size=500)
    R, y = polynomial._stacked_qr((A[i:i + 45], b[i:i + 45]) for i in range(0, 500, 45))
    np.testing.assert_allclose(np.linalg.solve(R, y), np.linalg.lstsq(A, b, rcond=None)[0], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.abs(np.linalg.svd(R, compute_uv=False)), np.linalg.svd(A, compute_uv=False))
    tensors, M, D = random_lagrangian(3, rng)
    Z, Zd, Zdd, F = exact_samples(tensors, M, D, 200, rng)
    F = F + 0.1 * rng.standard_normal(F.shape)  # off the model: the trim and the ridge matter
    kw = dict(balance=True, trim=0.1, ridge=1e-3, damping="quadratic")
    whole = fit_lagrangian(Z, Zd, Zdd, F, 4, **kw)
    monkeypatch.setattr(polynomial, "_FIT_BLOCK", 7)
    blocks = fit_lagrangian(Z, Zd, Zdd, F, 4, **kw)
    for a, c in zip([whole["M"], whole["P"], *whole["tensors"]], [blocks["M"], blocks["P"], *blocks["tensors"]]):
        np.testing.assert_allclose(c, a, rtol=1e-8, atol=1e-10 * np.abs(a).max())
    assert blocks["residual"] == pytest.approx(whole["residual"], rel=1e-10)


@pytest.mark.parametrize("balance", [False, True])
def test_fit_recovers_an_exact_quartic_lagrangian(balance):
    rng = np.random.default_rng(0)
    tensors, M, D = random_lagrangian(3, rng)
    Z, Zd, Zdd, F = exact_samples(tensors, M, D, 300, rng)
    fit = fit_lagrangian(Z, Zd, Zdd, F, 4, balance=balance)  # exact data: any row weights recover it
    assert fit["residual"] < 1e-12
    np.testing.assert_allclose(fit["M"], M, atol=1e-12)
    np.testing.assert_allclose(fit["D"], D, atol=1e-12)
    for got, want in zip(fit["tensors"], tensors):
        np.testing.assert_allclose(got, want, atol=1e-11)


def test_polynomial_potential_fast_path_literal_path_and_casadi_agree():
    torch.manual_seed(0)
    cfg = ModelConfig(n=5, m=3, potential_degree=4, damping="reference", potential_depth=1,
                      potential_width=8, kinetic_width=8, encoder_width=8, decoder_width=8)
    model = LLNN(cfg).double()
    with torch.no_grad():
        for T in model.polynomial:
            T.normal_()
    q, qd, qdd = (torch.randn(6, 5, dtype=torch.float64) for _ in range(3))
    fast, literal = physical_force(model, q, qd, qdd)[1], physical_force_literal(model, q, qd, qdd)[1]
    assert torch.allclose(fast, literal, rtol=1e-11, atol=1e-12)
    system = rom_from_arrays(cfg, weight_arrays(model), sym="SX")
    z = model.encode(q).detach()
    V = np.array(system.potential_function.map(6)(z.numpy().T)).ravel()
    np.testing.assert_allclose(V, model.V(z).detach().numpy(), rtol=1e-12)
    K = system.stiffness_function(z[0].numpy())
    K_torch = torch.autograd.functional.hessian(lambda x: model.V(x), z[0])
    np.testing.assert_allclose(np.array(K), K_torch.numpy(), rtol=1e-10, atol=1e-12)


def test_a_fitted_start_already_balances_the_forces_of_a_duffing_chain(tmp_path):
    data = generate("duffing-6", recipe="global", series=6, seed=1, progress=False)
    data.meta["system"] = "two-dof"  # the config's default data.system
    model = ModelConfig(n=6, m=4, potential_degree=4, damping="reference", encoder_depth=0,
                        decoder_depth=0, potential_depth=1, potential_width=16, kinetic_width=8)
    cfg = RunConfig(model, train=TrainConfig(epochs=1, pod=True, scale="global", init="fit", lr=1e-6,
                                             dtype="float64", rollout_seconds=20.0, selection="global"))
    result = train(cfg, tmp_path, data, progress=False)
    assert result.history[0]["val_force"] < 0.01  # relative: the fit holds on held-out series
    assert result.metrics["best_val_rollout"] < 0.05
    with pytest.raises(ConfigError, match="potential_degree"):
        RunConfig(ModelConfig(n=6, m=4), train=TrainConfig(init="fit"))
    with pytest.raises(ConfigError, match="potential_degree must be"):
        ModelConfig(n=6, m=4, potential_degree=5)


def test_a_kinetic_scale_of_its_own_reaches_the_casadi_rebuild():
    torch.manual_seed(1)
    cfg = ModelConfig(n=4, m=2, potential_degree=2, potential_depth=1, potential_width=8,
                      kinetic_width=8, encoder_width=8, decoder_width=8)
    model = LLNN(cfg).double()
    model.set_normalization(np.zeros(4), np.ones(4), 2.0, kinetic_scale=7.0)
    system = rom_from_arrays(cfg, weight_arrays(model), sym="SX")
    z = torch.randn(2, dtype=torch.float64)
    np.testing.assert_allclose(np.array(system.mass_function(z.numpy(), np.zeros(2))),
                               model.W(z[None])[0].detach().numpy(), rtol=1e-12)
    assert system.params["kinetic_scale"] == 7.0 and system.params["energy_scale"] == 2.0


def test_resume_refuses_to_change_how_the_model_was_set_up(tmp_path):
    data = generate("duffing-6", recipe="global", series=6, seed=1, progress=False)
    data.meta["system"] = "two-dof"
    model = ModelConfig(n=6, m=3, potential_degree=4, damping="reference", encoder_depth=0,
                        decoder_depth=0, potential_depth=1, potential_width=8, kinetic_width=8)
    base = dict(epochs=2, pod=True, scale="global", init="fit", dtype="float64")
    train(RunConfig(model, train=TrainConfig(**base)), tmp_path, data, progress=False)
    with pytest.raises(ConfigError, match="train.init"):
        train(RunConfig(model, train=TrainConfig(**{**base, "epochs": 3, "init": "default"})), tmp_path, data,
              resume=True, progress=False)
    resumed = train(RunConfig(model, train=TrainConfig(**{**base, "epochs": 3})), tmp_path, data,
                    resume=True, progress=False)
    assert resumed.metrics["epochs"] == 3


def test_fit_recovers_an_exact_quadratic_feature_damping():
    """damping = "quadratic": G(z)^T P G(z) zdot with G = d[z; k(z)]/dz, P recovered exactly."""
    from llnn_sym.manifold import QuadraticDamping

    rng = np.random.default_rng(1)
    tensors, M, _ = random_lagrangian(2, rng)
    A = rng.normal(size=(5, 5))
    P = A @ A.T
    z, zd = ca.SX.sym("z", 2), ca.SX.sym("zd", 2)
    law = QuadraticDamping(np.zeros((2, 2)), P)
    rhs = ca.Function("r", [z, zd], [ca.gradient(polynomial_expr(tensors, z), z) + law.force(None, z, zd)])
    Z, Zd, Zdd = (rng.normal(size=(400, 2)) for _ in range(3))
    F = Zdd @ M + np.array(rhs.map(400)(Z.T, Zd.T)).T
    fit = fit_lagrangian(Z, Zd, Zdd, F, 4, damping="quadratic", damping_ridge=0.0)
    assert fit["residual"] < 1e-11
    np.testing.assert_allclose(fit["P"], P, atol=1e-9)
    np.testing.assert_allclose(fit["M"], M, atol=1e-10)


@pytest.mark.parametrize("balance", [False, True])
def test_known_mass_and_damping_are_held_and_the_potential_fitted_to_the_rest(balance):
    """fit_lagrangian(known_mass=, known_damping=): those terms are not fitted (a wrong guess
    of them shows in the potential and the residual, the true ones recover V exactly)."""
    from llnn_sym.manifold import QuadraticDamping

    rng = np.random.default_rng(2)
    tensors, M, _ = random_lagrangian(2, rng)
    A = rng.normal(size=(5, 5))
    P = A @ A.T
    z, zd = ca.SX.sym("z", 2), ca.SX.sym("zd", 2)
    rhs = ca.Function("r", [z, zd], [ca.gradient(polynomial_expr(tensors, z), z)
                                     + QuadraticDamping(np.zeros((2, 2)), P).force(None, z, zd)])
    Z, Zd, Zdd = (rng.normal(size=(400, 2)) for _ in range(3))
    F = Zdd @ M + np.array(rhs.map(400)(Z.T, Zd.T)).T
    fit = fit_lagrangian(Z, Zd, Zdd, F, 4, damping="quadratic", balance=balance, known_mass=M, known_damping=P)
    assert fit["residual"] < 1e-11
    np.testing.assert_array_equal(fit["M"], M)
    np.testing.assert_allclose(fit["P"], P, rtol=1e-15)
    for got, want in zip(fit["tensors"], tensors):
        np.testing.assert_allclose(got, want, atol=1e-9)
    wrong = fit_lagrangian(Z, Zd, Zdd, F, 4, damping="quadratic", balance=balance, known_mass=1.1 * M,
                           known_damping=P)
    assert wrong["residual"] > 1e-3  # a held term is not refitted
    with pytest.raises(ValueError, match=r"known_damping must be \(5, 5\)"):
        fit_lagrangian(Z, Zd, Zdd, F, 4, damping="quadratic", known_damping=np.eye(2))


def test_known_latent_matrices_are_the_fe_matrices_seen_through_the_manifold():
    """train.fit_known: J0^T M J0 and B^T C B with G^T P G = J(z)^T C J(z), J = dD/dz (finite differences)."""
    from llnn_sym.manifold import feature_jacobian_np
    from training.trainer import known_latent_matrices

    torch.manual_seed(0)
    cfg = ModelConfig(n=6, m=2, encoder_depth=0, decoder_depth=0, damping="quadratic", manifold="quadratic",
                      potential_depth=1, potential_width=8, kinetic_width=8)
    model = LLNN(cfg).double()
    rng = np.random.default_rng(3)
    with torch.no_grad():
        model.decoder[0].weight.copy_(torch.as_tensor(rng.normal(size=(6, 2))))
        model.manifold.copy_(torch.as_tensor(rng.normal(size=(6, 3))))
        model.q_scale.copy_(torch.as_tensor(rng.uniform(0.5, 2.0, size=6)))
    A, B = rng.normal(size=(6, 6)), rng.normal(size=(6, 6))
    Mq, Cq = A @ A.T, B @ B.T
    M_lat, P = known_latent_matrices(model, Mq, Cq)
    z = rng.normal(size=2)
    decode = lambda x: model.decode(torch.as_tensor(x)[None])[0].detach().numpy()  # noqa: E731
    J = np.stack([(decode(z + h) - decode(z - h)) / 2e-6 for h in 1e-6 * np.eye(2)], axis=1)
    G = np.vstack([np.eye(2), feature_jacobian_np(z[None])[0]])
    np.testing.assert_allclose(G.T @ P @ G, J.T @ Cq @ J, rtol=1e-7)
    J0 = np.stack([(decode(h) - decode(-h)) / 2e-6 for h in 1e-6 * np.eye(2)], axis=1)
    np.testing.assert_allclose(M_lat, J0.T @ Mq @ J0, rtol=1e-7)
    assert known_latent_matrices(model, Mq)[1] is None
    constant = LLNN(dataclasses.replace(cfg, damping="constant", manifold="linear")).double()
    with torch.no_grad():
        constant.decoder[0].weight.copy_(model.decoder[0].weight)
        constant.q_scale.copy_(model.q_scale)
    np.testing.assert_allclose(known_latent_matrices(constant, Mq, Cq)[1], J0.T @ Cq @ J0, rtol=1e-7)


def test_fit_known_needs_a_fitted_pod_start_and_quadratic_damping():
    from training.config import DataConfig

    model = ModelConfig(n=6, m=2, encoder_depth=0, decoder_depth=0, damping="reference", potential_degree=4)
    data = DataConfig(system="beam-2")
    with pytest.raises(ConfigError, match="needs train.init = 'fit' and train.pod = true"):
        RunConfig(model=model, data=data, train=TrainConfig(fit_known="mass", pod=True))
    with pytest.raises(ConfigError, match="needs model.damping = 'constant' or 'quadratic'"):
        RunConfig(model=model, data=data, train=TrainConfig(fit_known="mass-damping", pod=True, init="fit"))
    RunConfig(model=dataclasses.replace(model, damping="constant"), data=data,
              train=TrainConfig(fit_known="mass-damping", pod=True, init="fit"))
    with pytest.raises(ConfigError, match="train.fit_known = 'all'"):
        TrainConfig(fit_known="all")
    RunConfig(model=model, data=data, train=TrainConfig(fit_known="mass", pod=True, init="fit"))


def test_an_uncentered_start_with_the_fe_mass_and_damping_passes_through_zero(tmp_path):
    """train.center = false and train.fit_known = "mass-damping" on a beam: q_shift = 0 (the
    manifold passes through the equilibrium), the start's latent mass and P are the FE model's."""
    from training.config import DataConfig
    from training.trainer import known_latent_matrices, system_matrices

    data = generate("beam-4", recipe="modal", series=4, seed=0, progress=False)
    model = ModelConfig(n=data.n, m=2, potential_degree=4, damping="quadratic", manifold="quadratic",
                        encoder_depth=0, decoder_depth=0, potential_depth=1, potential_width=8, kinetic_width=8)
    cfg = RunConfig(model, data=DataConfig(system="beam-4"),
                    train=TrainConfig(epochs=1, lr=1e-12, damping_lr=1e-12, min_lr=0.0, pod=True, pod_inner="mass",
                                      scale="global", center=False, init="fit", fit_balance=True,
                                      fit_known="mass-damping", dtype="float64"))
    fitted = train(cfg, tmp_path, data, progress=False).model
    assert not fitted.q_shift.any()
    assert not fitted.decode(torch.zeros(1, 2, dtype=torch.float64)).any()
    M_lat, P = known_latent_matrices(fitted, *system_matrices("beam-4", data.n))
    np.testing.assert_allclose(fitted.W(torch.zeros(1, 2, dtype=torch.float64))[0].detach().numpy(), M_lat,
                               rtol=1e-6, atol=1e-9 * np.abs(M_lat).max())
    np.testing.assert_allclose(fitted.damping_P().detach().numpy(), P, rtol=1e-6, atol=1e-8 * np.abs(P).max())


def test_a_trimmed_fit_recovers_a_quartic_potential_that_a_few_corrupted_samples_bias():
    """train.fit_trim: 5 % of the samples with a large force error (the heavy-tailed misfit of
    data off the model's equations) pull the plain fit away; dropping 10 % recovers V exactly."""
    rng = np.random.default_rng(1)
    tensors, M, D = random_lagrangian(2, rng)
    Z, Zd, Zdd, F = exact_samples(tensors, M, D, 400, rng)
    F[:20] += 50.0 * rng.normal(size=(20, 2))
    kw = dict(known_mass=M, known_damping=D, balance=True)
    plain = fit_lagrangian(Z, Zd, Zdd, F, 4, **kw)
    trimmed = fit_lagrangian(Z, Zd, Zdd, F, 4, trim=0.1, **kw)
    assert np.abs(plain["tensors"][1] - tensors[1]).max() > 0.1
    assert trimmed["residual"] < 1e-12
    for got, want in zip(trimmed["tensors"], tensors):
        np.testing.assert_allclose(got, want, atol=1e-10)
    with pytest.raises(ValueError, match="trim must be in"):
        fit_lagrangian(Z, Zd, Zdd, F, 4, trim=1.0)


def test_fit_trim_and_fit_samples_are_checked():
    model = ModelConfig(n=4, m=2)
    with pytest.raises(ConfigError, match="train.fit_trim must be in"):
        TrainConfig(fit_trim=0.5)
    with pytest.raises(ConfigError, match="fit_samples"):
        TrainConfig(fit_samples=-1)
    with pytest.raises(ConfigError, match="train.fit_trim = 0.1 trims the least-squares start"):
        RunConfig(model=model, train=TrainConfig(fit_trim=0.1))


def test_the_trainer_hands_fit_samples_and_fit_trim_to_the_fit(tmp_path, monkeypatch):
    import llnn_sym.polynomial as polynomial

    seen = {}
    original = polynomial.fit_lagrangian

    def recording(*args, **kwargs):
        if not seen:  # the trainer's call (the trimmed fit calls the fit again)
            seen.update(samples=kwargs["samples"], trim=kwargs["trim"], rows=len(args[0]))
        return original(*args, **kwargs)

    monkeypatch.setattr(polynomial, "fit_lagrangian", recording)
    data = generate("duffing-3", recipe="paper", series=4, duration=1.0, dt=0.01, seed=0, progress=False)
    model = ModelConfig(n=3, m=3, potential_degree=4, potential_depth=1, potential_width=8, kinetic_width=8)
    cfg = RunConfig(model, train=TrainConfig(epochs=1, init="fit", fit_samples=0, fit_trim=0.1, dtype="float64"))
    train(cfg, tmp_path, data, progress=False)
    assert seen == dict(samples=3 * 101, trim=0.1, rows=3 * 101)  # 3 training series, all samples


def test_a_constant_latent_damping_keeps_the_fitted_damping_that_rayleigh_loses(tmp_path):
    """model.damping = "constant" starts at the fit's own damping matrix D. On five-dof at m = 4
    the fitted D is not alpha M + beta K of the fitted M and K (the truncated fifth mode's share),
    so the "reference" start, D projected on alpha and beta, simulates the paper case worse."""
    from training.config import DataConfig
    from training.validate import paper_case, validate

    data = generate("five-dof", series=16, seed=0, progress=False)
    errors = {}
    for damping in ("constant", "reference"):
        model = ModelConfig(n=5, m=4, damping=damping, potential_degree=4, encoder_depth=0, decoder_depth=0,
                            potential_depth=0, kinetic_depth=0)
        cfg = RunConfig(model, data=DataConfig(system="five-dof"),
                        train=TrainConfig(epochs=1, lr=1e-12, damping_lr=1e-12, min_lr=0.0, pod=True, scale="global",
                                          projection="consistent", init="fit", fit_samples=0, dtype="float64"))
        fitted = train(cfg, tmp_path / damping, data, progress=False).model
        errors[damping] = validate(fitted, "five-dof", paper_case("five-dof")).e_q.max()
        if damping == "constant":
            assert fitted.alpha.item() < 1e-5 and fitted.beta.item() < 1e-5  # all of it in P
            P = fitted.damping_P().detach().numpy()
            assert np.linalg.eigvalsh(P).min() >= 0 and np.abs(P - np.diag(np.diag(P))).max() > 1e-3
    assert errors["constant"] < 0.02 and errors["reference"] > 2 * errors["constant"], errors


@pytest.mark.parametrize("sym", [ca.SX, ca.MX])
def test_closed_form_gradient_and_hvp_equal_ad_on_every_column(sym):
    """polynomial_gradient_and_hvp on B states as columns = CasADi's AD of V_poly state by state."""
    from llnn_sym.polynomial import polynomial_gradient_and_hvp

    rng = np.random.default_rng(5)
    m, B = 3, 4
    tensors = [symmetrize(rng.normal(size=(m,) * d)) for d in range(1, 5)]
    Z, V = sym.sym("Z", m, B), sym.sym("V", m, B)
    columns = ca.Function("c", [Z, V], list(polynomial_gradient_and_hvp(tensors, Z, V)))
    z, v = sym.sym("z", m), sym.sym("v", m)
    g = ca.gradient(polynomial_expr(tensors, z), z)
    one = ca.Function("one", [z, v], [g, ca.jtimes(g, z, v)])
    Zv, Vv = 2.0 * rng.normal(size=(m, B)), rng.normal(size=(m, B))
    got = [np.array(o) for o in columns(Zv, Vv)]
    for j in range(B):
        for a, b in zip(got, one(Zv[:, j], Vv[:, j])):
            np.testing.assert_allclose(a[:, j], np.array(b).ravel(), rtol=1e-12, atol=1e-12)
    assert polynomial_gradient_and_hvp(tensors[:2], Z)[1] is None


def test_closed_form_tangents_equal_ad():
    """polynomial_tangents: K e_k = d grad / dz_k and (dK/dz_k) v = d (K v) / dz_k, per column."""
    from llnn_sym.polynomial import polynomial_tangents

    rng = np.random.default_rng(6)
    m, B = 3, 2
    tensors = [symmetrize(rng.normal(size=(m,) * d)) for d in range(1, 5)]
    Z, V = ca.SX.sym("Z", m, B), ca.SX.sym("V", m, B)
    G, KV, Ke, dKV = polynomial_tangents(tensors, Z, V)
    got = ca.Function("t", [Z, V], [G, KV, *Ke, *dKV])
    z, v = ca.SX.sym("z", m), ca.SX.sym("v", m)
    g = ca.gradient(polynomial_expr(tensors, z), z)
    hv = ca.jtimes(g, z, v)
    want = ca.Function("w", [z, v], [g, hv, *[ca.jacobian(g, z)[:, k] for k in range(m)],
                                     *[ca.jacobian(hv, z)[:, k] for k in range(m)]])
    Zv, Vv = rng.normal(size=(m, B)), rng.normal(size=(m, B))
    out = [np.array(o) for o in got(Zv, Vv)]
    for j in range(B):
        for a, b in zip(out, want(Zv[:, j], Vv[:, j])):
            np.testing.assert_allclose(a[:, j], np.array(b).ravel(), rtol=1e-12, atol=1e-12)
