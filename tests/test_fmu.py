"""``llnn fmu``: the FMI 3.0 model-exchange FMU of pretrained:two-dof, through fmpy.

One FMU per module, compiled at -O0 (compiling is the slow part). fmpy applies an input at the
communication points and holds it in between, so the FMU and ``llnn simulate`` are
compared on the paper case (10 s, q0 = (0.3, 0.4)) with its force sampled every 0.05 s
and held (an .npz case), both integrated tightly (rtol 1e-11 and 1e-12): at ``llnn
simulate``'s default rtol 1e-8 its own integration error is ~5e-6 in this norm.
"""
import contextlib
import io
import json
import os
import subprocess
import sys
import xml.etree.ElementTree as ET
import zipfile

import numpy as np
import pytest

fmpy = pytest.importorskip("fmpy")
from fmpy.validation import validate_fmu  # noqa: E402

from export.codegen import find_compiler  # noqa: E402
from llnn_sym.cli import main as llnn  # noqa: E402
from llnn_sym.compare import paper_case  # noqa: E402
from llnn_sym.rom import load_rom  # noqa: E402

pytestmark = pytest.mark.skipif(find_compiler() is None, reason="no C compiler")
SPEC, Q0 = "pretrained:two-dof", (0.3, 0.4)
OUTPUTS = ["q[1]", "q[2]", "qdot[1]", "qdot[2]"]


@pytest.fixture(scope="module")
def fmu(tmp_path_factory):
    folder = tmp_path_factory.mktemp("fmu")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("CFLAGS", "-O0")  # the same numbers as the shipped -O3 (no fast-math), a fraction of the gcc time
        mp.chdir(folder)  # --out relative to the current folder
        assert llnn(["fmu", SPEC, "--out", "two_dof.fmu", "--q0", *map(str, Q0)]) == 0
    return folder / "two_dof.fmu"


@pytest.fixture(scope="module")
def held_case(tmp_path_factory):
    """The paper case with its force sampled every 0.05 s: (t (N,), f (N, 2), path of the .npz)."""
    case = paper_case(2, 0.05)
    f = np.array([np.asarray(case.force(tk), float).ravel() for tk in case.t])
    path = tmp_path_factory.mktemp("case") / "paper_held.npz"
    np.savez(path, t=case.t, f=f, q0=case.q0, qdot0=case.qdot0)
    return case.t, f, path


def _held_input(t, f):
    """fmpy's input table of f (N, 2) held on [t_k, t_k+1): a step at every t_k (a repeated time
    stamp, which fmpy treats as an input event and restarts CVode at)."""
    times = np.repeat(t, 2)[1:-1]  # t0, t1, t1, t2, t2, ..., t_N
    values = np.repeat(f[:-1], 2, axis=0)  # f0, f0, f1, f1, ...
    return np.array(list(zip(times, *values.T)), dtype=[("time", float), ("u[1]", float), ("u[2]", float)])


def test_the_fmu_passes_validation_and_names_its_variables_as_fmi_does(fmu):
    assert validate_fmu(str(fmu)) == []
    md = fmpy.read_model_description(str(fmu))
    assert md.fmiVersion == "3.0" and md.modelExchange is not None and md.coSimulation is None
    with zipfile.ZipFile(fmu) as archive:  # the FMI 3.0 attributes, as written
        me = ET.fromstring(archive.read("modelDescription.xml")).find("ModelExchange")
        assert {"binaries/x86_64-linux/two_dof.so", "sources/two_dof.c"} <= set(archive.namelist())
    assert me.get("providesDirectionalDerivatives") == me.get("providesAdjointDerivatives") == "true"
    by_name = {v.name: v for v in md.modelVariables}
    assert [v.name for v in md.modelVariables if v.causality == "input"] == ["u[1]", "u[2]"]
    assert [o.variable.name for o in md.outputs] == OUTPUTS
    rom = load_rom(SPEC)
    states = [s.variable for s in md.derivatives]
    names = [f"z[{i + 1}]" for i in range(rom.m)] + [f"zdot[{i + 1}]" for i in range(rom.m)]
    assert [s.derivative.name for s in states] == names
    assert [s.name for s in states] == [f"der({n})" for n in names]
    x0 = np.array(rom.lift(Q0, np.zeros(2)), float).ravel()  # start: the lift of the physical initial state
    np.testing.assert_allclose([float(by_name[n].start) for n in names], x0, rtol=1e-15)
    assert all(by_name[n].initial == "exact" for n in names)


def test_the_fmu_simulates_the_paper_case_as_llnn_simulate_does(fmu, held_case):
    t, f, path = held_case
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert llnn(["simulate", SPEC, "--case", str(path), "--rtol", "1e-11", "--atol", "1e-13", "--json"]) == 0
    want = np.array(json.loads(out.getvalue().strip().splitlines()[-1])["y"])
    res = fmpy.simulate_fmu(str(fmu), stop_time=t[-1], output_interval=0.05, input=_held_input(t, f),
                            relative_tolerance=1e-12, record_events=False, output=OUTPUTS)
    np.testing.assert_allclose(res["time"], t, atol=1e-12)
    got = np.column_stack([res[name] for name in OUTPUTS])
    relative = np.linalg.norm(got - want, axis=0) / np.linalg.norm(want, axis=0)
    assert np.all(relative <= 1e-6), relative


_BLOCKED_RUN = """
import importlib.abc, json, sys
class Blocked(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("casadi", "torch", "llnn_sym"):
            raise ImportError(f"{name} is blocked in this process")
sys.meta_path.insert(0, Blocked())
for name in ("casadi", "torch"):
    try:
        __import__(name)
    except ImportError:
        pass
    else:
        raise SystemExit(f"{name} could be imported")
import fmpy
res = fmpy.simulate_fmu(sys.argv[1], stop_time=2.0, output_interval=0.5, output=%r)
assert not any(m.split(".")[0] in ("casadi", "torch") for m in sys.modules)
print(json.dumps({k: res[k].tolist() for k in res.dtype.names}))
""" % OUTPUTS


def test_the_fmu_runs_where_neither_casadi_nor_torch_can_be_imported(fmu, tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    run = subprocess.run([sys.executable, "-c", _BLOCKED_RUN, str(fmu)], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-2000:]
    got = json.loads(run.stdout.strip().splitlines()[-1])
    want = fmpy.simulate_fmu(str(fmu), stop_time=2.0, output_interval=0.5, output=OUTPUTS)
    for name in OUTPUTS:
        np.testing.assert_array_equal(got[name], want[name])
    assert abs(got["q[1]"][0] - Q0[0]) < 0.05  # starts near the physical initial state (the lift, decoded)


@pytest.mark.parametrize("args, message", [
    (["truth:two-dof"], "is a true system"),
    ([SPEC, "--q0", "1", "2", "3"], "q0 needs 2 numbers"),
    ([SPEC, "--inputs", "3"], "inputs: distinct physical DOFs 1..2"),
])
def test_bad_fmu_requests_are_one_line_errors(args, message, tmp_path, capsys):
    assert llnn(["fmu", *args, "--out", str(tmp_path / "x.fmu")]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x.fmu").exists()
