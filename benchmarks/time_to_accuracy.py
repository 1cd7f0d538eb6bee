"""Time to the paper's accuracy: train the two-dof config from scratch, check the paper case.

    python benchmarks/time_to_accuracy.py [--config training/configs/two_dof.toml]
        [--set KEY=VALUE ...] [--seeds 0,1,2] [--check-every 5] [--max-minutes 20] [--out DIR] [--json]

Generates the config's dataset, trains, and every ``--check-every`` epochs runs
Algorithm 2 on the paper's validation case (``training.validate``) with the
current weights. Reports the wall time (dataset generation + training, without
the checks) until e_q <= (0.012, 0.016) and e_qdot <= (0.019, 0.020), the
paper's Figs. 4-5, and when half of those is reached (the stretch goal). Stops
at the stretch goal, at the config's own stopping rules, or after --max-minutes.
Each of ``--seeds`` (train.seed; default the config's) is one training, one after the other.
With --json the last line is a JSON summary: ``seconds_to_paper`` (one per seed, null where
not reached), ``seconds_to_half_paper``, ``load_average`` (the 1-minute load when each seed
started and when the last ended) and each seed's run under ``runs``. Every check also records
``cpu_s``, this process's CPU seconds by then (without the checks'): on a shared machine the
wall time depends on the other jobs, the CPU time much less.
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

PAPER_E_Q = np.array([0.012, 0.016])
PAPER_E_V = np.array([0.019, 0.020])
DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "training" / "configs" / "two_dof.toml"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=str(DEFAULT_CONFIG))
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--seeds", help="comma-separated training seeds, one run each (default: the config's)")
    parser.add_argument("--check-every", type=int, default=5, help="epochs between checks (default 5)")
    parser.add_argument("--max-minutes", type=float, default=20.0,
                        help="training time budget per seed in minutes (default 20)")
    parser.add_argument("--out", help="folder of the run folders (default: a temporary folder)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    seeds = [int(k) for k in args.seeds.split(",")] if args.seeds else [None]
    out = Path(args.out or tempfile.mkdtemp(prefix="time_to_accuracy_"))
    runs, load = [], []
    for seed in seeds:
        load.append(os.getloadavg()[0])
        runs.append(one_seed(args, seed, out / f"seed-{seed if seed is not None else 'config'}"))
    summary = dict(seeds=seeds, runs=runs, load_average=[*load, os.getloadavg()[0]],
                   seconds_to_paper=[r["reached_paper"] and r["reached_paper"]["wall_s"] for r in runs],
                   seconds_to_half_paper=[r["reached_half_paper"] and r["reached_half_paper"]["wall_s"] for r in runs])
    if args.json:
        print(json.dumps(summary))
    return 0


def one_seed(args, seed: int | None, run_dir: Path) -> dict:
    """One training from scratch with its checks; the summary of :func:`main`'s ``runs``."""
    from training.config import load_config
    from training.trainer import dataset_for, train
    from training.validate import paper_case, validate

    overrides = [*args.overrides, *([f"train.seed={seed}"] if seed is not None else [])]
    cfg = load_config(args.config, [*overrides, f"train.time_budget_s={args.max_minutes * 60}"])
    case = paper_case(cfg.data.system)
    t0, p0 = time.perf_counter(), time.process_time()
    data = dataset_for(cfg, None)
    gen_s = time.perf_counter() - t0
    checks, reached = [], {}
    check_s = check_cpu = 0.0

    def callback(epoch, model):
        nonlocal check_s, check_cpu
        if epoch % args.check_every:
            return False
        c0, q0 = time.perf_counter(), time.process_time()
        res = validate(model, cfg.data.system, case)
        check_s += time.perf_counter() - c0
        check_cpu += time.process_time() - q0
        wall = time.perf_counter() - t0 - check_s
        cpu = time.process_time() - p0 - check_cpu
        checks.append(dict(epoch=epoch, wall_s=wall, cpu_s=cpu, e_q=res.e_q.tolist(), e_v=res.e_v.tolist()))
        print(f"epoch {epoch}: {wall:.0f} s ({cpu:.0f} s CPU), e_q {np.round(res.e_q, 4)}, "
              f"e_qdot {np.round(res.e_v, 4)}", flush=True)
        for name, factor in (("paper", 1.0), ("half_paper", 0.5)):
            if name not in reached and np.all(res.e_q <= factor * PAPER_E_Q) and np.all(
                    res.e_v <= factor * PAPER_E_V):
                reached[name] = dict(epoch=epoch, wall_s=wall, cpu_s=cpu)
        return "half_paper" in reached

    result = train(cfg, run_dir, data, callback=callback)
    best = min(checks, key=lambda c: max(np.max(np.array(c["e_q"]) / PAPER_E_Q),
                                         np.max(np.array(c["e_v"]) / PAPER_E_V))) if checks else None
    summary = dict(
        reached_paper=reached.get("paper"), reached_half_paper=reached.get("half_paper"),
        best_check=best, dataset_seconds=gen_s, check_seconds=check_s,
        epochs=result.metrics["epochs"], stop_reason=result.metrics["stop_reason"],
        train_seconds=result.metrics["train_seconds"], run_dir=str(run_dir),
        overrides=overrides,
    )
    for name in ("paper", "half_paper"):
        r = reached.get(name)
        print(f"seed {seed}, {name}: " + (f"reached at epoch {r['epoch']}, {r['wall_s']:.0f} s" if r
                                          else "not reached"))
    return summary


if __name__ == "__main__":
    raise SystemExit(main())
