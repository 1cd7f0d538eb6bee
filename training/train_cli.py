"""``llnn train CONFIG.toml [--data FILE.npz] --out RUN_DIR [--set key=value ...] [--resume]``."""
from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("config", help="training config TOML ([model], [data], [train] tables)")
    parser.add_argument("--data", metavar="FILE.npz",
                        help="dataset file (default: generate the config's [data] dataset)")
    parser.add_argument("--out", required=True, metavar="RUN_DIR", help="run folder to write")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="TABLE.KEY=VALUE", help="override a config key, e.g. train.lr=1e-3")
    parser.add_argument("--resume", action="store_true",
                        help="continue from RUN_DIR/resume.pt (only [train] keys may change)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def main(args: argparse.Namespace) -> int:
    from .config import load_config
    from .datasets import load_dataset
    from .trainer import train

    cfg = load_config(args.config, args.overrides)
    data = load_dataset(args.data, n=cfg.model.n) if args.data else None
    result = train(cfg, args.out, data, resume=args.resume, progress=not args.quiet)
    m = result.metrics
    if not m["best_epoch"]:
        best = "no epoch had a finite validation score: the last epoch's weights are saved"
    elif m["best_val_rollout"] is not None:
        best = f"best validation rollout error {m['best_val_rollout']:.4g} at epoch {m['best_epoch']}"
    else:
        best = f"best validation loss {m['best_val_loss']:.4g} at epoch {m['best_epoch']}"
    failures = m.get("rollout_failures") or []
    if failures:
        first = failures[0]
        print(f"{len(failures)} validation rollout(s) scored inf (never selected), first at epoch "
              f"{first['epoch']}: {first['problem']}; all are listed in metrics.json (rollout_failures)")
    rayleigh = f"alpha {m['alpha']:.4g}, beta {m['beta']:.4g}"
    if cfg.model.damping in ("constant", "quadratic"):  # alpha, beta are only the Rayleigh part of C
        rayleigh = f"{cfg.model.damping} learned damping on top of {rayleigh}"
    mirrored = ", on the training series and their mirror images" if cfg.train.mirror else ""
    print(f"{args.out}: {m['epochs']} epochs ({m['stop_reason']}), {best}, {rayleigh}{mirrored}, "
          f"{m['train_seconds']:.1f} s")
    return 0
