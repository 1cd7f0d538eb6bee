"""``llnn mpc SPEC --scenario NAME``: closed-loop MPC of the TRUE plant with a model.

SPEC names the prediction model (``truth:two-dof``, a run folder, ``pretrained:NAME``
or an exported ROM folder); the plant is always a true system, integrated by cvodes (generalized-alpha for a large FE structure):
the scenario's, or ``--plant NAME`` (a built-in name or a user file ``FILE.py[:FACTORY]``,
which runs that file) with the scenario's weights and ``--q0`` / ``--target``. With ``--json`` the last line of output is one JSON object.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from .closed_loop import FALLBACKS, SCENARIOS, get_scenario, run_scenario
from .errors import UserError
from .limits import output_file
from .mpc import CODEGEN, HESSIANS, METHODS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("spec", metavar="SPEC",
                        help="prediction model: truth:NAME, a run folder, pretrained:NAME or a ROM folder")
    parser.add_argument("--scenario", required=True, choices=sorted(SCENARIOS),
                        help="control task (its plant is the true benchmark system)")
    parser.add_argument("--plant", metavar="NAME",
                        help="the true plant: a built-in name or FILE.py[:FACTORY] (runs that file), with the "
                             "scenario's n; default: the scenario's plant, which must be the system a run or ROM "
                             "folder SPEC records")
    parser.add_argument("--q0", metavar="VALUES", help="initial displacement, comma-separated (default: the scenario's)")
    parser.add_argument("--target", metavar="VALUES", help="target displacement, comma-separated (default: the scenario's)")
    parser.add_argument("--steps", type=int, help="control periods to run (default: the scenario's)")
    parser.add_argument("--horizon", type=int, help="shooting intervals N (default: the scenario's)")
    parser.add_argument("--period", type=float, help="control period in s (default: the scenario's)")
    parser.add_argument("--substeps", type=int,
                        help="RK4 steps per period in the prediction (default: the fewest under which no mode "
                             "of the model, linearized at the target, grows more than 10x over the horizon "
                             "through RK4, which holds an undamped mode up to omega * period / substeps = 2.8)")
    parser.add_argument("--method", choices=METHODS,
                        help="'ipopt' to convergence or 'rti', one Gauss-Newton SQP step per period "
                             "(default: the scenario's; rti implies --hessian gauss-newton)")
    parser.add_argument("--hessian", choices=HESSIANS, help="Hessian (default: the scenario's)")
    parser.add_argument("--codegen", choices=CODEGEN,
                        help="'c': solve from compiled code: for a ROM folder, its differentiable C library "
                             "compiled from the rebuilt ROM into the user cache (first use: minutes), else "
                             "gcc-compiled generated C of the NLP")
    parser.add_argument("--trust-library", action="store_true", dest="trust_library",
                        help="with --codegen c on a ROM folder: load the folder's own c/librom.so instead, "
                             "which RUNS THE FOLDER'S CODE (only for folders you made)")
    parser.add_argument("--expand", action="store_true", help="expand the whole NLP to SX (small models)")
    parser.add_argument("--max-iter", type=int, dest="max_iter", help="IPOPT iterations per solve (rti: SQP steps of a cold start)")
    parser.add_argument("--fallback", choices=FALLBACKS, default="hold",
                        help="input after a failed solve (default: hold the last one)")
    parser.add_argument("--show-solver", action="store_true", help="show IPOPT's output")
    parser.add_argument("--no-progress", action="store_true",
                        help="no progress bar (shown on stderr when it is a terminal)")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON (last line)")
    parser.add_argument("--plot", metavar="FILE.png", help="save positions, inputs and solve times")


def _overrides(args) -> dict:
    out = {k: getattr(args, k) for k in ("horizon", "period", "substeps", "method", "hessian", "codegen", "max_iter")
           if getattr(args, k) is not None}
    if out.get("method") == "rti" and "hessian" not in out:
        out["hessian"] = "gauss-newton"  # the only Hessian of the real-time iteration
    if args.expand:
        out["expand"] = True
    if args.show_solver:
        out["verbose"] = True
    return out


def _plant(args) -> str | None:
    """``--plant``, or the scenario's plant checked against the system the SPEC's folder records."""
    from .specs import recorded_system, truth_for

    recorded = "" if args.spec.startswith("truth:") else recorded_system(args.spec)
    if args.plant or recorded:
        plant = truth_for(args.plant, recorded, args.spec, "--plant")
        if not args.plant and plant != get_scenario(args.scenario).plant:
            raise UserError(f"scenario {args.scenario} controls {get_scenario(args.scenario).plant}, but "
                            f"{args.spec} was trained on {plant}: pass --plant {plant} (with --q0, --target)")
        return plant
    return None


def _numbers(text: str | None, flag: str) -> list[float] | None:
    if text is None:
        return None
    try:
        return [float(v) for v in text.split(",")]
    except ValueError:
        raise UserError(f"{flag} {text!r}: expected comma-separated numbers, e.g. 0.1,0") from None


def main(args) -> int:
    from .rom import ROM_FILE
    from .rom_folder import compiled_system
    from .specs import load_model

    if args.steps is not None and args.steps < 1:
        raise UserError(f"--steps must be >= 1, got {args.steps}")
    if args.plot:
        output_file(args.plot, "--plot")
    rom_folder = (Path(args.spec) / ROM_FILE).is_file()
    if args.trust_library and not (args.codegen == "c" and rom_folder):
        raise UserError("--trust-library applies only to --codegen c with a ROM folder SPEC")
    if args.codegen == "c" and rom_folder:
        model = compiled_system(args.spec, trust=args.trust_library)  # differentiable C: no NLP to compile
    else:
        model = load_model(args.spec)
    result, summary = run_scenario(model, args.scenario, steps=args.steps, fallback=args.fallback,
                                   progress=sys.stderr.isatty() and not args.no_progress, plant=_plant(args),
                                   q0=_numbers(args.q0, "--q0"), target_q=_numbers(args.target, "--target"),
                                   **_overrides(args))
    summary["spec"] = args.spec
    if args.plot:
        plot_closed_loop(result, args.scenario, args.plot)
        summary["plot"] = args.plot
    if args.json:
        print(json.dumps(summary))
    else:
        _print_summary(summary)
    return 0


def _print_summary(s: dict) -> None:
    fmt = lambda v: ", ".join(f"{x:+.4f}" for x in v)  # noqa: E731
    print(f"{s['scenario']}: model {s['model']} ({s['spec']}) on the true {s['plant']}, "
          f"{s['steps']} periods of {s['control_period_s']:g} s, {s['substeps']} RK4 step(s) per period")
    if len(s["final_q"]) <= PLOT_ALL_DOFS_UP_TO:
        print(f"  final q        [{fmt(s['final_q'])}]")
    else:
        print(f"  final max |q|  {max(map(abs, s['final_q'])):.4g} ({len(s['final_q'])} DOFs; all in --json)")
    print(f"  max |u|        {s['max_abs_u']:.4f}")
    print(f"  solve time     median {1e3 * s['solve_time_median_s']:.2f} ms, max {1e3 * s['solve_time_max_s']:.2f} ms"
          f"  (real-time factor {s['real_time_factor']:.3f})")
    print(f"  failed solves  {s['failed_solves']}" + (f"  ({', '.join(s['failed_statuses'])})" if s["failed_statuses"] else ""))
    if "rms_controlled" in s:
        print(f"  RMS {s['rms_coordinate']:<10} controlled {s['rms_controlled']:.4g}, uncontrolled "
              f"{s['rms_uncontrolled']:.4g} ({s['rms_controlled'] / s['rms_uncontrolled']:.3f} x); peak "
              f"{s['peak_controlled']:.4g} against {s['peak_uncontrolled']:.4g}")
    if "plot" in s:
        print(f"  plot           {s['plot']}")


def plot_closed_loop(result, scenario: str, path: str) -> None:
    """Save a three-panel figure: true positions (and target), inputs (and bounds), solve times."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sc = get_scenario(scenario)
    lo, hi = sc.settings.u_min, sc.settings.u_max
    fig, ax = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    for i in _plotted_dofs(result, sc):
        (line,) = ax[0].plot(result.t, result.q[:, i], label=f"q{i + 1}")
        ax[0].axhline(sc.target_q[i], ls=":", color=line.get_color())
    ax[0].set_ylabel("true q")
    ax[0].legend(loc="best", ncol=5)
    ax[1].step(result.t[:-1], result.u, where="post")
    for b in (lo, hi):
        ax[1].axhline(b, ls="--", color="k", lw=0.8)
    ax[1].set_ylabel("input u")
    ax[2].semilogy(result.t[:-1], result.solve_time_s * 1e3, ".", label="solve")
    ax[2].axhline(result.period * 1e3, ls="--", color="k", lw=0.8, label="control period")
    bad = ~result.success
    if bad.any():
        ax[2].semilogy(result.t[:-1][bad], result.solve_time_s[bad] * 1e3, "rx", label="failed")
    ax[2].set_ylabel("ms")
    ax[2].set_xlabel("t [s]")
    ax[2].legend(loc="best")
    fig.suptitle(f"llnn mpc --scenario {scenario}")
    fig.tight_layout()
    try:
        fig.savefig(path)
    except OSError as exc:
        raise UserError(f"--plot {path}: cannot write ({exc})") from None
    finally:
        plt.close(fig)


#: a closed loop of more DOFs shows only its scored and actuated ones
PLOT_ALL_DOFS_UP_TO = 10


def _plotted_dofs(result, sc) -> list[int]:
    """All DOFs of a small plant; else the scenario's RMS DOF and the actuated DOFs."""
    n = result.q.shape[1]
    if n <= PLOT_ALL_DOFS_UP_TO:
        return list(range(n))
    actuated = np.flatnonzero(np.any(np.asarray(sc.input_matrix, float) != 0, axis=1)) if sc.input_matrix else []
    shown = sorted({int(i) for i in actuated} | ({sc.rms_dof} if sc.rms_dof is not None else set()))
    return shown[:PLOT_ALL_DOFS_UP_TO] or list(range(PLOT_ALL_DOFS_UP_TO))
