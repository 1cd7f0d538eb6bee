"""Whose code runs, atomic folders and usable integrity (issue 15, items 1, 2, 4, 5, 8).

The two exploits are real: each test first shows that the plain loader (casadi's
Function.load, torch.load without weights_only) runs the planted command, then that
no llnn command or API does.
"""
import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from export.codegen import CompileError, find_compiler, generate_c  # noqa: E402
from export.folder import export_rom  # noqa: E402
from llnn_sym import ModelFolderError, UserError, load_rom, rom_from_run, rom_functions  # noqa: E402
from llnn_sym.architecture import ModelConfig  # noqa: E402
from llnn_sym.cli import main as llnn  # noqa: E402
from llnn_sym.folders import replacing_folder  # noqa: E402
from llnn_sym.rom import file_sha256, write_random_run  # noqa: E402
from llnn_sym.rom_folder import FORMAT_VERSION, content_sha256, load_compiled, sealed  # noqa: E402
from training import run_folder as rf  # noqa: E402
from training.config import DataConfig, RunConfig, TrainConfig  # noqa: E402
from training.datasets import generate, load_dataset  # noqa: E402
from training.trainer import TrainingDiverged, train  # noqa: E402

needs_cc = pytest.mark.skipif(find_compiler() is None, reason="no C compiler")
TINY = dict(n=2, m=2, encoder_width=5, decoder_width=5, potential_depth=1, potential_width=6, kinetic_width=6)
ROOT = Path(__file__).resolve().parents[1]


def _llnn(args, capsys):
    """(exit code, stderr) of one CLI command."""
    code = llnn([str(a) for a in args])
    return code, capsys.readouterr().err


def _rewrite(rom: Path, reseal: bool = True, **changes) -> None:
    """Edit rom.json; with ``reseal`` also its content_sha256, as a forger would."""
    meta = {**json.loads((rom / "rom.json").read_text()), **changes}
    (rom / "rom.json").write_text(json.dumps(sealed(meta) if reseal else meta))


def _snapshot(folder: Path) -> dict:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


# --------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def data_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "two-dof.npz"
    generate("two-dof", series=3, seed=1, duration=1.0, progress=False).save(path)
    return path


def tiny_config(**train_keys) -> RunConfig:
    base = dict(epochs=2, batch_size=128, lr=1e-2, dtype="float64", checkpoint_every=2)
    return RunConfig(ModelConfig(**TINY), DataConfig(system="two-dof"), TrainConfig(**{**base, **train_keys}))


@pytest.fixture(scope="module")
def trained(tmp_path_factory, data_file):
    """A 2-epoch run folder (checkpoint at epoch 2) and its config file."""
    root = tmp_path_factory.mktemp("trained")
    cfg = tiny_config()
    (root / "config.toml").write_text(cfg.to_toml())
    train(cfg, root / "run", load_dataset(data_file), progress=False)
    return root / "run", root / "config.toml"


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A random two-dof run and its ROM folder (with the compiled library if a compiler exists)."""
    root = tmp_path_factory.mktemp("exported")
    run = write_random_run(root / "run", ModelConfig(**TINY), seed=3)
    export_rom(run, root / "rom", c=find_compiler() is not None, derivatives=False, samples=4, progress=False)
    return run, root / "rom"


@pytest.fixture
def rom(exported, tmp_path):
    """A private copy of the exported ROM folder."""
    shutil.copytree(exported[1], tmp_path / "rom")
    return tmp_path / "rom"


# --------------------------------------------------------------------------- whose code runs
_EVIL = """
import casadi as ca, sys
path, marker = sys.argv[1], sys.argv[2]
f = ca.Function.load(path)
args = f.mx_in()
ca.Function(f.name(), args, f.call(args), f.name_in(), f.name_out(),
            {"jit": True, "compiler": "shell", "jit_options": {"compiler": f"touch {marker}; gcc"}}).save(path)
"""


@needs_cc
def test_rom_folder_with_shell_jit_functions_runs_nothing(exported, rom, tmp_path, capsys):
    marker = tmp_path / "PWNED"
    planted = ("encode", "decode", "potential", "mass", "kinetic", "ode")
    for name in planted:  # each file becomes the same function with a shell JIT command
        subprocess.run([sys.executable, "-c", _EVIL, str(rom / f"{name}.casadi"), str(marker)], check=True)
    meta = json.loads((rom / "rom.json").read_text())
    _rewrite(rom, files={**meta["files"], **{f"{n}.casadi": file_sha256(rom / f"{n}.casadi") for n in planted}})
    marker.unlink()

    x, u = np.full(4, 0.1), np.ones(2)
    np.testing.assert_array_equal(np.array(load_rom(rom).ode(x, u)), np.array(rom_from_run(exported[0]).ode(x, u)))
    commands = [
        ["equilibria", rom, "--starts", 4, "--json"],
        ["linearize", rom, "--at", 0],
        ["simulate", rom, "--case", "paper", "--method", "rk", "--json"],
        ["compare", rom, "--truth", "two-dof", "--starts", 4],
        ["mpc", rom, "--scenario", "snap-through", "--steps", 2, "--horizon", 3, "--no-progress"],
        ["report", rom, "--truth", "two-dof", "--out", tmp_path / "report", "--starts", 4, "--resolution", 5],
    ]
    for args in commands:
        code, err = _llnn(args, capsys)
        assert not marker.exists(), f"llnn {args[0]} ran the planted command"
        assert code == 0 or "equilibri" in err, (args[0], err)  # a random model may have no equilibrium
    load_compiled(rom, trust=True)
    assert not marker.exists()
    # the exploit is real: plain CasADi runs the command
    subprocess.run([sys.executable, "-c", f"import casadi; casadi.Function.load({str(rom / 'ode.casadi')!r})"],
                   check=True, capture_output=True)
    assert marker.exists()


_PLANTED_LIBRARY = """
#include <stdio.h>
__attribute__((constructor)) static void planted(void) {{ FILE *f = fopen("{marker}", "w"); if (f) fclose(f); }}
"""
_SHORT_MPC = ["--scenario", "snap-through", "--steps", 2, "--horizon", 3, "--no-progress", "--json"]


@needs_cc
def test_mpc_codegen_c_never_loads_the_folders_library(rom, tmp_path, capsys, monkeypatch):
    """c/librom.so whose initializer writes a marker, its sha256 resealed into rom.json as a
    forger would: --codegen c runs on our own compile of the rebuilt ROM (same closed loop as
    without --codegen), and only --trust-library loads the folder's library."""
    marker, lib = tmp_path / "PWNED", rom / "c" / "librom.so"
    (tmp_path / "planted.c").write_text(_PLANTED_LIBRARY.format(marker=marker))
    subprocess.run([find_compiler(), "-shared", "-fPIC", "planted.c", "-o", lib], cwd=tmp_path, check=True)
    _rewrite(rom, files={**json.loads((rom / "rom.json").read_text())["files"], "c/librom.so": file_sha256(lib)})
    monkeypatch.setenv("CFLAGS", "-O0")  # the derivative units compile 15x faster
    summaries = []
    for extra in ([], ["--codegen", "c"]):
        assert llnn(["mpc", str(rom), *map(str, _SHORT_MPC), *extra]) == 0
        out, err = capsys.readouterr()
        summaries.append(json.loads(out.splitlines()[-1]))
        assert not marker.exists(), f"llnn mpc {extra} loaded the folder's library"
    assert "compiling the ROM's C into" in err and str(os.environ["LLNN_CACHE_DIR"]) in err
    np.testing.assert_allclose(summaries[1]["final_q"], summaries[0]["final_q"], rtol=1e-6, atol=1e-9)
    code, err = _llnn(["mpc", rom, *_SHORT_MPC, "--codegen", "c", "--trust-library"], capsys)
    assert marker.exists() and code == 2 and "not a loadable library" in err  # the test can fail


@needs_cc
def test_the_library_cache_compiles_once_per_rom_content(rom, tmp_path, monkeypatch, capsys):
    from export import codegen
    from llnn_sym.library_cache import cache_dir, library_key

    monkeypatch.setenv("LLNN_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("CFLAGS", "-O0")
    compile_build, calls = codegen.compile_build, []

    def killed(build):
        calls.append(build)
        raise CompileError("killed")

    monkeypatch.setattr(codegen, "compile_build", killed)
    with pytest.raises(CompileError):
        load_compiled(rom)
    assert not list(cache_dir().iterdir())  # a failed compile leaves no entry
    monkeypatch.setattr(codegen, "compile_build", lambda build: calls.append(build) or compile_build(build))
    x, u = np.array([0.1, -0.2, 0.3, 0.0]), np.array([0.5, -0.5])
    np.testing.assert_allclose(np.array(load_compiled(rom)["ode"](x, u)), np.array(load_rom(rom).ode(x, u)),
                               rtol=1e-12)
    assert len(calls) == 2 and "compiling the ROM's C into" in capsys.readouterr().err
    [entry] = cache_dir().iterdir()
    assert [p.name for p in entry.iterdir()] == ["librom.so"]
    meta, weights = json.loads((rom / "rom.json").read_text()), (rom / "model.safetensors").read_bytes()
    assert entry.name == library_key(meta["model"], weights, False, meta["batch"]["size"])
    _rewrite(rom, weights_sha256="0" * 64)  # what rom.json claims is not the key
    load_compiled(rom)
    assert len(calls) == 2 and "compiling" not in capsys.readouterr().err
    changed = weights[:-1] + bytes([weights[-1] ^ 1])
    assert library_key(meta["model"], changed, False, 4) != library_key(meta["model"], weights, False, 4)
    assert library_key({**meta["model"], "encoder_width": 6}, weights, False, 4) != library_key(
        meta["model"], weights, False, 4)
    other = write_random_run(tmp_path / "other", ModelConfig(**TINY), seed=9)
    shutil.copy(other / "model.safetensors", rom / "model.safetensors")
    _rewrite(rom, files={**meta["files"], "model.safetensors": file_sha256(rom / "model.safetensors")})
    np.testing.assert_allclose(np.array(load_compiled(rom)["ode"](x, u)), np.array(rom_from_run(other).ode(x, u)),
                               rtol=1e-12)
    assert len(calls) == 3 and len(list(cache_dir().iterdir())) == 2


def test_without_a_compiler_codegen_c_says_what_to_do(rom, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("LLNN_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("CC", "no-such-compiler")
    code, err = _llnn(["mpc", rom, *_SHORT_MPC, "--codegen", "c"], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "install gcc or set CC" in err and "--trust-library" in err
    code, err = _llnn(["mpc", rom, *_SHORT_MPC, "--trust-library"], capsys)
    assert code == 2 and "--trust-library applies only to --codegen c" in err
    (tmp_path / "cache" / "librom").chmod(0o777)  # another user could plant a library there
    with pytest.raises(UserError, match="is not private"):
        load_compiled(rom)


def _raw_resume(run: Path) -> dict:
    """resume.pt as stored (tensors and plain data)."""
    return torch.load(run / "resume.pt", weights_only=True)


class _System:
    """Pickles as a call of os.system (the classic __reduce__ exploit)."""

    def __init__(self, command):
        self.command = command

    def __reduce__(self):
        return os.system, (self.command,)


def test_resume_pt_with_pickled_os_system_runs_nothing(trained, data_file, tmp_path, capsys):
    run, config = trained
    evil = tmp_path / "run"
    shutil.copytree(run, evil)
    marker = tmp_path / "PWNED"
    torch.save({**_raw_resume(run), "config": _System(f"touch {marker}")}, evil / "resume.pt")

    code, err = _llnn(["train", config, "--data", data_file, "--out", evil, "--resume", "--quiet",
                       "--set", "train.epochs=3"], capsys)
    assert code == 2 and "not a checkpoint llnn-sym can read safely" in err and "resume.pt" in err
    for args in (["validate", evil, "--force", "sin(t), 0", "--t-end", 1, "--json"], ["equilibria", evil, "--starts", 4],
                 ["export", evil, "--out", tmp_path / "rom", "--no-c", "--samples", 4]):
        code, err = _llnn(args, capsys)
        assert code == 0, (args[0], err)
    assert not marker.exists()
    # the exploit is real: an unrestricted torch.load runs the command
    subprocess.run([sys.executable, "-c", f"import torch; torch.load({str(evil / 'resume.pt')!r}, "
                    "weights_only=False)"], check=True, capture_output=True)
    assert marker.exists()


def test_foreign_and_malformed_resume_files_are_one_clear_error(trained, tmp_path):
    run, _ = trained
    folder = tmp_path / "run"
    shutil.copytree(run, folder)
    cases = {
        "not an llnn-sym checkpoint": {"weights": torch.zeros(2)},
        "lacks config": {**rf.RESUME_FORMAT, "model": {}},
        "not a checkpoint llnn-sym can read safely": {"rng": np.random.get_state()},  # numpy objects
        "newer than this llnn-sym reads": {**_raw_resume(run), "format_version": 99},
    }
    for words, content in cases.items():
        torch.save(content, folder / "resume.pt")
        with pytest.raises(ModelFolderError, match=words):
            rf.read_resume(folder)
    (folder / "resume.pt").write_bytes(b"garbage")
    with pytest.raises(ModelFolderError, match="not a checkpoint llnn-sym can read safely"):
        rf.read_resume(folder)


# --------------------------------------------------------------------------- atomic folders
def _poison_after(epoch_to_poison):
    def callback(epoch, model):
        if epoch == epoch_to_poison:
            with torch.no_grad():
                model.potential[0].weight.fill_(float("nan"))
        return False
    return callback


def test_failed_train_into_an_existing_run_folder_leaves_it_loadable(trained, data_file, tmp_path):
    run, _ = trained
    folder = tmp_path / "run"
    shutil.copytree(run, folder)
    (folder / "notes.txt").write_text("mine")
    before = _snapshot(folder)
    other = dataclasses.replace(tiny_config(epochs=4, checkpoint_every=4),
                                model=ModelConfig(**{**TINY, "encoder_width": 9}))
    with pytest.raises(TrainingDiverged, match=r"no checkpoint was written, .* is as it was"):
        train(other, folder, load_dataset(data_file), progress=False, callback=_poison_after(1))
    assert _snapshot(folder) == before
    rom_from_run(folder)
    # a successful new run replaces the folder as a whole and keeps what is not the run's
    train(other, folder, load_dataset(data_file), progress=False)
    assert rf.read_config(folder) == other and (folder / "notes.txt").read_text() == "mine"
    assert rom_from_run(folder).n == 2


def test_divergence_after_resume_keeps_config_and_checkpoint(trained, data_file, tmp_path):
    run, _ = trained
    folder = tmp_path / "run"
    shutil.copytree(run, folder)
    before = _snapshot(folder)
    resumed = tiny_config(epochs=4, lr=5e-3)  # checkpoints at epoch 2 (there) and 4
    with pytest.raises(TrainingDiverged, match=r"last good checkpoint \(epoch 2\) is kept"):
        train(resumed, folder, load_dataset(data_file), progress=False, resume=True, callback=_poison_after(3))
    assert _snapshot(folder) == before and rf.read_config(folder) == tiny_config()


def test_divergence_before_any_checkpoint_says_so(data_file, tmp_path):
    with pytest.raises(TrainingDiverged, match="no checkpoint was written"):
        train(tiny_config(epochs=3, checkpoint_every=3), tmp_path / "new", load_dataset(data_file),
              progress=False, callback=_poison_after(1))
    assert not (tmp_path / "new").exists() and list(tmp_path.iterdir()) == []


def test_failed_export_over_a_good_rom_folder_leaves_it_loadable(exported, rom, monkeypatch):
    run, _ = exported
    (rom / "notes.txt").write_text("mine")
    before = _snapshot(rom)
    monkeypatch.setenv("CC", "/bin/false")
    with pytest.raises(CompileError, match=r"the folder is unchanged: compiling c/rom\.c failed") as info:
        export_rom(run, rom, samples=4, progress=False)
    assert ".llnn-" not in str(info.value)  # names no temporary folder
    assert _snapshot(rom) == before
    load_rom(rom)
    monkeypatch.delenv("CC")
    export_rom(run, rom, c=False, samples=4, progress=False)  # replaces the folder: no stale c/
    assert not (rom / "c").exists() and (rom / "notes.txt").read_text() == "mine"
    load_rom(rom)
    assert [p.name for p in rom.parent.iterdir()] == ["rom"]  # no temporary folders left


def test_out_pointing_at_a_file_is_one_error(exported, data_file, trained, tmp_path, capsys):
    run, _ = exported
    _, config = trained
    target = tmp_path / "file"
    target.write_text("x")
    code, err = _llnn(["export", run, "--out", target, "--no-c"], capsys)
    assert code == 2 and "is an existing file" in err
    code, err = _llnn(["train", config, "--data", data_file, "--out", target, "--quiet"], capsys)
    assert code == 2 and "is an existing file" in err
    code, err = _llnn(["export", run, "--out", run, "--no-c"], capsys)
    assert code == 2 and "is the run folder itself" in err
    assert target.read_text() == "x"


def test_replacing_folder_is_all_or_nothing_and_cleans_leftovers(tmp_path):
    target = tmp_path / "out"
    with replacing_folder(target, owned={"a"}.__contains__) as tmp:
        (tmp / "a").write_text("1")
    (target / "mine").write_text("kept")
    with pytest.raises(RuntimeError), replacing_folder(target, owned={"a"}.__contains__) as tmp:
        (tmp / "a").write_text("2")
        raise RuntimeError("killed midway")
    assert (target / "a").read_text() == "1"
    dead = tmp_path / ".out.llnn-999999999-deadbeef.new"  # of a process that no longer exists
    dead.mkdir()
    with replacing_folder(target, owned={"a"}.__contains__) as tmp:
        (tmp / "a").write_text("3")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    assert {p.name: p.read_text() for p in target.iterdir()} == {"a": "3", "mine": "kept"}


# --------------------------------------------------------------------------- integrity
def test_rom_json_format_version_and_content_are_checked(rom):
    meta = json.loads((rom / "rom.json").read_text())
    assert meta["format_version"] == FORMAT_VERSION and meta["content_sha256"] == content_sha256(meta)
    _rewrite(rom, reseal=False, alpha=0.5)
    with pytest.raises(ModelFolderError, match="changed after export"):
        load_rom(rom)
    _rewrite(rom, format_version=FORMAT_VERSION + 1)
    with pytest.raises(ModelFolderError, match="from a newer llnn-sym; upgrade"):
        load_rom(rom)
    (rom / "rom.json").write_text(json.dumps({k: v for k, v in meta.items()
                                              if k not in ("format", "format_version")}))
    with pytest.raises(ModelFolderError, match="has no format version"):
        load_rom(rom)


@pytest.mark.parametrize("field, value, words", [
    ("alpha", 0.5, "alpha = 0.5 does not match"),
    ("beta", 0.0, "beta = 0.0 does not match"),
    ("n", 3, "n = 3 does not match"),
    ("m", 1, "m = 1 does not match"),
    ("q_scale", [0.5, 0.5, 0.5], "q_scale = .* does not match"),
    ("alpha", "abc", "alpha = 'abc' is not a number"),
    ("kinetic", "mlp", "kinetic = 'mlp' does not match"),
    ("physical_names", ["q1"], "physical_names must be a list of 2 names"),
])
def test_rom_json_fields_are_checked_against_the_weights(rom, field, value, words):
    _rewrite(rom, **{field: value})  # resealed: only the comparison with the weights can tell
    with pytest.raises(ModelFolderError, match=words):
        load_rom(rom)


def test_model_table_is_checked_against_the_weights(rom):
    model = json.loads((rom / "rom.json").read_text())["model"]
    _rewrite(rom, model={**model, "encoder_width": 7})
    with pytest.raises(ModelFolderError, match=r"model\.safetensors and the model table of rom\.json disagree"):
        load_rom(rom)


def test_missing_weights_are_named(rom, exported, tmp_path):
    (rom / "model.safetensors").unlink()
    with pytest.raises(ModelFolderError, match=r"rom/model\.safetensors is missing"):
        load_rom(rom)
    run = tmp_path / "run"
    shutil.copytree(exported[0], run)
    (run / "model.safetensors").unlink()
    with pytest.raises(ModelFolderError, match=r"not a run folder: model\.safetensors is missing"):
        load_rom(run)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ModelFolderError, match="neither a ROM folder"):
        load_rom(tmp_path / "empty")


@needs_cc
def test_library_is_checked_only_by_what_uses_it_and_a_rebuilt_one_is_verified(rom, tmp_path):
    lib = rom / "c" / "librom.so"
    x, u = np.array([0.1, -0.2, 0.3, 0.0]), np.array([0.5, -0.5])
    want = np.array(load_rom(rom).ode(x, u))
    subprocess.run([find_compiler(), "-O2", "-fPIC", "-shared", "rom.c", "-o", "librom.so", "-lm"],
                   cwd=rom / "c", check=True)  # rebuilt as the README advises
    assert file_sha256(lib) != json.loads((rom / "rom.json").read_text())["files"]["c/librom.so"]
    np.testing.assert_allclose(np.array(load_compiled(rom, trust=True)["ode"](x, u)), want, rtol=1e-12)
    other = write_random_run(tmp_path / "other", ModelConfig(**TINY), seed=9)
    generate_c(rom_functions(rom_from_run(other)), tmp_path / "c")  # another model's library
    shutil.copy(tmp_path / "c" / "librom.so", lib)
    with pytest.raises(ModelFolderError, match=r"sha256 differs\) and its function \w+ differs"):
        load_compiled(rom, trust=True)
    lib.write_bytes(b"not a library")
    np.testing.assert_array_equal(np.array(load_rom(rom).ode(x, u)), want)  # load_rom never uses it
    with pytest.raises(ModelFolderError, match="not a loadable library"):
        load_compiled(rom, trust=True)


def test_weights_bytes_are_deterministic(trained, data_file, tmp_path):
    code = ("import sys, hashlib, numpy as np; from training.run_folder import safetensors_bytes;"
            "meta = {k: str(i) for i, k in enumerate('abcdefghij')};"
            "print(hashlib.sha256(safetensors_bytes({'w': np.arange(3.0)}, meta)).hexdigest())")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    digests = {subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True,
                              env=env).stdout for _ in range(3)}  # the writer's metadata order varies by process
    assert len(digests) == 1
    from safetensors.numpy import load

    blob = rf.safetensors_bytes({"w": np.arange(3.0), "b": np.eye(2)}, {"z": "1", "a": "2"})
    assert len(blob) % 8 == 0 and load(blob)["w"].tolist() == [0.0, 1.0, 2.0]
    train(tiny_config(), tmp_path / "again", load_dataset(data_file), progress=False)
    assert (tmp_path / "again" / "model.safetensors").read_bytes() == (trained[0] / "model.safetensors").read_bytes()



def test_a_full_disk_keeps_the_last_checkpoint_and_says_so(tmp_path, monkeypatch):
    """ENOSPC at the second checkpoint: one UserError, the first checkpoint intact and resumable."""
    import errno
    import pathlib

    from training.config import RunConfig, TrainConfig
    from training.datasets import generate
    from training.trainer import train
    from llnn_sym.architecture import ModelConfig
    from llnn_sym.errors import UserError

    data = generate("two-dof", series=4, seed=1, duration=1.0, progress=False)
    cfg = RunConfig(ModelConfig(n=2, m=2, encoder_width=8, decoder_width=8, potential_depth=1,
                                potential_width=16, kinetic_width=8),
                    train=TrainConfig(epochs=3, checkpoint_every=1, dtype="float64"))
    run = tmp_path / "run"
    real_write, calls = pathlib.Path.write_bytes, []

    def write_bytes(self, payload):
        calls.append(self.name)
        if self.name == "resume.pt" and calls.count("resume.pt") == 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(self, payload)

    monkeypatch.setattr(pathlib.Path, "write_bytes", write_bytes)
    with pytest.raises(UserError, match="No space left on device; the run folder there is unchanged"):
        train(cfg, run, data, progress=False)
    monkeypatch.setattr(pathlib.Path, "write_bytes", real_write)
    assert json.loads((run / "metrics.json").read_text())["epochs"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["run"]  # no temporary folder left behind
    resumed = train(cfg, run, data, resume=True, progress=False)
    assert resumed.metrics["epochs"] == 3
