"""Forces and initial states per DOF (llnn_sym.inputs): the one parser of --force, --q0, --qdot0."""
import json

import numpy as np
import pytest

from llnn_sym.cli import main as llnn
from llnn_sym.errors import UserError
from llnn_sym.inputs import parse_force, parse_values


def test_an_indexed_force_is_the_explicit_vector_with_zeros():
    indexed = parse_force(["50=sin(t)"], 50)
    explicit = parse_force(", ".join(["0"] * 49 + ["sin(t)"]), 50)
    for t in (0.0, 0.3, 2.7):
        np.testing.assert_array_equal(indexed(t), explicit(t))
    both = parse_force(["3=sin(t)", "7=0.5*cos(2*t)"], 8)(1.2)
    expected = np.zeros(8)
    expected[[2, 6]] = np.sin(1.2), 0.5 * np.cos(2.4)
    np.testing.assert_array_equal(both, expected)
    ranged = parse_force(["2:4=t*i"], 5)(2.0)  # i is each DOF's 1-based index
    np.testing.assert_array_equal(ranged, [0, 4, 6, 8, 0])
    named = parse_force(["q2=t"], 2, names=("q1", "q2"))(3.0)
    np.testing.assert_array_equal(named, [0, 3])


def test_one_expression_in_i_and_n_gives_every_dof():
    n = 50
    np.testing.assert_allclose(parse_values("0.1*sin(pi*i/n)", n, "--q0"), 0.1 * np.sin(np.pi * np.arange(1, n + 1) / n))
    np.testing.assert_array_equal(parse_values("0.5", 3, "--force"), [0.5] * 3)  # a number: every DOF
    np.testing.assert_array_equal(parse_values(["0", "0.5"], 2, "--force"), [0, 0.5])  # n separate values
    np.testing.assert_array_equal(parse_values("0.3,0.4", 2, "--q0"), [0.3, 0.4])  # the original form
    np.testing.assert_array_equal(parse_values(None, 4, "--q0"), np.zeros(4))
    np.testing.assert_allclose(parse_force("where(i == n, sin(t), 0)", 4)(0.5), [0, 0, 0, np.sin(0.5)])


@pytest.mark.parametrize("items, message", [
    (["51=sin(t)"], "DOF 51 is out of range; DOFs are 1-based, 1..50 (n = 50)"),
    (["0=1"], "DOF 0 is out of range"),
    (["9:3=1"], "K1 <= K2"),
    (["3=1", "3=2"], "DOF 3 is given twice"),
    (["2:5=1", "4=1"], "DOF 4 is given twice"),
    (["3=1", "0.5"], "mixes DOF=EXPR items with plain ones"),
    (["3=1, 2"], "one expression per DOF=EXPR item"),
    (["3="], "not a valid expression"),
    (["=1"], "not a valid expression"),
    (["x3=1"], "unknown DOF 'x3'"),
    (["3=__import__('os')"], "unknown name '__import__'"),
    (["3=t.real"], "Attribute is not allowed"),
    (["1", "2", "3"], "3 separate values; give n = 50"),
    (["1, 2, 3"], "has 3 component(s); the system has n = 50"),
    (["3=nan"], "must be finite, got nan"),
    (["3=log(t-1)"], "cannot be evaluated at t = 0"),
])
def test_malformed_items_are_one_clear_error(items, message):
    with pytest.raises(UserError) as info:
        parse_force(items, 50)
    assert message in str(info.value) and "--force" in str(info.value)


def test_validate_takes_indexed_and_repeated_items_like_the_explicit_form(tmp_path, capsys):
    from llnn_sym.architecture import ModelConfig
    from training.config import RunConfig, TrainConfig
    from training.datasets import generate
    from training.trainer import train

    run = tmp_path / "run"
    cfg = RunConfig(ModelConfig(n=2, m=2, encoder_width=8, decoder_width=8, potential_depth=1, potential_width=8,
                                kinetic_width=8), train=TrainConfig(epochs=1, dtype="float64"))
    train(cfg, run, generate("two-dof", series=3, duration=1.0, progress=False), progress=False)
    last = lambda: json.loads(capsys.readouterr().out.strip().splitlines()[-1])  # noqa: E731
    common = ["validate", str(run), "--t-end", "1", "--json"]
    assert llnn(common + ["--force", "0, sin(2*t)", "--q0", "0.1,0", "--qdot0", "0,0.2"]) == 0
    explicit = last()
    assert llnn(common + ["--force", "2=sin(2*t)", "--q0", "1=0.1", "--qdot0", "2=0.2"]) == 0
    assert last() == explicit
    assert llnn(common + ["--force", "1=0", "--force", "2=sin(2*t)", "--q0", "0.1*(i==1)", "--qdot0", "0.2*(i-1)"]) == 0
    assert last() == explicit
    assert llnn(common + ["--force", "1=0", "2=sin(2*t)", "--q0", "0.1", "0", "--qdot0", "2=0.2"]) == 0
    assert last() == explicit
    assert llnn(common + ["--force", "3=sin(t)"]) == 2
    assert "--force '3=sin(t)': DOF 3 is out of range; DOFs are 1-based, 1..2 (n = 2)" in capsys.readouterr().err


def test_equilibria_take_indexed_and_named_forces(capsys):
    def equilibria(*force):
        assert llnn(["equilibria", "truth:two-dof", "--starts", "8", "--json", "--force", *force]) == 0
        return json.loads(capsys.readouterr().out.strip().splitlines()[-1])

    explicit = equilibria("0", "0.5")
    assert equilibria("2=0.5") == explicit and equilibria("q2=0.5") == explicit and equilibria("0, 0.5") == explicit
    assert llnn(["equilibria", "truth:two-dof", "--force", "q3=1"]) == 2
    assert "unknown DOF 'q3'; give a 1-based index 1..2 (the DOF names are q1, q2)" in capsys.readouterr().err


def test_a_parsed_force_traces_as_casadi_exactly_as_it_evaluates():
    import casadi as ca

    force = parse_force(["1=where(t < 1, 0.5*sin(3*t), 0) + heaviside(t - 0.2, 0.5)", "2:3=clip(t, 0, 0.3)*i/n",
                         "5=abs(minimum(cos(t), maximum(-0.2, tanh(t)))) + exp(-t)*sign(t - 0.5) + pi*arctan(t)"], 5)
    t = ca.MX.sym("t")
    traced = ca.Function("f", [t], [force.symbolic(t)])
    for tk in (0.0, 0.2, 0.37, 0.999, 1.5, 3.0):
        assert np.allclose(np.array(traced(tk)).ravel(), force(tk), rtol=1e-14, atol=1e-15)


def test_simulate_takes_force_and_initial_state_items(capsys):
    assert llnn(["simulate", "truth:two-dof", "--force", "1=0.5*sin(t)", "--q0", "0.1,0.2", "--t-end", "1",
                 "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    from llnn_sym import two_dof
    from llnn_sym.integrate import simulate

    t = np.linspace(0, 1, 101)
    ref = simulate(two_dof(), t=t, y0=([0.1, 0.2], [0, 0]), u=lambda s: np.array([0.5 * np.sin(s), 0 * s]))
    assert np.allclose(np.array(out["y"]), ref.y, atol=1e-8)
    assert llnn(["simulate", "truth:two-dof", "--case", "paper", "--q0", "0.1"]) == 2
    assert "takes no --q0" in capsys.readouterr().err


def test_simulate_of_a_rom_says_how_far_q0_is_off_its_coordinates(capsys):
    assert llnn(["simulate", "pretrained:five-dof", "--q0", "1=0.5", "--t-end", "0.1", "--json"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    out = json.loads(lines[-1])
    from llnn_sym.metrics import global_error
    from llnn_sym.specs import load_model

    rom, q0 = load_model("pretrained:five-dof"), np.array([0.5, 0, 0, 0, 0])
    assert out["q0_projection_error"] == pytest.approx(global_error(q0, rom.round_trip(q0)), rel=1e-12)
    assert out["q0_projection_error"] > 0.05  # DOF 1 alone is no shape of the paper's forced chain
    assert any("off the ROM's coordinates" in line and "no trajectory of the ROM reaches" in line for line in lines)
