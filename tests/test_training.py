"""Trainer, config and run folder: tiny real runs (two-dof data, small networks, float64)."""
import dataclasses
import json
import warnings

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file

from llnn_sym.architecture import ModelConfig
from llnn_sym.errors import ConfigError
from llnn_sym.systems import chain_matrix
from training import run_folder as rf
from training.config import DataConfig, RunConfig, TrainConfig, load_config, parse_override
from training.datasets import Dataset, generate
from training.loss import physical_force
from training.model import LLNN, _inv_softplus, weight_arrays
from training.rollout import rollout_error
from training.trainer import TrainingDiverged, _Average, cosine_rate, train
from training.validate import Case, relative_errors, simulate_model

TINY_MODEL = dict(n=2, m=2, encoder_width=8, decoder_width=8, potential_depth=1,
                  potential_width=16, kinetic_width=8)


@pytest.fixture(scope="module")
def two_dof_data():
    return generate("two-dof", series=5, seed=3, duration=2.0, progress=False)


def tiny_config(**train) -> RunConfig:
    base = dict(epochs=3, batch_size=128, lr=1e-2, dtype="float64", checkpoint_every=2)
    return RunConfig(ModelConfig(**TINY_MODEL), train=TrainConfig(**{**base, **train}))


def test_tiny_run_writes_the_run_folder_and_the_loss_decreases(tmp_path, two_dof_data):
    result = train(tiny_config(epochs=6), tmp_path, two_dof_data, progress=False)
    val = [row["val_loss"] for row in result.history]
    assert val[-1] < 0.8 * val[0]
    for name in ("config.toml", "model.safetensors", "metrics.json", "history.csv", "resume.pt"):
        assert (tmp_path / name).is_file()
    arrays = load_file(str(tmp_path / "model.safetensors"))
    assert all(a.dtype == np.float64 for a in arrays.values())
    assert arrays["normalization.energy_scale"].shape == ()
    np.testing.assert_allclose(arrays["normalization.q_shift"],
                               result.model.q_shift.numpy(), rtol=0, atol=0)
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["epochs"] == 6 and metrics["best_epoch"] == int(np.argmin(val)) + 1
    cfg = tiny_config(epochs=6)  # no data.system: the run records the dataset's
    assert rf.read_config(tmp_path) == dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, system="two-dof"))
    model, _ = rf.load_model(tmp_path)
    for k, v in arrays.items():
        np.testing.assert_array_equal(v, rf.read_weights(tmp_path)[k])


def _interrupt_at(epoch):
    def callback(e, model):
        if e == epoch:
            raise KeyboardInterrupt
        return False
    return callback


def test_resume_after_interruption_continues_bitwise(tmp_path, two_dof_data):
    straight = train(tiny_config(epochs=4), tmp_path / "a", two_dof_data, progress=False)
    with pytest.raises(KeyboardInterrupt):  # killed in epoch 3, after the checkpoint of epoch 2
        train(tiny_config(epochs=4), tmp_path / "b", two_dof_data, progress=False,
              callback=_interrupt_at(3))
    resumed = train(tiny_config(epochs=4), tmp_path / "b", two_dof_data, progress=False, resume=True)
    assert [r["epoch"] for r in resumed.history] == [1, 2, 3, 4]
    for a, b in zip(straight.history, resumed.history):
        assert {k: v for k, v in a.items() if k != "elapsed_s"} == {
            k: v for k, v in b.items() if k != "elapsed_s"}
    wa, wb = (load_file(str(p / "model.safetensors")) for p in (tmp_path / "a", tmp_path / "b"))
    for k in wa:
        np.testing.assert_array_equal(wa[k], wb[k])


def test_weight_average_is_validated_saved_and_resumed_bitwise(tmp_path, two_dof_data):
    raw = train(tiny_config(epochs=3), tmp_path / "raw", two_dof_data, progress=False)
    # a vanishing decay averages nothing: the raw run, to float32 rounding
    near = train(tiny_config(epochs=3, ema_decay=1e-9), tmp_path / "near", two_dof_data, progress=False)
    for a, b in zip(raw.history, near.history):
        assert b["val_loss"] == pytest.approx(a["val_loss"], rel=1e-4)
    ema_cfg = tiny_config(epochs=4, ema_decay=0.9)
    straight = train(ema_cfg, tmp_path / "a", two_dof_data, progress=False)
    assert [r["val_loss"] for r in straight.history[:3]] != [r["val_loss"] for r in raw.history]
    saved = load_file(str(tmp_path / "a" / "model.safetensors"))  # the average, not the raw weights
    train(tiny_config(epochs=4), tmp_path / "raw4", two_dof_data, progress=False)
    raw_saved = load_file(str(tmp_path / "raw4" / "model.safetensors"))
    assert any(not np.array_equal(saved[k], raw_saved[k]) for k in saved)
    # the update itself: avg <- decay avg + (1 - decay) weights, parameters only
    model = LLNN(ModelConfig(**TINY_MODEL))
    avg = _Average(model, 0.9)
    before = [p.detach().clone() for p in avg.model.parameters()]
    with torch.no_grad():
        for p in model.parameters():
            p.add_(1.0)
    avg.update(model)
    for b0, a1, p in zip(before, avg.model.parameters(), model.parameters()):
        torch.testing.assert_close(a1, 0.9 * b0 + 0.1 * p, rtol=1e-6, atol=1e-6)
    assert all(not p.requires_grad for p in avg.model.parameters())
    with pytest.raises(KeyboardInterrupt):
        train(ema_cfg, tmp_path / "b", two_dof_data, progress=False, callback=_interrupt_at(3))
    resumed = train(ema_cfg, tmp_path / "b", two_dof_data, progress=False, resume=True)
    assert [r["val_loss"] for r in resumed.history] == [r["val_loss"] for r in straight.history]
    wa, wb = (load_file(str(p / "model.safetensors")) for p in (tmp_path / "a", tmp_path / "b"))
    for k in wa:
        np.testing.assert_array_equal(wa[k], wb[k])
    with pytest.raises(ConfigError, match=r"train.ema_decay must be in \[0, 1\)"):
        TrainConfig(ema_decay=1.0)


def test_cosine_schedule_decays_from_lr_to_min_lr_and_resumes_bitwise(tmp_path, two_dof_data):
    cfg = tiny_config(epochs=5, scheduler="cosine", lr=1e-2, damping_lr=4e-2, min_lr=1e-4,
                      early_stopping_patience=0)
    straight = train(cfg, tmp_path / "a", two_dof_data, progress=False)
    k = np.arange(5)  # history's lr: the rate of that epoch; the damping group's is 4x
    expected = 1e-4 + (1e-2 - 1e-4) * 0.5 * (1 + np.cos(np.pi * k / 4))
    np.testing.assert_allclose([row["lr"] for row in straight.history], expected, rtol=1e-12)
    assert cosine_rate(4e-2, 1e-4, 5, 5) == pytest.approx(1e-4)
    assert cosine_rate(4e-2, 1e-4, 3, 5) == pytest.approx(0.5 * (4e-2 + 1e-4))
    with pytest.raises(KeyboardInterrupt):
        train(cfg, tmp_path / "b", two_dof_data, progress=False, callback=_interrupt_at(3))
    resumed = train(cfg, tmp_path / "b", two_dof_data, progress=False, resume=True)
    assert [r["val_loss"] for r in resumed.history] == [r["val_loss"] for r in straight.history]
    with pytest.raises(ConfigError, match="train.scheduler = 'step'"):
        TrainConfig(scheduler="step")


def test_rollout_error_is_algorithm_2_on_the_series_and_selects_the_saved_weights(tmp_path, two_dof_data):
    cfg = tiny_config(epochs=4, rollout_seconds=0.5, rollout_every=2)
    result = train(cfg, tmp_path, two_dof_data, progress=False)
    rolled = {r["epoch"]: r["val_rollout"] for r in result.history if r["val_rollout"] is not None}
    assert list(rolled) == [2, 4]
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["best_epoch"] == min(rolled, key=rolled.get)
    assert metrics["selected_on"] == "val_rollout (0.5 s, active)"
    _, val = two_dof_data.split(cfg.data.validation_fraction, seed=cfg.data.seed)
    model, _ = rf.load_model(tmp_path)
    errors = []  # independently: DOP853 per series, the force as the series' sine
    for s in range(val.series):
        amplitude, omega = val.forcing_amplitude[s], val.forcing_omega[s]
        case = Case(lambda t, a=amplitude, w=omega: a * np.sin(w * t), val.q[s, 0], val.qdot[s, 0],
                    t_end=0.5, dt=float(val.t[0, 1] - val.t[0, 0]))
        q, qd = simulate_model(model, case)
        errors += [relative_errors(val.q[s, :51], q), relative_errors(val.qdot[s, :51], qd)]
    assert rollout_error(model, val, 0.5) == pytest.approx(np.mean(errors), rel=1e-3)
    assert rollout_error(model, val, 0.5) == pytest.approx(metrics["best_val_rollout"], rel=1e-9)


def test_rollout_start_skips_the_early_rollouts_but_not_the_last_epoch(tmp_path, two_dof_data):
    cfg = tiny_config(epochs=7, rollout_seconds=0.5, rollout_every=2, rollout_start=4)
    result = train(cfg, tmp_path, two_dof_data, progress=False)
    assert [r["epoch"] for r in result.history if r["val_rollout"] is not None] == [4, 6, 7]
    assert json.loads((tmp_path / "metrics.json").read_text())["best_epoch"] in (4, 6, 7)
    with pytest.raises(ConfigError, match="train.rollout_start must be an integer >= 0"):
        TrainConfig(rollout_start=-1)


def test_compiled_loss_and_fused_adam_are_reproducible_and_follow_the_eager_run(tmp_path, two_dof_data):
    """train.compile: one graph for the full batches (the last, smaller one runs eagerly), the
    same weights on a second run, and the eager run's losses to float64 rounding."""
    eager = train(tiny_config(epochs=1, fused_adam=True), tmp_path / "eager", two_dof_data, progress=False)
    runs = [train(tiny_config(epochs=1, compile=True, fused_adam=True), tmp_path / str(i), two_dof_data,
                  progress=False) for i in range(2)]
    wa, wb = (load_file(str(tmp_path / str(i) / "model.safetensors")) for i in range(2))
    for k in wa:
        np.testing.assert_array_equal(wa[k], wb[k])
    for a, b in zip(eager.history, runs[0].history):
        assert b["train_loss"] == pytest.approx(a["train_loss"], rel=1e-9)
        assert b["val_loss"] == pytest.approx(a["val_loss"], rel=1e-9)
    plain = train(tiny_config(epochs=1), tmp_path / "plain", two_dof_data, progress=False)
    for a, b in zip(plain.history, eager.history):  # the fused Adam step: the same update
        assert b["val_loss"] == pytest.approx(a["val_loss"], rel=1e-9)


def test_rollout_error_of_a_blown_up_model_is_inf_and_silent(two_dof_data):
    torch.manual_seed(0)  # an initialization whose scaled V explodes with an overflow (checked)
    model = LLNN(ModelConfig(**TINY_MODEL)).to(torch.float64)
    with torch.no_grad():
        model.potential[-1].weight.mul_(-1e6)  # a steep, non-convex V: the response explodes
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy's overflow warnings would be raised here
        assert rollout_error(model, two_dof_data, 2.0) == float("inf")


def test_same_seed_same_result_other_seed_other_result(tmp_path, two_dof_data):
    runs = [train(tiny_config(epochs=1, seed=s), tmp_path / str(i), two_dof_data, progress=False)
            for i, s in enumerate((0, 0, 1))]
    losses = [r.history[0]["train_loss"] for r in runs]
    assert losses[0] == losses[1] != losses[2]


def test_nan_loss_stops_with_a_clear_message_and_keeps_the_last_checkpoint(tmp_path, two_dof_data):
    def poison(epoch, model):
        if epoch == 2:  # right after the checkpoint of epoch 2
            with torch.no_grad():
                model.potential[0].weight.fill_(float("nan"))
        return False

    with pytest.raises(TrainingDiverged, match=r"loss became nan in epoch 3.*epoch 2"):
        train(tiny_config(epochs=4), tmp_path, two_dof_data, progress=False, callback=poison)
    state = rf.read_resume(tmp_path)
    assert state["epoch"] == 2
    assert all(torch.isfinite(v).all() for v in state["model"].values())
    assert all(np.isfinite(a).all() for a in rf.read_weights(tmp_path).values())


def test_alpha_beta_learned_on_a_system_with_known_rayleigh_damping(tmp_path):
    """The truth is an L-LNN 'teacher' with alpha = 0.4, beta = 0.3, so its damping is
    exactly Rayleigh, C = alpha H_T + beta H_V. The student starts from the teacher's
    networks perturbed by 0.5 % noise and alpha = beta = 0.05, and must find both.
    (From scratch, errors of ~1e-3 in the learned M and K leak into alpha and beta
    more than a tight tolerance allows within a test's time.)"""
    teacher_cfg = ModelConfig(**TINY_MODEL)
    torch.manual_seed(5)
    teacher = LLNN(teacher_cfg).double()
    with torch.no_grad():
        teacher.alpha_raw.fill_(_inv_softplus(0.4))
        teacher.beta_raw.fill_(_inv_softplus(0.3))
    rng = np.random.default_rng(0)
    S, N = 6, 500
    q, qd, qdd = (rng.normal(size=(S, N, 2)) for _ in range(3))
    with torch.no_grad():
        _, f = physical_force(teacher, *(torch.as_tensor(x.reshape(-1, 2)) for x in (q, qd, qdd)))
    data = Dataset(t=np.tile(np.arange(N) * 0.01, (S, 1)), q=q, qdot=qd, qddot=qdd,
                   f=f.numpy().reshape(S, N, 2), forcing_amplitude=np.zeros((S, 2)),
                   forcing_omega=np.zeros((S, 2)), meta={"system": "two-dof"})
    start = weight_arrays(teacher)
    for k, v in start.items():
        if ".layers." in k:
            start[k] = v * (1 + 0.005 * rng.normal(size=v.shape))
    start["damping.alpha"] = start["damping.beta"] = np.array(0.05)
    cfg = RunConfig(teacher_cfg, train=TrainConfig(
        epochs=20, batch_size=100, lr=1e-4, damping_lr=5e-2, dtype="float64", checkpoint_every=20,
        normalize=False, lambda_=1e3))  # the teacher's decoder is no inverse of its encoder
    metrics = train(cfg, tmp_path, data, progress=False, initial_weights=start).metrics
    assert metrics["alpha"] == pytest.approx(0.4, abs=0.01)
    assert metrics["beta"] == pytest.approx(0.3, abs=0.01)


# --------------------------------------------------------------------------- errors
def write(tmp_path, text):
    path = tmp_path / "c.toml"
    path.write_text(text)
    return path


def test_bad_config_keys_and_values_name_the_key(tmp_path):
    good = "[model]\nn = 2\nm = 2\n"
    assert load_config(write(tmp_path, good)).train == TrainConfig()
    cases = {
        good + "[train]\nlearning_rate = 1e-3\n": r"\[train\]: unknown key\(s\) learning_rate",
        good + "[train]\nlr = 'fast'\n": r"train.lr = 'fast' must be of type float",
        good + "[train]\nbatch_size = 0\n": r"train.batch_size must be an integer >= 1",
        good + "[train]\ndtype = 'float16'\n": r"train.dtype = 'float16'",
        good + "[train]\ncompile = 1\n": r"train.compile = 1 must be of type bool",
        "[model]\nn = 2\nm = 2\ndamping = 'modal'\n":
            r"model.damping = 'modal'; expected one of hessian, reference",
        good + "[data]\nsmooth = 20\n": r"data.smooth must be 0 \(off\) or an odd number",
        good + "[optim]\nlr = 1\n": r"unknown table\(s\) optim",
        "[model]\nn = 2\nm = 2\nactivation = 'relu'\n": r"relu.*Hessian is zero",
        "[model]\nn = 2\nm = 2\nwidth = 3\n": r"unknown key\(s\) width",
        "[data]\nsystem = 'two-dof'\n": r"missing the \[model\] table",
        "[model\nn = 2": r"not valid TOML",
    }
    for text, pattern in cases.items():
        with pytest.raises(ConfigError, match=pattern):
            load_config(write(tmp_path, text))
    with pytest.raises(ConfigError, match=r"train.lr must be in \(0"):
        load_config(write(tmp_path, good), ["train.lr=-1"])
    with pytest.raises(ConfigError, match="TABLE.KEY=VALUE"):
        load_config(write(tmp_path, good), ["lr=1"])
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.toml")


def test_overrides_and_resolved_config_round_trip(tmp_path):
    path = write(tmp_path, "[model]\nn = 2\nm = 2\n[train]\nlambda = 0.5\n")
    cfg = load_config(path, ["train.lr=3e-3", "data.system=five-dof", "train.normalize=false"])
    assert (cfg.train.lr, cfg.train.lambda_, cfg.data.system, cfg.train.normalize) == (
        0.003, 0.5, "five-dof", False)
    assert parse_override("data.recipe='noisy'") == ("data", "recipe", "noisy")
    assert load_config(write(tmp_path, cfg.to_toml())) == cfg


def test_dataset_model_dimension_mismatch_is_a_clear_error(tmp_path):
    data = generate("five-dof", series=2, duration=0.5, progress=False)
    cfg = dataclasses.replace(tiny_config(), data=DataConfig(system="five-dof"))
    with pytest.raises(ConfigError, match=r"n = 5 DOFs.*model.n = 2"):
        train(cfg, tmp_path, data, progress=False)
    with pytest.raises(ConfigError, match=r"system 'five-dof'.*data.system = 'two-dof'"):
        train(dataclasses.replace(tiny_config(), data=DataConfig(system="two-dof")), tmp_path, data,
              progress=False)


def test_resume_refuses_another_model(tmp_path, two_dof_data):
    train(tiny_config(epochs=2), tmp_path, two_dof_data, progress=False)
    other = dataclasses.replace(tiny_config(epochs=4),
                                model=ModelConfig(**{**TINY_MODEL, "encoder_width": 9}))
    with pytest.raises(ConfigError, match=r"\[model\] table differs"):
        train(other, tmp_path, two_dof_data, progress=False, resume=True)
