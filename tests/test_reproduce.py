"""benchmarks/reproduce_paper.py end to end with --quick: one experiment, one seed, then reuse."""
from __future__ import annotations

import json

import pytest

pytest.importorskip("torch")

import reproduce_paper as reproduce  # noqa: E402 -- benchmarks/ is on the path (tests/conftest.py)


def test_quick_two_dof_table_json_and_reuse(tmp_path, capsys):
    out = tmp_path / "out"
    argv = ["--quick", "--experiments", "two-dof", "--seeds", "0", "--out", str(out)]
    assert reproduce.main(argv) == 0
    res = json.loads((out / "results.json").read_text())
    (run,) = res["runs"]
    assert run["experiment"] == "two-dof" and run["seed"] == 0 and run["status"] == "trained"
    assert run["epochs"] == 2 and run["stop_reason"] == "epochs"
    assert len(run["e_q"]) == 2 and len(run["e_qdot"]) == 2
    # the dt check compares the errors at both sampling steps, recomputed here
    by_dt = run["by_dt"]
    diff = max(abs(a - b) for k in ("e_q", "e_qdot") for a, b in zip(by_dt["0.01"][k], by_dt["0.02"][k]))
    assert run["dt_check"]["max_abs_difference"] == pytest.approx(diff)
    assert run["e_q"] == by_dt["0.01"]["e_q"]
    summary = res["experiments"]["two-dof"]
    assert summary["paper"] == {"e_q": [0.012, 0.016], "e_qdot": [0.019, 0.020]}
    assert summary["e_q_mean"] == run["e_q"] and summary["e_q_variance"] is None  # one seed
    assert (out / "two-dof-s0.png").stat().st_size > 1000
    table = (out / "table.md").read_text()
    assert table in capsys.readouterr().out
    assert "| two-dof | e_q | 1 | 0.012 | " + f"{run['e_q'][0]:.4f}" in table
    assert "| two-dof | 0 | " in table
    # a finished run folder is reused, not retrained
    assert reproduce.main(argv) == 0
    again = json.loads((out / "results.json").read_text())
    assert again["runs"][0]["status"] == "reused" and again["runs"][0]["e_q"] == run["e_q"]
    # an interrupted run (no stop reason yet, a checkpoint) is resumed from its checkpoint
    metrics = out / "runs" / "two-dof-s0" / "metrics.json"
    metrics.write_text(json.dumps({**json.loads(metrics.read_text()), "stop_reason": None}))
    assert reproduce.main(argv) == 0
    resumed = json.loads((out / "results.json").read_text())["runs"][0]
    assert resumed["status"] == "resumed" and resumed["stop_reason"] == "epochs"
    assert resumed["e_q"] == run["e_q"]
    # a finished folder of another config is refused, not overwritten or continued
    config = out / "runs" / "two-dof-s0" / "config.toml"
    config.write_text(config.read_text().replace("epochs = 2", "epochs = 3"))
    assert reproduce.main(argv) == 2
    assert "holds a finished run of another config" in capsys.readouterr().err


def test_unknown_experiment_is_a_user_error(tmp_path, capsys):
    assert reproduce.main(["--experiments", "three-dof", "--out", str(tmp_path)]) == 2
    assert "three-dof" in capsys.readouterr().err


def test_variance_over_seeds_is_the_sample_variance():
    runs = [dict(experiment="two-dof", seed=s, e_q=[a, 0.0], e_qdot=[0.0, a]) for s, a in ((0, 1.0), (1, 3.0))]
    s = reproduce._summaries(runs)["two-dof"]
    assert s["e_q_mean"] == [2.0, 0.0] and s["e_q_variance"] == [2.0, 0.0]
    assert s["e_qdot_variance"] == [0.0, 2.0] and s["failed"] == 0


def test_evaluate_a_shipped_model_without_training(tmp_path):
    out = tmp_path / "eval"
    assert reproduce.main(["--quick", "--evaluate", "pretrained:two-dof", "--out", str(out)]) == 0
    (run,) = json.loads((out / "results.json").read_text())["runs"]
    assert run["experiment"] == "two-dof" and run["status"] == "evaluated" and run["seed"] == 0
    assert (out / "pretrained-two-dof.png").is_file() and not (out / "runs").exists()
    # the shipped model is trained: its errors over the first 2 s are small at both dt
    assert max(run["e_q"] + run["e_qdot"]) < 0.1
    assert run["dt_check"]["agree_to_two_decimals"]
