"""Reach benchmark: an L-LNN at scale next to the strongest baselines of the same size.

Per system (``SYSTEMS``): generate the config's training data (timed), then fit on
the SAME training split (``Dataset.split`` with the config's fraction and seed):

``llnn``          the L-LNN, trained by ``llnn train`` in a child process (its peak RSS is
                  the child's ru_maxrss), simulated as ``llnn validate`` does
                  (training/validate.py ``simulate_model``); m = the config's model.m
``pod-galerkin``  POD of the training q to r = m, Galerkin ROM with the true physics
                  (llnn_sym.galerkin)
``opinf``         Operator Inference of size 2m (benchmarks/baselines.py: POD of [q; qdot],
                  linear + quadratic or cubic + input, structure and Tikhonov chosen on the
                  validation series only)
``linear``        the full model linearized at q = 0 (n DOFs; m = n)

and simulate every model on every held-out case (benchmarks/held_out.py) under the same
force function, against one truth simulation per case (CVODES, rtol 1e-10, atol 1e-12,
or the system's own integrator hook). Errors (llnn_sym.metrics): ``global_e_q`` =
||Q - Q_hat||_F / ||Q||_F over all DOFs and samples, ``worst_active_e_q`` = the largest
per-DOF relative error over the active DOFs (rms >= 1 % of the largest); the same for
qdot in the JSON. ``train_s`` is the fit time (L-LNN: metrics.json ``train_seconds``;
OpInf: POD, regression and the validation-based selection); ``peak_rss_mb`` is measured
for the L-LNN child only (null for the in-process baselines). On five-dof every model is
also scored on the paper's case with the shipped-model metric (training/validate.py:
DOP853 truth, per-DOF e_q and e_qdot).

    python benchmarks/reach.py [--systems five-dof,duffing-50] [--models llnn,pod-galerkin,opinf,linear]
                               [--config SYSTEM=PATH] [--m SYSTEM=M] [--evaluate [--run SYSTEM=PATH]]
                               [--quick] [--out DIR] [--json]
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
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks")]

from baselines import fit_opinf, linearized_system, timed  # noqa: E402
from held_out import HeldOut, held_out_cases  # noqa: E402

from llnn_sym.errors import SimulationError, UserError  # noqa: E402
from llnn_sym.galerkin import galerkin_rom  # noqa: E402
from llnn_sym.integrate import simulate  # noqa: E402
from llnn_sym.mechanics import MechanicalSystem  # noqa: E402
from llnn_sym.metrics import global_error, worst_active_error  # noqa: E402
from llnn_sym.pod import pod_basis  # noqa: E402
from llnn_sym.systems import get_system  # noqa: E402
from training.config import load_config  # noqa: E402
from training.datasets import generate, smooth  # noqa: E402
from training.run_folder import read_config  # noqa: E402
from training.validate import Case, paper_case, relative_errors, simulate_truth  # noqa: E402

MODELS = ("llnn", "pod-galerkin", "opinf", "linear")
CONFIGS = ROOT / "training" / "configs"
#: config of a system without its own training/configs/<name>.toml: this one with n, m, system set
FALLBACK_CONFIG = CONFIGS / "five_dof.toml"
TRUTH_TOLERANCES = dict(rtol=1e-10, atol=1e-12)
ROM_TOLERANCES = dict(rtol=1e-8, atol=1e-10)
#: --quick: a tiny version for tests
QUICK = dict(overrides=["data.series=6", "train.epochs=2", "train.rollout_seconds=0.0"], t_end=2.0,
             regularizers=(1e-6, 1e-2, 1.0), validation_series=2)


def cvodes(system: MechanicalSystem, case: Case, tolerances=TRUTH_TOLERANCES):
    """q, qdot (N, n) of ``system`` on ``case`` by llnn_sym.integrate.simulate (CVODES)."""
    traj = simulate(system, t=case.t, u=case.force, y0=(case.q0, case.qdot0), **tolerances)
    return traj.q, traj.qdot


@dataclasses.dataclass(frozen=True)
class SystemSpec:
    """A benchmark system.

    Attributes
    ----------
    truth : callable () -> MechanicalSystem
    m : int
        Latent size when the config does not set it (the fallback config's model.m).
    held_out : HeldOut
    simulate_truth : callable (system, case) -> (q, qdot)
        The truth integrator (also used for the n-sized linearized model): CVODES by
        default; a stiff FE model plugs its implicit integrator in here.
    paper : bool
        Also score the paper's validation case (training/validate.py metric).
    """

    truth: Callable[[], MechanicalSystem]
    m: int
    held_out: HeldOut
    simulate_truth: Callable = cvodes
    paper: bool = False


#: The systems. HOOK: a new system is one entry, e.g. for the von Karman beam
#: "beam-50": SystemSpec(lambda: get_system("beam-50"), 8, HeldOut((-2,), W, A, peak), implicit_simulate),
#: "beam-200": ..., "beam-1000": ... (and its config training/configs/beam_1000.toml).
SYSTEMS: dict[str, SystemSpec] = {
    "five-dof": SystemSpec(lambda: get_system("five-dof"), 4,
                           HeldOut(forced=(-1,), band=5.0, amplitude=1.0, shape_peak=0.5, rough=True), paper=True),
    "duffing-50": SystemSpec(lambda: get_system("duffing-50"), 8,
                             HeldOut(forced=(-1,), band=5.0, amplitude=1.0, shape_peak=1.0)),
}


# --------------------------------------------------------------------------- arguments
def _pairs(items: list[str], flag: str) -> dict[str, str]:
    out = {}
    for item in items:
        if "=" not in item:
            raise UserError(f"{flag} {item!r}: expected SYSTEM=VALUE, e.g. {flag} five-dof=...")
        name, value = item.split("=", 1)
        if name not in SYSTEMS:
            raise UserError(f"{flag} {item!r}: unknown system {name!r}; expected one of {', '.join(SYSTEMS)}")
        out[name] = value
    return out


def _names(text: str, allowed, flag: str) -> list[str]:
    names = [s.strip() for s in text.split(",") if s.strip()]
    bad = [s for s in names if s not in allowed]
    if bad or not names:
        raise UserError(f"{flag} {text!r}: expected a comma-separated list of {', '.join(allowed)}")
    return names


def config_for(name: str, spec: SystemSpec, path: str | None, m: str | None, quick: bool):
    """(config path, overrides, RunConfig) of a system's L-LNN training."""
    overrides = list(QUICK["overrides"]) if quick else []
    if path is None and (CONFIGS / f"{name.replace('-', '_')}.toml").is_file():
        path = str(CONFIGS / f"{name.replace('-', '_')}.toml")
    if path is None:
        path = str(FALLBACK_CONFIG)
        overrides = [f"model.n={spec.truth().n}", f"model.m={spec.m}", f'data.system="{name}"', *overrides]
    if m is not None:
        overrides.append(f"model.m={int(m)}")
    cfg = load_config(path, overrides)
    if cfg.data.system != name:
        raise UserError(f"config {path}: data.system = {cfg.data.system!r}, expected {name!r}")
    return path, overrides, cfg


# --------------------------------------------------------------------------- models
def _errors(q_true, v_true, q, v) -> dict:
    return dict(global_e_q=global_error(q_true, q), worst_active_e_q=_worst(q_true, q),
                global_e_qdot=global_error(v_true, v), worst_active_e_qdot=_worst(v_true, v))


def _worst(true, pred) -> float:
    return worst_active_error(true, pred) if np.all(np.isfinite(pred)) else math.inf


def _guarded(simulate_case):
    """A case simulator that returns inf arrays when the integration fails."""
    def run(case: Case):
        try:
            return simulate_case(case)
        except (RuntimeError, SimulationError):
            return np.full((case.t.size, case.n), np.inf), np.full((case.t.size, case.n), np.inf)
    return run


def train_llnn(config: str, overrides: list[str], data_path: Path, run_dir: Path) -> dict:
    """``llnn train`` in a child process: wall time, the child's peak RSS and metrics.json."""
    cmd = [sys.executable, "-m", "llnn_sym.cli", "train", config, "--data", str(data_path),
           "--out", str(run_dir), "--quiet", *[a for o in overrides for a in ("--set", o)]]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
           "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    start = time.perf_counter()
    with tempfile.TemporaryFile("w+") as log:
        child = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, text=True)
        _, status, usage = os.wait4(child.pid, 0)  # reaps the child and returns its own rusage
        child.returncode = os.waitstatus_to_exitcode(status)
        wall = time.perf_counter() - start
        if child.returncode:
            log.seek(0)
            raise UserError(f"llnn train failed (exit {child.returncode}): {log.read().strip()[-500:]}")
    metrics = json.loads((run_dir / "metrics.json").read_text())
    return dict(wall_s=wall, metrics=metrics, peak_rss_mb=usage.ru_maxrss / 1024)  # ru_maxrss: KiB


def llnn_entry(run: str, cases, truth_runs, paper, trained: dict | None) -> dict:
    from training.run_folder import load_model
    from training.validate import simulate_model

    model, cfg = load_model(run)
    metrics = trained["metrics"] if trained else json.loads(
        (Path(_resolve(run)) / "metrics.json").read_text())
    entry = dict(model="llnn", n=cfg.model.n, m=cfg.model.m, state_dim=2 * cfg.model.m,
                 train_s=metrics.get("train_seconds"),
                 peak_rss_mb=trained["peak_rss_mb"] if trained else None,
                 details=dict(run=str(run), epochs=metrics.get("epochs"), best_epoch=metrics.get("best_epoch"),
                              selected_on=metrics.get("selected_on"),
                              wall_s=trained["wall_s"] if trained else None))
    return _scored(entry, _guarded(lambda case: simulate_model(model, case)), cases, truth_runs, paper)


def _resolve(run: str):
    from llnn_sym.specs import resolve_run_dir

    return resolve_run_dir(run)


def _scored(entry: dict, simulate_case, cases, truth_runs, paper) -> dict:
    entry["cases"] = {}
    for name, case in cases.items():
        (q, v), seconds = timed(simulate_case, case)
        entry["cases"][name] = dict(**_errors(*truth_runs[name], q, v), simulate_s=seconds)
    if paper is not None:
        case, (q_true, v_true) = paper
        q, v = simulate_case(case)
        entry["paper_case"] = dict(e_q=relative_errors(q_true, q).tolist(), e_qdot=relative_errors(v_true, v).tolist())
    return entry


# --------------------------------------------------------------------------- one system
def run_system(name: str, spec: SystemSpec, args) -> dict:
    truth = spec.truth()
    run = args.run.get(name) or f"pretrained:{name}"
    if args.evaluate and "llnn" in args.models:  # the baselines get the data the run was trained on
        config, overrides, cfg = None, None, read_config(run)
    else:
        config, overrides, cfg = config_for(name, spec, args.config.get(name), args.m.get(name), args.quick)
    m = cfg.model.m
    d = cfg.data
    data, gen_s = timed(generate, d.system, series=d.series, recipe=d.recipe, noise=d.noise, seed=d.seed,
                        progress=False)
    if d.smooth:
        data = smooth(data, d.smooth)
    train, val = data.split(d.validation_fraction, seed=d.seed)

    cases = held_out_cases(truth, spec.held_out, t_end=QUICK["t_end"] if args.quick else 10.0)
    truth_runs, truth_s = {}, {}
    for case_name, case in cases.items():
        truth_runs[case_name], truth_s[case_name] = timed(spec.simulate_truth, truth, case)
    paper = None
    if spec.paper and not args.quick:
        pcase = paper_case(name)
        paper = (pcase, simulate_truth(name, pcase))

    out = dict(system=name, n=truth.n, m=m,
               data=dict(recipe=d.recipe, series=d.series, train_series=train.series,
                         validation_series=val.series, generate_s=gen_s),
               truth_s=truth_s, cases={k: c.description for k, c in cases.items()}, models=[])
    if paper is not None:
        out["paper_case"] = paper[0].description
    for model in args.models:
        print(f"[reach] {name}: {model} ({time.strftime('%H:%M:%S')})", file=sys.stderr, flush=True)
        if model == "llnn":
            trained = None
            if not args.evaluate:
                work = args.out / name
                work.mkdir(parents=True, exist_ok=True)
                data.save(work / "data.npz")
                run = work / "llnn"
                trained = train_llnn(config, overrides, work / "data.npz", run)
            out["models"].append(llnn_entry(str(run), cases, truth_runs, paper, trained))
        elif model == "pod-galerkin":
            (rom, basis), fit_s = timed(lambda: _galerkin(truth, train, m))
            entry = dict(model=model, n=truth.n, m=m, state_dim=2 * m, train_s=fit_s, peak_rss_mb=None,
                         details=dict(pod_energy_captured=basis.captured()))
            out["models"].append(_scored(entry, _guarded(lambda c: cvodes(rom, c, ROM_TOLERANCES)),
                                         cases, truth_runs, paper))
        elif model == "opinf":
            kw = dict(regularizers=QUICK["regularizers"], max_validation_series=QUICK["validation_series"]) \
                if args.quick else {}
            rom, fit_s = timed(fit_opinf, train, val, 2 * m, **kw)
            entry = dict(model=model, n=truth.n, m=m, state_dim=rom.r, train_s=fit_s, peak_rss_mb=None,
                         details=dict(structure=rom.structure, regularizer=rom.regularizer,
                                      inputs=(rom.inputs + 1).tolist(), selection=rom.selection))
            out["models"].append(_scored(entry, lambda c: rom.simulate(c.t, c.force, c.q0, c.qdot0),
                                         cases, truth_runs, paper))
        else:
            lin, fit_s = timed(linearized_system, truth)
            entry = dict(model=model, n=truth.n, m=truth.n, state_dim=2 * truth.n, train_s=fit_s,
                         peak_rss_mb=None, details=dict(linearized_at="q = 0"))
            out["models"].append(_scored(entry, _guarded(lambda c: spec.simulate_truth(lin, c)),
                                         cases, truth_runs, paper))
    return out


def _galerkin(truth, train, m):
    basis = pod_basis(train.q, m)
    return galerkin_rom(truth, basis), basis


# --------------------------------------------------------------------------- output
def format_table(result: dict) -> str:
    """One markdown table: per system and model, per case global / worst-active e_q."""
    case_names = list(dict.fromkeys(c for s in result["systems"] for c in s["cases"]))
    head = ["system", "model", "n", "m", "train_s", "peak_rss_mb", *[f"{c} (glob / worst)" for c in case_names]]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    num = lambda v, f: "-" if v is None else format(v, f)  # noqa: E731
    for s in result["systems"]:
        for mdl in s["models"]:
            cells = [s["system"], mdl["model"], str(mdl["n"]), str(mdl["m"]), num(mdl["train_s"], ".1f"),
                     num(mdl["peak_rss_mb"], ".0f")]
            for c in case_names:
                e = mdl["cases"].get(c)
                cells.append("-" if e is None else f"{e['global_e_q']:.3g} / {e['worst_active_e_q']:.3g}")
            lines.append("| " + " | ".join(cells) + " |")
    paper = [(s["system"], mdl) for s in result["systems"] for mdl in s["models"] if "paper_case" in mdl]
    if paper:
        lines += ["", "paper case, per-DOF e_q and e_qdot (training/validate.py metric):", "",
                  "| system | model | e_q | e_qdot |", "|---|---|---|---|"]
        fmt = lambda v: ", ".join(f"{x:.4f}" for x in v)  # noqa: E731
        lines += [f"| {s} | {mdl['model']} | {fmt(mdl['paper_case']['e_q'])} | {fmt(mdl['paper_case']['e_qdot'])} |"
                  for s, mdl in paper]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--systems", default=",".join(SYSTEMS), help=f"comma-separated, of {', '.join(SYSTEMS)}")
    parser.add_argument("--models", default=",".join(MODELS), help=f"comma-separated, of {', '.join(MODELS)}")
    parser.add_argument("--config", action="append", default=[], metavar="SYSTEM=PATH",
                        help="L-LNN training config (default training/configs/<system>.toml)")
    parser.add_argument("--m", action="append", default=[], metavar="SYSTEM=M", help="override model.m")
    parser.add_argument("--evaluate", action="store_true", help="evaluate shipped or given runs, train nothing")
    parser.add_argument("--run", action="append", default=[], metavar="SYSTEM=PATH",
                        help="with --evaluate: the L-LNN run folder (default pretrained:<system>)")
    parser.add_argument("--quick", action="store_true", help="tiny version (6 series, 2 epochs, 2 s cases, no paper case)")
    parser.add_argument("--out", type=Path, help="folder for data and L-LNN runs (default: a temporary one)")
    parser.add_argument("--json", action="store_true", help="print the results as one JSON object")
    args = parser.parse_args(argv)
    try:
        args.systems = _names(args.systems, SYSTEMS, "--systems")
        args.models = _names(args.models, MODELS, "--models")
        args.config, args.run, args.m = (_pairs(args.config, "--config"), _pairs(args.run, "--run"),
                                         _pairs(args.m, "--m"))
        if "opinf" in args.models:
            try:
                import opinf  # noqa: F401
            except ImportError:
                raise UserError("--models opinf needs the opinf package (pip install -e .[bench]); "
                                "or leave it out of --models") from None
        with tempfile.TemporaryDirectory(prefix="reach-") as tmp:
            args.out = args.out or Path(tmp)
            result = dict(benchmark="benchmarks/reach.py", argv=sys.argv[1:] if argv is None else list(argv),
                          quick=args.quick, evaluate=args.evaluate,
                          metrics="global_e_q = ||Q - Q_hat||_F / ||Q||_F (all DOFs, samples); worst_active_e_q ="
                                  " max per-DOF relative error over DOFs with rms >= 1 % of the largest",
                          systems=[run_system(name, SYSTEMS[name], args) for name in args.systems])
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(result, indent=1) if args.json else format_table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
