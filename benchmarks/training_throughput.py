"""Training throughput: samples per second of loss + backward, fast path vs literal Algorithm 1.

    python benchmarks/training_throughput.py [--json] [--repeats 7] [--threads 1]

Same model, same batch, same process for both; the two are timed alternately so
that load from other processes hits both alike. Cases: n = m = 2 (two-dof sizes
of Table 2, batch 256), (n, m) = (5, 4) (five-dof sizes, batch 400) and a
50-DOF Duffing chain with m = 8 (five-dof sizes, batch 256). Reported: the
median over the repeats. With --json the last line is
``{"speedup": {"n2": x, "n5": y, "n50": z}, "samples_per_second": {...}, ...}``.
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import torch
from tqdm.auto import tqdm

from llnn_sym.architecture import ModelConfig
from training.loss import LossScales, loss_terms
from training.model import LLNN

FIVE_DOF_SIZES = dict(kinetic_width=64)
CASES = {  # name -> (ModelConfig, batch size)
    "n2": (ModelConfig(n=2, m=2), 256),
    "n5": (ModelConfig(n=5, m=4, **FIVE_DOF_SIZES), 400),
    "n50": (ModelConfig(n=50, m=8, **FIVE_DOF_SIZES), 256),
}


def step_seconds(model, batch, literal: bool) -> float:
    """Wall time of one loss + backward."""
    model.zero_grad(set_to_none=True)
    t0 = time.perf_counter()
    loss_terms(model, *batch, 1.0, LossScales.unit(batch[0].shape[1], batch[0].dtype),
               literal=literal).total.backward()
    return time.perf_counter() - t0


def measure(repeats: int, literal_repeats_n50: int) -> dict:
    out = {}
    for name, (cfg, B) in tqdm(CASES.items(), desc="cases"):
        torch.manual_seed(0)
        model = LLNN(cfg)
        batch = [torch.randn(B, cfg.n) for _ in range(4)]
        reps = repeats if name != "n50" else literal_repeats_n50
        times = {"fast": [], "literal": []}
        step_seconds(model, batch, False)  # warm-up
        step_seconds(model, batch, True)
        for _ in tqdm(range(reps), desc=name, leave=False):
            for method in ("fast", "literal"):
                times[method].append(step_seconds(model, batch, method == "literal"))
        med = {k: statistics.median(v) for k, v in times.items()}
        out[name] = dict(batch=B, n=cfg.n, m=cfg.m, median_seconds=med,
                         samples_per_second={k: B / v for k, v in med.items()},
                         speedup=med["literal"] / med["fast"])
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print a JSON summary as the last line")
    parser.add_argument("--repeats", type=int, default=7, help="timed steps per method (default 7)")
    parser.add_argument("--repeats-n50", type=int, default=3,
                        help="timed steps per method for n = 50 (the literal step takes seconds)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    res = measure(args.repeats, args.repeats_n50)
    for name, r in res.items():
        sps = r["samples_per_second"]
        print(f"{name}: (n, m) = ({r['n']}, {r['m']}), batch {r['batch']}: fast {sps['fast']:.0f} "
              f"samples/s, literal {sps['literal']:.0f} samples/s, speedup {r['speedup']:.1f}x")
    if args.json:
        print(json.dumps({
            "speedup": {k: r["speedup"] for k, r in res.items()},
            "samples_per_second": {k: r["samples_per_second"] for k, r in res.items()},
            "threads": args.threads, "torch": torch.__version__,
        }))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
