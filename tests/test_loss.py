"""The fast derivative path against the literal Algorithm 1 and finite differences."""
import numpy as np
import pytest
import torch

from llnn_sym.architecture import ModelConfig
from training.loss import (LossScales, decode_state, latent_input, latent_kinematics,
                           latent_force, latent_mass, loss_terms, physical_force, physical_force_literal)
from training.model import ACTIVATIONS, LLNN

F64 = torch.float64


def tiny(kinetic, activation="gelu", n=3, m=2, seed=0, damping="hessian"):
    torch.manual_seed(seed)
    cfg = ModelConfig(n=n, m=m, kinetic=kinetic, activation=activation, encoder_width=8,
                      decoder_width=8, potential_depth=2, potential_width=8, kinetic_width=8,
                      damping=damping)
    model = LLNN(cfg).double()
    model.set_normalization(torch.linspace(-0.3, 0.2, n, dtype=F64), torch.linspace(0.7, 2.0, n, dtype=F64), 2.5)
    with torch.no_grad():  # alpha, beta away from their initial values, distinct
        model.alpha_raw.fill_(0.3)
        model.beta_raw.fill_(-0.8)
    return model


def batch(n, B=6, seed=1):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(B, n, generator=g, dtype=F64) for _ in range(4)]


@pytest.mark.parametrize("activation", sorted(ACTIVATIONS))
@pytest.mark.parametrize("kinetic", ["structured", "mlp"])
@pytest.mark.parametrize("damping", ["hessian", "reference"])
def test_fast_path_equals_literal_algorithm_1(kinetic, activation, damping):
    model = tiny(kinetic, activation, damping=damping)
    q, qd, qdd, f = batch(3)
    qh_fast, f_fast = physical_force(model, q, qd, qdd)
    qh_lit, f_lit = physical_force_literal(model, q, qd, qdd)
    assert f_lit.abs().max() > 0.1
    torch.testing.assert_close(f_fast, f_lit, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(qh_fast, qh_lit, rtol=1e-12, atol=1e-12)
    # and the parameter gradients of the loss (what training uses)
    scales = LossScales(torch.tensor([1.0, 2.0, 0.5], dtype=F64), 1.7)
    params = list(model.parameters())
    g = [torch.autograd.grad(loss_terms(model, q, qd, qdd, f, 0.3, scales, literal=lit).total,
                             params, allow_unused=True, materialize_grads=True)  # V's last bias
         for lit in (False, True)]
    for a, b in zip(*g):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-10)


@pytest.mark.parametrize("kinetic", ["structured", "mlp"])
def test_latent_kinematics_match_finite_differences_along_a_curve(kinetic):
    model = tiny(kinetic)
    q, qd, qdd, _ = batch(3, B=2)
    z, zd, zdd, _ = latent_kinematics(model, q, qd, qdd)
    curve = lambda t: model.encode(q + qd * t + 0.5 * qdd * t * t)
    h = 1e-4
    torch.testing.assert_close(zd, (curve(h) - curve(-h)) / (2 * h), rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(zdd, (curve(h) - 2 * curve(0.0) + curve(-h)) / h**2, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(z, model.encode(q))


def test_mass_matrix_W_is_symmetric_positive_definite():
    model = tiny("structured", m=4, n=5)
    z = 3.0 * torch.randn(200, 4, dtype=F64)
    W = model.W(z)
    torch.testing.assert_close(W, W.transpose(-1, -2))
    eig = torch.linalg.eigvalsh(W)
    assert eig.min() >= 0.999 * model.cfg.mass_epsilon * model.energy_scale


@pytest.mark.parametrize("kinetic", ["structured", "mlp"])
def test_latent_mass_and_decoder_maps_match_torch_func(kinetic):
    model = tiny(kinetic)
    z, zd = torch.randn(2, 4, 2, dtype=F64)
    H_ref = torch.stack([torch.func.hessian(lambda v: model.T(z[b], v))(zd[b]) for b in range(4)])
    torch.testing.assert_close(latent_mass(model, z, zd), H_ref, rtol=1e-12, atol=1e-12)
    J = torch.stack([torch.func.jacrev(model.decode)(z[b]) for b in range(4)])
    q, qd = decode_state(model, z, zd)
    torch.testing.assert_close(q, model.decode(z))
    torch.testing.assert_close(qd, torch.einsum("bij,bj->bi", J, zd))
    f = torch.randn(4, 3, dtype=F64)
    torch.testing.assert_close(latent_input(model, z, f), torch.einsum("bij,bi->bj", J, f))


@pytest.mark.parametrize("kinetic", ["structured", "mlp"])
def test_reference_damping_is_the_rayleigh_matrix_at_encode_0_for_every_state(kinetic):
    model = tiny(kinetic, damping="reference")
    z0 = model.encode(torch.zeros(3, dtype=F64))
    C0 = (model.alpha * torch.func.hessian(lambda v: model.T(z0, v))(torch.zeros(2, dtype=F64))
          + model.beta * torch.func.hessian(model.V)(z0))
    z, zd = torch.randn(2, 5, 2, dtype=F64)
    zero = torch.zeros_like(zd)
    damping_force = latent_force(model, z, zd, zero) - latent_force(model, z, zero, zero)
    undamped = tiny(kinetic, damping="reference")  # same weights, no damping: the rest of f_z
    with torch.no_grad():
        undamped.alpha_raw.fill_(-50.0)
        undamped.beta_raw.fill_(-50.0)
    damping_force -= latent_force(undamped, z, zd, zero) - latent_force(undamped, z, zero, zero)
    torch.testing.assert_close(damping_force, zd @ C0, rtol=1e-10, atol=1e-12)
    assert C0.abs().max() > 0.05


def test_loss_terms_are_the_normalized_eq_17():
    model = tiny("structured")
    q, qd, qdd, f = batch(3)
    scales = LossScales(torch.tensor([1.0, 2.0, 0.5], dtype=F64), 1.7)
    t = loss_terms(model, q, qd, qdd, f, 0.3, scales)
    q_hat, f_q = physical_force_literal(model, q, qd, qdd)
    recon = np.mean(((q_hat - q) / scales.q_scale).detach().numpy() ** 2)
    force = np.mean(((f_q - f).detach().numpy() / 1.7) ** 2)
    assert t.recon.item() == pytest.approx(recon, rel=1e-12)
    assert t.force.item() == pytest.approx(force, rel=1e-10)
    assert t.total.item() == pytest.approx(recon + 0.3 * force, rel=1e-10)


def quadratic(kinetic="structured", activation="gelu", n=4, m=2, seed=0, damping="quadratic"):
    """A tiny model on a quadratic manifold with a learned damping P (quadratic or constant), random Theta and P."""
    torch.manual_seed(seed)
    cfg = ModelConfig(n=n, m=m, kinetic=kinetic, activation=activation, encoder_width=8, decoder_depth=0,
                      potential_depth=2, potential_width=8, kinetic_width=8, damping=damping,
                      manifold="quadratic")
    model = LLNN(cfg).double()
    model.set_normalization(torch.linspace(-0.3, 0.2, n, dtype=F64), torch.linspace(0.7, 2.0, n, dtype=F64), 2.5)
    with torch.no_grad():
        model.manifold.copy_(0.5 * torch.randn_like(model.manifold))
        model.damping_factor.copy_(0.4 * torch.randn_like(model.damping_factor))
        model.damping_scale.fill_(1.7)
        model.alpha_raw.fill_(0.3)
        model.beta_raw.fill_(-0.8)
    return model


@pytest.mark.parametrize("kinetic, damping", [("structured", "quadratic"), ("mlp", "quadratic"), ("structured", "constant")])
def test_quadratic_manifold_and_learned_damping_fast_path_equals_literal(kinetic, damping):
    model = quadratic(kinetic, damping=damping)
    q, qd, qdd, f = batch(4)
    qh_fast, f_fast = physical_force(model, q, qd, qdd)
    qh_lit, f_lit = physical_force_literal(model, q, qd, qdd)
    torch.testing.assert_close(f_fast, f_lit, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(qh_fast, qh_lit, rtol=1e-12, atol=1e-12)
    scales = LossScales(torch.linspace(0.5, 2.0, 4, dtype=F64), 1.7)
    params = [p for p in model.parameters() if p.requires_grad]
    g = [torch.autograd.grad(loss_terms(model, q, qd, qdd, f, 0.3, scales, literal=lit).total,
                             params, allow_unused=True, materialize_grads=True) for lit in (False, True)]
    for a, b in zip(*g):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-10)


def test_quadratic_manifold_maps_match_autograd():
    """decode_state's qdot = J_dec zdot and latent_input's J_dec^T f against torch.func."""
    model = quadratic()
    g = torch.Generator().manual_seed(3)
    z, zd = torch.randn(5, 2, generator=g, dtype=F64), torch.randn(5, 2, generator=g, dtype=F64)
    f = torch.randn(5, 4, generator=g, dtype=F64)
    J = torch.func.vmap(torch.func.jacfwd(model.decode))(z)  # (B, n, m)
    q, qd = decode_state(model, z, zd)
    torch.testing.assert_close(q, model.decode(z), rtol=1e-13, atol=1e-13)
    torch.testing.assert_close(qd, torch.einsum("bij,bj->bi", J, zd), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(latent_input(model, z, f), torch.einsum("bij,bi->bj", J, f), rtol=1e-12, atol=1e-12)
    assert model.manifold.abs().max() > 0.1 and (J - J[:1]).abs().max() > 0.1  # the decoder is curved


def test_quadratic_damping_is_the_feature_form_and_dissipates():
    """G^T P G zdot with G = d[z; k(z)]/dz formed explicitly; zdot^T C zdot >= 0."""
    model = quadratic(m=3, n=5)
    g = torch.Generator().manual_seed(4)
    z, zd = torch.randn(6, 3, generator=g, dtype=F64), torch.randn(6, 3, generator=g, dtype=F64)
    G = torch.func.vmap(torch.func.jacfwd(lambda v: torch.cat([v, model.features(v)])))(z)
    C = G.transpose(1, 2) @ model.damping_P() @ G
    force = model.learned_damping_force(z, zd)
    torch.testing.assert_close(force, torch.einsum("bij,bj->bi", C, zd), rtol=1e-12, atol=1e-12)
    assert (torch.einsum("bi,bi->b", zd, force) >= 0).all()
