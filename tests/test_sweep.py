"""llnn sweep: the grid, run folder names, local processes and Ray giving the same runs, resumption."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from llnn_sym import cli
from llnn_sym.errors import ConfigError, UserError
from training import run_folder as rf
from training.config import load_config
from training.sweep import (SweepRun, best_run, format_table, parse_grid, plan, run_name, run_sweep,
                            write_results)

pytest.importorskip("torch")

TINY = """
[model]
n = 2
m = 2
encoder_width = 8
decoder_width = 8
potential_depth = 1
potential_width = 16
kinetic_width = 8

[data]
system = "two-dof"

[train]
epochs = 3
batch_size = 128
lr = 1e-2
dtype = "float64"
checkpoint_every = 2
rollout_seconds = 0.5
rollout_every = 1
"""
#: what may differ between two runs of one config (timing, where and how it ran)
VOLATILE = ("train_seconds", "run_dir", "status")


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """A tiny config and a small two-dof dataset file (5 series of 2 s)."""
    from training.datasets import generate

    root = tmp_path_factory.mktemp("sweep")
    config = root / "tiny.toml"
    config.write_text(TINY)
    data = root / "two-dof.npz"
    generate("two-dof", series=5, seed=3, duration=2.0, progress=False).save(data)
    return config, data


def _stable(rows):
    return [{k: v for k, v in row.items() if k not in VOLATILE} for row in rows]


def _weights(run: SweepRun) -> bytes:
    return (Path(run.run_dir) / rf.WEIGHTS).read_bytes()


def test_grid_values_are_typed_as_set_overrides():
    grid = parse_grid(["train.seed=0,1,2", "train.lambda=0.05, 1e-1", "train.normalize=true,false",
                       "data.system=two-dof,five-dof", 'data.recipe="a,b","c"'])
    assert grid == {"train.seed": [0, 1, 2], "train.lambda": [0.05, 0.1], "train.normalize": [True, False],
                    "data.system": ["two-dof", "five-dof"], "data.recipe": ["a,b", "c"]}
    assert all(type(v) is int for v in grid["train.seed"])


@pytest.mark.parametrize("item, message", [
    ("train.seed", "expected TABLE.KEY=V1,V2"),
    ("seed=0,1", "expected TABLE.KEY=V1,V2"),
    ("train.seed=0,,1", "comma-separated values"),
    ("train.seed=1,1", "repeated"),
])
def test_malformed_grid_options_are_config_errors(item, message):
    with pytest.raises(ConfigError, match=message):
        parse_grid([item])


def test_a_grid_key_given_twice_is_a_config_error():
    with pytest.raises(ConfigError, match="given twice"):
        parse_grid(["train.seed=0", "train.seed=1"])


def test_run_names_are_the_grid_points_and_safe_for_file_systems():
    assert run_name({"train.seed": 0, "train.lambda": 0.05}) == "seed=0,lambda=0.05"
    assert run_name({"data.seed": 1, "train.seed": 0}) == "data.seed=1,train.seed=0"  # same short name
    assert run_name({"train.normalize": False, "data.system": "../x y"}) == "normalize=false,system=.._x_y"
    assert run_name({}) == "base"


def test_bad_keys_and_values_are_one_line_errors_before_anything_starts(setup, tmp_path, capsys):
    config, _ = setup
    out = tmp_path / "out"
    for grid, key in ((["train.lamda=0.1,0.2"], "lamda"), (["train.seed=0,0.5"], "train.seed"),
                      (["train.lambda=-1,1"], "train.lambda")):
        assert cli.main(["sweep", str(config), *[f"--grid={g}" for g in grid], "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and key in err and err.startswith("llnn sweep: error:")
    assert cli.main(["sweep", str(config), "--grid", "train.seed=0,1", "--out", str(out), "--workers", "0"]) == 2
    assert "--workers must be at least 1" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="both in --set and in --grid"):
        plan(config, ["train.seed=0,1"], out, overrides=["train.seed=3"])
    assert not out.exists()


def test_local_processes_and_ray_give_the_same_runs_bit_for_bit(setup, tmp_path):
    ray = pytest.importorskip("ray")
    config, data = setup
    grid = ["train.seed=0,1"]
    local = plan(config, grid, tmp_path / "local", data=data)
    assert [r.name for r in local] == ["seed=0", "seed=1"]
    local_rows = run_sweep(local, workers=2, log=lambda line: None)  # two spawned processes
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        remote = plan(config, grid, tmp_path / "ray", data=data)
        ray_rows = run_sweep(remote, ray="auto", log=lambda line: None)  # the instance started above
    finally:
        ray.shutdown()
    assert _stable(local_rows) == _stable(ray_rows)
    assert [_weights(r) for r in local] == [_weights(r) for r in remote]
    # the seeds differ, and each row is what its run folder says
    assert local_rows[0]["score"] != local_rows[1]["score"]
    for run, row in zip(local, local_rows):
        metrics = json.loads((Path(run.run_dir) / rf.METRICS).read_text())
        assert row["score"] == metrics["best_val_rollout"] and row["epochs"] == 3 == metrics["epochs"]
        assert rf.read_config(run.run_dir) == load_config(config, ["train.seed=%d" % row["train.seed"]])


def test_one_process_resumes_partial_runs_and_reuses_finished_ones(setup, tmp_path):
    config, data = setup
    runs = plan(config, ["train.lambda=0.5,1"], tmp_path, data=data)
    first = run_sweep(runs, workers=1, log=lambda line: None)
    assert [r["status"] for r in first] == ["trained", "trained"]
    metrics = Path(runs[1].run_dir) / rf.METRICS
    metrics.write_text(json.dumps({**json.loads(metrics.read_text()), "stop_reason": None}))  # interrupted
    lines = []
    again = run_sweep(runs, workers=1, log=lines.append)
    assert [r["status"] for r in again] == ["reused", "resumed"]
    assert _stable(again) == _stable(first)
    assert lines[1].startswith("[2/2] lambda=1: resumed, score ")
    # the table and the files: the lowest rollout score is the best run
    best, on = best_run(runs, again)
    assert best == min(again, key=lambda r: r["score"])["run"] and on.startswith("val_rollout")
    table = format_table(again, ["train.lambda"], best)
    assert f"* {best}" in table and "resumed" in table
    csv_path, json_path = write_results(tmp_path, again, ["train.lambda"], best, on)
    with open(csv_path) as fh:
        read = list(csv.DictReader(fh))
    assert [r["run"] for r in read] == ["lambda=0.5", "lambda=1"]
    assert float(read[0]["score"]) == again[0]["score"]
    assert json.loads(json_path.read_text())["best"] == best
    # a finished folder of another config is refused before any run starts
    changed = Path(runs[0].run_dir) / rf.CONFIG
    changed.write_text(changed.read_text().replace("epochs = 3", "epochs = 4"))
    with pytest.raises(UserError, match="holds a finished run of another config"):
        run_sweep(runs, workers=1, log=lambda line: None)


def test_validation_losses_of_different_lambdas_name_no_best_run(setup, tmp_path):
    config, _ = setup
    def rows(runs, scores):
        return [dict(run=r.name, status="trained", score=s, selected_on="val_loss") for r, s in zip(runs, scores)]

    lambdas = plan(config, ["train.lambda=0.5,1"], tmp_path, overrides=["train.rollout_seconds=0"])
    best, why = best_run(lambdas, rows(lambdas, (2.0, 1.0)))
    assert best is None and "not comparable" in why
    seeds = plan(config, ["train.seed=0,1"], tmp_path, overrides=["train.rollout_seconds=0"])
    assert best_run(seeds, rows(seeds, (2.0, 1.0))) == ("seed=1", "val_loss")
    failed = rows(seeds, (2.0, None))
    failed[0]["status"] = "failed"
    assert best_run(seeds, failed) == (None, "no run has a finite validation score")


def test_without_ray_installed_ray_jobs_run_locally_with_a_warning(monkeypatch, capsys):
    import sys

    from training.executor import map_jobs

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    assert map_jobs(abs, [-1, 2, -3], workers=1, ray="auto") == [1, 2, 3]
    assert "--ray needs Ray" in capsys.readouterr().err
