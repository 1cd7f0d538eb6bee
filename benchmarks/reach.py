"""Reach benchmark: an L-LNN at scale next to the strongest baselines of the same size.

Per system (``SYSTEMS``): generate the config's training data (timed), then fit on
the SAME training split (``Dataset.split`` with the config's fraction and seed):

``llnn``          the L-LNN, trained by ``llnn train`` in a child process (its peak RSS is
                  the child's ru_maxrss), simulated as ``llnn validate`` does
                  (training/validate.py ``simulate_model``); m = the config's model.m
``pod-galerkin``  POD of the training q to r = m, Galerkin ROM with the true physics
                  (llnn_sym.galerkin)
``qm-galerkin``   the same POD subspace plus a quadratic correction Theta k(z) fitted to the
                  rest of the training q (a quadratic manifold, llnn_sym.manifold), Galerkin
                  with the true physics (llnn_sym.galerkin.manifold_galerkin_rom): on the
                  von Karman beam it carries the slaved axial motion the linear basis lacks
``opinf``         Operator Inference of size 2m (benchmarks/baselines.py: POD of [q; qdot],
                  linear + quadratic or cubic + input, structure and Tikhonov chosen on the
                  validation series only)
``linear``        the full model linearized at q = 0 (n DOFs; m = n)

and simulate every model on every held-out case (benchmarks/held_out.py, outside the
training distribution of the entry's recipe) under the same force function, against one
truth simulation per case: CVODES (rtol 1e-10, atol 1e-12) or, for the stiff FE beams, the
generalized-alpha integrator (llnn_sym.implicit, :class:`Implicit`; ``--truth-check``
adds its Richardson error estimate). The n-sized linearized model uses the truth's
integrator; POD-Galerkin CVODES (BDF, rtol 1e-8, atol 1e-10); OpInf its own ``predict``
(scipy solve_ivp, DOP853, or BDF on the stiff beams). Errors (llnn_sym.metrics):
``global_e_q`` = ||Q - Q_hat||_F / ||Q||_F over all DOFs and samples, ``worst_active_e_q`` =
the largest per-DOF relative error over the active DOFs (rms >= 1 % of the largest); the
same for qdot in the JSON, and per-DOF ``e_q`` on systems of <= 10 DOFs. ``train_s`` is the fit time (L-LNN: metrics.json
``train_seconds``; POD-Galerkin: POD and building the ROM; OpInf: POD, regression and the
validation-based selection). ``peak_rss_mb``: the L-LNN child's ru_maxrss; every baseline
is fitted and simulated in a forked child process, whose ru_maxrss includes the memory it
inherits (data and truth runs: ``details.rss_at_fork_mb``). On five-dof every model is
also scored on the paper's case with the shipped-model metric (training/validate.py:
DOP853 truth, per-DOF e_q and e_qdot). ``--floor 4,8`` adds POD-Galerkin ROMs of those
sizes (the linear floor; also for qm-galerkin); ``--plot DIR`` draws the system's plot case (reach_plots.py).

Floors: every ROM but OpInf and the linearized model has ``details.projection``, per case the
errors of the truth projected on the ROM's own coordinates (the L-LNN: decode(encode(q)); the
Galerkin ROMs: their basis or manifold), the best any ROM on those coordinates can do; and each
system has ``own_pod_floor``, per case the errors of the case's OWN best m-dim subspace (the first m
singular vectors of its truth q). A small own floor under a large projection error says that the
training data's coordinates, not their number m, keep a ROM from the case. Where the truth has a
constant mass, the cases of the L-LNN and the Galerkin ROMs also have ``static_correction`` (rows
"MODEL + R f"): the errors of their displacements plus the mode-acceleration correction R f of the
truth's K(0) (llnn_sym.recovery: the quasi-static response of the modes their coordinates leave out).

    python benchmarks/reach.py [--systems five-dof,beam-17,...] [--models llnn,pod-galerkin,qm-galerkin,opinf,linear]
                               [--config SYSTEM=PATH] [--m SYSTEM=M] [--evaluate [--run SYSTEM=PATH]]
                               [--floor M,M] [--truth-check] [--plot DIR] [--quick] [--out DIR] [--json]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import pickle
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
from held_out import GlobalHeldOut, HeldOut, Structure  # noqa: E402

from llnn_sym.errors import SimulationError, UserError  # noqa: E402
from llnn_sym.galerkin import galerkin_rom, manifold_galerkin_rom  # noqa: E402
from llnn_sym.manifold import QuadraticManifold  # noqa: E402
from llnn_sym.implicit import integrate_implicit  # noqa: E402
from llnn_sym.integrate import simulate  # noqa: E402
from llnn_sym.mechanics import MechanicalSystem  # noqa: E402
from llnn_sym.metrics import global_error, worst_active_error  # noqa: E402
from llnn_sym.pod import pod_basis  # noqa: E402
from llnn_sym.recovery import StaticCorrection  # noqa: E402
from llnn_sym.systems import get_system  # noqa: E402
from training.config import load_config  # noqa: E402
from training.datasets import RECIPES, _recipe, generate, smooth, system_mirror  # noqa: E402
from training.run_folder import read_config  # noqa: E402
from training.validate import Case, paper_case, relative_errors, simulate_truth  # noqa: E402

MODELS = ("llnn", "pod-galerkin", "qm-galerkin", "opinf", "linear")
CONFIGS = ROOT / "training" / "configs"
#: config of a system without its own training/configs/<name>.toml: this one with n, m, system set
FALLBACK_CONFIG = CONFIGS / "five_dof.toml"
TRUTH_TOLERANCES = dict(rtol=1e-10, atol=1e-12)
ROM_TOLERANCES = dict(rtol=1e-8, atol=1e-10)
#: --quick: a tiny version for tests
QUICK = dict(overrides=["data.series=6", "train.epochs=2", "train.rollout_seconds=0.0"],
             regularizers=(1e-6, 1e-2, 1.0), validation_series=2)


def cvodes(system: MechanicalSystem, case: Case, tolerances=TRUTH_TOLERANCES):
    """q, qdot (N, n) of ``system`` on ``case`` by llnn_sym.integrate.simulate (CVODES)."""
    traj = simulate(system, t=case.t, u=case.force, y0=(case.q0, case.qdot0), **tolerances)
    return traj.q, traj.qdot


@dataclasses.dataclass(frozen=True)
class Implicit:
    """The truth integrator of a stiff FE model: llnn_sym.implicit (generalized-alpha).

    ``substeps`` steps per sample; Newton tolerance rtol 1e-10 x max|q| + ``atol`` (in the
    units of q: without an absolute floor the test fails on round-off when a nearly
    single-mode motion passes through q ~ 0, measured on beam-335). The error of the result is
    estimated by Richardson, ||q_s - q_{s/2}||_F / ||q_s||_F / 3 (second order), see
    :meth:`error_estimate`.
    """

    substeps: int
    atol: float

    def __call__(self, system: MechanicalSystem, case: Case):
        return self.run(system, case, self.substeps)

    def run(self, system: MechanicalSystem, case: Case, substeps: int):
        sol = integrate_implicit(system, lambda t: np.asarray(case.force(t), float)[None], case.t,
                                 case.q0[None], case.qdot0[None], substeps=substeps, atol=self.atol)
        return sol.q[0], sol.qdot[0]

    def error_estimate(self, system: MechanicalSystem, case: Case, q: np.ndarray) -> float:
        """Richardson estimate of the global q error of ``q`` (this integrator's result)."""
        return global_error(q, self.run(system, case, self.substeps // 2)[0]) / 3.0


@dataclasses.dataclass(frozen=True)
class SystemSpec:
    """A benchmark system.

    Attributes
    ----------
    system : str
        The truth, a :func:`llnn_sym.systems.get_system` name.
    recipe : str
        The training recipe (training/datasets.py RECIPES); the held-out cases are outside it.
    config : str or None
        The L-LNN config, a file in training/configs/; missing (or None): FALLBACK_CONFIG with
        model.n, model.m (= ``m``), data.system, data.recipe and data.series (the recipe's) set.
    m : int
        Latent size when no config sets it.
    held_out : HeldOut or GlobalHeldOut
    simulate_truth : callable (system, case) -> (q, qdot)
        The truth integrator (also used for the n-sized linearized model): CVODES by
        default; a stiff FE model uses :class:`Implicit`.
    paper : bool
        Also score the paper's validation case (training/validate.py metric).
    stiff : bool
        The ROMs are stiff (a fine FE mesh): OpInf is integrated by BDF instead of DOP853.
    plot_case : str
        The held-out case ``--plot`` draws.
    also_recipes : tuple of str
        Other training recipes a config may use with these held-out cases (beams: ``modal-8``,
        the ``modal`` series plus 8-mode ones; its loads reach the out-of-band frequencies).
    """

    system: str
    recipe: str
    config: str | None
    m: int
    held_out: HeldOut | GlobalHeldOut
    simulate_truth: Callable = cvodes
    paper: bool = False
    stiff: bool = False
    plot_case: str = "modal-decay"
    also_recipes: tuple[str, ...] = ()

    def truth(self) -> MechanicalSystem:
        return get_system(self.system)


BEAM_RECIPE = RECIPES["beam-N"]["modal"]
#: beams on the ``modal`` recipe: point load at 0.35 L (training: modal loads), levels in the
#: nonlinear regime (peak deflections 0.6-2 h measured on beam-17, benchmarks/RESULTS.md)
BEAM_HELD_OUT = GlobalHeldOut(BEAM_RECIPE, point=0.35, level=35.0, band_factors=(1.2, 1.5), slow_level=2.0,
                              slow_factors=(0.2, 0.35), chirp_level=0.2, chirp=(0.5, 1.3), static_peak=1.0,
                              modal_peak=1.5)
#: the duffing-50 chain on the ``global`` recipe: the point load on the last mass; levels and
#: peaks just above the recipe's (loads 0.01-0.1, initial peaks <= 0.2; its responses peak at
#: 0.13-0.29), not in the strongly nonlinear regime where no 8-dimensional ROM holds the response
CHAIN_HELD_OUT = GlobalHeldOut(RECIPES["duffing-N"]["global"], point=1.0, level=0.3, band_factors=(1.2, 1.5),
                               slow_level=0.15, slow_factors=(0.2, 0.35), chirp_level=0.1, chirp=(0.5, 1.3),
                               static_peak=0.25, modal_peak=0.3)
#: generalized-alpha steps per sample of the beams' truth (dt = T1 / 50; Richardson error estimates in
#: benchmarks/RESULTS.md), Newton atol 1e-12 m (1e-9 h)
BEAM_TRUTH = Implicit(substeps=32, atol=1e-12)


def _beam(elements: int) -> SystemSpec:
    return SystemSpec(f"beam-{elements}", "modal", f"beam_{elements}.toml", 8, BEAM_HELD_OUT, BEAM_TRUTH,
                      stiff=True, also_recipes=("modal-8",))


#: The systems (a new one is one entry).
SYSTEMS: dict[str, SystemSpec] = {
    "five-dof": SystemSpec("five-dof", "paper", "five_dof.toml", 4,
                           HeldOut(forced=(-1,), band=5.0, amplitude=1.0, shape_peak=0.5, rough=True), paper=True,
                           plot_case="rough-decay"),
    "duffing-50-paper": SystemSpec("duffing-50", "paper", None, 8,
                                   HeldOut(forced=(-1,), band=5.0, amplitude=1.0, shape_peak=1.0)),
    "duffing-50-global": SystemSpec("duffing-50", "global", "duffing_50.toml", 8, CHAIN_HELD_OUT),
    "beam-17": _beam(17),
    "beam-67": _beam(67),
    "beam-335": _beam(335),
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


def _sizes_arg(text: str) -> list[int]:
    try:
        sizes = [int(k) for k in text.split(",") if k.strip()]
    except ValueError:
        sizes = [0]
    if any(k < 1 for k in sizes):
        raise UserError(f"--floor {text!r}: expected comma-separated positive latent sizes, e.g. 4,8")
    return sizes


def config_for(name: str, spec: SystemSpec, path: str | None, m: str | None, quick: bool):
    """(config path, overrides, RunConfig) of a system's L-LNN training and its data."""
    overrides = list(QUICK["overrides"]) if quick else []
    if path is None and spec.config is not None and (CONFIGS / spec.config).is_file():
        path = str(CONFIGS / spec.config)
    if path is None:
        path = str(FALLBACK_CONFIG)
        series = _recipe(spec.system, spec.recipe)[1].series
        overrides = [f"model.n={spec.truth().n}", f"model.m={spec.m}", f'data.system="{spec.system}"',
                     f'data.recipe="{spec.recipe}"', f"data.series={series}", *overrides]
    if m is not None:
        overrides.append(f"model.m={int(m)}")
    cfg = load_config(path, overrides)
    _check_data(f"config {path}", cfg, spec)
    return path, overrides, cfg


def _check_data(where: str, cfg, spec: SystemSpec):
    if cfg.data.system != spec.system or cfg.data.recipe not in (spec.recipe, *spec.also_recipes):
        raise UserError(f"{where}: data.system, data.recipe = {cfg.data.system!r}, {cfg.data.recipe!r}; "
                        f"the held-out cases of this entry need {spec.system!r} and recipe "
                        f"{' or '.join(repr(r) for r in (spec.recipe, *spec.also_recipes))}")


# --------------------------------------------------------------------------- models
#: systems up to this size also report per-DOF errors (``e_q``, the validate.py metric)
PER_DOF_UP_TO = 10


def _errors(q_true, v_true, q, v) -> dict:
    out = dict(global_e_q=global_error(q_true, q), worst_active_e_q=_worst(q_true, q),
               global_e_qdot=global_error(v_true, v), worst_active_e_qdot=_worst(v_true, v))
    if q_true.shape[1] <= PER_DOF_UP_TO:
        out["e_q"] = relative_errors(q_true, q).tolist()
    return out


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


def _rss_mb() -> float:
    """This process's resident set size now (MB), from /proc/self/statm."""
    return int(Path("/proc/self/statm").read_text().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def in_child(fn: Callable[[], dict]) -> tuple[dict, float, float]:
    """``fn()`` in a forked child: (its result, the child's peak RSS in MB, this process's RSS at the fork).

    The child shares this process's memory (the data and truth runs) copy-on-write; its
    peak (``os.wait4``'s ru_maxrss) counts the inherited pages it touches plus what the fit
    and the simulations allocate (measured: a 200 MB allocation in a child forked at 176 MB
    RSS peaked at 318 MB, so inherited pages it never touches are not counted).
    """
    start_rss = _rss_mb()
    read, write = os.pipe()
    sys.stdout.flush(), sys.stderr.flush()
    pid = os.fork()
    if pid == 0:  # the child: never returns
        os.close(read)
        try:
            payload = pickle.dumps((True, fn()))
        except BaseException as exc:  # noqa: BLE001 -- reported by the parent
            payload = pickle.dumps((False, f"{type(exc).__name__}: {exc}"))
        with os.fdopen(write, "wb") as out:
            out.write(payload)
        os._exit(0)
    os.close(write)
    with os.fdopen(read, "rb") as inp:
        payload = inp.read()
    _, _, usage = os.wait4(pid, 0)
    if not payload:
        raise RuntimeError("the baseline's child process died without a result (out of memory?)")
    ok, value = pickle.loads(payload)
    if not ok:
        raise RuntimeError(f"baseline failed in its child process: {value}")
    return value, usage.ru_maxrss / 1024, start_rss  # ru_maxrss: KiB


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


def llnn_entry(run: str, truth, cases, truth_runs, paper, trained: dict | None, keep) -> dict:
    """The L-LNN's CasADi rebuild (equal to the torch model to ~1e-15, see llnn export) on the
    cases, by CVODES BDF like POD-Galerkin: adaptive and stiff-safe, and much faster than
    scipy's solve_ivp stepping the torch model; per case also :func:`static_corrected`'s errors."""
    from llnn_sym.rom import rom_from_run

    run_dir = _resolve(run)
    rom = rom_from_run(run_dir, sym="SX")
    metrics = trained["metrics"] if trained else json.loads((Path(run_dir) / "metrics.json").read_text())
    entry = dict(model="llnn", n=rom.n, m=rom.m, state_dim=2 * rom.m,
                 train_s=metrics.get("train_seconds"),
                 peak_rss_mb=trained["peak_rss_mb"] if trained else None,
                 details=dict(run=str(run), epochs=metrics.get("epochs"), best_epoch=metrics.get("best_epoch"),
                              selected_on=metrics.get("selected_on"),
                              wall_s=trained["wall_s"] if trained else None,
                              integrator="CVODES BDF, rtol 1e-8, atol 1e-10",
                              projection=projection_errors(rom.round_trip, truth_runs)))
    return _scored(entry, _guarded(lambda c: cvodes(rom, c, ROM_TOLERANCES)), cases, truth_runs, paper, keep,
                   static_corrected(truth, rom))


def static_corrected(truth, rom):
    """:func:`_scored`'s ``more`` for a ROM of a constant-mass truth: per case the errors of its
    q + R f (llnn_sym.recovery) as ``static_correction``; None for any other truth."""
    try:
        correct = StaticCorrection(truth, rom)
    except (ValueError, np.linalg.LinAlgError):  # no constant-mass form, or J0^T K0 J0 singular
        return None

    def more(case, q, q_true):
        if not np.isfinite(q).all():
            return {}
        q_c = q + correct(np.stack([np.asarray(case.force(t), float) for t in case.t]))
        return dict(static_correction=dict(global_e_q=global_error(q_true, q_c), worst_active_e_q=_worst(q_true, q_c)))
    return more


def _resolve(run: str):
    from llnn_sym.specs import resolve_run_dir

    return resolve_run_dir(run)


def _scored(entry: dict, simulate_case, cases, truth_runs, paper, keep=None, more=None) -> dict:
    """``entry`` with the errors of ``simulate_case`` on every case (and the fields of
    ``more(case, q, q_true)``); q of the case ``keep`` in "_q"."""
    entry["cases"] = {}
    for name, case in cases.items():
        (q, v), seconds = timed(simulate_case, case)
        entry["cases"][name] = dict(**_errors(*truth_runs[name], q, v), simulate_s=seconds,
                                    **(more(case, q, truth_runs[name][0]) if more else {}))
        if name == keep:
            entry["_q"] = q
    if paper is not None:
        case, (q_true, v_true) = paper
        q, v = simulate_case(case)
        entry["paper_case"] = dict(e_q=relative_errors(q_true, q).tolist(), e_qdot=relative_errors(v_true, v).tolist())
    return entry


def projection_errors(reconstruct, truth_runs) -> dict:
    """Per case, the errors of the truth's own projection ``reconstruct(q)`` (T, n) -> (T, n) on a
    ROM's coordinates: the best any ROM on them can do (``global_e_q``, ``worst_active_e_q``)."""
    out = {}
    for name, (q, _) in truth_runs.items():
        p = reconstruct(q)
        out[name] = dict(global_e_q=global_error(q, p), worst_active_e_q=_worst(q, p))
    return out


def own_pod_floor(truth_runs, m: int) -> dict:
    """Per case, the errors of the case's OWN best m-dim subspace (the first m singular vectors of its
    truth q, uncentered): how far m coordinates are from the motion when the basis is not the limit."""
    def own(q):
        u, s, vt = np.linalg.svd(q, full_matrices=False)
        return (u[:, :m] * s[:m]) @ vt[:m]
    return projection_errors(own, truth_runs)


def galerkin_entry(truth, train, m: int, truth_runs, score) -> dict:
    """POD-Galerkin of size m: fit (timed) and score (CVODES, BDF).

    ``details.projection``: per case, the errors of the truth's own projection on the basis,
    q_s + Phi Phi^T (q - q_s) (the best any ROM in that subspace can do).
    """
    basis, fit_s = timed(pod_basis, train.q, m)
    rom, build_s = timed(galerkin_rom, truth, basis)
    entry = dict(model="pod-galerkin", n=truth.n, m=m, state_dim=2 * m, train_s=fit_s + build_s,
                 details=dict(pod_energy_captured=basis.captured(),
                              projection=projection_errors(lambda q: basis.reconstruct(basis.project(q)), truth_runs),
                              integrator="CVODES BDF, rtol 1e-8, atol 1e-10"))
    return score(entry, _guarded(lambda c: cvodes(rom, c, ROM_TOLERANCES)), static_corrected(truth, rom))


def qm_galerkin_entry(truth, train, m: int, truth_runs, score) -> dict:
    """Galerkin of size m on the quadratic manifold of the training q (llnn_sym.manifold: the
    same POD subspace as pod-galerkin plus Theta k(z) fitted to the rest), true physics.
    ``details.projection``: the truth's own projection q -> D(E q) per case."""
    manifold, fit_s = timed(QuadraticManifold.fit, train.q, m)
    rom, build_s = timed(manifold_galerkin_rom, truth, manifold)
    entry = dict(model="qm-galerkin", n=truth.n, m=m, state_dim=2 * m, train_s=fit_s + build_s,
                 details=dict(projection=projection_errors(lambda q: manifold.reconstruct(manifold.project(q)),
                                                           truth_runs),
                              integrator="CVODES BDF, rtol 1e-8, atol 1e-10"))
    return score(entry, _guarded(lambda c: cvodes(rom, c, ROM_TOLERANCES)), static_corrected(truth, rom))


def opinf_entry(truth, train, val, m: int, quick: bool, method: str, score) -> dict:
    kw = dict(regularizers=QUICK["regularizers"], max_validation_series=QUICK["validation_series"]) if quick else {}
    rom, fit_s = timed(fit_opinf, train, val, 2 * m, method=method, **kw)
    entry = dict(model="opinf", n=truth.n, m=m, state_dim=rom.r, train_s=fit_s,
                 details=dict(structure=rom.structure, regularizer=rom.regularizer, input_rank=rom.inputs.shape[1],
                              input_dofs=rom.input_dofs(), selection=rom.selection,
                              integrator=f"opinf predict: scipy solve_ivp {method}, rtol 1e-8, atol 1e-10"))
    return score(entry, lambda c: rom.simulate(c.t, c.force, c.q0, c.qdot0))


def linear_entry(truth, spec: SystemSpec, score) -> dict:
    lin, fit_s = timed(linearized_system, truth)
    entry = dict(model="linear", n=truth.n, m=truth.n, state_dim=2 * truth.n, train_s=fit_s,
                 details=dict(linearized_at="q = 0", integrator=_describe(spec.simulate_truth)))
    return score(entry, _guarded(lambda c: spec.simulate_truth(lin, c)))


def _describe(integrator) -> str:
    if isinstance(integrator, Implicit):
        return f"generalized-alpha (llnn_sym.implicit), {integrator.substeps} steps per sample, Newton atol {integrator.atol:g}"
    return "CVODES BDF, rtol 1e-10, atol 1e-12"


# --------------------------------------------------------------------------- one system
def run_system(name: str, spec: SystemSpec, args) -> dict:
    truth = spec.truth()
    run = args.run.get(name) or f"pretrained:{spec.system}"
    if args.evaluate and "llnn" in args.models:  # the baselines get the data the run was trained on
        config, overrides, cfg = None, None, read_config(run)
        _check_data(f"run {run}", cfg, spec)
    else:
        config, overrides, cfg = config_for(name, spec, args.config.get(name), args.m.get(name), args.quick)
    m = cfg.model.m
    d = cfg.data
    _log(f"{name}: data ({d.recipe}, {d.series} series)")
    data, gen_s = timed(generate, d.system, series=d.series, recipe=d.recipe, noise=d.noise, seed=d.seed,
                        progress=False)
    if d.smooth:
        data = smooth(data, d.smooth)
    train, val = data.split(d.validation_fraction, seed=d.seed)
    if cfg.train.mirror:  # the baselines' training data are the L-LNN's: the series and their mirror images
        train = train.mirrored(system_mirror(d.system))

    cases = spec.held_out.cases(truth, short=args.quick)
    truth_runs, truth_s, truth_error = {}, {}, {}
    for case_name, case in cases.items():
        _log(f"{name}: truth of {case_name}")
        truth_runs[case_name], truth_s[case_name] = timed(spec.simulate_truth, truth, case)
        if isinstance(spec.simulate_truth, Implicit) and args.truth_check:
            truth_error[case_name] = spec.simulate_truth.error_estimate(truth, case, truth_runs[case_name][0])
    paper = None
    if spec.paper and not args.quick:
        pcase = paper_case(spec.system)
        paper = (pcase, simulate_truth(spec.system, pcase))

    out = dict(system=name, truth=spec.system, n=truth.n, m=m,
               data=dict(recipe=d.recipe, series=d.series, train_series=train.series, mirrored=cfg.train.mirror,
                         validation_series=val.series, generate_s=gen_s),
               truth_integrator=_describe(spec.simulate_truth), truth_s=truth_s,
               truth_peak=_peaks(truth, truth_runs), cases={k: c.description for k, c in cases.items()},
               models=[])
    out["own_pod_floor"] = own_pod_floor(truth_runs, m)
    if truth_error:
        out["truth_error_estimate"] = truth_error
    if paper is not None:
        out["paper_case"] = paper[0].description
    keep = spec.plot_case if args.plot else None
    score = lambda entry, sim, more=None: _scored(entry, sim, cases, truth_runs, paper, keep, more)  # noqa: E731
    baselines = dict(
        pod_galerkin=lambda size: galerkin_entry(truth, train, size, truth_runs, score),
        qm_galerkin=lambda size: qm_galerkin_entry(truth, train, size, truth_runs, score),
        opinf=lambda: opinf_entry(truth, train, val, m, args.quick, "BDF" if spec.stiff else "DOP853", score),
        linear=lambda: linear_entry(truth, spec, score))
    for model in args.models:
        _log(f"{name}: {model}")
        if model == "llnn":
            trained = None
            if not args.evaluate:
                work = args.out / name
                work.mkdir(parents=True, exist_ok=True)
                data.save(work / "data.npz")
                run = work / "llnn"
                trained = train_llnn(config, overrides, work / "data.npz", run)
            out["models"].append(llnn_entry(str(run), truth, cases, truth_runs, paper, trained, keep))
            continue
        key = model.replace("-", "_")
        jobs = [lambda size=size, key=key: baselines[key](size) for size in _sizes(m, args.floor)] \
            if model.endswith("galerkin") else [baselines[model]]
        for job in jobs:
            entry, peak, start = in_child(job)
            entry["peak_rss_mb"] = peak
            entry["details"]["rss_at_fork_mb"] = start
            out["models"].append(entry)
    if args.plot:
        from reach_plots import plot_system

        for path in plot_system(out, truth, cases[spec.plot_case], truth_runs[spec.plot_case][0], args.plot):
            _log(f"{name}: wrote {path}")
    for entry in out["models"]:
        entry.pop("_q", None)
    return out


def _sizes(m: int, floor: list[int]) -> list[int]:
    """POD-Galerkin sizes: m, then the --floor sizes not equal to m."""
    return [m, *[k for k in floor if k != m]]


def _peaks(truth, truth_runs) -> dict:
    """Per case: the truth's peak displacement over the displacement scale (a beam: |w| / h)."""
    structure = Structure.of(truth)
    return {k: float(np.abs(q[:, structure.response]).max() / structure.scale) for k, (q, _) in truth_runs.items()}


def _log(text: str):
    print(f"[reach] {text} ({time.strftime('%H:%M:%S')})", file=sys.stderr, flush=True)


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
            if any("static_correction" in e for e in mdl["cases"].values()):
                fixed = [mdl["cases"].get(c, {}).get("static_correction") for c in case_names]
                lines.append("| " + " | ".join([s["system"], f"{mdl['model']} + R f", "", "", "", ""] + [
                    "-" if e is None else f"{e['global_e_q']:.3g} / {e['worst_active_e_q']:.3g}" for e in fixed]) + " |")
    lines += ["", "| system | truth | data (s) | truth integrator | truth (s) per case | truth peak / scale per case |",
              "|---|---|---|---|---|---|"]
    lines += [f"| {s['system']} | {s['truth']} ({s['data']['recipe']}, {s['data']['series']} series) | "
              f"{s['data']['generate_s']:.1f} | {s['truth_integrator']} | "
              f"{', '.join(f'{v:.1f}' for v in s['truth_s'].values())} | "
              f"{', '.join(f'{v:.2f}' for v in s['truth_peak'].values())} |" for s in result["systems"]]
    lines += ["", "floors, global / worst active e_q: the truth projected on each ROM's coordinates, and on each "
              "case's own best m-dim subspace:", "", "| system | coordinates | " + " | ".join(case_names) + " |",
              "|---|---|" + "---|" * len(case_names)]
    cell = lambda e: "-" if e is None else f"{e['global_e_q']:.3g} / {e['worst_active_e_q']:.3g}"  # noqa: E731
    for s in result["systems"]:
        rows = [(f"own POD-{s['m']} of each case", s["own_pod_floor"])]
        rows += [(f"{mdl['model']} (m = {mdl['m']})", mdl["details"]["projection"])
                 for mdl in s["models"] if "projection" in mdl["details"]]
        lines += [f"| {s['system']} | {label} | " + " | ".join(cell(floor.get(c)) for c in case_names) + " |"
                  for label, floor in rows]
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
    parser.add_argument("--floor", default="", metavar="M[,M...]",
                        help="also POD-Galerkin ROMs of these sizes (the linear floor; also for qm-galerkin), e.g. 4,8")
    parser.add_argument("--truth-check", action="store_true",
                        help="estimate the implicit truth's error per case (Richardson: one more run at half the steps)")
    parser.add_argument("--plot", type=Path, metavar="DIR",
                        help="PNGs per system: the deformed structure at a few instants and the midspan over "
                             "time, truth vs each model, on the system's plot case")
    parser.add_argument("--json", action="store_true", help="print the results as one JSON object")
    args = parser.parse_args(argv)
    try:
        args.floor = _sizes_arg(args.floor)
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
