"""``llnn data``: generate a dataset of a built-in or user system (paper section 3.2) as one .npz file."""
from __future__ import annotations

import argparse

from .datasets import RECIPES, generate


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("system", help="two-dof, five-dof, duffing-N (a chain of N masses), "
                                       "beam-N (clamped-clamped von Karman beam of N elements), "
                                       "cantilever-N, or a user system FILE.py[:FACTORY] (runs that "
                                       "file; its factory, default make, returns a MechanicalSystem)")
    parser.add_argument("--out", required=True, metavar="FILE.npz", help="output file")
    parser.add_argument("--series", type=int, default=None,
                        help="number of series (default: the recipe's: two-dof 50, five-dof 70, "
                             "noisy five-dof 100, beams 16)")
    parser.add_argument("--noise", type=float, default=0.0,
                        help="relative Gaussian noise on q, qdot, qddot, f "
                             "(0.05: std = 5%% of each channel's std); default 0")
    parser.add_argument("--recipe", default=None,
                        choices=sorted({name for family in RECIPES.values() for name in family}),
                        help="paper (default): section 3.2; noisy: section 4 (five-dof: forces on "
                             "masses 2 and 5, omega in [0, 12], 100 series); global (duffing-N): "
                             "loads on the first 4 modes, modal initial displacements; beams: "
                             "modal (default), points, free; user systems: paper (every DOF forced as "
                             "two-dof's), noisy (see the README's dataset table)")
    parser.add_argument("--seed", type=int, default=0, help="seed of forcing and noise (default 0)")


def main(args: argparse.Namespace) -> int:
    ds = generate(args.system, series=args.series, recipe=args.recipe, noise=args.noise,
                  seed=args.seed)
    ds.save(args.out)
    print(
        f"wrote {args.out}: {ds.meta['system']} recipe {ds.meta['recipe']}, {ds.series} series x "
        f"{ds.samples} samples, n = {ds.n}, q in [{ds.q.min():.3g}, {ds.q.max():.3g}], "
        f"f in [{ds.f.min():.3g}, {ds.f.max():.3g}], noise {args.noise:g}, seed {args.seed}"
    )
    return 0
