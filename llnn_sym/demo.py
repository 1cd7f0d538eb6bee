"""``llnn demo [--out DIR]``: the whole story on the built-in two-dof default, in a few minutes.

:func:`run_demo` runs, one line per step with its wall time:

1. the model: ``pretrained:two-dof``, or, when no such model is shipped, a short
   training run of ``training/configs/two_dof.toml`` (time budget, default 60 s);
2. validation on the paper's case, Algorithm 2 errors next to the paper's;
3. export to CasADi functions and compiled C, verified against torch and the
   library against CasADi (``export.folder.export_rom``);
4. equilibria of ROM and truth, matched, and the linearization (natural
   frequencies, damping ratios) at the stable wells (``llnn_sym.compare``);
5. the ``snap-through`` MPC with the ROM as prediction model on the TRUE plant
   (``llnn_sym.closed_loop``, the scenario's settings), skipped with the
   reason if that is not available;
6. the HTML report (:func:`llnn_sym.report.write_report`).

It ends with a summary table, writes ``DIR/summary.json`` and prints the report's path.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .compare import compare, energy_grids
from .errors import UserError
from .report import PAPER_ERRORS, Step, validate_paper_case, write_report
from .specs import load_model, pretrained_names, resolve_run_dir

DEFAULT_MODEL = "pretrained:two-dof"
DEFAULT_OUT = Path("demo-output")
TRUTH = "two-dof"
SCENARIO = "snap-through"
#: the short training run when no pretrained model is shipped: the shipped config, a time
#: budget, and a 10x larger learning rate than its 1e-4 (better after a minute of training)
SHORT_RUN_OVERRIDES = ("train.lr=1e-3", "train.early_stopping_patience=0")
#: the demo's snap-through: the scenario's defaults (real-time iteration, 10 x 0.3 s) for 20
#: periods (6 s; it settles in ~2 s); ~2 s with a paper-size ROM.
DEMO_MPC_STEPS = 20


@dataclasses.dataclass(frozen=True)
class DemoResult:
    """What :func:`run_demo` produced.

    Attributes
    ----------
    report : Path
        ``out/report.html``.
    steps : tuple of Step
    summary : dict
        The numbers of each step (also in ``out/summary.json``).
    """

    report: Path
    steps: tuple
    summary: dict


def two_dof_config() -> Path:
    """The shipped two-dof training config (``training/configs/two_dof.toml``)."""
    import training

    return Path(training.__file__).parent / "configs" / "two_dof.toml"


def train_short_run(run_dir, seconds: float = 60.0, overrides: Sequence[str] = (), progress: bool = True) -> Path:
    """Train the two-dof config for ``seconds`` (time budget) into ``run_dir``.

    ``overrides`` (``TABLE.KEY=VALUE``) come after :data:`SHORT_RUN_OVERRIDES`
    and the budget, so they win.
    """
    from training.config import load_config
    from training.trainer import train

    cfg = load_config(two_dof_config(), [*SHORT_RUN_OVERRIDES, f"train.time_budget_s={seconds}", *overrides])
    return train(cfg, run_dir, progress=progress).run_dir


class _Pipeline:
    """Numbered steps: a line when each starts and one with its result and wall time."""

    def __init__(self, total: int):
        self.total = total
        self.steps: list[Step] = []

    @contextlib.contextmanager
    def step(self, name: str):
        note = {"result": "", "ok": True}
        print(f"[{len(self.steps) + 1}/{self.total}] {name} ...", flush=True)
        tic = time.perf_counter()
        yield note
        seconds = time.perf_counter() - tic
        self.steps.append(Step(name, seconds, note["result"], note["ok"]))
        print(f"      {'' if note['ok'] else 'SKIPPED: '}{note['result']}  ({seconds:.1f} s)", flush=True)


def _vec(v, digits: int = 3) -> str:
    return "(" + ", ".join(f"{x:.{digits}f}" for x in np.ravel(v)) + ")"


def _snap_through(model, steps: int):
    """(result, summary) of the snap-through scenario, or (None, reason it was skipped)."""
    try:
        from .closed_loop import SCENARIOS, run_scenario
    except ImportError as exc:
        return None, f"llnn_sym.closed_loop is not importable ({exc})"
    if SCENARIOS.get(SCENARIO) is None:
        return None, f"llnn_sym.closed_loop has no {SCENARIO!r} scenario"
    try:
        return run_scenario(model, SCENARIO, progress=True, steps=steps), None
    except (UserError, RuntimeError) as exc:  # RuntimeError: a CasADi / IPOPT failure
        return None, f"the MPC could not run on this model: {str(exc).strip().splitlines()[-1]}"


def run_demo(
    out=DEFAULT_OUT,
    *,
    model: str | None = None,
    train_seconds: float = 60.0,
    train_overrides: Sequence[str] = (),
    mpc_steps: int = DEMO_MPC_STEPS,
    starts: int = 64,
    resolution: int = 61,
) -> DemoResult:
    """Run the demo pipeline into ``out`` (see the module docstring).

    Parameters
    ----------
    out : path
        Output folder (created).
    model : str, optional
        A two-dof run folder or ``pretrained:NAME``; default ``pretrained:two-dof``,
        or a short training run if that is not shipped.
    train_seconds : float
        Time budget of that training run.
    train_overrides : sequence of str
        Further ``TABLE.KEY=VALUE`` overrides of the training config.
    mpc_steps : int
        Control periods of the snap-through MPC (the scenario's settings).
    starts, resolution : int
        Newton starts of the equilibrium search; energy grid points per axis.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    pipe = _Pipeline(6)
    summary: dict = {}

    with pipe.step("model") as note:
        if model is None and DEFAULT_MODEL.split(":", 1)[1] in pretrained_names():
            model = DEFAULT_MODEL
        if model is None:
            print(f"      no pretrained model {DEFAULT_MODEL} is shipped in this installation: training "
                  f"a short two-dof run ({train_seconds:g} s budget) instead; its errors are far from "
                  "a fully trained model's", flush=True)
            run_dir = train_short_run(out / "run", train_seconds, train_overrides)
            metrics = json.loads((run_dir / "metrics.json").read_text())
            note["result"] = (f"trained {run_dir}: {metrics['epochs']} epochs in {metrics['train_seconds']:.0f} s, "
                              f"best validation loss {metrics['best_val_loss']:.3g} (no pretrained model shipped)")
            source = str(run_dir)
        else:
            run_dir = resolve_run_dir(model)
            note["result"] = model if Path(model) == run_dir else f"{model} ({run_dir})"
            source = model
        rom = load_model(run_dir)
        truth = load_model(f"truth:{TRUTH}")
        if rom.n != truth.n:
            raise UserError(f"--model {model}: the demo needs a two-dof model (n = 2), this one has n = {rom.n}")
        summary["model"] = {"spec": source, "run_dir": str(run_dir), "n": rom.n, "m": rom.m}

    with pipe.step("validate on the paper's case (Algorithm 2)") as note:
        validation = validate_paper_case(rom, truth)
        paper = PAPER_ERRORS[TRUTH]
        note["result"] = (f"e_q = {_vec(validation.e_q)} (paper {_vec(paper['e_q'])}), "
                          f"e_qdot = {_vec(validation.e_qdot)} (paper {_vec(paper['e_qdot'])})")
        summary["validation"] = {"e_q": validation.e_q.tolist(), "e_qdot": validation.e_qdot.tolist(),
                                 "paper_e_q": list(paper["e_q"]), "paper_e_qdot": list(paper["e_qdot"])}

    with pipe.step("export to CasADi and compiled C (verified)") as note:
        from export.folder import export_rom

        # without the derivative units: nothing in the demo differentiates the library, and
        # they are most of the compile time (see the README's "Differentiable C library")
        exported = export_rom(run_dir, out / "rom", derivatives=False, batch=None)  # what the demo uses
        torch_diff = max(exported.torch_difference.values())
        lib_diff = max(exported.library_difference.values()) if exported.library_difference else None
        c_text = (f"C library vs CasADi {lib_diff:.1e}" if lib_diff is not None
                  else f"C: {exported.c.message if exported.c else 'not generated'}")
        note["result"] = (f"{exported.rom_dir}: {len(exported.torch_difference)} functions, "
                          f"max rel. difference vs torch {torch_diff:.1e}, {c_text}")
        summary["export"] = {"rom_dir": str(exported.rom_dir), "torch_max_relative_difference": torch_diff,
                             "library_max_relative_difference": lib_diff, "seconds": exported.seconds}

    with pipe.step("equilibria and linearization at the wells, ROM vs truth") as note:
        comparison = compare(rom, truth, starts=starts)
        stable = [m for m in comparison.matches if m.truth_modes is not None and m.rom_modes is not None]
        wn_err = [float(np.max(np.abs(m.rom_modes.wn - m.truth_modes.wn) / m.truth_modes.wn))
                  for m in stable if m.rom_modes.wn.size == m.truth_modes.wn.size]
        found = sum(m.rom is not None and m.rom.stability == m.truth.stability for m in comparison.matches)
        note["result"] = (f"{found}/{len(comparison.matches)} true equilibria found with their class, "
                          f"{len(comparison.unmatched)} extra; wells linearized: {len(stable)}"
                          + (f", natural frequencies within {max(wn_err):.1%}" if wn_err else ""))
        summary["equilibria"] = {**comparison.to_dict(), "wn_max_relative_error": max(wn_err) if wn_err else None}

    with pipe.step(f"{SCENARIO} MPC with the ROM on the true plant") as note:
        mpc, skipped = _snap_through(rom, mpc_steps)
        if mpc is None:
            note.update(result=skipped, ok=False)
            summary["mpc"] = {"skipped": skipped}
        else:
            s = mpc[1]
            note["result"] = (f"final q = {_vec(s['final_q'])} (target (-1, -1)), max |u| {s['max_abs_u']:.2f}, "
                              f"median solve {1e3 * s['solve_time_median_s']:.1f} ms per {s['control_period_s']:g} s "
                              f"period (real-time factor {s['real_time_factor']:.2f}), {s['failed_solves']} failed solves")
            summary["mpc"] = s

    with pipe.step("energy contours and the HTML report") as note:
        grids = energy_grids(rom, truth, resolution=resolution)
        report = write_report(rom, out, truth=TRUTH, mpc=mpc, mpc_skipped=skipped, validation=validation,
                              comparison=comparison, grids=grids, steps=tuple(pipe.steps), source=source,
                              title=f"llnn demo: {source} vs the true two-dof system")
        note["result"] = str(report)
    summary["steps"] = [dataclasses.asdict(s) for s in pipe.steps]
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=float) + "\n")
    return DemoResult(report, tuple(pipe.steps), summary)


def format_summary(steps: Sequence[Step]) -> str:
    """The steps as a fixed-width table (step, seconds, result)."""
    width = max(len(s.name) for s in steps)
    lines = [f"{'step':<{width}}  {'s':>6}  result", f"{'-' * width}  {'-' * 6}  {'-' * 40}"]
    lines += [f"{s.name:<{width}}  {s.seconds:6.1f}  {'' if s.ok else 'SKIPPED: '}{s.result}" for s in steps]
    lines.append(f"{'total':<{width}}  {sum(s.seconds for s in steps):6.1f}")
    return "\n".join(lines)


# --------------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, metavar="DIR",
                        help=f"output folder (default {DEFAULT_OUT}/)")
    parser.add_argument("--model", metavar="SPEC",
                        help=f"a two-dof run folder or pretrained:NAME (default {DEFAULT_MODEL}, "
                             "or a short training run when it is not shipped)")
    parser.add_argument("--train-seconds", type=float, default=60.0, metavar="S",
                        help="time budget of that training run (default 60)")
    parser.add_argument("--train-set", action="append", default=[], metavar="TABLE.KEY=VALUE",
                        help="override a key of the training config of that run")
    parser.add_argument("--mpc-steps", type=int, default=DEMO_MPC_STEPS, metavar="K",
                        help=f"snap-through MPC control periods of 0.3 s (default {DEMO_MPC_STEPS})")
    parser.add_argument("--starts", type=int, default=64, help="Newton starts for the equilibria (default 64)")
    parser.add_argument("--resolution", type=int, default=61, help="energy grid points per axis (default 61)")


def main(args: argparse.Namespace) -> int:
    if args.mpc_steps < 1:
        raise UserError(f"--mpc-steps must be >= 1, got {args.mpc_steps}")
    tic = time.perf_counter()
    result = run_demo(args.out, model=args.model, train_seconds=args.train_seconds,
                      train_overrides=args.train_set, mpc_steps=args.mpc_steps, starts=args.starts,
                      resolution=args.resolution)
    print()
    print(format_summary(result.steps))
    print(f"\ndone in {time.perf_counter() - tic:.0f} s. Report: {result.report.resolve()}")
    return 0
