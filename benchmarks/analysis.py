"""Timing of the analysis path: equilibria, linearize, simulate, discretize.

On the true systems and on a ROM of the default architecture (5 -> 4, random
weights in a temporary run folder; timing does not depend on training).

    python benchmarks/analysis.py
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from llnn_sym.architecture import ModelConfig
from llnn_sym.compare import paper_case
from llnn_sym.equilibria import equilibria
from llnn_sym.integrate import discretize, simulate
from llnn_sym.linearize import linearize
from llnn_sym.rom import write_random_run
from llnn_sym.specs import load_model


def random_run_folder(path: Path, n: int = 5, m: int = 4) -> Path:
    return write_random_run(path, ModelConfig(n=n, m=m), seed=0)


def timed(fn):
    tic = time.perf_counter()
    fn()
    return time.perf_counter() - tic


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        models = {
            "truth:two-dof": load_model("truth:two-dof"),
            "truth:five-dof": load_model("truth:five-dof"),
            "ROM 5->4 (MX)": load_model(random_run_folder(Path(tmp) / "run")),
        }
        rows = []
        for label, system in tqdm(models.items(), desc="models"):
            case = paper_case(system.n)
            F = discretize(system, 0.01)
            x0 = np.array(system.lift(case.q0, case.qdot0), float).ravel()
            rows.append((label, {
                "equilibria (64 starts)": timed(lambda: equilibria(system, starts=64)),
                "linearize": timed(lambda: linearize(system, x0)),
                "simulate paper case, cvodes": timed(
                    lambda: simulate(system, x0, case.t, case.force)),
                "rk4 step (F(x, u) call)": timed(
                    lambda: [F(x0, case.force(0.0)) for _ in range(1000)]) / 1000,
            }))
    for label, times in rows:
        print(label)
        for what, sec in times.items():
            print(f"  {what:<30} {sec * 1e3:10.2f} ms")


if __name__ == "__main__":
    main()
