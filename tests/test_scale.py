"""Training at scale: global normalization, the POD autoencoder (one coordinate map), the
consistent force projection and selection on global errors, on a small Duffing chain."""
import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from llnn_sym.architecture import ModelConfig
from llnn_sym.errors import ConfigError, DatasetError
from llnn_sym.mechanics import Mirror
from llnn_sym.metrics import global_error
from llnn_sym.pod import pod_basis
from llnn_sym.systems import Beam
from training.config import DataConfig, RunConfig, TrainConfig
from training.datasets import generate
from training.loss import LossScales, consistent_force, loss_terms, physical_force
from training.model import LLNN
from training.rollout import rollout_error
from training.trainer import fit_normalization, fix_pod_autoencoder, train

N, M = 8, 3
MODEL = dict(n=N, m=M, encoder_depth=0, decoder_depth=0, potential_depth=1, potential_width=16,
             kinetic_width=8, damping="reference")


@pytest.fixture(scope="module")
def chain_data():
    return generate(f"duffing-{N}", series=6, recipe="noisy", seed=2, duration=3.0, progress=False)


def pod_model(data, dtype=torch.float64):
    model = LLNN(ModelConfig(**MODEL)).to(dtype)
    q, f = data.q.reshape(-1, N), data.f.reshape(-1, N)
    norm = fit_normalization(q, f, "global")
    model.set_normalization(norm["q_shift"], norm["q_scale"], norm["energy_scale"])
    fix_pod_autoencoder(model, q, f)
    return model, norm


def test_global_scale_is_one_number_and_per_dof_scales_are_floored():
    q = np.random.default_rng(0).normal(size=(100, 3)) * [1.0, 1e-3, 1e-12]
    per_dof = fit_normalization(q, q, "per-dof")["q_scale"]
    assert per_dof[1] == pytest.approx(0.01 * per_dof[0])  # floored at 1 % of the largest
    glob = fit_normalization(q, q, "global")["q_scale"]
    assert np.all(glob == glob[0]) and glob[0] == pytest.approx(np.sqrt(np.mean(q.std(0) ** 2)))


def test_pod_autoencoder_is_one_coordinate_map_and_spans_the_pod_basis(chain_data):
    model, norm = pod_model(chain_data)
    q = torch.as_tensor(chain_data.q.reshape(-1, N))
    z = model.encode(q)
    assert torch.allclose(model.encode(model.decode(z)), z, atol=1e-12)  # E(D(z)) = z
    J_enc = torch.autograd.functional.jacobian(lambda x: model.encode(x), q[0])
    J_dec = torch.autograd.functional.jacobian(lambda x: model.decode(x), z[0])
    assert torch.allclose(J_enc @ J_dec, torch.eye(M, dtype=q.dtype), atol=1e-12)
    assert (z.var(0, correction=0).mean()).item() == pytest.approx(1.0, rel=1e-9)  # O(1), isotropic
    basis = pod_basis((chain_data.q.reshape(-1, N) - norm["q_shift"]) / norm["q_scale"], M)
    span = np.linalg.qr(J_dec.numpy())[0]
    assert np.linalg.svd(basis.modes.T @ span, compute_uv=False) == pytest.approx(np.ones(M))
    assert not any(p.requires_grad for p in (*model.encoder.parameters(), *model.decoder.parameters()))


def test_consistent_projection_is_the_generalized_force_and_gives_pod_the_same_gradients(chain_data):
    model, norm = pod_model(chain_data)
    q, qd, qdd, f = (torch.as_tensor(a[:2].reshape(-1, N)[:64]) for a in
                     (chain_data.q, chain_data.qdot, chain_data.qddot, chain_data.f))
    P = model.decoder[0].weight * model.q_scale[:, None]  # J_dec (n, m), constant
    E = model.encoder[0].weight / model.q_scale  # J_enc (m, n)
    assert torch.allclose(consistent_force(model, q, f), f @ P @ E, atol=1e-12)
    scales = LossScales(torch.as_tensor(norm["q_scale"]), norm["f_scale"])
    grads = []
    for projection in ("paper", "consistent"):
        model.zero_grad()
        loss_terms(model, q, qd, qdd, f, 1.0, scales, projection=projection).total.backward()
        grads.append(torch.cat([p.grad.ravel() for p in model.parameters() if p.grad is not None]))
    assert torch.allclose(grads[0], grads[1], rtol=1e-9, atol=1e-12)


def test_rollout_scores_active_and_global_errors(chain_data):
    model, _ = pod_model(chain_data)
    active, glob = (rollout_error(model, chain_data, 1.0, metric) for metric in ("active", "global"))
    assert np.isfinite(active) and np.isfinite(glob) and active != glob


def test_pod_config_needs_a_linear_autoencoder_and_m_at_most_n():
    with pytest.raises(ConfigError, match="encoder_depth = 0"):
        RunConfig(ModelConfig(**{**MODEL, "encoder_depth": 1}), train=TrainConfig(pod=True))
    with pytest.raises(ConfigError, match="exceeds model.n"):
        RunConfig(ModelConfig(**{**MODEL, "m": N + 1}))
    with pytest.raises(ConfigError, match="train.selection"):
        TrainConfig(selection="mean")


def test_a_pod_run_trains_selects_on_global_error_and_scores_the_last_epoch(tmp_path, chain_data):
    cfg = RunConfig(ModelConfig(**MODEL), train=TrainConfig(
        epochs=3, rollout_every=5, rollout_seconds=1.0, selection="global", scale="global", pod=True,
        projection="consistent", dtype="float64", lr=3e-3, batch_size=256))
    data = chain_data
    data.meta["system"] = "two-dof"  # the config's default data.system
    result = train(cfg, tmp_path, data, progress=False)
    m = result.metrics
    assert m["best_epoch"] == 3 and m["selected_on"] == "val_rollout (1 s, global)"
    assert np.isfinite(m["best_val_rollout"]) and m["alpha"] is not None
    z = result.model.encode(torch.as_tensor(chain_data.q[0]))
    assert torch.allclose(result.model.encode(result.model.decode(z)), z, atol=1e-10)


def test_mass_weighted_pod_is_mass_orthonormal_and_one_coordinate_map():
    from training.trainer import system_matrices

    data = generate("beam-6", recipe="modal", series=3, seed=0, progress=False)
    n = data.n
    M, _ = system_matrices("beam-6", data.n)
    model = LLNN(ModelConfig(n=n, m=3, encoder_depth=0, decoder_depth=0, potential_depth=1,
                             potential_width=8, kinetic_width=8)).double()
    q, f = data.q.reshape(-1, n), data.f.reshape(-1, n)
    norm = fit_normalization(q, f, "global")
    model.set_normalization(norm["q_shift"], norm["q_scale"], norm["energy_scale"])
    fix_pod_autoencoder(model, q, f, M)
    J_dec = (model.decoder[0].weight * model.q_scale[:, None]).detach().numpy()
    J_enc = (model.encoder[0].weight / model.q_scale).detach().numpy()
    np.testing.assert_allclose(J_enc @ J_dec, np.eye(3), atol=1e-10)
    gram = J_dec.T @ M @ J_dec  # = (c s)^2 Phi^T M Phi = (c s)^2 I
    np.testing.assert_allclose(gram / gram[0, 0], np.eye(3), atol=1e-10)
    np.testing.assert_allclose(J_enc, J_dec.T @ M / gram[0, 0], rtol=1e-8, atol=1e-12)  # encoder = Phi^T M / ...
    with pytest.raises(ConfigError, match="pod_inner = 'mass'"):
        system_matrices("no-such-system", 3)


def test_mirrored_training_data_give_a_symmetric_pod_basis_and_a_clear_error_without_a_mirror(tmp_path):
    """train.mirror on a clamped-clamped beam: the dataset gains the series' mirror images, and each
    POD mode of the run is symmetric or antisymmetric; on a system without a mirror, a ConfigError."""
    data = generate("beam-6", recipe="modal", series=3, seed=0, progress=False)
    mirror = Beam(elements=6).mirror
    doubled = data.mirrored(mirror)
    assert doubled.series == 6 and doubled.meta["mirrored"]
    np.testing.assert_array_equal(doubled.q[3:], mirror(data.q))
    np.testing.assert_array_equal(doubled.f[:3], data.f)
    with pytest.raises(DatasetError, match="n = 15 DOFs with a mirror of 3"):
        data.mirrored(Mirror([1, 0, 2], [1, 1, 1]))
    with pytest.raises(DatasetError, match="already holds mirror images"):
        doubled.mirrored(mirror)
    model = ModelConfig(n=data.n, m=3, encoder_depth=0, decoder_depth=0, potential_depth=1,
                        potential_width=8, kinetic="structured", kinetic_width=8)
    tc = TrainConfig(epochs=1, rollout_seconds=0.0, pod=True, pod_inner="mass", scale="global",
                     center=False, mirror=True)
    cfg = RunConfig(model=model, data=DataConfig(system="beam-6", series=3), train=tc)
    result = train(cfg, tmp_path / "run", data=data, progress=False)
    J_dec = (result.model.decoder[0].weight * result.model.q_scale[:, None]).detach().double().numpy()
    for mode in J_dec.T:
        parity = min(np.abs(mirror(mode) - mode).max(), np.abs(mirror(mode) + mode).max())
        assert parity < 1e-6 * np.abs(mode).max()
    chain = dataclasses.replace(cfg, data=DataConfig(system="duffing-15", series=3))
    with pytest.raises(ConfigError, match="train.mirror = true needs a system with a mirror symmetry"):
        train(chain, tmp_path / "chain", data=dataclasses.replace(data, meta={}), progress=False)


CONFIGS = Path(__file__).parents[1] / "training" / "configs"


@pytest.mark.parametrize("name", sorted(p.stem for p in CONFIGS.glob("*.toml")))
def test_every_shipped_config_loads_and_builds_its_model(name):
    from training.config import load_config

    cfg = load_config(CONFIGS / f"{name}.toml")
    model = LLNN(cfg.model)
    assert model.cfg.n >= model.cfg.m and sum(p.numel() for p in model.parameters()) > 0
