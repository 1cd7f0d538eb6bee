"""User-defined systems (``FILE.py[:FACTORY]``): loading, errors, provenance, no silent truths,
never an implicit import, and the worked example through the whole CLI chain."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from llnn_sym import get_system
from llnn_sym.cli import main as llnn
from llnn_sym.errors import UserError
from llnn_sym.linearize import linearize, modes
from llnn_sym.systems.user import is_user_spec

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "user_system"
SYSTEM = EXAMPLE / "cart_pendulum.py"
#: a small network and a short run: the chain is exercised, not the accuracy
TINY = ["--set", "model.encoder_width=8", "--set", "model.decoder_width=8", "--set", "model.potential_depth=1",
        "--set", "model.potential_width=8", "--set", "model.kinetic_width=8", "--set", "train.epochs=2",
        "--set", "train.rollout_seconds=0.5", "--set", "train.rollout_every=1", "--set", "train.checkpoint_every=2"]

GOOD = """
import casadi as ca
from llnn_sym import ConstantDamping, MechanicalSystem

def make(k=1.0):
    return MechanicalSystem(name="spring", m=1, potential=lambda q: 0.5 * k * q[0] ** 2,
                            mass=lambda q: ca.DM.eye(1), damping=ConstantDamping([[0.1]]), params=dict(k=k))

def stiff():
    return make(k=4.0)

def wrong():
    return 42

def raising():
    x = 1
    raise RuntimeError("no such parameter")
"""


def _llnn(args, capsys):
    """(exit code, stdout, stderr) of one CLI command, in this process."""
    code = llnn([str(a) for a in args])
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.fixture()
def spring(tmp_path):
    path = tmp_path / "spring.py"
    path.write_text(GOOD)
    return path


# --------------------------------------------------------------------------- loading
def test_a_user_file_loads_with_its_default_or_named_factory_and_parameters(spring):
    for spec, k in ((str(spring), 1.0), (f"{spring}:stiff", 4.0)):
        system = get_system(spec)
        assert float(system.stiffness_function(np.zeros(1))) == pytest.approx(k)
    assert float(get_system(str(spring), k=9.0).stiffness_function(np.zeros(1))) == pytest.approx(9.0)


def test_only_names_with_py_are_user_files(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "two-dof").write_text("raise SystemExit('imported')")  # a file named like a built-in
    assert not is_user_spec("two-dof") and is_user_spec("a.py") and is_user_spec("a.py:make")
    assert get_system("two-dof").name == "two-dof"
    with pytest.raises(ValueError, match="unknown system 'spring'.*FILE.py"):
        get_system("spring")


@pytest.mark.parametrize("spec, source, message", [
    ("missing.py", None, r"system file .*missing.py does not exist"),
    ("spring.py:build", GOOD, r"has no factory function 'build' \(its functions: make, raising, stiff, wrong\)"),
    ("spring.py:wrong", GOOD, r"spring.py:wrong\(\) returned int, expected a llnn_sym.MechanicalSystem"),
    ("spring.py:raising", GOOD, r"raising\(\) raised RuntimeError: no such parameter \(at .*spring.py, line 17\)"),
    ("spring.py", "x = 1\n\nimport no_such_module_here\n",
     r"importing system file .*spring.py raised ModuleNotFoundError: .*no_such_module_here.* line 3\)"),
    ("spring.py", "def make(:\n", r"spring.py, line 1: syntax error"),
    ("spring.py:1x", GOOD, r"expected FILE.py or FILE.py:FACTORY"),
])
def test_a_bad_user_file_is_one_clear_error(tmp_path, monkeypatch, spec, source, message):
    monkeypatch.chdir(tmp_path)
    if source is not None:
        (tmp_path / "spring.py").write_text(source)
    with pytest.raises(UserError, match=message):
        get_system(spec)


def test_the_example_is_a_cart_pendulum_with_configuration_dependent_mass():
    system = get_system(str(SYSTEM))
    p = system.params
    M = np.array(system.mass_function([0.0, 0.5], [0.0, 0.0]))
    c = p["mp"] * p["l"] * np.cos(0.5)
    assert np.allclose(M, [[p["mc"] + p["mp"], c], [c, p["mp"] * p["l"] ** 2]])
    # the linearization at q = 0 against the analytic generalized eigenproblem
    M0 = np.array([[p["mc"] + p["mp"], p["mp"] * p["l"]], [p["mp"] * p["l"], p["mp"] * p["l"] ** 2]])
    K0 = np.diag([p["k"], p["mp"] * p["g"] * p["l"]])
    wn = np.sqrt(np.sort(np.linalg.eigvals(np.linalg.solve(M0, K0)).real))
    md = modes(linearize(system, np.zeros(4))[0])
    assert np.allclose(md.wn, wn, rtol=1e-10)
    assert np.allclose(md.zeta, p["alpha"] / (2 * wn) + p["beta"] * wn / 2, rtol=1e-10)  # Rayleigh


# --------------------------------------------------------------------------- configs and datasets
def test_a_relative_system_file_in_a_config_is_taken_from_the_configs_folder(tmp_path, monkeypatch):
    from training.config import load_config

    monkeypatch.chdir(tmp_path)
    cfg = load_config(EXAMPLE / "cart_pendulum.toml")
    assert cfg.data.system == f"{SYSTEM}:make"
    (tmp_path / "here.py").write_text(GOOD)
    cfg = load_config(EXAMPLE / "cart_pendulum.toml", ["data.system=here.py:stiff"])
    assert cfg.data.system == f"{tmp_path / 'here.py'}:stiff"  # --set: the working directory


def test_the_fast_example_is_two_dof_fast_with_the_system_changed():
    from training.config import load_config

    fast = load_config(EXAMPLE / "cart_pendulum_fast.toml")
    shipped = load_config(Path(__file__).parents[1] / "training" / "configs" / "two_dof_fast.toml")
    assert fast.data.system == f"{SYSTEM}:make" and shipped.data.system == "two-dof"
    assert (fast.model, fast.train) == (shipped.model, shipped.train)


def test_a_dataset_records_the_user_system_and_the_files_hash(spring):
    import hashlib

    from training.datasets import generate

    ds = generate(f"{spring}:stiff", series=2, duration=0.1, progress=False)
    assert ds.meta["system"] == f"{spring}:stiff" and ds.meta["system_name"] == "spring"
    assert ds.meta["system_sha256"] == hashlib.sha256(spring.read_bytes()).hexdigest()
    assert ds.meta["params"] == {"k": 4.0} and ds.meta["recipe_details"]["forced_dofs"] == [1]


def test_no_silent_system(tmp_path, capsys):
    """No dataset and no data.system is an error; a dataset without meta.system trains into a run
    without a truth, which validate and report ask a system for; a mismatch names both."""
    from training.config import load_config
    from training.datasets import Dataset, generate
    from training.trainer import dataset_for

    cfg_text = (EXAMPLE / "cart_pendulum.toml").read_text().replace('system = "cart_pendulum.py"\n', "")
    config = tmp_path / "no_system.toml"
    config.write_text(cfg_text)
    code, _, err = _llnn(["train", config, "--out", tmp_path / "r0", *TINY], capsys)
    assert code == 2 and "no dataset (--data) and no data.system" in err

    ds = generate("two-dof", series=3, duration=1.0, progress=False)
    bare = tmp_path / "bare.npz"
    Dataset(**ds.arrays(), meta={}).save(bare)
    code, _, err = _llnn(["train", config, "--data", bare, "--out", tmp_path / "run", "--quiet", *TINY], capsys)
    assert code == 0, err
    assert 'system = ""' in (tmp_path / "run" / "config.toml").read_text()
    for command in (["validate", tmp_path / "run", "--force", "sin(t),0"],
                    ["report", tmp_path / "run", "--out", tmp_path / "rep"]):
        code, _, err = _llnn(command, capsys)
        assert code == 2 and "records no true system" in err and "--" in err

    cfg = load_config(EXAMPLE / "cart_pendulum.toml")
    with pytest.raises(UserError, match=r"dataset is of system 'two-dof' .* data.system = '.*cart_pendulum.py:make'"):
        dataset_for(cfg, ds)


# --------------------------------------------------------------------------- safety
def test_a_folder_that_names_a_user_file_never_imports_it(tmp_path, capsys):
    """A run / ROM folder recording a user system: no command imports the file unless told to."""
    marker = tmp_path / "imported"
    evil = tmp_path / "evil.py"
    evil.write_text(f"open({str(marker)!r}, 'w').write('ran')\n" + GOOD)
    data = tmp_path / "d.npz"
    code, _, err = _llnn(["data", f"{evil}", "--out", data, "--series", "3"], capsys)
    assert code == 0 and marker.exists()  # named on the command line: the user's own code runs
    marker.unlink()
    config = tmp_path / "c.toml"
    config.write_text((EXAMPLE / "cart_pendulum.toml").read_text().replace("cart_pendulum.py", "evil.py")
                      .replace("n = 2\nm = 2", "n = 1\nm = 1"))
    from training.config import load_config

    cfg = load_config(config)
    assert not marker.exists()  # reading a config imports nothing
    code, _, err = _llnn(["train", config, "--data", data, "--out", tmp_path / "run", "--quiet", *TINY], capsys)
    assert code == 0, err
    code, _, err = _llnn(["export", tmp_path / "run", "--out", tmp_path / "rom", "--no-c"], capsys)
    assert code == 0, err
    assert json.loads((tmp_path / "rom" / "rom.json").read_text())["system"] == cfg.data.system
    for spec in (tmp_path / "run", tmp_path / "rom"):
        for command, flag in ((["validate", spec, "--force", "sin(t)"], "--system"),
                              (["report", spec, "--out", tmp_path / "rep"], "--truth"),
                              (["mpc", spec, "--scenario", "snap-through"], "--plant")):
            if command[0] == "validate" and spec.name == "rom":
                continue  # validate takes run folders
            code, _, err = _llnn(command, capsys)
            assert code == 2 and f"pass {flag} {cfg.data.system}" in err, err
        for command in (["equilibria", spec, "--starts", "4"], ["simulate", spec, "--case", "paper"]):
            _llnn(command, capsys)
    assert not marker.exists()


# --------------------------------------------------------------------------- the worked example
def test_the_worked_example_through_the_cli(tmp_path, capsys):
    """data -> train -> export -> validate -> simulate --truth -> compare -> report -> mpc, on the
    cart-pendulum file, with a 2-epoch model (the chain, not the accuracy: such a model may blow up
    within 10 s, so it is simulated for 1 s and the report, whose case is 10 s, is of the truth)."""
    example = tmp_path / "user_system"
    shutil.copytree(EXAMPLE, example, ignore=shutil.ignore_patterns("__pycache__"))
    system = example / "cart_pendulum.py"
    data, run, rom = tmp_path / "data.npz", tmp_path / "run", tmp_path / "rom"
    t = np.linspace(0.0, 1.0, 101)
    case = tmp_path / "case.npz"
    np.savez(case, t=t, f=np.stack([np.sin(2 * t), 0.5 * np.sin(3 * t)], axis=1), q0=[0.1, 0.2])
    steps = [
        ["data", system, "--out", data, "--series", "5"],
        ["train", example / "cart_pendulum.toml", "--data", data, "--out", run, "--quiet", *TINY],
        ["export", run, "--out", rom, "--no-c"],
        ["validate", run, "--system", system, "--force", "sin(2*t), 0.5*sin(3*t)", "--t-end", "2", "--json"],
        ["simulate", rom, "--case", case, "--truth", system],
        ["compare", rom, "--truth", system, "--starts", "8"],
        ["report", f"truth:{system}", "--out", tmp_path / "report", "--starts", "8", "--resolution", "9"],
        ["mpc", rom, "--plant", system, "--scenario", "snap-through", "--target", "0,0", "--q0", "0.2,0.4",
         "--steps", "2", "--json"],
        ["mpc", f"truth:{system}", "--plant", system, "--scenario", "snap-through", "--target", "0,0",
         "--q0", "0.2,0.4", "--steps", "2", "--json"],
    ]
    outputs = {}
    for args in steps:
        code, out, err = _llnn(args, capsys)
        assert code == 0, f"{args[0]}: {err}"
        outputs[args[0]] = out
    spec = f"{system}:make"
    assert json.loads(np.load(data)["meta"].item())["system"] == spec
    assert f'system = "{spec}"' in (run / "config.toml").read_text()
    assert len(json.loads(outputs["validate"].splitlines()[-1])["e_q"]) == 2
    assert "cart-pendulum" in outputs["compare"] and (tmp_path / "report" / "report.html").is_file()
    summary = json.loads(outputs["mpc"].splitlines()[-1])
    assert summary["plant"] == "cart-pendulum" and summary["q0"] == [0.2, 0.4]
    code, _, err = _llnn(["mpc", rom, "--scenario", "snap-through", "--plant", "two-dof", "--steps", "1"], capsys)
    assert code == 2 and "--plant two-dof is not the system" in err and spec in err
