"""Algorithm 2: the latent ODE, the true simulation, force expressions and the CLI."""
import json

import numpy as np
import pytest
import torch

from llnn_sym.architecture import ModelConfig
from llnn_sym.cli import main as llnn
from llnn_sym.errors import UserError
from llnn_sym.inputs import parse_force
from training.config import RunConfig, TrainConfig
from training.datasets import generate
from training.model import LLNN
from training.trainer import train
from training.validate import Case, paper_case, relative_errors, simulate_latent, simulate_truth

SMALL = dict(encoder_width=8, decoder_width=8, potential_depth=1, potential_width=8, kinetic_width=8)


def test_parse_force_evaluates_numpy_expressions_and_rejects_the_rest():
    f = parse_force("0.5*(sin(2*t)+sin(4*t)), where(t < 1, 1.0, exp(-t)) + pi", 2)
    t = 1.7
    np.testing.assert_allclose(f(t), [0.5 * (np.sin(2 * t) + np.sin(4 * t)), np.exp(-t) + np.pi])
    np.testing.assert_allclose(parse_force("0, 0, 0, 0, sin(2*t)", 5)(0.25), [0, 0, 0, 0, np.sin(0.5)])
    np.testing.assert_allclose(parse_force("sin(t)", 2)(0.25), [np.sin(0.25)] * 2)  # one for every DOF
    bad = {"__import__('os')": "unknown name", "t.real, t": "Attribute", "sin(t), t, 0": "3 component",
           "(lambda: 1)(), t": "Lambda", "pi(1), t": "only calls", "lambda: 1, t": "Lambda", "sin(t),": "1 component", "sin(t,, 2": "not a valid"}
    for text, message in bad.items():
        with pytest.raises(UserError, match=message):
            parse_force(text, 2)


def test_paper_cases_are_those_of_the_paper():
    c2, c5 = paper_case("two-dof"), paper_case("five-dof")
    t = 0.3
    np.testing.assert_allclose(c2.force(t), np.array([0.5, 1.0]) * (np.sin(2 * t) + np.sin(4 * t)))
    np.testing.assert_allclose(c5.force(t)[4], sum(np.sin(2 * k * t) for k in (1, 2, 3, 4)))
    assert np.all(c5.force(t)[:4] == 0)
    np.testing.assert_array_equal(c2.q0, [0.3, 0.4])
    np.testing.assert_array_equal(c5.q0, [0.1, 0.2, 0.3, 0.4, 0.5])
    assert c2.t[-1] == 10.0 and c2.t.size == 1001 and not c5.qdot0.any()
    with pytest.raises(UserError, match="no paper validation case"):
        paper_case("duffing-50")


def test_truth_simulation_matches_the_rk4_dataset():
    ds = generate("two-dof", series=1, seed=4, duration=3.0, progress=False)
    F, w = ds.forcing_amplitude[0], ds.forcing_omega[0]
    case = Case(lambda t: F * np.sin(w * t), np.zeros(2), np.zeros(2), t_end=3.0, dt=0.01)
    q, qd = simulate_truth("two-dof", case)
    np.testing.assert_allclose(q, ds.q[0], atol=1e-6)  # RK4 at dt = 0.01: O(1e-8) errors
    np.testing.assert_allclose(qd, ds.qdot[0], atol=1e-6)


@pytest.mark.parametrize("kinetic", ["structured", "mlp"])
def test_latent_ode_conserves_energy_without_damping_and_force(kinetic):
    default = torch.get_default_dtype()  # the same random weights whatever the default dtype
    torch.set_default_dtype(torch.float32)
    try:
        torch.manual_seed(2)
        model = LLNN(ModelConfig(n=2, m=2, kinetic=kinetic, activation="softplus", **SMALL)).double()
    finally:
        torch.set_default_dtype(default)
    with torch.no_grad():  # alpha = beta = softplus(-40) ~ 4e-18
        model.alpha_raw.fill_(-40.0)
        model.beta_raw.fill_(-40.0)
        # softplus nets with positive output weights are convex: V bounded below, and the
        # mlp T's H_T positive definite, so the random system has a tame motion
        model.kinetic[-1].weight.abs_()
        model.potential[-1].weight.abs_()
    case = Case(lambda t: np.zeros(2), np.array([0.2, -0.1]), np.array([0.3, 0.1]), t_end=2.0)
    z, zd = (torch.as_tensor(a).requires_grad_(True) for a in simulate_latent(model, case))
    T = model.T(z, zd)
    p = torch.autograd.grad(T.sum(), zd)[0]
    E = ((p * zd).sum(-1) - T + model.V(z)).detach().numpy()  # the Hamiltonian
    assert np.ptp(zd.detach().numpy()) > 0.1  # it moves
    assert np.abs(E - E[0]).max() < 1e-6 * (1 + abs(E[0]))


def test_relative_errors_are_those_of_algorithm_2():
    true = np.array([[1.0, 2.0], [3.0, -1.0]])
    pred = np.array([[1.0, 1.0], [4.0, -1.0]])
    np.testing.assert_allclose(relative_errors(true, pred), [1 / np.sqrt(10), 1 / np.sqrt(5)])


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("run")
    data = generate("two-dof", series=3, duration=1.0, progress=False)
    cfg = RunConfig(ModelConfig(n=2, m=2, **SMALL), train=TrainConfig(epochs=1, dtype="float64"))
    train(cfg, run, data, progress=False)
    return run


def test_validate_cli_json_last_line_and_plot(tiny_run, tmp_path, capsys):
    png = tmp_path / "v.png"
    assert llnn(["validate", str(tiny_run), "--case", "paper", "--json", "--plot", str(png)]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(out) == {"e_q", "e_v", "global_e_q", "global_e_qdot", "worst_active_e_q", "active_dofs"}
    assert len(out["e_q"]) == len(out["e_v"]) == 2 and out["active_dofs"] == 2
    assert out["worst_active_e_q"] == max(out["e_q"]) and 0 < out["global_e_q"] <= max(out["e_q"])
    assert all(np.isfinite(out["e_q"])) and png.stat().st_size > 10_000
    args = ["validate", str(tiny_run), "--force", "sin(t), 0", "--q0", "0.1,0", "--t-end", "1", "--json"]
    assert llnn(args) == 0
    assert len(json.loads(capsys.readouterr().out.strip().splitlines()[-1])["e_v"]) == 2


def test_validate_cli_errors_name_the_argument(tiny_run, capsys):
    assert llnn(["validate", str(tiny_run), "--force", "sin(t), 0, 0"]) == 2
    assert "--force 'sin(t), 0, 0' has 3 component(s); the system has n = 2" in capsys.readouterr().err
    assert llnn(["validate", str(tiny_run), "--force", "0, 0", "--q0", "3=0.1"]) == 2
    assert "--q0 '3=0.1': DOF 3 is out of range; DOFs are 1-based, 1..2 (n = 2)" in capsys.readouterr().err
    assert llnn(["validate", "pretrained:no-such-model"]) == 2
    assert "unknown pretrained model 'no-such-model'" in capsys.readouterr().err
