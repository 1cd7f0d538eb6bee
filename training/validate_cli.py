"""``llnn validate RUN_DIR [--case paper | --force ITEM... --q0 ITEM... | --data FILE.npz] [--json] [--plot FILE.png]``."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from llnn_sym.errors import UserError
from llnn_sym.inputs import add_case_arguments
from llnn_sym.specs import truth_for


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from llnn_sym.recorded import INTERPOLATIONS

    parser.add_argument("run_dir", help="run folder, or pretrained:NAME")
    parser.add_argument("--case", choices=("paper", "custom"), default=None,
                        help="paper: the paper's validation case of the run's system (default "
                             "without --force or --data); custom: --force and --q0")
    add_case_arguments(parser)
    parser.add_argument("--dt", type=float, default=0.01, help="sampling step [s] (default 0.01)")
    parser.add_argument("--system", help="true system to compare with: a built-in name or FILE.py[:FACTORY] "
                                         "(runs that file); default: the run's data.system, which must be "
                                         "named here when it is a user file")
    parser.add_argument("--data", metavar="FILE.npz",
                        help="validate on recorded series instead of a truth model: the .npz format of "
                             "`llnn data` / `llnn train --data` (t, q, qdot, qddot, f); each series is "
                             "replayed from its first sample under its recorded force")
    parser.add_argument("--interpolation", choices=INTERPOLATIONS, default="cubic",
                        help="with --data: the force between samples, cubic spline (default, for smooth "
                             "forces), linear, or hold (zero-order hold, sample-and-hold actuation)")
    parser.add_argument("--series", metavar="LIST",
                        help="with --data: the 1-based series to replay, e.g. 1,3,5 (default all)")
    parser.add_argument("--json", action="store_true",
                        help='print {"e_q": [...], "e_v": [...], "global_e_q": ..., ...} as the last line')
    parser.add_argument("--plot", metavar="FILE.png",
                        help="plot true vs predicted q_i and qdot_i (with --data: FILE-1.png, ... one per series)")


def main(args: argparse.Namespace) -> int:
    from llnn_sym.limits import output_file

    from .run_folder import load_model

    if args.plot:
        output_file(args.plot, "--plot")
    model, cfg = load_model(args.run_dir)
    if args.data:
        return _main_data(args, model)
    result = _validate_case(args, model, cfg)
    n = cfg.model.n
    _print_dofs(result.e_q, result.e_v, result.active)
    print(f"global e_q = {result.global_e_q:.4g}  e_qdot = {result.global_e_v:.4g} (Frobenius over all "
          f"DOFs); worst active-DOF e_q = {result.worst_active_e_q:.4g} ({int(result.active.sum())} of {n} "
          "DOFs active: rms >= 1 % of the largest)")
    if args.plot:
        from .validate import plot

        plot(result, args.plot)
        print(f"plot written to {args.plot}")
    if args.json:
        print(json.dumps(result.to_json()))
    return 0


def _validate_case(args, model, cfg):
    from llnn_sym.inputs import parse_force, parse_values

    from .validate import Case, paper_case, validate

    system = truth_for(args.system, cfg.data.system, args.run_dir)
    n = cfg.model.n
    case_name = args.case or ("custom" if args.force else "paper")
    if case_name == "paper":
        if args.force or args.q0 or args.qdot0:
            raise UserError("--case paper takes no --force, --q0 or --qdot0; use --case custom")
        case = paper_case(system)
    else:
        if not args.force:
            raise UserError("--case custom needs --force (expressions in t, see --help)")
        if not (args.t_end > 0 and 0 < args.dt <= args.t_end):
            raise UserError(f"--t-end {args.t_end} and --dt {args.dt}: need 0 < dt <= t_end")
        shown = lambda items: " ".join(items or ["0"])  # noqa: E731
        case = Case(parse_force(args.force, n), parse_values(args.q0, n, "--q0"),
                    parse_values(args.qdot0, n, "--qdot0"), args.t_end, args.dt,
                    f"F = ({shown(args.force)}), q0 = ({shown(args.q0)})")
        case.t  # noqa: B018 -- the grid's size budget, checked before any simulation
    return validate(model, system, case)


def _main_data(args, model) -> int:
    from .datasets import load_dataset
    from .validate import validate_data

    given = [f"--{k.replace('_', '-')}" for k in ("case", "force", "q0", "qdot0", "system") if getattr(args, k)]
    if given:
        raise UserError(f"--data replays the recorded series; it takes no {', '.join(given)}")
    data = load_dataset(args.data, n=model.cfg.n)
    result = validate_data(model, data, args.data, args.interpolation, parse_series(args.series, data.series))
    for v, errors in zip(result.series, result.per_series()):
        print(f"{v.case.name}: {v.truth.t.size} samples to t = {v.truth.t[-1]:g}; global e_q = "
              f"{errors['global_e_q']:.4g}  e_qdot = {errors['global_e_qdot']:.4g}")
    print(f"over all {len(result.series)} series (force interpolation: {args.interpolation}):")
    _print_dofs(result.e_q, result.e_qdot, result.active)
    print(f"global e_q = {result.global_e_q:.4g}  e_qdot = {result.global_e_qdot:.4g}; worst active-DOF "
          f"e_q = {result.worst_active_e_q:.4g} ({int(result.active.sum())} of {model.cfg.n} DOFs active)")
    if args.plot:
        from llnn_sym.report import plot_responses

        path = Path(args.plot)
        for k, v in zip(result.numbers, result.series):
            target = path.with_name(f"{path.stem}-{k}{path.suffix or '.png'}")
            plot_responses(v, target, rom_label="L-LNN", truth_label="recorded")
            print(f"plot written to {target}")
    if args.json:
        print(json.dumps(result.to_json()))
    return 0


def parse_series(text: str | None, count: int) -> list[int] | None:
    """``"1,3"`` -> [0, 2] (0-based), each in 1..count; None for all."""
    if text is None:
        return None
    try:
        chosen = [int(x) - 1 for x in text.split(",")]
    except ValueError:
        raise UserError(f"--series {text!r}: expected comma-separated 1-based series numbers") from None
    bad = [k + 1 for k in chosen if not 0 <= k < count]
    if bad:
        raise UserError(f"--series {text!r}: no series {bad[0]}; the data have {count} (1..{count})")
    return chosen


def _print_dofs(e_q, e_qdot, active) -> None:
    """Per-DOF errors: all of them up to n = 20, else the 5 active DOFs with the largest e_q."""
    import numpy as np

    n = e_q.size
    shown = range(n) if n <= 20 else np.argsort(-np.where(active, e_q, -1))[:5]
    if n > 20:
        print("the 5 active DOFs with the largest e_q:")
    for i in shown:
        print(f"DOF {i + 1}: e_q = {e_q[i]:.4g}  e_qdot = {e_qdot[i]:.4g}")
