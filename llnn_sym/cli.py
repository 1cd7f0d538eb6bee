"""The ``llnn`` command line.

Each sub-command lives in its own module exposing ``add_arguments(parser)``
and ``main(args) -> int | None``. Only the chosen command's module is
imported, so symbolic commands start without torch.
"""
from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys

from .errors import UserError

#: command -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "data": ("training.data_cli", "generate a benchmark dataset (.npz)"),
    "train": ("training.train_cli", "train an L-LNN from a config and a dataset"),
    "sweep": ("training.sweep_cli", "train one config over a grid of overrides, runs side by side (Ray or processes)"),
    "validate": ("training.validate_cli", "Algorithm 2: simulate a trained model against the truth"),
    "export": ("export.cli", "rebuild a trained model as CasADi functions and C code"),
    "fmu": ("export.cli", "an FMI 3.0 model-exchange FMU of a ROM (for fmpy, Modelica tools, Simulink)"),
    "equilibria": ("llnn_sym.analysis_cli", "find and classify equilibria"),
    "linearize": ("llnn_sym.analysis_cli", "linearize at an equilibrium (python-control)"),
    "simulate": ("llnn_sym.analysis_cli", "integrate a model under a force"),
    "compare": ("llnn_sym.analysis_cli", "compare a ROM with the true system"),
    "mpc": ("llnn_sym.mpc_cli", "closed-loop MPC of the true plant with the ROM"),
    "report": ("llnn_sym.report", "write an HTML report"),
    "demo": ("llnn_sym.demo", "run the whole story on the built-in default"),
}


def _available() -> dict[str, tuple[str, str]]:
    """Commands whose module is present in this installation."""
    out = {}
    for name, (module, help_) in COMMANDS.items():
        if importlib.util.find_spec(module.rsplit(".", 1)[0]) is None:
            continue
        try:
            if importlib.util.find_spec(module) is not None:
                out[name] = (module, help_)
        except ModuleNotFoundError:
            pass
    return out


def build_parser(argv: list[str]) -> tuple[argparse.ArgumentParser, object | None]:
    from . import __version__

    parser = argparse.ArgumentParser(
        prog="llnn", description="Latent-Lagrangian neural network ROMs, rebuilt as CasADi."
    )
    parser.add_argument("--version", action="version", version=f"llnn-sym {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    chosen = argv[0] if argv else None
    module = None
    for name, (mod, help_) in _available().items():
        p = sub.add_parser(name, help=help_, description=help_)
        if name == chosen:
            module = importlib.import_module(mod)
            add = getattr(module, f"add_{name}_arguments", None) or module.add_arguments
            add(p)
            p.set_defaults(_main=getattr(module, f"main_{name}", None) or module.main)
    return parser, module


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser, _ = build_parser(argv)
    args = parser.parse_args(argv)
    if not getattr(args, "_main", None):
        parser.print_help()
        return 1
    try:
        return int(args._main(args) or 0)
    except UserError as exc:
        print(f"llnn {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"llnn {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
