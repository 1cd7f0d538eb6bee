"""The shipped models: loadable by name, torch-free, and as accurate as recorded."""
import json
from pathlib import Path

import numpy as np
import pytest

from llnn_sym.report import PAPER_ERRORS, validate_paper_case
from llnn_sym.specs import PRETRAINED_DIR, load_model, pretrained_names
from llnn_sym.systems import get_system

CONFIGS = Path(__file__).resolve().parents[1] / "training" / "configs"


def test_both_paper_systems_and_the_beam_are_shipped():
    assert {"two-dof", "five-dof", "beam-335"} <= set(pretrained_names())


def test_two_dof_matches_its_recorded_accuracy_under_half_the_papers_errors():
    """Recorded in benchmarks/RESULTS.md (the session-4 reproduction, 400 epochs, seed 0)."""
    v = validate_paper_case(load_model("pretrained:two-dof"), get_system("two-dof"))
    np.testing.assert_allclose(v.e_q, [0.003967, 0.00583], rtol=0.02)
    np.testing.assert_allclose(v.e_qdot, [0.008593, 0.006506], rtol=0.02)
    paper = PAPER_ERRORS["two-dof"]
    assert np.all(v.e_q < 0.5 * np.array(paper["e_q"])), v.e_q
    assert np.all(v.e_qdot < 0.5 * np.array(paper["e_qdot"])), v.e_qdot


def test_five_dof_matches_its_recorded_accuracy_under_half_the_papers_errors():
    """Recorded in benchmarks/RESULTS.md ("What limits five-dof", linear autoencoder and
    reference damping, seed 0)."""
    v = validate_paper_case(load_model("pretrained:five-dof"), get_system("five-dof"))
    np.testing.assert_allclose(v.e_q, [0.01331, 0.007136, 0.0057, 0.004311, 0.009601], rtol=0.02)
    np.testing.assert_allclose(v.e_qdot, [0.04417, 0.02277, 0.01523, 0.01007, 0.008175], rtol=0.02)
    paper = PAPER_ERRORS["five-dof"]
    assert np.all(v.e_q < 0.5 * np.array(paper["e_q"])), v.e_q
    assert np.all(v.e_qdot < 0.5 * np.array(paper["e_qdot"])), v.e_qdot


@pytest.mark.parametrize("name, config", [("beam-335", "beam_335.toml"), ("beam-335-m8", "beam_335_m8.toml")])
def test_the_beams_are_their_shipped_configs_and_have_the_fe_models_linear_modes(name, config):
    """pretrained:beam-335 (m = 4, from data) and pretrained:beam-335-m8 (m = 8, gray-box) were trained by
    their configs as they are; linearized at rest they have the FE model's first four frequencies
    (0.10 % at most, recorded in benchmarks/RESULTS.md) and Rayleigh damping ratios (1.7 %)."""
    pytest.importorskip("torch")
    from llnn_sym.linearize import linearize, modes
    from llnn_sym.structural import ConstantMassForm
    from training.config import load_config

    assert load_config(CONFIGS / config) == load_config(PRETRAINED_DIR / name / "config.toml")
    rom, truth = load_model(f"pretrained:{name}"), get_system("beam-335")
    got = modes(linearize(rom, np.zeros(2 * rom.m), input_matrix=np.zeros((rom.n, 1)))[0])
    omega = ConstantMassForm.from_system(truth).modes(4)[0]
    zeta = truth.params["rayleigh_a"] / (2 * omega) + truth.params["rayleigh_b"] * omega / 2
    assert np.max(np.abs(got.wn[:4] / omega - 1)) < 0.002
    assert np.max(np.abs(got.zeta[:4] / zeta - 1)) < 0.03


@pytest.mark.parametrize("name", ["two-dof", "five-dof", "beam-335", "beam-335-m8"])
def test_shipped_folder_is_a_complete_run(name):
    folder = PRETRAINED_DIR / name
    metrics = json.loads((folder / "metrics.json").read_text())
    assert metrics["stop_reason"] == "epochs"
    assert (folder / "config.toml").read_text().count("[model]") == 1
