"""``llnn sweep CONFIG --grid TABLE.KEY=V1,V2 ... --out DIR [--ray ADDRESS] [--workers K]``."""
from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("config", help="training config TOML ([model], [data], [train] tables)")
    parser.add_argument("--grid", action="append", default=[], metavar="TABLE.KEY=V1,V2,...",
                        help="values of a config key, one run per point of the product of all --grid "
                             "options, e.g. --grid train.seed=0,1,2 --grid train.lambda=0.05,0.15")
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="sweep folder: one run folder per point (reused when finished, resumed "
                             "when partial), sweep.csv and sweep.json")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="TABLE.KEY=VALUE",
                        help="override a config key for every run, e.g. train.epochs=100")
    parser.add_argument("--data", metavar="FILE.npz",
                        help="dataset file for every run (default: each run generates its [data] set)")
    parser.add_argument("--ray", metavar="ADDRESS",
                        help="run each training as a Ray task of one CPU: auto (the cluster of `ray "
                             "start`), HOST:PORT, ray://HOST:10001, or local (a Ray instance of "
                             "--workers CPUs); default: local processes")
    parser.add_argument("--workers", type=int, metavar="K",
                        help="local processes at once (default: one per core; 1: one run after the "
                             "other in this process); with --ray local, its CPUs")


def main(args: argparse.Namespace) -> int:
    from .executor import available_cores, check_workers
    from .sweep import best_run, format_table, plan, run_sweep, write_results

    check_workers(args.workers)
    runs = plan(args.config, args.grid, args.out, args.overrides, args.data)
    where = (f"Ray ({args.ray})" if args.ray else
             f"{min(args.workers or available_cores(), len(runs))} local process(es)")
    print(f"{len(runs)} run(s) of {args.config} in {args.out} on {where}")
    rows = run_sweep(runs, workers=args.workers, ray=args.ray)
    keys = list(runs[0].point)
    best, on = best_run(runs, rows)
    print(format_table(rows, keys, best), end="")
    print(f"best: {best} (lowest {on})" if best else f"no best run: {on}")
    csv_path, json_path = write_results(args.out, rows, keys, best, on)
    print(f"written: {csv_path}, {json_path}")
    failed = [row["run"] for row in rows if row["status"] == "failed"]
    return 1 if failed else 0
