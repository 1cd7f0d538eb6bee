"""Every documented model option trains with the shipped recipes, and a learned mass that
cannot be inverted scores inf in model selection instead of raising."""
import argparse
import json
import math
from pathlib import Path

import pytest
import torch

from llnn_sym.architecture import ACTIVATION_NAMES, DAMPING_VARIANTS, KINETIC_VARIANTS, ModelConfig
from training import rollout as rollout_module
from training import train_cli
from training.config import DTYPES, load_config
from training.datasets import generate
from training.model import LLNN
from training.rollout import rollout, rollout_error
from training.trainer import train

CONFIGS = Path(__file__).resolve().parents[1] / "training" / "configs"
#: the recipe's networks shrunk to a few neurons, 2 epochs, a rollout (selection) every epoch
TINY = ["model.encoder_width=6", "model.decoder_width=6", "model.potential_depth=1",
        "model.potential_width=8", "model.kinetic_width=6", "train.epochs=2", "train.batch_size=512",
        "train.rollout_seconds=0.3", "train.rollout_every=1", "train.checkpoint_every=2"]


@pytest.fixture(scope="module")
def two_dof_data():
    return generate("two-dof", series=5, seed=1, duration=1.0, progress=False)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("activation", ACTIVATION_NAMES)
@pytest.mark.parametrize("damping", DAMPING_VARIANTS)
@pytest.mark.parametrize("kinetic", KINETIC_VARIANTS)
def test_every_model_option_trains_with_the_two_dof_recipe(tmp_path, two_dof_data, kinetic, damping,
                                                             activation, dtype):
    cfg = load_config(CONFIGS / "two_dof.toml", TINY + [
        f"model.kinetic={kinetic}", f"model.damping={damping}", f"model.activation={activation}",
        f"train.dtype={dtype}"])
    result = train(cfg, tmp_path, two_dof_data, progress=False)
    assert [r["epoch"] for r in result.history] == [1, 2]
    assert all(r["val_rollout"] is not None for r in result.history)  # selection ran every epoch
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["epochs"] == 2 and math.isfinite(metrics["final_val_loss"])
    assert metrics["rollout_failures"] == [
        {"epoch": r["epoch"], "problem": r["val_rollout_problem"]} for r in result.history
        if r["val_rollout_problem"]]


@pytest.mark.parametrize("kinetic", KINETIC_VARIANTS)
def test_the_five_dof_recipe_trains_with_either_kinetic_energy(tmp_path, kinetic):
    data = generate("five-dof", series=5, seed=1, duration=1.0, progress=False)
    cfg = load_config(CONFIGS / "five_dof.toml", TINY + [f"model.kinetic={kinetic}"])
    result = train(cfg, tmp_path, data, progress=False)
    assert len(result.history) == 2 and (tmp_path / "model.safetensors").is_file()


def _singular_mlp_model() -> LLNN:
    """An mlp kinetic energy with a zero output layer: T is constant, H_T = d2T/dzdot2 = 0."""
    torch.manual_seed(0)
    model = LLNN(ModelConfig(n=2, m=2, kinetic="mlp", encoder_width=6, decoder_width=6,
                             potential_depth=1, potential_width=8, kinetic_width=6)).to(torch.float64)
    with torch.no_grad():
        model.kinetic[-1].weight.zero_()
    return model


def test_a_singular_learned_mass_scores_inf_and_says_why(two_dof_data):
    score = rollout(_singular_mlp_model(), two_dof_data, 0.5)
    assert score.value == math.inf
    assert "singular" in score.problem and "t = 0 s" in score.problem
    assert rollout_error(_singular_mlp_model(), two_dof_data, 0.5) == math.inf
    model = _singular_mlp_model()
    with torch.no_grad():
        model.kinetic[-1].weight.fill_(float("nan"))
    assert "not finite" in rollout(model, two_dof_data, 0.5).problem


def test_training_whose_mass_is_always_singular_finishes_reports_and_summarizes(
        tmp_path, two_dof_data, monkeypatch, capsys):
    # every rollout meets a singular mass: none is finite, nothing can be selected
    monkeypatch.setattr(rollout_module, "latent_mass",
                        lambda model, z, zd: torch.zeros(z.shape[0], z.shape[1], z.shape[1], dtype=z.dtype))
    data_file = tmp_path / "data.npz"
    two_dof_data.save(data_file)
    args = argparse.Namespace(config=str(CONFIGS / "two_dof.toml"), data=str(data_file), out=str(tmp_path / "run"),
                              overrides=TINY + ["model.kinetic=mlp"], resume=False, quiet=True)
    assert train_cli.main(args) == 0
    out, err = capsys.readouterr()
    assert err.count("validation rollout scored inf: the learned mass H_T is singular") == 2
    assert "no epoch had a finite validation score" in out and "2 validation rollout(s) scored inf" in out
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["best_epoch"] == 0 and [f["epoch"] for f in metrics["rollout_failures"]] == [1, 2]
