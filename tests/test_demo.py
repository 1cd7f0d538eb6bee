"""``llnn demo``: the short training run and the whole pipeline on a tiny model, through the CLI."""
import json
import tomllib

import numpy as np
import pytest

pytest.importorskip("torch")

from llnn_sym.cli import main  # noqa: E402
from llnn_sym.demo import SHORT_RUN_OVERRIDES, format_summary, train_short_run  # noqa: E402
from llnn_sym.report import Step, validate_paper_case  # noqa: E402
from llnn_sym.specs import load_model  # noqa: E402

TINY = ["model.encoder_width=8", "model.decoder_width=8", "model.potential_depth=1",
        "model.potential_width=8", "model.kinetic_width=8", "data.series=4", "train.epochs=30",
        "train.lr=1e-2"]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return train_short_run(tmp_path_factory.mktemp("tiny") / "run", 20, TINY, progress=False)


def test_short_run_is_the_shipped_config_with_a_budget_and_the_overrides(tmp_path):
    path = train_short_run(tmp_path / "r", 0.5, ["data.series=3", "model.potential_width=8",
                                                 "model.kinetic_width=8"], progress=False)
    cfg = tomllib.loads((path / "config.toml").read_text())
    assert cfg["train"]["time_budget_s"] == 0.5
    assert cfg["train"]["lr"] == 1e-3 and "train.lr=1e-3" in SHORT_RUN_OVERRIDES  # not the config's 1e-4
    assert cfg["train"]["early_stopping_patience"] == 0
    assert cfg["model"]["potential_depth"] == 3 and cfg["model"]["encoder_width"] == 64  # the shipped sizes
    metrics = json.loads((path / "metrics.json").read_text())
    assert metrics["stop_reason"] == "time budget" and metrics["train_seconds"] >= 0.5


def test_demo_pipeline_through_the_cli(run, tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--model", str(run), "--mpc-steps", "2", "--starts", "8",
                 "--resolution", "21"]) == 0
    text = capsys.readouterr().out
    for k in range(1, 7):
        assert f"[{k}/6]" in text
    assert text.rstrip().endswith(f"Report: {(out / 'report.html').resolve()}")
    summary = json.loads((out / "summary.json").read_text())
    # validation: the same numbers as the report's library function
    v = validate_paper_case(load_model(run), load_model("truth:two-dof"))
    np.testing.assert_allclose(summary["validation"]["e_q"], v.e_q, rtol=1e-12)
    assert summary["validation"]["paper_e_q"] == [0.012, 0.016]
    # export: a verified ROM folder whose functions are those of the run
    assert summary["export"]["torch_max_relative_difference"] < 1e-9
    assert summary["export"]["library_max_relative_difference"] < 1e-12
    exported, rebuilt = load_model(out / "rom"), load_model(run)
    x, u = np.array([0.1, -0.2, 0.3, 0.05]), np.array([0.4, -0.7])
    np.testing.assert_allclose(np.array(exported.ode(x, u)), np.array(rebuilt.ode(x, u)), rtol=1e-13)
    # MPC: it ran on the true plant, or the demo says why not
    mpc = summary["mpc"]
    assert ("skipped" in mpc and mpc["skipped"]) or (mpc["steps"] == 2 and mpc["plant"] == "two-dof")
    assert [s["name"] for s in summary["steps"]][0] == "model" and len(summary["steps"]) == 6
    page = (out / "report.html").read_text()
    assert "How this report was made" in page and "export to CasADi and compiled C" in page
    assert ("SKIPPED" in text) == ("skipped" in mpc)


def test_summary_table_marks_skipped_steps_and_totals():
    table = format_summary([Step("model", 1.24, "pretrained:two-dof"), Step("mpc", 0.5, "no scenario", ok=False)])
    lines = table.splitlines()
    assert lines[2].split() == ["model", "1.2", "pretrained:two-dof"]
    assert lines[3].split() == ["mpc", "0.5", "SKIPPED:", "no", "scenario"]
    assert lines[-1].split() == ["total", "1.7"]
