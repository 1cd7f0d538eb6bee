"""Every bad input of issue 15 (items 5-7) is one line on stderr and exit code 2.

One table row per case: the ``llnn`` arguments, run in-process on tiny fixtures, and
words the message must contain. RELIABILITY.md lists each case with its outcome before
the fix (tracebacks, hangs, silent NaN or "0 equilibria" with exit 0).
"""
import json
import re
import shutil

import numpy as np
import pytest

torch = pytest.importorskip("torch")
from safetensors.numpy import load_file, save_file  # noqa: E402

from llnn_sym.cli import main as llnn  # noqa: E402
from llnn_sym.rom_folder import content_sha256  # noqa: E402
from training.datasets import generate  # noqa: E402

TINY = """[model]
n = 2
m = 2
encoder_width = 4
decoder_width = 4
potential_depth = 1
potential_width = 4
kinetic_width = 4
[data]
system = "two-dof"
series = 4
[train]
epochs = 2
batch_size = 1024
early_stopping_patience = 0
"""


def _edit_weights(src, dst, edit):
    shutil.copytree(src, dst)
    save_file(edit(load_file(str(src / "model.safetensors"))), str(dst / "model.safetensors"))


def _edit_rom_json(src, dst, **changes):
    """A rom.json edited and sealed again (its content hash recomputed), as a forger would."""
    shutil.copytree(src, dst)
    meta = json.loads((src / "rom.json").read_text())
    meta.update(changes)
    meta.pop("content_sha256")
    (dst / "rom.json").write_text(json.dumps({**meta, "content_sha256": content_sha256(meta)}))


@pytest.fixture(scope="module")
def bad(tmp_path_factory):
    """A folder of tiny fixtures: data, configs, a trained run, its ROM, and broken copies."""
    root = tmp_path_factory.mktemp("bad")
    ds = generate("two-dof", series=4, duration=1.0, progress=False)
    ds.save(root / "data.npz")
    arrays = ds.arrays()
    np.savez(root / "n1.npz", **{k: (v[:, :1] if k in ("t", "q", "qdot", "qddot", "f") else v)
                                 for k, v in arrays.items()})
    np.savez(root / "complex.npz", **{**arrays, "q": arrays["q"] + 0.1j})
    (root / "tiny.toml").write_text(TINY)
    for name, text in (("mgtn", TINY.replace("m = 2", "m = 3")),
                       ("eps", TINY.replace("kinetic_width = 4", 'kinetic_width = 4\nmass_epsilon = "small"')),
                       ("wide", TINY.replace("encoder_width = 4", "encoder_width = 100000000")),
                       ("scalar", "model = 3\n")):
        (root / f"{name}.toml").write_text(text)
    assert llnn(["train", str(root / "tiny.toml"), "--data", str(root / "data.npz"),
                 "--out", str(root / "run"), "--quiet"]) == 0
    run = root / "run"
    assert llnn(["export", str(run), "--out", str(root / "rom"), "--no-c", "--samples", "4"]) == 0
    _edit_weights(run, root / "nanrun", lambda w: {k: v * np.nan if k.startswith("potential") else v
                                                   for k, v in w.items()})
    _edit_weights(run, root / "negbeta", lambda w: {**w, "damping.beta": np.array(-0.5)})
    # anti-damping (alpha = -500, read by the torch-free rebuild of the run): not finite within 0.2 s
    # (at -50 RK4's states grow to ~1e43 by t = 10, where the rank-deficient learned mass stops the growth)
    _edit_weights(run, root / "blowup", lambda w: {**w, "damping.alpha": np.array(-500.0)})
    _edit_rom_json(root / "rom", root / "rom_alpha", alpha="abc")
    _edit_rom_json(root / "rom", root / "rom_n3", n=3)
    _edit_rom_json(root / "rom", root / "rom_qs", q_scale=[1.0, 1.0, 1.0])
    t = np.linspace(0.0, 1.0, 11)
    np.savez(root / "case_nanf.npz", t=t, f=np.full((11, 2), np.nan), q0=np.zeros(2))
    np.savez(root / "case_nanq0.npz", t=t, f=np.zeros((11, 2)), q0=np.array([np.nan, 0.0]))
    np.save(root / "array.npy", np.zeros(3))
    return root


V = ["validate", "{run}", "--case", "custom", "--t-end", "0.1"]
SIM = ["simulate", "truth:two-dof", "--case"]
#: (case, argv with {placeholders} for fixture paths, words the message must contain)
ROWS = [
    ("dataset N = 1", ["train", "{tiny.toml}", "--data", "{n1.npz}", "--out", "{out}", "--quiet",
                       "--set", "train.rollout_seconds=1"], ["n1.npz", "N >= 2"]),
    ("complex dataset", ["train", "{tiny.toml}", "--data", "{complex.npz}", "--out", "{out}", "--quiet"],
     ["array q is complex"]),
    ("m > n", ["train", "{mgtn.toml}", "--data", "{data.npz}", "--out", "{out}", "--quiet"], ["model.m = 3", "n = 2"]),
    ("mass_epsilon string", ["train", "{eps.toml}", "--data", "{data.npz}", "--out", "{out}", "--quiet"],
     ["model.mass_epsilon", "'small'"]),
    ("table as a scalar", ["train", "{scalar.toml}", "--out", "{out}", "--quiet"], ["model = 3", "table"]),
    ("--set into a scalar table", ["train", "{scalar.toml}", "--out", "{out}", "--quiet", "--set", "model.n=2"],
     ["--set", "model = 3"]),
    ("width 1e8", ["train", "{wide.toml}", "--data", "{data.npz}", "--out", "{out}", "--quiet"], ["weights", "at most"]),
    ("mirror without a symmetry", ["train", "{tiny.toml}", "--data", "{data.npz}", "--out", "{out}", "--quiet",
                                   "--set", "train.mirror=true"], ["train.mirror = true", "'two-dof' has none"]),
    ("--noise nan", ["data", "two-dof", "--series", "1", "--noise", "nan", "--out", "{out}.npz"], ["--noise", "nan"]),
    ("truth:duffing-0", ["equilibria", "truth:duffing-0"], ["duffing-0", "1 to"]),
    ("truth:duffing-100000", ["equilibria", "truth:duffing-100000"], ["duffing-100000", "1 to 2000"]),
    ("data duffing-100000", ["data", "duffing-100000", "--out", "{out}.npz"], ["duffing-100000", "1 to 2000"]),
    ("NaN weights: equilibria", ["equilibria", "{nanrun}"], ["not finite", "start points"]),
    ("NaN force: equilibria", ["equilibria", "truth:two-dof", "--force", "nan"], ["--force", "finite"]),
    ("1e300 force: equilibria", ["equilibria", "truth:two-dof", "--force", "1e300"], ["not finite", "too large"]),
    ("NaN region", ["equilibria", "truth:two-dof", "--region", "nan", "1"], ["region", "finite"]),
    ("NaN force: compare", ["compare", "{run}", "--truth", "two-dof", "--force", "nan"], ["--force", "finite"]),
    ("rk of a blown-up ROM", ["simulate", "{blowup}", "--case", "paper", "--method", "rk", "--dt", "0.05"],
     ["not finite", "blows up"]),
    ("cvodes of a blown-up ROM", ["simulate", "{blowup}", "--case", "paper", "--dt", "0.05"], ["cvodes", "failed"]),
    ("NaN model: validate", ["validate", "{nanrun}"], ["non-finite", "potential"]),
    ("negative beta: export", ["export", "{negbeta}", "--out", "{out}", "--no-c"], ["damping.beta", "positive"]),
    ("export --samples -3", ["export", "{run}", "--out", "{out}", "--no-c", "--samples", "-3"], ["--samples"]),
    ("rom.json alpha abc", ["equilibria", "{rom_alpha}"], ["alpha", "'abc'"]),
    ("rom.json n = 3", ["equilibria", "{rom_n3}"], ["rom.json", "n = 3"]),
    ("rom.json 3 q_scale", ["equilibria", "{rom_qs}"], ["q_scale", "does not match"]),
    ("--force 9**9**9", V + ["--force", "9**9**9, t"], ["overflows"]),
    ("--force t(1)", V + ["--force", "t(1), t"], ["only calls"]),
    ("--force sin()", V + ["--force", "sin(), t"], ["sin()", "t = 0"]),
    ("--force 1/0", V + ["--force", "1/0, t"], ["division by zero"]),
    ("--force 1+2j", V + ["--force", "1+2j, t"], ["2j", "real number"]),
    ("--force e**1000000", V + ["--force", "e**1000000, t"], ["overflows"]),
    ("--force string", V + ["--force", "'a'*999999999, t"], ["'a'", "real number"]),
    ("--force log(-1)", V + ["--force", "log(t-1), t"], ["log"]),
    ("--t-end 1e12 --dt 1e-3", ["validate", "{run}", "--force", "0, 0", "--t-end", "1e12", "--dt", "1e-3"],
     ["samples", "at most"]),
    ("validate --q0 nan", V + ["--force", "0, 0", "--q0", "nan,0"], ["--q0", "finite"]),
    ("validate --system foo", V + ["--force", "0, 0", "--system", "foo"], ["--system", "foo"]),
    ("validate --plot into a missing folder", V + ["--force", "0, 0", "--plot", "{missing}/x.png"],
     ["--plot", "does not exist"]),
    ("case file NaN f", SIM + ["{case_nanf.npz}"], ["array f", "finite"]),
    ("case file NaN q0", SIM + ["{case_nanq0.npz}"], ["array q0", "finite"]),
    ("case file .npy", SIM + ["{array.npy}"], ["single array"]),
    ("--dt 0", SIM + ["paper", "--dt", "0"], ["--dt", "0 < dt"]),
    ("--dt -0.01", SIM + ["paper", "--dt", "-0.01"], ["--dt", "-0.01"]),
    ("--dt 1e-9", SIM + ["paper", "--dt", "1e-9"], ["samples", "at most"]),
    ("simulate --plot into a missing folder", SIM + ["paper", "--plot", "{missing}/x.png"], ["does not exist"]),
    ("mpc --plot into a missing folder", ["mpc", "truth:two-dof", "--scenario", "snap-through", "--steps", "1",
                                          "--plot", "{missing}/x.png"], ["does not exist"]),
    ("report --resolution 0", ["report", "{run}", "--out", "{out}", "--resolution", "0"], ["resolution", "got 0"]),
]


@pytest.mark.parametrize("case, argv, words", ROWS, ids=[r[0] for r in ROWS])
def test_bad_input_is_one_line_and_exit_code_2(bad, tmp_path, capsys, case, argv, words):
    paths = {p.name: str(p) for p in bad.iterdir()}
    paths.update(out=str(tmp_path / "out"), missing=str(tmp_path / "missing"))
    args = [re.sub(r"\{([^}]+)\}", lambda mt: paths[mt.group(1)], a) for a in argv]
    capsys.readouterr()
    assert llnn(args) == 2, case
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if "error:" in line]
    assert len(lines) == 1 and "Traceback" not in err, err
    for word in words:
        assert word in lines[0], (word, lines[0])


def test_resume_applies_a_changed_learning_rate_with_the_plateau_scheduler(bad, tmp_path):
    """Issue 15 item 5: --resume --set train.lr=... kept the checkpoint's rate."""
    out, base = str(tmp_path / "run"), ["train", str(bad / "tiny.toml"), "--data", str(bad / "data.npz"), "--quiet"]
    assert llnn(base + ["--out", out, "--set", "train.checkpoint_every=1"]) == 0
    assert llnn(base + ["--out", out, "--resume", "--set", "train.epochs=3", "--set", "train.lr=0.01",
                        "--set", "train.checkpoint_every=1"]) == 0
    rates = np.genfromtxt(tmp_path / "run" / "history.csv", delimiter=",", names=True)["lr"]
    np.testing.assert_allclose(rates, [1e-4, 1e-4, 1e-2])


def test_threads_beyond_the_cores_are_capped(bad, tmp_path):
    import os

    assert llnn(["train", str(bad / "tiny.toml"), "--data", str(bad / "data.npz"), "--quiet",
                 "--out", str(tmp_path / "run"), "--set", "train.threads=1000"]) == 0
    assert torch.get_num_threads() <= len(os.sched_getaffinity(0))
    torch.set_num_threads(1)
