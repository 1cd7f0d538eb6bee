"""Training throughput: samples per second of loss + backward, fast path vs literal Algorithm 1.

    python benchmarks/training_throughput.py [--json] [--repeats 7] [--threads 1]
        [--compile 256,1024]

Same model, same batch, same process for both; the two are timed alternately so
that load from other processes hits both alike. Cases: n = m = 2 (two-dof sizes
of Table 2, batch 256), (n, m) = (5, 4) (five-dof sizes, batch 400) and a
50-DOF Duffing chain with m = 8 (five-dof sizes, batch 256). Reported: the
median over the repeats. With --json the last line is
``{"speedup": {"n2": x, "n5": y, "n50": z}, "samples_per_second": {...}, ...}``.
``--compile B1,B2,...`` adds the trainer's ``train.compile`` path on the two-dof sizes at those
batch sizes: loss + backward, compiled and eager timed alternately, and the compile time of each
graph (cold or from inductor's on-disk cache, whichever this machine has); in the JSON under
``compiled``.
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


def compiled_rates(batches: list[int], repeats: int) -> dict:
    """Samples/s of loss + backward, eager and through the trainer's ``train.compile`` path
    (:func:`training.trainer._batch_loss`), n = m = 2 two-dof sizes, per batch size."""
    from training.config import TrainConfig
    from training.trainer import _batch_loss

    cfg, _ = CASES["n2"]
    out = {}
    for B in batches:
        torch.manual_seed(0)
        model = LLNN(cfg)
        batch = [torch.randn(B, cfg.n) for _ in range(4)]
        scales = LossScales.unit(cfg.n, batch[0].dtype)
        paths = {k: _batch_loss(model, TrainConfig(batch_size=B, compile=k == "compiled"), scales)
                 for k in ("eager", "compiled")}
        t0 = time.perf_counter()
        paths["compiled"](*batch).total.backward()
        compile_s = time.perf_counter() - t0
        times = {k: [] for k in paths}
        for _ in tqdm(range(repeats), desc=f"compiled, batch {B}", leave=False):
            for k, loss in paths.items():
                model.zero_grad(set_to_none=True)
                t0 = time.perf_counter()
                loss(*batch).total.backward()
                times[k].append(time.perf_counter() - t0)
        med = {k: statistics.median(v) for k, v in times.items()}
        out[B] = dict(compile_seconds=compile_s, samples_per_second={k: B / v for k, v in med.items()},
                      speedup=med["eager"] / med["compiled"])
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print a JSON summary as the last line")
    parser.add_argument("--repeats", type=int, default=7, help="timed steps per method (default 7)")
    parser.add_argument("--repeats-n50", type=int, default=3,
                        help="timed steps per method for n = 50 (the literal step takes seconds)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--compile", help="comma-separated batch sizes: also time the compiled loss on them")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    res = measure(args.repeats, args.repeats_n50)
    compiled = compiled_rates([int(b) for b in args.compile.split(",")], 3 * args.repeats) if args.compile else {}
    for name, r in res.items():
        sps = r["samples_per_second"]
        print(f"{name}: (n, m) = ({r['n']}, {r['m']}), batch {r['batch']}: fast {sps['fast']:.0f} "
              f"samples/s, literal {sps['literal']:.0f} samples/s, speedup {r['speedup']:.1f}x")
    for B, r in compiled.items():
        sps = r["samples_per_second"]
        print(f"n2, batch {B}: compiled {sps['compiled']:.0f} samples/s, eager {sps['eager']:.0f} samples/s, "
              f"speedup {r['speedup']:.2f}x; compiled in {r['compile_seconds']:.1f} s")
    if args.json:
        print(json.dumps({
            "speedup": {k: r["speedup"] for k, r in res.items()},
            "samples_per_second": {k: r["samples_per_second"] for k, r in res.items()},
            "threads": args.threads, "torch": torch.__version__, "compiled": compiled,
        }))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
