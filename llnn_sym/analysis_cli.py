"""``llnn equilibria | linearize | simulate | compare``: analysis of a ROM or a true system.

SPEC is ``truth:NAME``, a run folder, ``pretrained:NAME`` or an exported ROM
folder (:func:`llnn_sym.specs.load_model`). With ``--json`` the last line of
the output is one JSON document.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from .errors import UserError
from .inputs import add_case_arguments
from .integrate import METHODS
from .limits import finite, output_file, time_grid


# --------------------------------------------------------------------------- shared arguments
def _add_model(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("spec", metavar="SPEC",
                        help="truth:NAME, a run folder, pretrained:NAME or an exported ROM folder")


def _add_search(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--force", nargs="+", action="extend", metavar="ITEM", help=FORCE_HELP)
    parser.add_argument("--region", type=float, nargs=2, metavar=("LO", "HI"),
                        help="search box in generalized (latent) coordinates, the same for each")
    parser.add_argument("--starts", type=int, default=64, help="Newton starts (default 64)")


#: the constant force of equilibria, linearize and compare (items of llnn_sym.inputs)
FORCE_HELP = ("constant physical force (default 0): one value for every DOF (or an expression in i, the "
              "1-based DOF index, and n), n values, or K=VALUE items for DOF K (K1:K2 a range, or a DOF "
              "name), the rest zero, e.g. --force 0 0.5 or --force 50=1.5 or --force 3=1 7=-1")


def _force(system, items) -> np.ndarray:
    from .inputs import parse_values

    return parse_values(items, system.n, "--force", system.physical_names)


def _equilibria(system, args):
    from .equilibria import equilibria

    return equilibria(system, _force(system, args.force), args.region, args.starts)


def _load(spec):
    from .specs import load_model

    return load_model(spec)


def _truth(args):
    """``--truth``, checked against the system the SPEC's folder records (a mismatch is an error)."""
    from .specs import recorded_system, truth_for

    recorded = "" if args.spec.startswith("truth:") else recorded_system(args.spec)
    return _load(f"truth:{truth_for(args.truth, recorded, args.spec, '--truth')}")


#: vectors longer than this print as a summary (the whole vector is in --json)
SHOWN = 10
#: ``llnn simulate`` of a ROM flags an initial displacement this far off the ROM's coordinates
Q0_WARN = 0.05


def _vec(v) -> str:
    """``[+0.100000, ...]``; above SHOWN entries the first few, the largest |entry| and its index."""
    v = np.ravel(v)
    if v.size <= SHOWN:
        return "[" + ", ".join(f"{x:+.6f}" for x in v) + "]"
    k = int(np.argmax(np.abs(v)))
    return (f"[{', '.join(f'{x:+.6f}' for x in v[:4])}, ... ({v.size} entries; largest "
            f"|entry| {abs(v[k]):.6g} at {k + 1})]")


# --------------------------------------------------------------------------- equilibria
def add_equilibria_arguments(parser: argparse.ArgumentParser) -> None:
    _add_model(parser)
    _add_search(parser)
    parser.add_argument("--json", action="store_true",
                        help='last line: [{"q", "z", "stability", "V"}, ...]')


def main_equilibria(args) -> int:
    system = _load(args.spec)
    found = _equilibria(system, args)
    print(f"{len(found)} equilibria of {system.name} under u = {_vec(_force(system, args.force))}")
    for i, e in enumerate(found):
        latent = "" if system.encoder is None else f"  z = {_vec(e.z)}"
        print(f"{i:>3}  {e.stability:<8}  V = {e.V:+.6f}  q = {_vec(e.q)}{latent}")
    if args.json:
        print(json.dumps([e.to_dict() for e in found]))
    return 0


# --------------------------------------------------------------------------- linearize
def add_linearize_arguments(parser: argparse.ArgumentParser) -> None:
    _add_model(parser)
    parser.add_argument("--at", type=int, required=True, metavar="INDEX",
                        help="index into the list `llnn equilibria` prints (same --force, --region, --starts)")
    _add_search(parser)
    parser.add_argument("--inputs", type=int, nargs="+", metavar="DOF",
                        help="actuated physical DOFs, 1-based (default: all)")
    parser.add_argument("--json", action="store_true",
                        help="last line: A, B, C, D, names, operating point, wn, zeta")


def main_linearize(args) -> int:
    from .linearize import linearize, modes

    system = _load(args.spec)
    found = _equilibria(system, args)
    if not found:
        raise UserError(f"--at {args.at}: {system.name} has no equilibria in the search box "
                        "(widen it with --region, or add --starts)")
    if not 0 <= args.at < len(found):
        raise UserError(f"--at {args.at}: {system.name} has {len(found)} equilibria (0..{len(found) - 1})")
    eq = found[args.at]
    B = None
    if args.inputs:
        if any(not 1 <= k <= system.n for k in args.inputs):
            raise UserError(f"--inputs: DOFs are 1..{system.n}, got {args.inputs}")
        B = np.eye(system.n)[:, [k - 1 for k in args.inputs]]
    ss, point = linearize(system, eq.x, eq.u, B)
    md = modes(ss)
    print(f"{system.name} linearized at equilibrium {args.at} ({eq.stability}), q = {_vec(eq.q)}")
    if max(ss.nstates, ss.ninputs, ss.noutputs) <= 2 * SHOWN:
        print(ss)
    else:
        print(f"state-space model: {ss.nstates} states, {ss.ninputs} inputs, {ss.noutputs} outputs (--json has it)")
    print(f"{'wn':>10} {'zeta':>10}  pole")
    for w, z, p in list(zip(md.wn, md.zeta, md.poles))[:2 * SHOWN]:
        print(f"{w:10.6f} {z:10.6f}  {p:.6f}")
    if md.wn.size > 2 * SHOWN:
        print(f"... the lowest {2 * SHOWN} of {md.wn.size} modes (--json has all)")
    if args.json:
        print(json.dumps({
            "A": ss.A.tolist(), "B": ss.B.tolist(), "C": ss.C.tolist(), "D": ss.D.tolist(),
            "states": ss.state_labels, "inputs": ss.input_labels, "outputs": ss.output_labels,
            "x0": point.x.tolist(), "u0": point.u.tolist(), "y0": point.y.tolist(),
            "wn": md.wn.tolist(), "zeta": md.zeta.tolist(),
        }))
    return 0


# --------------------------------------------------------------------------- simulate
def add_simulate_arguments(parser: argparse.ArgumentParser) -> None:
    _add_model(parser)
    parser.add_argument("--case", metavar="paper|FILE",
                        help="`paper` (the paper's validation case for n = 2 or 5) or an .npz with "
                             "t (N,), f (N, n), q0 (n,) and optionally qdot0 (n,); f is held per interval. "
                             "Without it: --force / --q0 / --qdot0 over --t-end")
    add_case_arguments(parser, "simulated time without --case (default 10)")
    parser.add_argument("--method", default="auto", choices=METHODS,
                        help="integrator (default auto: generalized-alpha for a full-order structure of "
                             "n >= 100 DOFs, which is stiff, else cvodes)")
    parser.add_argument("--rtol", type=float, default=1e-8, help="relative tolerance of cvodes/idas (default 1e-8)")
    parser.add_argument("--atol", type=float, default=1e-10, help="absolute tolerance of cvodes/idas (default 1e-10)")
    parser.add_argument("--dt", type=float, default=0.01,
                        help="output step of --case paper and of --force / --q0 (default 0.01)")
    parser.add_argument("--truth", metavar="NAME",
                        help="also simulate truth:NAME (NAME may be FILE.py[:FACTORY], which runs that file) "
                             "and print Algorithm 2's relative errors")
    parser.add_argument("--static-correction", action="store_true",
                        help="add to a ROM's displacements the mode-acceleration static correction R f of the "
                             "FE model (--truth, or the system the SPEC's folder records): the quasi-static "
                             "response of the modes its coordinates leave out, for loads below their "
                             "frequencies (llnn_sym.recovery)")
    parser.add_argument("--plot", metavar="FILE.png", help="plot q(t) and qdot(t)")
    parser.add_argument("--json", action="store_true", help="last line: t, y (and errors with --truth)")


def _case_from_file(path: Path, n: int):
    from .compare import Case

    try:
        data = np.load(path)
    except (OSError, ValueError, EOFError) as exc:  # EOFError: an empty file
        raise UserError(f"--case {path}: not a readable .npz file ({exc})") from None
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise UserError(f"--case {path}: a single array, not an .npz file of named arrays t, f, q0")
    for key in ("t", "f", "q0"):
        if key not in data:
            raise UserError(f"--case {path}: array {key} is missing (need t, f, q0; qdot0 optional)")
    t, f, q0 = (finite(data[k], f"--case {path}: array {k}") for k in ("t", "f", "q0"))
    qd0 = finite(data["qdot0"], f"--case {path}: array qdot0") if "qdot0" in data else np.zeros(n)
    if t.ndim != 1 or f.shape != (t.size, n) or q0.shape != (n,) or qd0.shape != (n,):
        raise UserError(f"--case {path}: expected t (N,), f (N, {n}), q0 ({n},), qdot0 ({n},); got "
                        f"t {t.shape}, f {f.shape}, q0 {q0.shape}, qdot0 {qd0.shape}")
    return Case(path.name, t, f, q0, qd0)


def _simulate_case(args, system):
    """The case of ``llnn simulate``: --case paper, --case FILE, or --force / --q0 / --qdot0."""
    from .compare import Case, paper_case
    from .inputs import parse_force, parse_values

    given = [f"--{k.replace('_', '-')}" for k in ("force", "q0", "qdot0") if getattr(args, k)]
    if args.case is not None:
        if given:
            raise UserError(f"--case {args.case} takes no {', '.join(given)}; give either")
        return paper_case(system.n, args.dt) if args.case == "paper" else _case_from_file(Path(args.case), system.n)
    if not given:
        raise UserError("give --case paper|FILE, or --force and/or --q0 (see --help)")
    t = time_grid(args.t_end, args.dt, "--t-end and --dt")
    n, names = system.n, system.physical_names
    force = parse_force(args.force, n, names) if args.force else np.zeros(n)
    shown = lambda items: " ".join(items or ["0"])  # noqa: E731
    return Case("custom", t, force, parse_values(args.q0, n, "--q0", names), parse_values(args.qdot0, n, "--qdot0", names),
                f"F = ({shown(args.force)}), q0 = ({shown(args.q0)})")


def main_simulate(args) -> int:
    from .compare import relative_errors
    from .integrate import simulate
    from .metrics import global_error, worst_active_error
    from .structure_plots import plot_deformation

    if args.plot:
        output_file(args.plot, "--plot")
    system = _load(args.spec)
    case = _simulate_case(args, system)
    if not (0 < args.rtol < 1 and 0 < args.atol < 1):
        raise UserError(f"--rtol and --atol must be in (0, 1), got {args.rtol:g} and {args.atol:g}")
    run = lambda s: simulate(s, None, case.t, case.force, y0=(case.q0, case.qdot0), method=args.method,  # noqa: E731
                             rtol=args.rtol, atol=args.atol)
    truth = _truth(args) if args.truth else None
    traj = run(system)
    if args.static_correction:
        traj = _statically_corrected(args, system, traj, truth)
    print(f"{system.name}: {case.name}, {case.t.size} samples to t = {case.t[-1]:g}, {args.method}")
    print(f"final q = {_vec(traj.q[-1])}  qdot = {_vec(traj.qdot[-1])}")
    out = {"t": traj.t.tolist(), "y": traj.y.tolist()}
    if system.encoder is not None and np.any(case.q0):
        outside = out["q0_projection_error"] = global_error(case.q0, system.round_trip(case.q0))
        print(f"q0 is {100 * outside:.3g} % off the ROM's coordinates (|q0 - decode(encode(q0))| / |q0|)"
              + (": a part of the state no trajectory of the ROM reaches" if outside > Q0_WARN else ""))
    ref = None
    if truth is not None:
        ref = run(truth)
        e_q, e_qd = relative_errors(traj, ref)
        print(f"relative errors vs truth:{args.truth} (Algorithm 2)")
        if system.n > 2 * SHOWN:
            g_q, g_qd = global_error(ref.q, traj.q), global_error(ref.qdot, traj.qdot)
            worst = worst_active_error(ref.q, traj.q)
            print(f"  global e_q = {g_q:.4f}  e_qdot = {g_qd:.4f}; worst active DOF e_q = {worst:.4f} "
                  f"(DOFs with rms >= 1 % of the largest; --json has every DOF)")
            out.update(global_e_q=g_q, global_e_qdot=g_qd, worst_active_e_q=worst)
        else:
            for i in range(system.n):
                print(f"  {system.physical_names[i]:>6}: e_q = {e_q[i]:.4f}  e_qdot = {e_qd[i]:.4f}")
        out.update(e_q=e_q.tolist(), e_qdot=e_qd.tolist())
    if args.plot:
        beam = _beam(args, system, truth)
        if beam is None:
            _plot_response(traj, ref, system, args.plot)
        elif system.encoder is None:  # the FE model itself
            plot_deformation(beam, args.plot, traj.t, q_true=traj.q)
        else:
            plot_deformation(beam, args.plot, traj.t, traj.q, None if ref is None else ref.q, label=system.name)
        print(f"wrote {args.plot}")
    if args.json:
        print(json.dumps(out))
    return 0


def _statically_corrected(args, system, traj, truth):
    """``traj`` with R f of the FE model (``truth`` from --truth, or the SPEC's recorded system) added to q."""
    import dataclasses

    from .recovery import StaticCorrection
    from .specs import recorded_system, truth_for

    if system.encoder is None:
        raise UserError(f"--static-correction corrects a ROM's displacements; {args.spec} is a full-order model")
    name = args.truth
    if truth is None:  # the recorded system, never a recorded user file (a folder runs no code)
        name = truth_for(None, recorded_system(args.spec), args.spec, "--truth")
        truth = _load(f"truth:{name}")
    try:
        correct = StaticCorrection(truth, system)
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise UserError(f"--static-correction with truth:{name}: {exc}") from None
    y = traj.y.copy()
    y[:, : system.n] += correct(traj.u)
    print(f"q includes the static correction R f of truth:{name} (mode acceleration)")
    return dataclasses.replace(traj, y=y)


def _beam(args, system, truth):
    """The beam geometry for ``--plot``: the truth's, the system's, or that of the built-in beam the
    SPEC's folder records; None for anything else (then every DOF is plotted)."""
    from .specs import recorded_system
    from .structure_plots import beam_geometry
    from .systems import get_system

    beam = beam_geometry(truth if truth is not None else system)
    if beam is None and not args.spec.startswith("truth:"):
        recorded = recorded_system(args.spec)
        if recorded and recorded.startswith(("beam-", "cantilever-")):
            beam = beam_geometry(get_system(recorded))
    return beam if beam is not None and beam.n == system.n else None


def _plot_response(traj, ref, system, path) -> None:
    """q(t) and qdot(t) per DOF; above 2 SHOWN DOFs only the SHOWN with the largest rms."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = np.arange(system.n)
    if system.n > 2 * SHOWN:
        shown = np.sort(np.argsort(-np.sqrt(np.mean((traj.q if ref is None else ref.q) ** 2, axis=0)))[:SHOWN])
    n = shown.size
    fig, axes = plt.subplots(n, 2, figsize=(10, 1.8 * n + 1), sharex=True, squeeze=False)
    for row, i in enumerate(shown):
        for col, (data, label) in enumerate(((traj.q, "q"), (traj.qdot, "qdot"))):
            ax = axes[row, col]
            if ref is not None:
                ref_data = ref.q if col == 0 else ref.qdot
                ax.plot(ref.t, ref_data[:, i], "k-", lw=1.2, label="truth")
            ax.plot(traj.t, data[:, i], "C1--", lw=1.2, label=system.name)
            ax.set_ylabel(f"{label}{i + 1}")
    axes[0, 0].legend(loc="upper right", fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("t")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --------------------------------------------------------------------------- compare
def add_compare_arguments(parser: argparse.ArgumentParser) -> None:
    _add_model(parser)
    parser.add_argument("--truth", required=True, metavar="NAME",
                        help="the true system (two-dof, five-dof, ..., or FILE.py[:FACTORY], which runs that file)")
    parser.add_argument("--out", type=Path, metavar="DIR",
                        help="write comparison.txt, comparison.json, energy_V.png, energy_T.png here")
    parser.add_argument("--force", nargs="+", action="extend", metavar="ITEM",
                        help=FORCE_HELP.replace("constant physical force", "constant physical force for both"))
    parser.add_argument("--starts", type=int, default=64, help="Newton starts (default 64)")


def main_compare(args) -> int:
    from .compare import compare, energy_grids, format_comparison, plot_energy_contours

    rom, truth = _load(args.spec), _truth(args)
    result = compare(rom, truth, _force(truth, args.force), starts=args.starts)
    text = format_comparison(result)
    grids = energy_grids(rom, truth)
    text += "\n\nenergies in physical coordinates, relative RMS difference learned vs true\n"
    text += "\n".join(f"  slice q{g.dofs[0] + 1}-q{g.dofs[1] + 1}: V {g.relative_rms('V'):.4f}  "
                      f"T {g.relative_rms('T'):.4f}" for g in grids)
    print(text)
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "comparison.txt").write_text(text + "\n")
        doc = result.to_dict()
        doc["energy_relative_rms"] = [{"dofs": list(g.dofs), "V": g.relative_rms("V"),
                                       "T": g.relative_rms("T")} for g in grids]
        (args.out / "comparison.json").write_text(json.dumps(doc, indent=1) + "\n")
        for which in ("V", "T"):
            plot_energy_contours(grids, which, args.out / f"energy_{which}.png")
        print(f"wrote {args.out}/comparison.txt, comparison.json, energy_V.png, energy_T.png")
    return 0
