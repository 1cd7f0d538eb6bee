"""What the derivative functions cost in the exported C library, and what they buy.

    python benchmarks/c_derivatives.py [--run pretrained:two-dof] [--json]

Exports the run twice (with and without the derivative units), measuring the wall
time of code generation + compilation and the compiler's CPU time (user + system of
the child processes, which a loaded machine inflates less than wall time), and the
size of the sources and of the library. Above ``llnn_sym.rom.FULL_JACOBIAN_MAX_N``
physical DOFs, where the library leaves out ``jac_ode`` and ``jac_ode_implicit``, a third
export puts them back ("with_full_jacobians", the library before that limit). Then times,
per call from Python, the Jacobian of ``ode`` in [x; u], its Jacobian in [x; a] for one
actuator (u = e_k a, k the middle DOF) and the Hessian (of a fixed linear combination of
``ode``'s outputs) through ``casadi.external`` of each library against the same
derivatives of the CasADi functions on CasADi's virtual machine (per-call CPU time of
this thread), and checks they agree.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks")]

from export_speed import best_time  # noqa: E402  (this thread's CPU time: immune to other load)


def children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", default="pretrained:two-dof", help="run folder or pretrained:NAME")
    parser.add_argument("--json", action="store_true", help="print one JSON line last")
    args = parser.parse_args(argv)

    from export.folder import export_rom
    from llnn_sym import rom as rom_module
    from llnn_sym.rom_folder import load_compiled, load_rom_folder
    from llnn_sym.specs import resolve_run_dir

    tmp = Path(tempfile.mkdtemp(prefix="llnn-c-derivatives-"))
    report = {"run": args.run, "cflags": os.environ.get("CFLAGS", "default"), "cores": os.cpu_count(),
              "load_average": os.getloadavg()[0]}
    variants = [("with_derivatives", True), ("without_derivatives", False)]
    n = rom_module.read_model_config(resolve_run_dir(args.run)).n
    if n > rom_module.FULL_JACOBIAN_MAX_N:
        variants.insert(1, ("with_full_jacobians", True))
    limit = rom_module.FULL_JACOBIAN_MAX_N
    for label, derivatives in variants:
        cpu, tic = children_cpu(), time.perf_counter()
        try:
            rom_module.FULL_JACOBIAN_MAX_N = n if label == "with_full_jacobians" else limit
            result = export_rom(args.run, tmp / label, derivatives=derivatives, progress=False)
        finally:
            rom_module.FULL_JACOBIAN_MAX_N = limit
        report[label] = {
            "codegen_compile_wall_s": round(result.seconds["codegen_compile"], 1),
            "compiler_cpu_s": round(children_cpu() - cpu, 1),
            "export_wall_s": round(time.perf_counter() - tic, 1),
            "c_source_mb": round(sum(p.stat().st_size for p in (tmp / label / "c").glob("*.c")) / 1e6, 2),
            "library_mb": round(result.c.library.stat().st_size / 1e6, 2),
            "command": result.c.command.split("; ")[0],
        }
        print(label, report[label], flush=True)
    system = load_rom_folder(tmp / "with_derivatives")
    x, u, a = ca.MX.sym("x", 2 * system.m), ca.MX.sym("u", system.n), ca.MX.sym("a")
    actuator = ca.DM.zeros(system.n)
    actuator[system.n // 2] = 1.0
    w = ca.DM(np.linspace(1.0, 2.0, 2 * system.m))
    state = np.array(system.lift(system.params["q_shift"], np.zeros(system.n))).ravel()
    points = {"jacobian": (state, np.ones(system.n)), "actuator_jacobian": (state, 1.0), "hessian": (state, np.ones(system.n))}
    odes = {f"c_{label}": load_compiled(tmp / label, trust=True)["ode"]  # each its own export
            for label, derivatives in variants if derivatives}
    timings = {}
    for label, ode in (*odes.items(), ("casadi_vm", system.ode)):
        timings[label] = {k: (f, np.array(f(*points[k]))) for k, f in {
            "jacobian": ca.Function("jacobian_ode", [x, u], [ca.jacobian(ode(x, u), ca.vertcat(x, u))]),
            "actuator_jacobian": ca.Function("actuator_jacobian_ode", [x, a],
                                             [ca.jacobian(ode(x, actuator * a), ca.vertcat(x, a))]),
            "hessian": ca.Function("hessian_ode", [x, u], [ca.hessian(ca.dot(w, ode(x, u)), ca.vertcat(x, u))[0]]),
        }.items()}
    for kind in points:
        want = timings["casadi_vm"][kind][1]
        for label in odes:
            got = timings[label][kind][1]
            report[f"{kind}_{label}_relative_difference"] = float(np.max(np.abs(got - want)) / np.max(np.abs(want)))
        for label in timings:
            f = timings[label][kind][0]
            call = lambda: f(*points[kind])  # noqa: E731
            once = best_time(call, 1, repeat=1)
            report[f"{kind}_{label}_us"] = round(1e6 * best_time(call, max(1, min(200, int(0.2 / max(once, 1e-9))))), 1)
    for key, value in report.items():
        print(f"{key:56s} {value}")
    if args.json:
        print(json.dumps(report))
    return report


if __name__ == "__main__":
    main()
