"""The exported C library carries derivative functions: ``casadi.external`` of it is differentiable.

One export with derivatives per module, compiled at -O0 (its compile is the slow
part); the rebuilt libraries below compile ``rom.c`` alone, also at -O0.
"""
import dataclasses
import json
import shutil

import casadi as ca
import numpy as np
import pytest

from export.codegen import compile_library, find_compiler
from export.folder import export_rom
from llnn_sym.architecture import ModelConfig
from llnn_sym.errors import ModelFolderError
from llnn_sym import rom as rom_module
from llnn_sym.rom import CONTRACT, DERIVATIVES, library_derivatives, rom_from_run, rom_functions, write_random_run
from llnn_sym.rom_folder import compiled_system, load_compiled, load_rom_folder, sample_arguments

pytestmark = pytest.mark.skipif(find_compiler() is None, reason="no C compiler")
TINY = dict(encoder_width=5, decoder_width=5, potential_depth=2, potential_width=6, kinetic_width=6)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("differentiable")
    run = write_random_run(root / "run", ModelConfig(n=3, m=2, **TINY), seed=4)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("CFLAGS", "-O0")  # what is tested is the derivatives, not their speed: gcc 15x faster
        result = export_rom(run, root / "rom", samples=8, progress=False)
    return run, result


def _points(system, count=3):
    return {name: [a[:, :count] for a in args] for name, args in sample_arguments(system, count, seed=7).items()}


def test_jacobians_and_hessians_of_the_external_functions_agree_with_casadi(exported):
    """jacobian of every differentiated function, and hessian of a random combination of the
    outputs of those with second order, through the library vs CasADi's own, to 1e-12."""
    run, result = exported
    system = rom_from_run(run)
    reference, compiled = rom_functions(system), load_compiled(result.rom_dir, trust=True)
    points, rng = _points(system), np.random.default_rng(0)
    for name, order in DERIVATIVES.items():
        ins = [ca.MX.sym(i, reference[name].size_in(k)) for k, i in enumerate(CONTRACT[name][0])]
        z, w = ca.vertcat(*ins), ca.DM(rng.normal(size=reference[name].size_out(0)))

        def derivatives(f):
            out = [ca.jacobian(f(*ins), z)] + ([ca.hessian(ca.dot(w, f(*ins)), z)[0]] if order == 2 else [])
            return ca.Function("d", ins, out)

        got, want = derivatives(compiled[name]), derivatives(reference[name])
        for k in range(points[name][0].shape[1]):
            args = [a[:, k] for a in points[name]]
            for g, r in zip(got.call(args), want.call(args)):
                g, r = np.array(g), np.array(r)
                assert np.max(np.abs(g - r)) <= 1e-12 * np.max(np.abs(r)), name
    # Function.jacobian() of the external is the library's own jac_ode
    assert compiled["ode"].jacobian().name() == "jac_ode" and compiled["ode"].jacobian().is_a("External")


def test_the_folder_records_and_export_verified_the_derivatives(exported):
    _, result = exported
    meta = json.loads((result.rom_dir / "rom.json").read_text())
    assert meta["c"]["derivatives"] == library_derivatives(3) == {f: ["jac", "fwd1", "adj1", "fwd1_adj1"][:3 + (o == 2)]
                                                                 for f, o in DERIVATIVES.items()}
    assert [f"c/{s}" in meta["files"] for s in meta["c"]["derivative_sources"]] == [True] * len(DERIVATIVES)
    checked = meta["verification"]["library_max_relative_difference"]
    names = {f"{p}_{f}" for f in DERIVATIVES for p in ("jac", "fwd1", "adj1")}
    names |= {f"fwd1_adj1_{f}" for f, order in DERIVATIVES.items() if order == 2}
    assert names <= set(checked) and max(checked.values()) < 1e-12
    assert (result.rom_dir / "c" / "rom_ode_derivatives.c").is_file() and result.c.derivatives == library_derivatives(3)


def test_above_the_size_limit_the_library_has_no_full_jacobian_of_ode_and_casadi_forms_it(tmp_path, monkeypatch):
    """Above FULL_JACOBIAN_MAX_N the library leaves out jac_ode and jac_ode_implicit (their C is most
    of the compile at n = 1002); the externals' Jacobians, formed by CasADi from fwd1 / adj1, still
    agree with CasADi's own to 1e-12, and compiled_system accepts the library."""
    run = write_random_run(tmp_path / "run", ModelConfig(n=3, m=2, **TINY), seed=5)
    monkeypatch.setattr(rom_module, "FULL_JACOBIAN_MAX_N", 2)
    monkeypatch.setenv("CFLAGS", "-O0")
    result = export_rom(run, tmp_path / "rom", samples=8, progress=False, batch=0)
    assert result.c.derivatives["ode"] == ["fwd1", "adj1", "fwd1_adj1"]
    assert result.c.derivatives["ode_implicit"] == ["fwd1", "adj1"] and "jac" in result.c.derivatives["lift"]
    library = str(result.c.library)
    checked = json.loads((result.rom_dir / "rom.json").read_text())["verification"]["library_max_relative_difference"]
    assert {"fwd1_ode", "adj1_ode", "fwd1_adj1_ode", "fwd1_ode_implicit", "jac_lift"} <= set(checked)
    assert not any(k.startswith("jac_") and "ode" in k for k in checked)  # only what the library carries
    with pytest.raises(RuntimeError):
        ca.external("jac_ode", library)
    ca.external("fwd1_adj1_ode", library)  # the second order is there
    reference, compiled = rom_functions(rom_from_run(run)), compiled_system(result.rom_dir, trust=True)
    points = _points(rom_from_run(run))
    for name in ("ode", "ode_implicit"):
        ins = [ca.MX.sym(i, reference[name].size_in(k)) for k, i in enumerate(CONTRACT[name][0])]
        z = ca.vertcat(*ins)
        jac = lambda f: ca.Function("J", ins, [ca.jacobian(f(*ins), z)])  # noqa: E731
        external = getattr(compiled, rom_module.ATTRIBUTES[name])
        assert external.is_a("External"), name
        got, want = jac(external), jac(reference[name])
        for k in range(points[name][0].shape[1]):
            args = [a[:, k] for a in points[name]]
            g, r = np.array(got.call(args)[0]), np.array(want.call(args)[0])
            assert np.max(np.abs(g - r)) <= 1e-12 * np.max(np.abs(r)), name


def test_a_rebuilt_library_has_its_derivatives_checked(exported, tmp_path):
    rom = tmp_path / "rom"
    shutil.copytree(exported[1].rom_dir, rom)
    c, lib = rom / "c", rom / "c" / "librom.so"
    compile_library(find_compiler(), [c / "rom.c"], lib, ["-O0"])  # rom.c alone: no derivatives
    assert set(load_compiled(rom, trust=True)) == set(CONTRACT)  # accepted: its functions agree
    with pytest.raises(ModelFolderError, match="carries no derivatives of ode"):
        compiled_system(rom, trust=True)
    jac = rom_functions(rom_from_run(exported[0]))["ode"].jacobian()  # its exact signature, twice its values
    args = jac.mx_in()
    cg = ca.CodeGenerator("wrong.c")
    cg.add(ca.Function("jac_ode", args, [2 * o for o in jac.call(args)], jac.name_in(), jac.name_out()))
    cg.generate(str(c) + "/")
    compile_library(find_compiler(), [c / "rom.c", c / "wrong.c"], lib, ["-O0"])
    with pytest.raises(ModelFolderError, match=r"its function jac_ode differs from the CasADi rebuild"):
        load_compiled(rom, trust=True)


def test_mpc_codegen_c_runs_on_the_library_without_compiling(exported, monkeypatch):
    from llnn_sym import mpc as mpc_module
    from llnn_sym.mpc import MPC, MPCSettings

    _, result = exported
    settings = MPCSettings(horizon=6, period=0.1, u_min=-2.0, u_max=2.0, terminal="stage")
    target = [0.1, -0.1, 0.05]
    monkeypatch.setattr(mpc_module, "_compile", lambda *a: pytest.fail("codegen='c' compiled C"))
    model = compiled_system(result.rom_dir, trust=True)
    assert model.ode.is_a("External") and model.params["library"].endswith("librom.so")
    x0 = np.array(model.lift([0.0, 0.1, 0.0], np.zeros(3))).ravel()
    for extra in ({}, {"method": "rti", "hessian": "gauss-newton", "tol": 1e-10}):
        s = dataclasses.replace(settings, **extra)
        base = MPC(load_rom_folder(result.rom_dir), s, target).solve(x0)
        sol = MPC(model, dataclasses.replace(s, codegen="c"), target).solve(x0)
        assert sol.success and base.success, (sol.status, base.status)
        np.testing.assert_allclose(sol.U, base.U, atol=1e-8)
