"""``llnn validate RUN_DIR [--case paper | --force EXPRS --q0 VALUES] [--json] [--plot FILE.png]``."""
from __future__ import annotations

import argparse
import json

from llnn_sym.errors import UserError
from llnn_sym.specs import truth_for


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", help="run folder, or pretrained:NAME")
    parser.add_argument("--case", choices=("paper", "custom"), default=None,
                        help="paper: the paper's validation case of the run's system (default "
                             "without --force); custom: --force and --q0")
    parser.add_argument("--force", metavar="EXPRS",
                        help="n comma-separated expressions in t with numpy functions, e.g. "
                             "'0.5*(sin(2*t)+sin(4*t)), sin(2*t)+sin(4*t)'")
    parser.add_argument("--q0", metavar="VALUES", help="initial displacement, e.g. 0.3,0.4 (default 0)")
    parser.add_argument("--qdot0", metavar="VALUES", help="initial velocity (default 0)")
    parser.add_argument("--t-end", type=float, default=10.0, help="simulated time [s] (default 10)")
    parser.add_argument("--dt", type=float, default=0.01, help="sampling step [s] (default 0.01)")
    parser.add_argument("--system", help="true system to compare with: a built-in name or FILE.py[:FACTORY] "
                                         "(runs that file); default: the run's data.system, which must be "
                                         "named here when it is a user file")
    parser.add_argument("--json", action="store_true",
                        help='print {"e_q": [...], "e_v": [...], "global_e_q": ..., ...} as the last line')
    parser.add_argument("--plot", metavar="FILE.png", help="plot true vs predicted q_i and qdot_i")


def main(args: argparse.Namespace) -> int:
    import numpy as np

    from llnn_sym.limits import output_file

    from .run_folder import load_model
    from .validate import Case, paper_case, parse_force, parse_vector, plot, validate

    if args.plot:
        output_file(args.plot, "--plot")
    model, cfg = load_model(args.run_dir)
    system = truth_for(args.system, cfg.data.system, args.run_dir)
    n = cfg.model.n
    case_name = args.case or ("custom" if args.force else "paper")
    if case_name == "paper":
        if args.force or args.q0 or args.qdot0:
            raise UserError("--case paper takes no --force, --q0 or --qdot0; use --case custom")
        case = paper_case(system)
    else:
        if not args.force:
            raise UserError("--case custom needs --force (n comma-separated expressions in t)")
        if not (args.t_end > 0 and 0 < args.dt <= args.t_end):
            raise UserError(f"--t-end {args.t_end} and --dt {args.dt}: need 0 < dt <= t_end")
        vec = lambda text, name: np.zeros(n) if text is None else parse_vector(text, n, name)
        case = Case(parse_force(args.force, n), vec(args.q0, "--q0"), vec(args.qdot0, "--qdot0"),
                    args.t_end, args.dt, f"F = ({args.force}), q0 = ({args.q0 or 0})")
        case.t  # noqa: B018 -- the grid's size budget, checked before any simulation
    result = validate(model, system, case)
    shown = range(n) if n <= 20 else np.argsort(-np.where(result.active, result.e_q, -1))[:5]
    if n > 20:
        print("the 5 active DOFs with the largest e_q:")
    for i in shown:
        print(f"DOF {i + 1}: e_q = {result.e_q[i]:.4g}  e_qdot = {result.e_v[i]:.4g}")
    print(f"global e_q = {result.global_e_q:.4g}  e_qdot = {result.global_e_v:.4g} (Frobenius over all "
          f"DOFs); worst active-DOF e_q = {result.worst_active_e_q:.4g} ({int(result.active.sum())} of {n} "
          "DOFs active: rms >= 1 % of the largest)")
    if args.plot:
        plot(result, args.plot)
        print(f"plot written to {args.plot}")
    if args.json:
        print(json.dumps(result.to_json()))
    return 0
