"""`llnn export`: verified ROM folders, their C code and the standalone C example."""
import json
import shutil
import subprocess
import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

torch = pytest.importorskip("torch")
from safetensors.numpy import save_file  # noqa: E402

from export.codegen import find_compiler  # noqa: E402
from export.folder import export_rom  # noqa: E402
from export.verify import VerificationError  # noqa: E402
from llnn_sym import ModelFolderError, load_rom, rom_from_arrays, rom_from_run, rom_functions, simulate  # noqa: E402
from llnn_sym.architecture import ModelConfig  # noqa: E402
from llnn_sym.batched import BATCH_CONTRACT  # noqa: E402
from llnn_sym.cli import main as llnn  # noqa: E402
from llnn_sym.rom import CONTRACT  # noqa: E402
from llnn_sym.rom_folder import sealed  # noqa: E402
from training.model import LLNN, weight_arrays  # noqa: E402

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "c"
TINY = dict(encoder_width=5, decoder_width=5, potential_depth=2, potential_width=6, kinetic_width=6)
needs_cc = pytest.mark.skipif(find_compiler() is None, reason="no C compiler")


def make_run(folder: Path, kinetic: str, n=2, m=2, seed=0, damping="hessian") -> Path:
    """A run folder of a random model: config.toml with a [model] table, model.safetensors."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    cfg = ModelConfig(n=n, m=m, kinetic=kinetic, activation="gelu", damping=damping, **TINY)
    model = LLNN(cfg).double()
    model.set_normalization(rng.normal(size=n) * 0.1, rng.uniform(0.5, 2, size=n), 2.0)
    with torch.no_grad():
        model.alpha_raw.fill_(-1.0)
        model.beta_raw.fill_(-2.0)
    folder.mkdir(parents=True)
    save_file(weight_arrays(model), str(folder / "model.safetensors"))
    table = "".join(f"{k} = {v}\n" for k, v in TINY.items())
    (folder / "config.toml").write_text(
        f'[model]\nn = {n}\nm = {m}\nkinetic = "{kinetic}"\ndamping = "{damping}"\n{table}')
    return folder


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """Exported ROMs: structured (with C), mlp (without C), structured with reference damping."""
    root = tmp_path_factory.mktemp("export")
    out = {}
    for key, kinetic, damping, c in (("structured", "structured", "hessian", find_compiler() is not None),
                                     ("mlp", "mlp", "hessian", False),
                                     ("reference", "structured", "reference", False)):
        run = make_run(root / f"run-{key}", kinetic, damping=damping)
        out[key] = (run, export_rom(run, root / f"rom-{key}", c=c, derivatives=False, samples=16, progress=False))
    return out


def test_folder_holds_the_contract(exported):
    run, result = exported["structured"]
    meta = json.loads((result.rom_dir / "rom.json").read_text())
    assert (meta["n"], meta["m"], meta["kinetic"]) == (2, 2, "structured")
    assert meta["alpha"] == pytest.approx(np.log1p(np.exp(-1.0)))
    assert meta["versions"]["casadi"] == ca.__version__ and len(meta["weights_sha256"]) == 64
    params = load_rom(result.rom_dir).params
    np.testing.assert_array_equal(params["q_scale"], rom_from_run(run).params["q_scale"])
    assert params["kinetic"] == "structured" and params["energy_scale"] == 2.0
    for name, (ins, outs) in CONTRACT.items():
        f = ca.Function.load(str(result.rom_dir / f"{name}.casadi"))  # plain CasADi load
        assert (tuple(f.name_in()), tuple(f.name_out())) == (ins, outs)
    assert max(result.torch_difference.values()) < 1e-12


@pytest.mark.parametrize("kinetic", ["structured", "mlp", "reference"])
def test_load_rom_round_trip_reproduces_every_function(exported, kinetic):
    run, result = exported[kinetic]
    loaded, rebuilt = rom_functions(load_rom(result.rom_dir)), rom_functions(rom_from_run(run))
    rng = np.random.default_rng(2)
    for name, f in rebuilt.items():
        args = [rng.normal(size=f.size_in(i)) * 0.5 for i in range(f.n_in())]
        np.testing.assert_allclose(np.array(loaded[name](*args)), np.array(f(*args)),
                                   rtol=1e-12, atol=1e-14, err_msg=name)


def test_reference_damping_is_carried_by_rom_json(exported, tmp_path):
    run, result = exported["reference"]
    meta = json.loads((result.rom_dir / "rom.json").read_text())
    C0 = np.array(meta["damping_matrix"])
    assert meta["damping"] == "reference" and C0.shape == (2, 2)
    np.testing.assert_allclose(C0, rom_from_run(run).params["damping_matrix"], rtol=1e-15)
    loaded = load_rom(result.rom_dir)
    np.testing.assert_array_equal(loaded.damping.C, C0)
    np.testing.assert_array_equal(loaded.params["damping_matrix"], C0)
    assert "damping_matrix" not in json.loads((exported["mlp"][1].rom_dir / "rom.json").read_text())
    broken = tmp_path / "rom"
    shutil.copytree(result.rom_dir, broken)
    for key, value in (("damping_matrix", [[1.0, 0.0]]), ("damping", "modal")):
        (broken / "rom.json").write_text(json.dumps(sealed({**meta, key: value})))  # edited and resealed
        with pytest.raises(ModelFolderError, match=rf"{key} = .* does not match the model its weights"):
            load_rom(broken)


@needs_cc
def test_compiled_library_was_checked(exported):
    _, result = exported["structured"]
    assert result.c.library.is_file() and result.c.header.is_file()
    assert set(result.library_difference) == set(CONTRACT) | set(BATCH_CONTRACT)  # derivatives=False
    assert max(result.library_difference.values()) < 1e-12
    ode = ca.external("ode", str(result.c.library))
    x, u = np.array([0.1, -0.2, 0.3, 0.0]), np.array([0.5, -0.5])
    f = ca.Function.load(str(result.rom_dir / "ode.casadi"))
    np.testing.assert_allclose(np.array(ode(x, u)), np.array(f(x, u)), rtol=1e-13)


@needs_cc
def test_a_tuned_library_that_fails_its_check_is_rebuilt_from_casadis_own_c(tmp_path, monkeypatch, capsys):
    import export.folder as folder

    real, calls = folder.compare, []

    def first_library_check_fails(functions, reference, samples, rtol, what):
        calls.append(what)
        if what == "compiled C vs CasADi" and calls.count(what) == 1:
            raise VerificationError(f"{what}: function ode differs by 1 (relative), more than {rtol:g}")
        return real(functions, reference, samples, rtol, what)

    monkeypatch.setattr(folder, "compare", first_library_check_fails)
    run = make_run(tmp_path / "run", "structured")
    result = export_rom(run, tmp_path / "rom", derivatives=False, batch=None, samples=8, progress=False)
    assert calls.count("compiled C vs CasADi") == 2  # the plain library was checked for real
    assert "the tuned C failed its check" in capsys.readouterr().err
    meta = json.loads((result.rom_dir / "rom.json").read_text())
    assert "CasADi's own C" in meta["c"]["message"] and sorted(p.name for p in (tmp_path / "rom" / "c").iterdir()) == \
        ["librom.so", "rom.c", "rom.h"]
    assert "llnn_mtimes" not in (tmp_path / "rom" / "c" / "rom.c").read_text()  # untuned
    load_rom(result.rom_dir)  # every listed file is in place with its hash
    ode, f = ca.external("ode", str(result.c.library)), ca.Function.load(str(result.rom_dir / "ode.casadi"))
    x, u = np.array([0.1, -0.2, 0.3, 0.0]), np.array([0.5, -0.5])
    np.testing.assert_allclose(np.array(ode(x, u)), np.array(f(x, u)), rtol=1e-13)


def test_missing_and_corrupted_files_are_named(exported, tmp_path):
    _, result = exported["mlp"]
    rom = tmp_path / "rom"
    shutil.copytree(result.rom_dir, rom)
    (rom / "stiffness.casadi").unlink()
    with pytest.raises(ModelFolderError, match=r"stiffness\.casadi is missing"):
        load_rom(rom)
    shutil.copy(result.rom_dir / "stiffness.casadi", rom)
    data = bytearray((rom / "potential.casadi").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (rom / "potential.casadi").write_bytes(bytes(data))
    with pytest.raises(ModelFolderError, match=r"potential\.casadi is corrupted"):
        load_rom(rom)
    (rom / "rom.json").write_text("{not json")
    with pytest.raises(ModelFolderError, match=r"rom\.json is corrupted"):
        load_rom(rom)


def test_a_file_removed_from_the_list_is_an_error(exported, tmp_path):
    _, result = exported["mlp"]
    rom = tmp_path / "rom"
    shutil.copytree(result.rom_dir, rom)
    meta = json.loads((rom / "rom.json").read_text())
    for name in ("decode.casadi", "model.safetensors"):
        files = {k: v for k, v in meta["files"].items() if k != name}
        (rom / "rom.json").write_text(json.dumps(sealed({**meta, "files": files})))
        with pytest.raises(ModelFolderError, match=rf"does not list {name} in its files"):
            load_rom(rom)


def test_verification_refuses_to_write(tmp_path):
    run = make_run(tmp_path / "run", "structured")
    with pytest.raises(VerificationError, match=r"function \w+ differs by .* more than 1e-30"):
        export_rom(run, tmp_path / "rom", c=False, samples=4, torch_rtol=1e-30, progress=False)
    assert not (tmp_path / "rom").exists()


def test_cli_no_c_and_missing_compiler(tmp_path, monkeypatch, capsys):
    run = make_run(tmp_path / "run", "mlp", n=3, m=2)
    assert llnn(["export", str(run), "--out", str(tmp_path / "a"), "--no-c", "--samples", "4"]) == 0
    assert not (tmp_path / "a" / "c").exists() and (tmp_path / "a" / "ode.casadi").is_file()
    monkeypatch.setenv("CC", "no-such-compiler-anywhere")
    assert llnn(["export", str(run), "--out", str(tmp_path / "b"), "--samples", "4"]) == 0
    assert "no C compiler found" in capsys.readouterr().out
    assert (tmp_path / "b" / "c" / "rom.c").is_file() and not (tmp_path / "b" / "c" / "librom.so").exists()
    assert llnn(["export", str(tmp_path / "nowhere"), "--out", str(tmp_path / "c")]) == 2


@needs_cc
def test_c_example_matches_python_simulation(exported, tmp_path):
    _, result = exported["structured"]
    shutil.copy(EXAMPLE / "simulate_rom.c", tmp_path)
    shutil.copy(EXAMPLE / "Makefile", tmp_path)
    subprocess.run(["make", "-s", f"ROM_DIR={result.rom_dir}", "CFLAGS=-O1"], cwd=tmp_path, check=True)
    dt, steps, omega, y0, F = 0.01, 200, 1.3, [0.2, -0.1, 0.0, 0.3], [0.8, -0.4]
    cmd = [str(tmp_path / "simulate_rom"), str(dt), str(steps), str(omega), *map(str, y0 + F)]
    table = np.loadtxt(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.splitlines())
    t = np.arange(steps + 1) * dt
    np.testing.assert_allclose(table[:, 0], t, atol=1e-12)
    system = load_rom(result.rom_dir)
    traj = simulate(system, t=t, u=lambda s: np.array(F) * np.sin(omega * s), y0=(y0[:2], y0[2:]),
                    rtol=1e-11, atol=1e-12)
    assert np.ptp(traj.y[:, 0]) > 1e-3  # the force moves the model
    np.testing.assert_allclose(table[:, 1:], traj.y, atol=1e-7)


def test_load_rom_needs_no_torch(exported):
    _, result = exported["mlp"]
    code = (
        "import sys, numpy as np, llnn_sym\n"
        f"s = llnn_sym.load_rom({str(result.rom_dir)!r})\n"
        "print(float(np.array(s.ode(np.ones(4) * 0.1, np.ones(2))).sum()))\n"
        "assert 'torch' not in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)


def test_cli_verifies_on_dataset_rows(tmp_path, capsys):
    from training.datasets import Dataset

    run = make_run(tmp_path / "run", "structured")
    rng = np.random.default_rng(7)
    signals = {k: rng.normal(size=(2, 6, 2)) * 0.3 for k in ("q", "qdot", "qddot", "f")}
    t = np.tile(np.arange(6) * 0.01, (2, 1))
    Dataset(t=t, forcing_amplitude=np.zeros((2, 2)), forcing_omega=np.zeros((2, 2)), **signals).save(
        tmp_path / "data.npz")
    args = ["export", str(run), "--out", str(tmp_path / "rom"), "--no-c", "--data", str(tmp_path / "data.npz")]
    assert llnn(args) == 0
    meta = json.loads((tmp_path / "rom" / "rom.json").read_text())
    assert meta["verification"]["samples"] == "dataset rows"
    capsys.readouterr()
    args[-1] = str(tmp_path / "missing.npz")
    assert llnn(args) == 2 and "missing.npz" in capsys.readouterr().err


@needs_cc
def test_compile_errors_are_reported(tmp_path, monkeypatch):
    from export.codegen import CompileError, generate_c

    x = ca.MX.sym("x", 2)
    f = {"twice": ca.Function("twice", [x], [2 * x])}
    monkeypatch.setenv("CFLAGS", "--no-such-flag")
    with pytest.raises(CompileError, match="--no-such-flag"):
        generate_c(f, tmp_path / "c", name="twice")
    monkeypatch.delenv("CFLAGS")
    build = generate_c(f, tmp_path / "c", name="twice")
    assert float(ca.external("twice", str(build.library))(1.5)[0]) == 3.0


@needs_cc
@pytest.mark.parametrize("activation", ["gelu", "elu", "softplus", "tanh"])
def test_vector_math_library_equals_scalar_math(tmp_path, activation):
    """The SIMD variants of erf, exp, ... (glibc's libmvec) give the scalar library's ode to
    round-off, over states that saturate the activations; and they are really called."""
    from export.codegen import DEFAULT_CFLAGS, compile_library, generate_c, vector_math_flags

    vector = vector_math_flags()
    if not vector:
        pytest.skip("no vector math library for this compiler")
    torch.manual_seed(0)
    cfg = ModelConfig(n=2, m=2, activation=activation, **TINY)
    ode = rom_functions(rom_from_arrays(cfg, weight_arrays(LLNN(cfg).double())))["ode"]
    build = generate_c({"ode": ode}, tmp_path, name="rom", compile=False)
    for name, flags in (("scalar", DEFAULT_CFLAGS), ("vector", f"{DEFAULT_CFLAGS} {vector}")):
        compile_library(find_compiler(), [build.source], tmp_path / f"lib{name}.so", [flags])
    rng = np.random.default_rng(1)
    x, u = rng.normal(scale=30, size=(4, 300)), rng.normal(size=(2, 300))
    scalar, vectorized = (np.array(ca.external("ode", str(tmp_path / f"lib{k}.so")).map(300)(x, u))
                          for k in ("scalar", "vector"))
    assert np.all(np.isfinite(scalar))
    np.testing.assert_allclose(vectorized, scalar, rtol=1e-10, atol=1e-13 * np.abs(scalar).max())  # 4 ulp, amplified
    if shutil.which("nm"):
        symbols = subprocess.run(["nm", "-D", str(tmp_path / "libvector.so")], capture_output=True, text=True).stdout
        assert "_ZGV" in symbols


@needs_cc
def test_tuned_dense_product_kernel_equals_numpy(tmp_path):
    """Every branch of the replaced casadi_mtimes_dense (row vector, panels of 64 and 16 rows,
    32 x 6 blocks with the columns and rows left over, leftover rows, few-row dot products)
    against numpy, writing the product (into zeros: ``llnn_mtimes`` with set = 1) and adding
    it to a matrix."""
    from export.codegen import generate_c

    rng = np.random.default_rng(0)
    shapes = [(1, 2), (1, 3), (1, 7), (1, 20), (2, 40), (3, 9), (16, 5), (33, 20), (70, 64), (128, 128), (150, 30), (5, 300)]
    functions, cases = {}, []
    for i, (rows, inner) in enumerate(shapes):
        for cols in (1, 2, 3, 5, 6, 13):
            W, x, z = rng.normal(size=(rows, inner)), ca.MX.sym("x", inner, cols), ca.MX.sym("z", rows, cols)
            name = f"p{i}_{cols}"
            functions[name] = ca.Function(name, [x, z], [ca.mtimes(ca.MX(ca.DM(W)), x),
                                                         ca.mac(ca.MX(ca.DM(W)), x, z)])
            cases.append((name, W, rng.normal(size=(inner, cols)), rng.normal(size=(rows, cols))))
    build = generate_c(functions, tmp_path, name="products")
    assert "llnn_mtimes(" in build.source.read_text()
    for name, W, x, z in cases:
        product, added = (np.array(r) for r in ca.external(name, str(build.library))(x, z))
        np.testing.assert_allclose(product, W @ x, rtol=1e-12, atol=1e-12, err_msg=name)
        np.testing.assert_allclose(added, W @ x + z, rtol=1e-12, atol=1e-12, err_msg=name)
