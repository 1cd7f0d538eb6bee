"""The shipped models: loadable by name, torch-free, and as accurate as recorded."""
import json

import numpy as np
import pytest

from llnn_sym.report import PAPER_ERRORS, validate_paper_case
from llnn_sym.specs import PRETRAINED_DIR, load_model, pretrained_names
from llnn_sym.systems import get_system


def test_both_paper_systems_are_shipped():
    assert {"two-dof", "five-dof"} <= set(pretrained_names())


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


@pytest.mark.parametrize("name", ["two-dof", "five-dof"])
def test_shipped_folder_is_a_complete_run(name):
    folder = PRETRAINED_DIR / name
    metrics = json.loads((folder / "metrics.json").read_text())
    assert metrics["stop_reason"] == "epochs"
    assert (folder / "config.toml").read_text().count("[model]") == 1
