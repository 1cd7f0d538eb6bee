"""``llnn export RUN_DIR --out ROM_DIR [--no-c] [--data FILE.npz]``."""
from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", metavar="RUN_DIR", help="a run folder or pretrained:NAME")
    parser.add_argument("--out", required=True, metavar="ROM_DIR", help="the ROM folder to write")
    parser.add_argument("--no-c", action="store_true", help="skip C code generation and compilation")
    parser.add_argument("--data", metavar="FILE.npz",
                        help="verify on rows of this dataset (default: the normalization's range)")
    parser.add_argument("--samples", type=int, default=64, help="verification samples (default 64)")


def main(args: argparse.Namespace) -> int:
    from llnn_sym.rom import read_model_config
    from llnn_sym.specs import resolve_run_dir

    from llnn_sym.errors import UserError

    from .folder import export_rom

    if args.samples < 1:
        raise UserError(f"--samples must be >= 1, got {args.samples}")
    dataset = None
    if args.data:
        from training.datasets import load_dataset

        dataset = load_dataset(args.data, n=read_model_config(resolve_run_dir(args.run)).n)
    result = export_rom(args.run, args.out, dataset=dataset, c=not args.no_c, samples=args.samples)
    print(f"wrote {result.rom_dir}: {len(result.torch_difference)} functions, max relative"
          f" difference to torch {max(result.torch_difference.values()):.1e}")
    if result.c is not None:
        print(f"C: {result.c.message}")
        if result.library_difference:
            print(f"compiled library vs CasADi: max relative difference"
                  f" {max(result.library_difference.values()):.1e}")
    return 0
