"""benchmarks/peers.py: the L-LNN row is Algorithm 2's, the peers recover a polynomial truth,
missing peers are rows, not crashes."""
from __future__ import annotations

import dataclasses
import json
import sys

import casadi as ca
import numpy as np
import pytest

import peers  # noqa: E402 -- benchmarks/ is on the path (tests/conftest.py)


def short_paper_case(system: str, t_end: float = 1.0):
    from training.validate import paper_case

    return dataclasses.replace(paper_case(system), t_end=t_end)


def test_llnn_row_equals_validate():
    pytest.importorskip("torch")
    from training.run_folder import load_model
    from training.validate import validate

    case = short_paper_case("two-dof")
    train, val, cfg = peers.shipped_split("pretrained:two-dof")
    entries = peers.fit_models("pretrained:two-dof", ["llnn"], train, val, cfg.model.m)
    (row,) = peers.score(entries, "two-dof", {"short": case})
    expected = validate(load_model("pretrained:two-dof")[0], "two-dof", case)
    got = row["cases"]["short"]
    np.testing.assert_allclose(got["e_q"], expected.e_q, rtol=1e-12)
    np.testing.assert_allclose(got["e_qdot"], expected.e_v, rtol=1e-12)
    assert got["global_e_q"] == pytest.approx(expected.global_e_q, rel=1e-12)
    assert row["state_dim"] == 4 and row["fit_s"] > 0


@pytest.mark.parametrize("name", ["opinf", "sindy"])
def test_peer_at_full_size_recovers_the_cubic_five_dof(name):
    """five-dof is linear + cubic in [q; qdot]: at r = 2n a cubic peer can be the truth itself.

    Both reproduce a validation series (the data's own trajectory); OpInf (linear + cubic
    operators only) also the paper case from a displaced start, which SINDy's full degree-3
    library (constant and quadratic terms too) does only to ~3 % from 10 series.
    """
    pytest.importorskip({"opinf": "opinf", "sindy": "pysindy"}[name])
    train, val, _ = peers.shipped_split("pretrained:five-dof")
    train, val = train.subset(slice(0, 10)), val.subset(slice(0, 1))
    grid = dict(opinf=dict(regularizers=(1e-10,), structures=("cubic",)),
                sindy=dict(degrees=(3,), thresholds=(0.0,)))[name]
    fit = dict(opinf=peers.fit_opinf, sindy=peers.fit_sindy)[name]
    rom = fit(train, val, 10, **grid)
    (candidate,) = rom.selection  # its rollout of the validation series against the data's own q
    assert candidate["validation_global_e_q"] < 1e-4
    if name == "opinf":
        case = short_paper_case("five-dof", 2.0)
        errors = peers.algorithm2_errors(peers.simulate_truth("five-dof", case),
                                         *rom.simulate(case.t, case.force, case.q0, case.qdot0))
        assert max(errors["e_q"]) < 1e-4 and max(errors["e_qdot"]) < 1e-3


def test_failed_rollout_scores_inf():
    truth = (np.ones((5, 2)), np.ones((5, 2)))
    bad = np.full((5, 2), np.inf)
    errors = peers.algorithm2_errors(truth, bad, bad)
    assert errors["e_q"] == [np.inf, np.inf] and errors["global_e_qdot"] == np.inf


def test_missing_peer_is_a_row(monkeypatch):
    monkeypatch.setitem(sys.modules, "pysindy", None)  # import pysindy raises ImportError
    train, val, cfg = peers.shipped_split("pretrained:two-dof")
    (row,) = peers.fit_models("pretrained:two-dof", ["sindy"], train, val, cfg.model.m)
    assert row["model"] == "sindy" and "not installed" in row["unavailable"]
    assert "not installed" in peers.format_tables(dict(systems=[dict(system="two-dof", n=2, m=2, data=dict(
        train_series=40, validation_series=10), models=peers.score([row], "two-dof", {}))]))


def test_jacobian_of_matches_the_analytic_one():
    x, u = ca.MX.sym("x", 2), ca.MX.sym("u", 1)
    f = ca.Function("ode", [x, u], [ca.vertcat(x[0] * u, ca.sin(x[1]))])
    J = np.array(peers.jacobian_of(f)([0.3, -0.7], 2.0))
    np.testing.assert_allclose(J, [[2.0, 0.0, 0.3], [0.0, np.cos(-0.7), 0.0]], rtol=1e-15)


def test_json_line_last_without_models_or_tools(capsys):
    assert peers.main(["--systems", "two-dof", "--models", "", "--tools", "", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["benchmark"] == "benchmarks/peers.py" and out["systems"] == [] and "tools" not in out


def test_bad_names_exit_2(capsys):
    assert peers.main(["--models", "llnn,dmd"]) == 2
    assert "--models" in capsys.readouterr().err
