"""Reproduce the paper's section 4: train every experiment for several seeds, compare with the paper.

    python benchmarks/reproduce_paper.py --out DIR [--runs-dir DIR] [--seeds 0,1,2]
        [--experiments two-dof,two-dof-noisy,five-dof,five-dof-noisy] [--quick]
        [--workers K | --ray ADDRESS]
    python benchmarks/reproduce_paper.py --out DIR --evaluate pretrained:two-dof,pretrained:five-dof

Each experiment is the shipped config (``training/configs/two_dof.toml`` or
``five_dof.toml``) plus overrides, trained with ``training.trainer.train`` for
each seed (``train.seed``; the data seed stays the config's), then Algorithm 2
(``training.validate.validate``) on the paper's validation case:

- ``two-dof``: the config as shipped;
- ``two-dof-noisy``: ``data.noise=0.05 data.smooth=21 train.epochs=200`` (5 % noise on the
  data, then the smoothing below; raw, it beats 3 of the paper's 4 means). 200 epochs, not the
  config's 400: on noisy series the selection score sits at the noise floor from epoch ~80
  on, so a longer schedule only widens the range it picks from (RESULTS, "Session 4");
- ``five-dof``: the config as shipped;
- ``five-dof-noisy``: ``data.recipe=noisy data.series=100 data.noise=0.05 data.smooth=81
  train.epochs=300 train.lambda=0.15``: the paper's noisy recipe, then an 81-sample
  Savitzky-Golay filter over every series (``training.datasets.smooth``), trained 300
  epochs (its runs select epochs 130-235) with 3x the clean config's force weight. Our
  addition: trained on the raw noisy data the model fails (paper case e_q1 1.56;
  benchmarks/RESULTS.md, "Noisy data"); 81 samples halve the noise left by 21 and, since
  the filter commutes with the linear part of the equations of motion, keep the physics
  (RESULTS, "Five-dof noisy: a wider smoothing window").

Reported per run: e_q_i and e_qdot_i per DOF; per experiment: their mean and
sample variance (ddof 1) over the seeds, next to the paper's numbers (the paper
quotes variances of order 1e-5 for two-dof and 1e-4 for five-dof). The
inference time-step check validates the same model on the paper case sampled at
dt = 0.01 and dt = 0.02 (the paper: identical to two decimals); they agree to two
decimals when every error differs by less than 0.005.

Outputs in ``--out``: ``table.md`` (also printed), ``results.json`` and one
response plot per run, ``EXPERIMENT-sSEED.png`` (``training.validate.plot``).
Run folders go to ``--runs-dir`` (default ``OUT/runs``) as ``EXPERIMENT-sSEED``. The
trainings are one sweep (``training.sweep``, as ``llnn sweep``): each run one job of one
CPU, ``--workers`` local processes at once (default one per core) or Ray tasks
(``--ray ADDRESS``); the evaluations follow, in this process. A folder whose metrics.json
has a stop reason (a finished run) and whose config.toml is the experiment's is reused
without training (one of another config is refused before any training starts), and an
unfinished one with a checkpoint is resumed, so an interrupted reproduction can be rerun
with the same command.

``--evaluate SPECS`` skips training and evaluates existing run folders or
``pretrained:NAME`` models (experiment from their ``data.system`` and ``data.noise``).

Cost: the full reproduction is 12 trainings of one torch thread each:
~14 min each for two-dof (the shipped 400-epoch run took 869 s; the noisy experiment's
200 epochs half that) and ~12-20 min for five-dof (the shipped 600-epoch run took 993 s;
the noisy recipe's 300 epochs on 100 series ~14 min), 2-3 hours of CPU; with a free core per worker the
wall time is about that divided by ``--workers`` (benchmarks/RESULTS.md, "Sweeps", for what a
shared machine gives); the validations add ~10 s per run. ``--quick`` (2 epochs on 5 series, a 2 s paper case) is a smoke test of
the whole pipeline, a few seconds per run; its numbers mean nothing.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "training" / "configs"
DTS = (0.01, 0.02)
QUICK_OVERRIDES = ("data.series=5", "train.epochs=2", "train.rollout_every=1",
                   "train.rollout_seconds=1.0", "train.checkpoint_every=1")
QUICK_T_END = 2.0

#: the paper's noisy-data errors (section 4, 5 % noise); the clean ones are llnn_sym.report.PAPER_ERRORS
PAPER_NOISY_ERRORS = {
    "two-dof": {"e_q": (0.051, 0.062), "e_qdot": (0.097, 0.083)},
    "five-dof": {"e_q": (0.22, 0.12, 0.12, 0.13, 0.096), "e_qdot": (0.73, 0.18, 0.34, 0.16, 0.035)},
}


@dataclasses.dataclass(frozen=True)
class Experiment:
    """A shipped config with overrides, and the paper's errors for it."""

    name: str
    system: str
    config: Path
    overrides: tuple[str, ...]
    noisy: bool

    @property
    def paper(self) -> dict:
        from llnn_sym.report import PAPER_ERRORS

        return (PAPER_NOISY_ERRORS if self.noisy else PAPER_ERRORS)[self.system]


EXPERIMENTS = {e.name: e for e in (
    Experiment("two-dof", "two-dof", CONFIGS / "two_dof.toml", (), False),
    Experiment("two-dof-noisy", "two-dof", CONFIGS / "two_dof.toml",
               ("data.noise=0.05", "data.smooth=21", "train.epochs=200"), True),
    Experiment("five-dof", "five-dof", CONFIGS / "five_dof.toml", (), False),
    Experiment("five-dof-noisy", "five-dof", CONFIGS / "five_dof.toml",
               ("data.recipe=noisy", "data.series=100", "data.noise=0.05", "data.smooth=81",
                "train.epochs=300", "train.lambda=0.15"), True),
)}


def main(argv=None) -> int:
    """Run the reproduction; returns 0 (the results are in ``--out``)."""
    args = _parser().parse_args(argv)
    from llnn_sym.errors import UserError

    try:
        return _run(args)
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, help="folder for table.md, results.json, plots")
    parser.add_argument("--experiments", default=",".join(EXPERIMENTS),
                        help=f"comma-separated, of {', '.join(EXPERIMENTS)} (default: all)")
    parser.add_argument("--seeds", default="0,1,2", help="train.seed values (default 0,1,2)")
    parser.add_argument("--runs-dir", help="run folders, reused or resumed (default OUT/runs)")
    parser.add_argument("--quick", action="store_true",
                        help="smoke test: 2 epochs on 5 series, 2 s paper case (numbers meaningless)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="TABLE.KEY=VALUE",
                        help="an extra override of every run, e.g. train.epochs=20 (a shortened reproduction)")
    parser.add_argument("--workers", type=int, metavar="K",
                        help="trainings at once on local processes (default: one per core)")
    parser.add_argument("--ray", metavar="ADDRESS",
                        help="train on Ray instead, one task of one CPU per run: auto, HOST:PORT, "
                             "ray://HOST:10001 or local (see `llnn sweep`)")
    parser.add_argument("--evaluate", metavar="SPECS",
                        help="no training: evaluate these comma-separated run folders / pretrained:NAME")
    return parser


def _run(args) -> int:
    from tqdm import tqdm

    from llnn_sym.errors import UserError

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.evaluate:
        jobs = [(None, None, spec) for spec in args.evaluate.split(",")]
    else:
        names = [s.strip() for s in args.experiments.split(",") if s.strip()]
        unknown = [s for s in names if s not in EXPERIMENTS]
        if unknown:
            raise UserError(f"--experiments: unknown {', '.join(unknown)}; expected some of "
                            + ", ".join(EXPERIMENTS))
        try:
            seeds = [int(s) for s in args.seeds.split(",")]
        except ValueError:
            raise UserError(f"--seeds {args.seeds!r}: expected comma-separated integers") from None
        runs_dir = Path(args.runs_dir) if args.runs_dir else out / "runs"
        jobs = [(EXPERIMENTS[n], s, runs_dir / f"{n}-s{s}") for n in names for s in seeds]
        statuses = _train_all(jobs, args)
    runs = []
    bar = tqdm(jobs, desc="evaluate", unit="run", dynamic_ncols=True)
    for exp, seed, target in bar:
        bar.set_postfix_str(str(target if exp is None else target.name))
        model, cfg = _load(target)  # the saved (selected) weights in float64, as `llnn validate` sees them
        if exp is None:
            exp, status = _experiment_of(cfg), "evaluated"
            seed, label = cfg.train.seed, Path(str(target).replace("pretrained:", "pretrained-")).name
        else:
            status, label = statuses[target.name], target.name
        runs.append(dict(experiment=exp.name, seed=seed, run=str(target), status=status,
                         **_evaluate(model, exp.system, out / f"{label}.png", args.quick),
                         **_train_summary(target)))
    bar.close()
    results = dict(quick=args.quick, dts=list(DTS),
                   experiments=_summaries(runs), runs=runs)
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    table = format_table(results)
    (out / "table.md").write_text(table)
    print(table)
    print(f"written: {out / 'table.md'}, {out / 'results.json'}, {len(runs)} plot(s) in {out}")
    return 0


def _load(spec):
    from training.run_folder import load_model

    return load_model(spec)


def _experiment_of(cfg) -> Experiment:
    noisy = cfg.data.noise > 0
    for exp in EXPERIMENTS.values():
        if exp.system == cfg.data.system and exp.noisy == noisy:
            return exp
    from llnn_sym.errors import UserError

    raise UserError(f"a model of data.system = {cfg.data.system!r} has no paper experiment "
                    f"(expected one of {', '.join(sorted({e.system for e in EXPERIMENTS.values()}))})")


def experiment_config(exp: Experiment, seed: int, quick: bool = False, extra: tuple[str, ...] = ()):
    """The resolved :class:`training.config.RunConfig` of one run (``extra``: ``--set`` overrides)."""
    from training.config import load_config

    overrides = [*exp.overrides, f"train.seed={seed}", *(QUICK_OVERRIDES if quick else ()), *extra]
    return load_config(exp.config, overrides)


def _train_all(jobs, args) -> dict[str, str]:
    """Train every (experiment, seed, run folder) job as one sweep run (``training.sweep``):
    side by side on ``--workers`` local processes or Ray tasks (``--ray``); a finished run
    folder is reused, a partial one resumed. Returns each run's status by folder name."""
    from llnn_sym.errors import UserError
    from training.sweep import SweepRun, run_sweep

    runs = [SweepRun(target.name, str(target.absolute()), experiment_config(exp, seed, args.quick, tuple(args.overrides)),
                     point=dict(experiment=exp.name, seed=seed)) for exp, seed, target in jobs]
    start = time.perf_counter()
    rows = run_sweep(runs, workers=args.workers, ray=args.ray)
    print(f"{len(runs)} training run(s) done in {time.perf_counter() - start:.0f} s")
    failed = [f"{row['run']} ({row['error']})" for row in rows if row["status"] == "failed"]
    if failed:
        raise UserError(f"training failed: {'; '.join(failed)}; the other run folders are kept and "
                        "reused by the same command")
    return {row["run"]: row["status"] for row in rows}


def _evaluate(model, system: str, plot_path: Path, quick: bool) -> dict:
    """Algorithm 2 on the paper case at every dt of DTS; plots the first."""
    from llnn_sym.errors import SimulationError
    from training.validate import paper_case, plot, validate

    base = paper_case(system)
    if quick:
        base = dataclasses.replace(base, t_end=QUICK_T_END)
    errors = {}
    for dt in DTS:
        try:
            res = validate(model, system, dataclasses.replace(base, dt=dt))
        except SimulationError as exc:
            errors[f"{dt:g}"] = dict(e_q=None, e_qdot=None, failed=str(exc))
            continue
        errors[f"{dt:g}"] = dict(e_q=res.e_q.tolist(), e_qdot=res.e_v.tolist())
        if dt == DTS[0]:
            plot(res, plot_path)
    first, second = (errors[f"{dt:g}"] for dt in DTS)
    check = None
    if first["e_q"] is not None and second["e_q"] is not None:
        a = np.array(first["e_q"] + first["e_qdot"])
        b = np.array(second["e_q"] + second["e_qdot"])
        diff = float(np.max(np.abs(a - b)))
        # |a - b| < half a unit of the second decimal; rounding both could still differ at a
        # rounding boundary (0.1850 vs 0.1848), which says nothing about the time step
        check = dict(max_abs_difference=diff, agree_to_two_decimals=diff < 0.005)
    return dict(e_q=first["e_q"], e_qdot=first["e_qdot"], by_dt=errors, dt_check=check,
                plot=plot_path.name if first["e_q"] is not None else None)


def _train_summary(target) -> dict:
    from training.run_folder import METRICS
    from llnn_sym.specs import resolve_run_dir

    path = resolve_run_dir(target) / METRICS
    if not path.is_file():
        return {}
    m = json.loads(path.read_text())
    return {k: m.get(k) for k in ("best_epoch", "epochs", "train_seconds", "stop_reason")}


def _summaries(runs: list[dict]) -> dict:
    """Per experiment: paper errors, mean and sample variance over the runs that simulated."""
    out = {}
    for name in dict.fromkeys(r["experiment"] for r in runs):
        ok = [r for r in runs if r["experiment"] == name and r["e_q"] is not None]
        entry = dict(paper={k: list(v) for k, v in EXPERIMENTS[name].paper.items()},
                     seeds=[r["seed"] for r in ok], failed=sum(r["experiment"] == name for r in runs) - len(ok))
        for key in ("e_q", "e_qdot"):
            values = np.array([r[key] for r in ok]) if ok else np.zeros((0, 0))
            entry[f"{key}_mean"] = values.mean(0).tolist() if ok else None
            entry[f"{key}_variance"] = values.var(0, ddof=1).tolist() if len(ok) > 1 else None
        out[name] = entry
    return out


def format_table(results: dict) -> str:
    """The markdown tables of a results.json document: errors vs the paper, then the dt check."""
    f = lambda x: "—" if x is None else f"{x:.4f}"
    g = lambda x: "—" if x is None else f"{x:.1e}"
    lines = []
    if results["quick"]:
        lines += ["**--quick smoke test: 2 epochs, 2 s paper case; the numbers mean nothing.**", ""]
    lines += ["| experiment | error | DOF | paper | " + " | ".join(_seed_headers(results))
              + " | mean | variance | mean / paper |",
              "|---|---|---|---|" + "---|" * (len(_seed_headers(results)) + 3)]
    for name, s in results["experiments"].items():
        runs = [r for r in results["runs"] if r["experiment"] == name]
        for key in ("e_q", "e_qdot"):
            for i, paper in enumerate(s["paper"][key]):
                per_seed = []
                for r in runs:
                    per_seed.append(f(r[key][i]) if r[key] is not None else "failed")
                per_seed += [""] * (len(_seed_headers(results)) - len(per_seed))
                mean = s[f"{key}_mean"][i] if s[f"{key}_mean"] else None
                var = s[f"{key}_variance"][i] if s[f"{key}_variance"] else None
                ratio = f"{mean / paper:.2f}" if mean is not None else "—"
                lines.append(f"| {name} | {key} | {i + 1} | {paper:g} | " + " | ".join(per_seed)
                             + f" | {f(mean)} | {g(var)} | {ratio} |")
    lines += ["", f"Inference time step: the paper case sampled at dt = {results['dts'][0]:g} "
              f"and {results['dts'][1]:g} s.", "",
              "| experiment | seed | run | max abs difference of all e_q, e_qdot | agree to two decimals (< 0.005) |",
              "|---|---|---|---|---|"]
    for r in results["runs"]:
        c = r["dt_check"]
        lines.append(f"| {r['experiment']} | {r['seed']} | {r['run']} | "
                     + (f"{c['max_abs_difference']:.1e} | {'yes' if c['agree_to_two_decimals'] else 'no'} |"
                        if c else "— | simulation failed |"))
    return "\n".join(lines) + "\n"


def _seed_headers(results: dict) -> list[str]:
    """Column headers: one per run of the experiment with the most runs (their seeds, in order)."""
    per_exp = {}
    for r in results["runs"]:
        per_exp.setdefault(r["experiment"], []).append(r["seed"])
    longest = max(per_exp.values(), key=len)
    if all(v == longest for v in per_exp.values()):
        return [f"seed {s}" for s in longest]
    return [f"run {k + 1}" for k in range(len(longest))]


if __name__ == "__main__":
    sys.exit(main())
