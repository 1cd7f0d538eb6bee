"""Batched ROM functions (llnn_sym.batched): B states per call, against the one-state functions."""
import json
import shutil

import casadi as ca
import numpy as np
import pytest

from export.codegen import compile_library, find_compiler
from llnn_sym.architecture import ModelConfig
from llnn_sym.batched import batch_unsupported, batched_functions, batched_linearization, batched_ode, cholesky_solve
from llnn_sym.errors import ModelFolderError, UserError
from llnn_sym.polynomial import array_name
from llnn_sym.rom import read_weights, rom_from_arrays, rom_functions, write_random_run
from llnn_sym.rom_folder import load_compiled

TINY = dict(encoder_width=6, decoder_width=6, potential_depth=2, potential_width=8, kinetic_width=8)
B = 7


def _model(tmp_path, damping="hessian", **extra):
    config = ModelConfig(n=3, m=2, damping=damping, **TINY, **extra)
    run = write_random_run(tmp_path / f"run-{damping}", config, seed=3, q_shift=[0.1, -0.2, 0.0])
    return run, config, read_weights(run)


def _states(seed=0):
    rng = np.random.default_rng(seed)
    return 0.6 * rng.normal(size=(4, B)), rng.normal(size=(3, B))


@pytest.mark.parametrize("damping, degree", [("hessian", 0), ("reference", 0), ("constant", 4)])
@pytest.mark.parametrize("rows", [False, True])
def test_batched_linearization_equals_the_one_state_jacobians(tmp_path, damping, degree, rows):
    """batched_linearization (V's derivatives chained by hand, the networks in either layout):
    per state the one-state ode at u = A v and its Jacobians (``ode.jacobian()``, dxdot/du A),
    and the same ode as batched_ode in the other layout; degree: a polynomial part of V."""
    _, config, arrays = _model(tmp_path, damping, potential_degree=degree)
    A = np.array([[1.0, 0.0], [0.5, -1.0], [0.0, 2.0]])  # u = A v, n_v = 2
    X, U = _states(1)
    V = U[:2]
    f, dx, dv = (np.array(a) for a in batched_linearization(config, arrays, B, A, rows)(X, V))
    assert f.shape == (4, B) and dx.shape == (4, 4 * B) and dv.shape == (4, 2 * B)
    other = np.array(batched_ode(config, arrays, B, rows=not rows)(X, A @ V))
    np.testing.assert_allclose(f, other, rtol=0, atol=1e-12 * np.abs(other).max())
    ode = rom_functions(rom_from_arrays(config, arrays))["ode"]
    for j in range(B):
        u = A @ V[:, j]
        want = np.array(ode(X[:, j], u)).ravel()
        jx, ju = (np.array(a) for a in ode.jacobian()(X[:, j], u, 0))
        np.testing.assert_allclose(f[:, j], want, rtol=0, atol=1e-12 * np.abs(want).max())
        np.testing.assert_allclose(dx[:, 4 * j:4 * j + 4], jx, rtol=0, atol=1e-12 * np.abs(jx).max())
        np.testing.assert_allclose(dv[:, 2 * j:2 * j + 2], ju @ A, rtol=0, atol=1e-12 * np.abs(ju @ A).max())


@pytest.mark.parametrize("damping, chunk, degree", [("hessian", B, 0), ("reference", B, 0), ("hessian", 3, 0),
                                                    ("constant", B, 4), ("hessian", 3, 3)])
def test_batched_functions_match_the_one_state_ones(tmp_path, damping, chunk, degree):
    """chunk 3: columns 0-2, 3-5 and 6 through two chunk functions; degree: a polynomial part of V."""
    _, config, arrays = _model(tmp_path, damping, potential_degree=degree)
    batched, one = batched_functions(config, arrays, B, chunk), rom_functions(rom_from_arrays(config, arrays))
    ode = one["ode"]
    X, U = _states()
    xdot = np.array(batched["ode_batch"](X, U))
    for j in range(B):
        want = np.array(ode(X[:, j], U[:, j])).ravel()
        np.testing.assert_allclose(xdot[:, j], want, rtol=0, atol=1e-12 * np.abs(want).max())

    dx, du = (np.array(a) for a in batched["ode_jacobian_batch"](X, U))
    assert dx.shape == (4, 4 * B) and du.shape == (4, 3 * B)
    h = 1e-6
    for j in (0, B - 1):  # each state's block against central differences of the one-state ode
        fd_x = np.column_stack([(np.array(ode(X[:, j] + h * e, U[:, j])) - np.array(ode(X[:, j] - h * e, U[:, j])))
                                .ravel() / (2 * h) for e in np.eye(4)])
        fd_u = np.column_stack([(np.array(ode(X[:, j], U[:, j] + h * e)) - np.array(ode(X[:, j], U[:, j] - h * e)))
                                .ravel() / (2 * h) for e in np.eye(3)])
        np.testing.assert_allclose(dx[:, 4 * j:4 * j + 4], fd_x, atol=1e-6 * np.abs(fd_x).max())
        np.testing.assert_allclose(du[:, 3 * j:3 * j + 3], fd_u, atol=1e-6 * np.abs(fd_u).max())
        jx, ju = ode.jacobian()(X[:, j], U[:, j], 0)
        np.testing.assert_allclose(dx[:, 4 * j:4 * j + 4], np.array(jx), rtol=0, atol=1e-12 * np.abs(jx).max())
        np.testing.assert_allclose(du[:, 3 * j:3 * j + 3], np.array(ju), rtol=0, atol=1e-12 * np.abs(ju).max())

    dt = 0.03
    got = np.array(batched["rk4_step_batch"](X, U, dt))
    for j in range(B):
        x, u = X[:, j], U[:, j]
        k1 = np.array(ode(x, u)).ravel()
        k2 = np.array(ode(x + dt / 2 * k1, u)).ravel()
        k3 = np.array(ode(x + dt / 2 * k2, u)).ravel()
        k4 = np.array(ode(x + dt * k3, u)).ravel()
        want = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        np.testing.assert_allclose(got[:, j], want, rtol=0, atol=1e-12 * np.abs(want).max())


def test_batched_linearization_and_the_rom_read_the_polynomial_tensors_alike(tmp_path):
    """Saved tensors that are not symmetric: the one-state ROM and the batched linearization's
    closed-form tangents symmetrize them alike (one reader, rom.potential_tensors), so the
    Jacobians agree; a tensor of the wrong shape is named."""
    _, config, arrays = _model(tmp_path, potential_degree=3)
    rng = np.random.default_rng(4)
    arrays = {**arrays, **{array_name(d): rng.normal(size=(2,) * d) for d in (2, 3)}}
    X, U = _states(2)
    _, dx, _ = (np.array(a) for a in batched_linearization(config, arrays, B, np.eye(3), False)(X, U))
    ode = rom_functions(rom_from_arrays(config, arrays))["ode"]
    for j in range(B):
        jx = np.array(ode.jacobian()(X[:, j], U[:, j], 0)[0])
        np.testing.assert_allclose(dx[:, 4 * j:4 * j + 4], jx, rtol=0, atol=1e-12 * np.abs(jx).max())
    with pytest.raises(ModelFolderError, match=r"potential\.polynomial\.3 has shape \(2, 2\), expected \(2, 2, 2\)"):
        batched_ode(config, {**arrays, array_name(3): np.zeros((2, 2))}, B)


def test_cholesky_solve_against_numpy():
    rng = np.random.default_rng(1)
    m, count = 4, 5
    A = rng.normal(size=(count, m, m))
    M = A @ A.transpose(0, 2, 1) + 0.1 * np.eye(m)
    b = rng.normal(size=(m, count))
    rows = ca.MX.sym("M", m * m, count)  # entry (i, j) of every state in row i m + j
    rhs = ca.MX.sym("b", m, count)
    entries = [[rows[i * m + j, :] for j in range(m)] for i in range(m)]
    f = ca.Function("solve", [rows, rhs], [cholesky_solve(entries, rhs)])
    got = np.array(f(M.reshape(count, m * m).T, b))
    want = np.column_stack([np.linalg.solve(M[k], b[:, k]) for k in range(count)])
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("variant", [dict(kinetic="mlp"), dict(damping="quadratic"), dict(manifold="quadratic", decoder_depth=0)])
def test_unsupported_variants_are_named(variant):
    config = ModelConfig(n=3, m=2, **{**TINY, **variant})
    reason = batch_unsupported(config)
    key, value = next(iter(variant.items()))  # the variant's first key is the unsupported one
    assert reason is not None and f"model.{key} = {value!r}" in reason
    with pytest.raises(ValueError, match=f"model.{key}"):
        batched_functions(config, {}, B)
    assert batch_unsupported(ModelConfig(n=3, m=2, **TINY)) is None


@pytest.mark.skipif(find_compiler() is None, reason="no C compiler")
def test_export_writes_and_checks_the_batched_library(tmp_path):
    pytest.importorskip("torch")
    from export.folder import export_rom

    run, config, arrays = _model(tmp_path)
    result = export_rom(run, tmp_path / "rom", derivatives=False, samples=8, batch=B, progress=False)
    meta = json.loads((tmp_path / "rom" / "rom.json").read_text())
    assert meta["batch"]["size"] == B and set(meta["batch"]["functions"]) == {
        "ode_batch", "ode_jacobian_batch", "rk4_step_batch"}
    assert all(v <= 1e-12 for v in meta["batch"]["max_relative_difference_to_one_state_ode"].values())
    assert {"ode_batch.casadi", "c/rom_batch.c", "c/rom_batch.h"} <= set(meta["files"])
    assert result.library_difference["ode_batch"] <= 1e-12
    compiled = load_compiled(tmp_path / "rom", trust=True)
    X, U = _states(2)
    ode = rom_functions(rom_from_arrays(config, arrays))["ode"]
    np.testing.assert_allclose(np.array(compiled["ode_batch"](X, U)), np.array(ode.map(B)(X, U)),
                               rtol=0, atol=1e-12 * float(np.abs(np.array(ode.map(B)(X, U))).max()))
    for name, units in (("rebuilt", ["rom.c", "rom_batch.c"]), ("no-batch", ["rom.c"])):
        # a library rebuilt by the user (in a copy: a loaded library is not rewritten) is compared,
        # its batched functions included, or left out if it lacks them
        rom = shutil.copytree(tmp_path / "rom", tmp_path / name)
        compile_library(find_compiler(), [rom / "c" / u for u in units], rom / "c" / "librom.so", ["-O0"])
        assert ("ode_batch" in load_compiled(rom, trust=True)) == (name == "rebuilt")
    (tmp_path / "rom" / "ode_batch.casadi").write_text("changed")
    with pytest.raises(UserError, match="ode_batch.casadi is corrupted"):
        load_compiled(tmp_path / "rom")


def test_export_skips_unsupported_variants_and_says_why(tmp_path):
    pytest.importorskip("torch")
    from export.folder import export_rom

    run, _, _ = _model(tmp_path, kinetic="mlp")
    result = export_rom(run, tmp_path / "rom", c=False, samples=4, batch=B, progress=False)
    meta = json.loads((tmp_path / "rom" / "rom.json").read_text())
    assert meta["batch"]["size"] is None and "model.kinetic = 'mlp'" in meta["batch"]["reason"]
    assert "model.kinetic" in result.batch_note and not (tmp_path / "rom" / "ode_batch.casadi").exists()


def test_cli_rejects_a_negative_batch(tmp_path, capsys):
    from llnn_sym.cli import main as llnn

    run, _, _ = _model(tmp_path)
    assert llnn(["export", str(run), "--out", str(tmp_path / "rom"), "--batch", "-1"]) == 2
    assert "--batch must be >= 0" in capsys.readouterr().err
