"""``llnn export RUN_DIR --out ROM_DIR [--no-c] [--no-derivatives] [--data FILE.npz] [--batch B]``."""
from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from llnn_sym.batched import DEFAULT_BATCH

    parser.add_argument("run", metavar="RUN_DIR", help="a run folder or pretrained:NAME")
    parser.add_argument("--out", required=True, metavar="ROM_DIR", help="the ROM folder to write")
    parser.add_argument("--no-c", action="store_true", help="skip C code generation and compilation")
    parser.add_argument("--no-derivatives", action="store_true",
                        help="leave the derivative functions (jac_, fwd1_, adj1_, fwd1_adj1_) out of the C "
                             "library: a much faster compile, but casadi.external of it is not differentiable")
    parser.add_argument("--data", metavar="FILE.npz",
                        help="verify on rows of this dataset (default: the normalization's range)")
    parser.add_argument("--samples", type=int, default=64, help="verification samples (default 64)")
    parser.add_argument("--batch", type=int, default=DEFAULT_BATCH, metavar="B",
                        help=f"batch size of the batched functions ode_batch, ode_jacobian_batch, rk4_step_batch "
                             f"(B states per call as matrix columns; default {DEFAULT_BATCH}; 0: none)")


def main(args: argparse.Namespace) -> int:
    from llnn_sym.rom import read_model_config
    from llnn_sym.specs import resolve_run_dir

    from llnn_sym.errors import UserError

    from .folder import export_rom

    if args.samples < 1:
        raise UserError(f"--samples must be >= 1, got {args.samples}")
    if args.batch < 0:
        raise UserError(f"--batch must be >= 0 (0: no batched functions), got {args.batch}")
    dataset = None
    if args.data:
        from training.datasets import load_dataset

        dataset = load_dataset(args.data, n=read_model_config(resolve_run_dir(args.run)).n)
    result = export_rom(args.run, args.out, dataset=dataset, c=not args.no_c,
                        derivatives=not args.no_derivatives, samples=args.samples, batch=args.batch)
    print(f"wrote {result.rom_dir}: {len(result.torch_difference)} functions, max relative"
          f" difference to torch {max(result.torch_difference.values()):.1e}")
    if result.batch_note:
        print(f"batched functions: {result.batch_note}")
    if result.c is not None:
        print(f"C: {result.c.message}")
        if result.library_difference:
            print(f"compiled library vs CasADi: max relative difference"
                  f" {max(result.library_difference.values()):.1e}")
    return 0


# --------------------------------------------------------------------------- llnn fmu
def add_fmu_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("spec", metavar="SPEC", help="a ROM folder, a run folder or pretrained:NAME")
    parser.add_argument("--out", required=True, metavar="FILE.fmu", help="the FMU to write")
    parser.add_argument("--q0", type=float, nargs="+", metavar="Q",
                        help="physical initial positions (n); the states start at their lift (default 0)")
    parser.add_argument("--qdot0", type=float, nargs="+", metavar="V",
                        help="physical initial velocities (n, default 0)")
    parser.add_argument("--inputs", type=int, nargs="+", metavar="DOF",
                        help="actuated physical DOFs, 1-based: u[j] is the force on the j-th (default: all)")


def main_fmu(args: argparse.Namespace) -> int:
    """``llnn fmu SPEC --out FILE.fmu``: an FMI 3.0 model-exchange FMU of the ROM (casadi only, no torch)."""
    from llnn_sym.specs import load_model

    from .fmu import build_fmu

    if str(args.spec).startswith("truth:"):
        from llnn_sym.errors import UserError

        raise UserError(f"{args.spec} is a true system; an FMU is built from a ROM (a ROM folder, a run "
                        "folder or pretrained:NAME)")
    system = load_model(args.spec)
    build = build_fmu(system, args.out, q0=args.q0, qdot0=args.qdot0, inputs=args.inputs)
    print(f"wrote {build.path}: FMI 3.0 model exchange, {build.model_identifier} for {build.platform}, "
          f"{2 * system.m} states, {len(args.inputs or range(system.n))} inputs, {2 * system.n} outputs "
          f"({sum(build.seconds.values()):.1f} s, of which {build.seconds['compile']:.1f} s compiling)")
    return 0
