"""Peers of the shipped L-LNNs: OpInf, SINDy with control and the torch-to-CasADi tools.

    python benchmarks/peers.py [--systems two-dof,five-dof] [--models llnn,opinf,sindy]
                               [--tools ours,l4casadi,torch2casadi] [--quick] [--json]

**Reduced-order models** (``--models``), per shipped model ``pretrained:SYSTEM``: its training
data is regenerated with its own recipe (its config.toml ``[data]``: training/datasets.py
``generate``, the split ``Dataset.split`` of ``llnn train``), and every peer is fitted on the
training series and chosen on the validation series only (benchmarks/baselines.py):

``llnn``   the shipped model, simulated as ``llnn validate`` does (training/validate.py
           ``simulate_model``: torch float64, DOP853 rtol 1e-8, atol 1e-10)
``opinf``  Operator Inference (opinf 0.6) of size r = 2m on the POD coordinates of [q; qdot],
           linear + quadratic or cubic + input operators; structure and Tikhonov regularizer
           (1e-6..1e2) chosen by the validation series' rollout error (``fit_opinf``)
``sindy``  SINDy with control (pysindy 2.1) on the same coordinates and inputs, monomials of
           the state up to degree 1..5 plus linear inputs, STLSQ; degree and threshold chosen
           the same way (``fit_sindy``)

Every model runs on the paper's case (training/validate.py ``paper_case``) and the held-out
cases of benchmarks/held_out.py (other forcings; free decays from displaced states), against
the truth of training/validate.py (``simulate_truth``, DOP853 rtol 1e-11); the metric is
Algorithm 2's, per DOF e_q_i = ||q_i - q_i_hat|| / ||q_i|| (and e_qdot_i), plus the global
Frobenius error over all DOFs. A blown-up rollout scores inf.

**Export tools** (``--tools``), on pretrained:two-dof's ``ode(x, u) -> xdot``:

``ours``          ``llnn export`` (export/folder.py): ``ode.casadi`` on CasADi's virtual machine
                  and the compiled C library (``casadi.external``); the C Jacobian is a second
                  generated library (the export's C has no derivatives of its own)
``l4casadi``      ``l4casadi.L4CasADi`` around the project's torch ode (training.loss)
``torch2casadi``  ``torch2casadi.export`` of the same torch ode to ONNX, loaded with
                  ``casadi.GraphBuilder`` (CasADi's ONNX Runtime backend)

per tool: the largest relative difference of ``ode`` and of its Jacobian d xdot / d [x; u]
(Frobenius, per state) from ``ode.casadi`` over 64 states lifted from training samples;
the best-of-5 process CPU time (all threads, so libtorch's count; torch set to one thread) of
one call from Python with DM arguments, and per state of the function mapped over 1,000
states; the build time; and the shared libraries a compiled
result needs at run time (``ldd``; torch2casadi writes no C, its graphs run in the ONNX Runtime
library, whose needs are listed). A tool that is not installed, or fails, is a row with
the reason. With ``--json`` the last line printed is one JSON object.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks")]

from baselines import fit_opinf, fit_sindy, timed  # noqa: E402,F401 -- fit_* also for tests
from export_speed import best_time  # noqa: E402
from held_out import HeldOut  # noqa: E402
from reach import SYSTEMS as REACH_SYSTEMS  # noqa: E402
from reach import _names  # noqa: E402

from llnn_sym.errors import SimulationError, UserError  # noqa: E402
from llnn_sym.metrics import global_error  # noqa: E402
from llnn_sym.specs import resolve_run_dir  # noqa: E402
from llnn_sym.systems import get_system  # noqa: E402
from training.datasets import generate, smooth  # noqa: E402
from training.run_folder import read_config  # noqa: E402
from training.validate import Case, paper_case, relative_errors, simulate_truth  # noqa: E402

MODELS = ("llnn", "opinf", "sindy")
TOOLS = ("ours", "l4casadi", "torch2casadi")
#: the held-out cases per shipped model; two-dof: its recipe forces both DOFs with |F| <= 5 at
#: 0-5 rad/s from rest; free decays from a peak of 1 (the wells are at 0 and (-1, -1))
HELD_OUT = {"two-dof": HeldOut(forced=(0, 1), band=5.0, amplitude=5.0, shape_peak=1.0, rough=True),
            "five-dof": REACH_SYSTEMS["five-dof"].held_out}
#: --quick: grids and validation series of the fits, cases 2 s long
QUICK = dict(opinf=dict(regularizers=(1e-6, 1e-2), max_validation_series=1),
             sindy=dict(degrees=(1, 3), thresholds=(0.0,), max_validation_series=1))
#: states of the accuracy check, states of the batched timing
ACCURACY_STATES, BATCH = 64, 1000
#: the export tools' model
TOOL_RUN = "pretrained:two-dof"


def _log(text: str):
    print(f"[peers] {text} ({time.strftime('%H:%M:%S')})", file=sys.stderr, flush=True)


# --------------------------------------------------------------------------- reduced-order models
def shipped_split(run: str):
    """(train, validation, config) of a run's training data, regenerated with its own recipe."""
    cfg = read_config(run)
    d = cfg.data
    data = generate(d.system, series=d.series, recipe=d.recipe, noise=d.noise, seed=d.seed, progress=False)
    if d.smooth:
        data = smooth(data, d.smooth)
    train, val = data.split(d.validation_fraction, seed=d.seed)
    return train, val, cfg


def system_cases(system: str, short: bool = False) -> dict[str, Case]:
    """The paper case and the held-out cases of a shipped system (2 s long if ``short``)."""
    paper = paper_case(system)
    if short:
        paper = dataclasses.replace(paper, t_end=2.0)
    return {"paper": paper, **HELD_OUT[system].cases(get_system(system), short=short)}


def algorithm2_errors(truth, q, v) -> dict:
    """Per-DOF e_q, e_qdot (Algorithm 2) and the global errors; inf where the rollout failed."""
    q_true, v_true = truth
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(v))):
        inf = [math.inf] * q_true.shape[1]
        return dict(e_q=inf, e_qdot=inf, global_e_q=math.inf, global_e_qdot=math.inf)
    return dict(e_q=relative_errors(q_true, q).tolist(), e_qdot=relative_errors(v_true, v).tolist(),
                global_e_q=global_error(q_true, q), global_e_qdot=global_error(v_true, v))


def fit_models(run: str, models, train, val, m: int, quick: bool = False) -> list[dict]:
    """One entry per model: name, fit time, details and ``simulate(case) -> (q, qdot)``."""
    from training.run_folder import load_model
    from training.validate import simulate_model

    entries = []
    for name in models:
        _log(f"{run}: fit {name}")
        if name == "llnn":
            model, _ = load_model(run)
            metrics = json.loads((Path(resolve_run_dir(run)) / "metrics.json").read_text())
            entries.append(dict(model="llnn", state_dim=2 * m, fit_s=metrics.get("train_seconds"),
                                details=dict(run=run, epochs=metrics.get("epochs"),
                                             selected_on=metrics.get("selected_on")),
                                simulate=lambda c, model=model: simulate_model(model, c)))
            continue
        fit = dict(opinf=fit_opinf, sindy=fit_sindy)[name]
        try:
            rom, fit_s = timed(fit, train, val, 2 * m, **(QUICK[name] if quick else {}))
        except ImportError as exc:
            entries.append(dict(model=name, unavailable=f"not installed ({exc.name}): pip install -e .[bench]"))
            continue
        details = (dict(structure=rom.structure, regularizer=rom.regularizer) if name == "opinf" else
                   dict(degree=rom.degree, threshold=rom.threshold, terms=rom.terms))
        entries.append(dict(model=name, state_dim=rom.r, fit_s=fit_s,
                            details=dict(**details, input_rank=rom.inputs.shape[1], selection=rom.selection),
                            simulate=lambda c, rom=rom: rom.simulate(c.t, c.force, c.q0, c.qdot0)))
    return entries


def score(entries: list[dict], system: str, cases: dict[str, Case]) -> list[dict]:
    """The entries (their ``simulate`` dropped) with Algorithm 2's errors on every case."""
    truths = {}
    for name, case in cases.items():
        truths[name] = simulate_truth(system, case)
    rows = []
    for entry in entries:
        row = {k: v for k, v in entry.items() if k != "simulate"}
        if "simulate" in entry:
            row["cases"] = {}
            for name, case in cases.items():
                try:
                    (q, v), seconds = timed(entry["simulate"], case)
                except (RuntimeError, SimulationError):
                    q = v = np.full((case.t.size, case.n), np.inf)
                    seconds = None
                row["cases"][name] = dict(**algorithm2_errors(truths[name], q, v), simulate_s=seconds)
        rows.append(row)
    return rows


def rom_system(system: str, models, quick: bool) -> dict:
    """Fit and score every model of ``models`` on one shipped system."""
    run = f"pretrained:{system}"
    (train, val, cfg), data_s = timed(shipped_split, run)
    if quick:
        train, val = train.subset(slice(0, 6)), val.subset(slice(0, 2))
    cases = system_cases(system, short=quick)
    entries = fit_models(run, models, train, val, cfg.model.m, quick)
    _log(f"{system}: truth and scoring")
    return dict(system=system, run=run, n=cfg.model.n, m=cfg.model.m,
                data=dict(recipe=cfg.data.recipe, train_series=train.series, validation_series=val.series,
                          generate_s=data_s),
                cases={k: c.description for k, c in cases.items()}, models=score(entries, system, cases))


# --------------------------------------------------------------------------- export tools
@dataclasses.dataclass
class Reference:
    """Our ``ode.casadi`` of a run, its Jacobian, and the test states.

    Attributes
    ----------
    ode : casadi.Function
        ``ode(x, u) -> xdot``, x (2m,), u (n,).
    jacobian : casadi.Function
        ``(x, u) -> d xdot / d [x; u]`` (2m, 2m + n).
    states : (k, 2m) ndarray
    forces : (k, n) ndarray
    rom_dir : Path
    build_s : float
        ``llnn export`` wall time (rebuild, torch check, save, codegen, gcc).
    library : Path
    """

    ode: ca.Function
    jacobian: ca.Function
    states: np.ndarray
    forces: np.ndarray
    rom_dir: Path
    build_s: float
    library: Path

    @property
    def sizes(self) -> tuple[int, int]:
        return self.states.shape[1], self.forces.shape[1]


def jacobian_of(ode: ca.Function) -> ca.Function:
    """``(x, u) -> d ode / d [x; u]`` of any ``ode(x, u)`` CasADi function."""
    x, u = ca.MX.sym("x", ode.size1_in(0)), ca.MX.sym("u", ode.size1_in(1))
    return ca.Function("ode_jacobian", [x, u], [ca.jacobian(ode(x, u), ca.vertcat(x, u))], ["x", "u"], ["J"])


def reference(run: str, folder: Path, quick: bool) -> Reference:
    """Export ``run`` into ``folder`` (timed) and lift training samples to test states."""
    from export.folder import export_rom

    result, build_s = timed(export_rom, run, folder / "rom", progress=False)
    ode = ca.Function.load(str(result.rom_dir / "ode.casadi"))
    lift = ca.Function.load(str(result.rom_dir / "lift.casadi"))
    train, _, _ = shipped_split(run)
    rng = np.random.default_rng(0)
    pick = rng.choice(train.series * train.samples, ACCURACY_STATES, replace=False)
    flat = lambda a: a.reshape(-1, a.shape[-1])[pick]  # noqa: E731
    q, qd, f = flat(train.q), flat(train.qdot), flat(train.f)
    states = np.array([np.array(lift(qk, vk)).ravel() for qk, vk in zip(q, qd)])
    return Reference(ode, jacobian_of(ode), states, f, result.rom_dir, build_s, result.c.library)


def measure(name: str, ode: ca.Function, jacobian: ca.Function | None, ref: Reference, build_s: float,
            library: Path | None, notes: str = "", quick: bool = False, search=()) -> dict:
    """Accuracy against ``ref``, per-call and batched times of one tool's ``ode``; what its
    compiled ``library`` (if any) needs at run time (``search``: folders the tool loads from)."""
    xdot = np.array([np.array(ode(x, u)).ravel() for x, u in zip(ref.states, ref.forces)])
    xdot_ref = np.array([np.array(ref.ode(x, u)).ravel() for x, u in zip(ref.states, ref.forces)])
    row = dict(tool=name, build_s=build_s, notes=notes,
               ode_max_rel_diff=float(np.max(np.linalg.norm(xdot - xdot_ref, axis=1)
                                             / np.linalg.norm(xdot_ref, axis=1))))
    x, u = ca.DM(ref.states[0]), ca.DM(ref.forces[0])
    number = 20 if quick else 200
    row["ode_call_us"] = 1e6 * best_time(lambda: ode(x, u), number, timer=time.process_time)
    if jacobian is not None:
        diffs = [np.linalg.norm(np.array(jacobian(xk, uk)) - np.array(ref.jacobian(xk, uk)))
                 / np.linalg.norm(np.array(ref.jacobian(xk, uk))) for xk, uk in zip(ref.states, ref.forces)]
        row["jacobian_max_rel_diff"] = float(max(diffs))
        row["jacobian_call_us"] = 1e6 * best_time(lambda: jacobian(x, u), number // 2, timer=time.process_time)
    batch = 100 if quick else BATCH
    X, U = ca.DM(np.resize(ref.states, (batch, ref.sizes[0])).T), ca.DM(np.resize(ref.forces, (batch, ref.sizes[1])).T)
    mapped = ode.map(batch)
    row["ode_batched_us_per_state"] = 1e6 * best_time(lambda: mapped(X, U), 1, timer=time.process_time) / batch
    row["runtime"] = None if library is None else runtime_libraries(library, search)
    row["c_without_libtorch"] = None if library is None else not any(  # nor ONNX Runtime
        "torch" in lib or "onnxruntime" in lib for lib in row["runtime"]["libraries"])
    return row


def runtime_libraries(library: Path, search=()) -> dict:
    """What ``library`` needs at run time (``ldd``, with ``search`` folders on LD_LIBRARY_PATH).

    Returns ``{"libraries": ``library`` and the names it links (without the loader and vdso),
    "outside_system_mb": the size of ``library`` and of those found outside /lib and /usr/lib}``.
    """
    env = {**os.environ, "LD_LIBRARY_PATH": os.pathsep.join(map(str, search))}
    out = subprocess.run(["ldd", str(library)], capture_output=True, text=True, check=False, env=env).stdout
    names, extra = [library.name], library.stat().st_size
    for line in out.splitlines():
        parts = line.split()
        if not parts or parts[0].startswith(("linux-vdso", "/lib64/ld-linux")):
            continue
        names.append(parts[0])
        path = parts[2] if len(parts) > 2 and parts[1] == "=>" else ""
        if path.startswith("/") and not path.startswith(("/lib", "/usr/lib")):
            extra += Path(path).stat().st_size
    return dict(libraries=sorted(names), outside_system_mb=round(extra / 2**20, 1))


def ours_rows(ref: Reference, folder: Path, quick: bool) -> list[dict]:
    """``ode.casadi`` on the VM and the compiled C (ode from the export, its Jacobian generated)."""
    from export.codegen import generate_c, load_library

    rows = [measure("ours: ode.casadi (CasADi VM)", ref.ode, ref.jacobian, ref, ref.build_s, None,
                    "float64; serialized CasADi, needs the casadi library", quick)]
    ode_c = load_library(ref.library, ["ode"])["ode"]
    jac_c, jac_s = None, None
    notes = "float64; the export's librom.so (ode); libc and libm only"
    if not quick:
        build, jac_s = timed(generate_c, {"ode_jacobian": ref.jacobian}, folder / "jac", name="ode_jacobian")
        jac_c = load_library(build.library, ["ode_jacobian"])["ode_jacobian"]
        notes += f"; the Jacobian: a second generated library, {jac_s:.1f} s more of codegen + gcc"
    rows.append(measure("ours: compiled C (casadi.external)", ode_c, jac_c, ref, ref.build_s, ref.library,
                        notes, quick))
    return rows


def torch_ode(run: str, dtype=None, cramer: bool = False):
    """The trained model's ode on one row (training.loss), a torch module xu (1, 2m + n) -> xdot (1, 2m).

    ``dtype``: float64 by default. ``cramer``: solve the m = 2 mass system by Cramer's rule
    instead of ``torch.linalg.solve`` (which ONNX export does not support).
    """
    import torch

    from export.reference import torch_model
    from llnn_sym.rom import read_model_config, read_weights
    from training.loss import latent_force, latent_input, latent_mass

    folder = Path(resolve_run_dir(run))
    model = torch_model(read_model_config(folder), read_weights(folder)).eval().to(dtype or torch.float64)
    m = model.cfg.m
    if cramer and m != 2:
        raise ValueError(f"Cramer's rule is written for m = 2, the model has m = {m}")
    solve = _cramer if cramer else torch.linalg.solve

    class ODE(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.model = model

        def forward(self, xu):
            z, zd, f = xu[:, :m], xu[:, m:2 * m], xu[:, 2 * m:]
            with torch.enable_grad():
                rhs = latent_input(self.model, z, f) - latent_force(self.model, z, zd, torch.zeros_like(z))
                zdd = solve(latent_mass(self.model, z, zd), rhs)
            return torch.cat([zd, zdd], -1)

    return ODE().eval()


def _cramer(M, b):
    """x (k, 2) with M x = b for M (k, 2, 2), b (k, 2), by Cramer's rule."""
    import torch

    a, c, d, e = M[:, 0, 0], M[:, 0, 1], M[:, 1, 0], M[:, 1, 1]
    det = a * e - c * d
    return torch.stack([(e * b[:, 0] - c * b[:, 1]) / det, (a * b[:, 1] - d * b[:, 0]) / det], -1)


def _on_rows(tool_fn, ref: Reference, row: bool = True) -> ca.Function:
    """``ode(x, u)`` of a tool's function of xu, one row (1, 2m + n) or a column if not ``row``."""
    (k, p) = ref.sizes
    x, u = ca.MX.sym("x", k), ca.MX.sym("u", p)
    xu = ca.vertcat(x, u)
    return ca.Function("ode", [x, u], [ca.reshape(tool_fn(xu.T if row else xu), k, 1)], ["x", "u"], ["xdot"])


def _jacobian_or_reason(ode: ca.Function, ref: Reference) -> tuple[ca.Function | None, str]:
    """(:func:`jacobian_of` ``ode``, "") if it evaluates, else (None, "; Jacobian failed: why")."""
    try:
        jacobian = jacobian_of(ode)
        jacobian(ref.states[0], ref.forces[0])
    except RuntimeError as exc:
        return None, f"; Jacobian failed: {_last_line(exc)}"
    return jacobian, ""


def l4casadi_row(run: str, ref: Reference, folder: Path, quick: bool) -> dict:
    """l4casadi around the float32 torch ode (its C++ side passes float32 tensors)."""
    import l4casadi
    import torch

    tic = time.perf_counter()
    wrapped = l4casadi.L4CasADi(torch_ode(run, torch.float32), name="ode_l4c", build_dir=str(folder / "l4c"),
                                generate_jac=True, generate_adj1=True, generate_jac_adj1=False)
    ode = _on_rows(wrapped, ref)
    build_s = time.perf_counter() - tic
    library = next((folder / "l4c").glob("libode_l4c*.so"), None)
    jacobian, jac_note = _jacobian_or_reason(ode, ref)
    search = [Path(l4casadi.__file__).parent / "lib", Path(torch.__file__).parent / "lib"]
    return measure("l4casadi", ode, jacobian, ref, build_s, library,
                   f"l4casadi {l4casadi_version()}, float32; libtorch runs the traced model{jac_note}", quick, search)


def l4casadi_version() -> str:
    from importlib.metadata import version

    return version("l4casadi")


def torch2casadi_row(run: str, ref: Reference, folder: Path, quick: bool) -> dict:
    import torch
    import torch2casadi

    runtime = os.environ.get("CASADI_ONNXRUNTIME_LIB") or onnxruntime_library()
    if runtime is None:
        return dict(tool="torch2casadi", unavailable="CasADi's ONNX backend needs an ONNX Runtime library "
                                                     "(pip install onnxruntime, or set CASADI_ONNXRUNTIME_LIB)")
    os.environ["CASADI_ONNXRUNTIME_LIB"] = str(runtime)
    k, p = ref.sizes
    errors = []
    for dtype, cramer in ((torch.float64, False), (torch.float64, True), (torch.float32, True)):
        what = f"{str(dtype).split('.')[-1]}{', Cramer solve' if cramer else ''}"
        target = folder / f"t2c-{len(errors)}"
        tic = time.perf_counter()
        try:
            path = torch2casadi.export(torch_ode(run, dtype, cramer), torch.zeros(1, k + p, dtype=dtype), target,
                                       name="ode", hessian=False)
            fn = ca.GraphBuilder(str(path)).create("ode")
            ode = _on_rows(fn, ref, row=False)
            ode(ref.states[0], ref.forces[0])
        except Exception as exc:  # noqa: BLE001 -- reported in the row
            errors.append(f"{what}: {type(exc).__name__}: {_reason(exc)}")
            continue
        build_s = time.perf_counter() - tic
        jacobian, jac_note = _jacobian_or_reason(ode, ref)
        return measure("torch2casadi", ode, jacobian, ref, build_s, Path(runtime),  # no C: the ONNX Runtime runs it
                       f"{what}; CasADi's ONNX Runtime backend ({Path(runtime).name})"
                       + "".join(f"; {e}" for e in errors) + jac_note, quick)
    return dict(tool="torch2casadi", unavailable="export failed: " + " | ".join(errors))


def onnxruntime_library() -> Path | None:
    """The libonnxruntime.so of the onnxruntime wheel, if installed."""
    import importlib.util

    spec = importlib.util.find_spec("onnxruntime")
    if spec is None or not spec.submodule_search_locations:
        return None
    return next(Path(spec.submodule_search_locations[0], "capi").glob("libonnxruntime.so*"), None)


def _reason(exc: BaseException) -> str:
    """The first ``<class ...>: why`` line of an exporter's report, else its last line."""
    summary = [ln for ln in str(exc).splitlines() if ln.startswith("<class")]
    return summary[0].split(">: ", 1)[-1][:200] if summary else _last_line(exc)


def _last_line(exc: BaseException) -> str:
    lines = [ln for ln in str(exc).splitlines() if ln.strip()]
    return (lines[-1] if lines else "")[:200]


def tool_rows(tools, quick: bool) -> dict:
    """Every tool of ``tools`` on TOOL_RUN's ode, next to our export."""
    import torch

    torch.set_num_threads(1)  # one state per call, like the C; libtorch's pool would only add overhead
    folder = Path(tempfile.mkdtemp(prefix="llnn-peers-"))
    _log(f"tools: llnn export {TOOL_RUN}")
    ref = reference(TOOL_RUN, folder, quick)
    rows = []
    for name in tools:
        _log(f"tools: {name}")
        if name == "ours":
            rows += ours_rows(ref, folder, quick)
            continue
        try:
            rows.append(dict(l4casadi=l4casadi_row, torch2casadi=torch2casadi_row)[name](TOOL_RUN, ref, folder, quick))
        except ImportError as exc:
            rows.append(dict(tool=name, unavailable=f"not installed ({exc.name})"))
        except Exception as exc:  # noqa: BLE001 -- a failing peer is a row, not a crash
            rows.append(dict(tool=name, unavailable=f"failed: {type(exc).__name__}: {_last_line(exc)}"))
    return dict(run=TOOL_RUN, states=ACCURACY_STATES, batch=100 if quick else BATCH, rows=rows)


# --------------------------------------------------------------------------- output
def _fmt(v, f=".3g"):
    return "-" if v is None else ("inf" if isinstance(v, float) and math.isinf(v) else format(v, f))


def format_tables(result: dict) -> str:
    """Markdown: per system and model the largest per-DOF e_q / e_qdot of every case, the paper
    case's per-DOF errors, and the export tools."""
    lines = []
    per = lambda v: ", ".join(_fmt(x, ".2g") for x in v)  # noqa: E731
    systems = result.get("systems", [])
    cases = list(dict.fromkeys(c for s in systems for c in s.get("cases", {})))
    if systems:
        lines += ["| system | model | state | fit (s) | " + " | ".join(cases) + " |",
                  "|---|---|---|---|" + "---|" * len(cases)]
    for s in systems:
        for mdl in s["models"]:
            if "unavailable" in mdl:
                lines.append(f"| {s['system']} | {mdl['model']} | unavailable: {mdl['unavailable']} |"
                             + " |" * (len(cases) + 1))
                continue
            cells = [f"{_fmt(max(e['e_q']))} / {_fmt(max(e['e_qdot']))}" if e else "-"
                     for e in (mdl["cases"].get(c) for c in cases)]
            lines.append(f"| {s['system']} | {mdl['model']} | {mdl['state_dim']} | {_fmt(mdl['fit_s'], '.1f')} | "
                         + " | ".join(cells) + " |")
    paper = [(s["system"], mdl) for s in systems for mdl in s["models"] if "paper" in mdl.get("cases", {})]
    if paper:
        lines += ["", "paper case, per DOF:", "", "| system | model | e_q | e_qdot |", "|---|---|---|---|"]
        lines += [f"| {s} | {mdl['model']} | {per(mdl['cases']['paper']['e_q'])} | "
                  f"{per(mdl['cases']['paper']['e_qdot'])} |" for s, mdl in paper]
    if systems:
        lines.append("")
    if "tools" in result:
        lines += [f"export tools on {result['tools']['run']}'s ode:", "",
                  "| tool | ode rel. diff | Jacobian rel. diff | ode call (us) | Jacobian call (us) | "
                  "batched (us / state) | build (s) | C without libtorch / ONNX Runtime "
                  "(run-time MB outside the system) | notes |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for r in result["tools"]["rows"]:
            if "unavailable" in r:
                lines.append(f"| {r['tool']} | unavailable: {r['unavailable']} | | | | | | | |")
                continue
            lines.append(f"| {r['tool']} | {_fmt(r['ode_max_rel_diff'], '.2g')} | "
                         f"{_fmt(r.get('jacobian_max_rel_diff'), '.2g')} | {_fmt(r['ode_call_us'], '.0f')} | "
                         f"{_fmt(r.get('jacobian_call_us'), '.0f')} | {_fmt(r['ode_batched_us_per_state'], '.1f')} | "
                         f"{_fmt(r['build_s'], '.1f')} | {_standalone(r)} | {r['notes']} |")
    return "\n".join(lines)


def _standalone(row: dict) -> str:
    if row["c_without_libtorch"] is None:
        return "-"
    return f"{'yes' if row['c_without_libtorch'] else 'no'} ({row['runtime']['outside_system_mb']:g})"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--systems", default="two-dof,five-dof", help="comma-separated, of two-dof, five-dof")
    parser.add_argument("--models", default=",".join(MODELS),
                        help=f"comma-separated, of {', '.join(MODELS)}; empty: none")
    parser.add_argument("--tools", default=",".join(TOOLS),
                        help=f"comma-separated, of {', '.join(TOOLS)}; empty: none")
    parser.add_argument("--quick", action="store_true", help="tiny grids, 6 + 2 series, 2 s cases, 100 states")
    parser.add_argument("--json", action="store_true", help="print one JSON line last")
    args = parser.parse_args(argv)
    try:
        systems = _names(args.systems, HELD_OUT, "--systems")
        models, tools = [_names(text, allowed, flag) if text.strip() else []
                         for text, allowed, flag in ((args.models, MODELS, "--models"), (args.tools, TOOLS, "--tools"))]
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    result = dict(benchmark="benchmarks/peers.py", argv=sys.argv[1:] if argv is None else list(argv), quick=args.quick,
                  systems=[rom_system(s, models, args.quick) for s in systems] if models else [])
    if tools:
        result["tools"] = tool_rows(tools, args.quick)
    print(format_tables(result))
    if args.json:
        print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
