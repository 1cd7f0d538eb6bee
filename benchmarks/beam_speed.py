"""Speed of the FE beam's potential V, internal force dV/dq and sparse tangent d2V/dq2 in CasADi.

For SX and MX: time to build each Function (expression + derivative) and the time of one
evaluation (median of repeats), at the sizes given.

    OMP_NUM_THREADS=1 python benchmarks/beam_speed.py --elements 17 67 335
"""
from __future__ import annotations

import argparse
import json
import time

import casadi as ca
import numpy as np

from llnn_sym.systems import Beam


def _median_eval(fun: ca.Function, q: np.ndarray, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fun(q)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def measure(elements: int, sym: str, repeats: int = 50) -> dict:
    beam = Beam(elements=elements, sym=sym)
    S = ca.SX if sym == "SX" else ca.MX
    q0 = np.random.default_rng(0).standard_normal(beam.n) * 1e-3
    out = dict(elements=elements, n=beam.n, sym=sym)
    for what in ("V", "f_int", "K"):
        t0 = time.perf_counter()
        q = S.sym("q", beam.n)
        V = beam.potential(q)
        expr = {"V": V, "f_int": ca.gradient(V, q), "K": ca.hessian(V, q)[0]}[what]
        fun = ca.Function(what, [q], [expr], {"cse": True})
        out[f"{what}_build_s"] = time.perf_counter() - t0
        out[f"{what}_eval_us"] = 1e6 * _median_eval(fun, q0, repeats)
        if what == "K":
            out["K_nnz"] = fun.nnz_out(0)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--elements", type=int, nargs="+", default=[17, 67, 335])
    args = parser.parse_args()
    rows = [measure(N, sym) for N in args.elements for sym in ("SX", "MX")]
    print(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
