"""How fast the exported ROM is: ``ode`` through torch, the CasADi VM and compiled C.

    python benchmarks/export_speed.py [--run RUN_DIR] [--batch B] [--json]

For the shipped two-dof networks (``pretrained:two-dof``; a randomly initialized
model of the paper's two-dof size until it exists: V 3 x 128, encoder/decoder
1 x 64, structured T 1 x 128, n = m = 2) this measures

* the per-call time of ``ode(x, u)`` on one state through (a) torch (the
  trainer's hand-written derivative path ``training.loss``, and the autograd
  reference ``export.reference``), (b) the CasADi virtual machine, (c) the
  compiled library via ``casadi.external`` (through ``Function.buffer``, and as
  a plain call with DM arguments), (d) the compiled library mapped over 10,000
  states (per state); (c) also with CasADi's own dense kernel, and (c'') with V's
  gradient and Hessian-vector product by CasADi's AD (four sweeps through V)
  instead of the rebuild's fused value-and-tangent sweeps (two);
* the wall time of ``llnn export`` (rebuild + torch verification + save +
  codegen + compile + library check) and the size of the C sources;
* the FLOPs of one ``ode`` evaluation, counted from its instructions (matrix
  products 2 n m k, every other operation one per element), the bytes of constant
  matrices (the weights) its products read, both for (c) and (c''), and the rate (d)
  achieves; the time one core needs to read those bytes from cache (a vectorized sum over
  an array of that size, compiled with the same flags): the bound of a one-state ``ode``;
  and the core's float64 peak (16 independent chains of 8-lane fused multiply-adds in
  registers, same flags): the bound of any FLOP rate;
* (e) the batched ``ode_batch`` of the library (exported with ``--batch``, default
  1024 states per call, networks as matrix-matrix products) per state, against the
  torch fast path evaluating the same states as one batch, and its FLOP rate
  (FLOPs of ``ode_batch`` counted the same way).

Per-call times are the calling thread's CPU time (``time.thread_time``, best of
5; the pairs whose ratios are reported, one-state C and torch, fused and AD sweeps, batched C
and torch, best of 7 rounds timed alternately), single-threaded on both sides (``torch.set_num_threads(1)``; one state per
call gains nothing from threads), so other load on a shared machine does not
inflate them; the export time is wall time. With ``--json`` the last line is one
JSON object (``ode_call_speedup_vs_torch`` = (a) / (c), ``export_compile_s``,
``batched_speedup_vs_torch`` = torch batch / (e), ``batched_gflops``, ...).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
import timeit
from pathlib import Path

import casadi as ca
import numpy as np
from tqdm.auto import tqdm

from llnn_sym.buffered import BufferedFunction

STATES = 10_000


def best_time(call, number: int, repeat: int = 5, timer=time.thread_time) -> float:
    """Best per-call time of ``call`` in seconds: this thread's CPU time (immune to other load) by
    default; ``timer=time.perf_counter`` for wall time (code that may run on other threads)."""
    call()
    return min(timeit.repeat(call, number=number, repeat=repeat, timer=timer)) / number


_READ_KERNEL = """
typedef double v8 __attribute__((vector_size(64), aligned(64)));
double sweep(const double* a, long n, long reps) {
  v8 s0 = {0}, s1 = {0}, s2 = {0}, s3 = {0};
  for (long r = 0; r < reps; ++r)
    for (long i = 0; i + 32 <= n; i += 32) {
      s0 += *(const v8*)(a + i); s1 += *(const v8*)(a + i + 8);
      s2 += *(const v8*)(a + i + 16); s3 += *(const v8*)(a + i + 24);
    }
  v8 s = s0 + s1 + s2 + s3;
  double t = 0;
  for (int k = 0; k < 8; ++k) t += s[k];
  return t;
}
"""


_FMA_KERNEL = """
typedef double v8 __attribute__((vector_size(64)));
double fma_chains(double m, double c, long reps) {
  v8 a[16];
  for (int q = 0; q < 16; ++q) for (int k = 0; k < 8; ++k) a[q][k] = q + k;
  for (long r = 0; r < reps; ++r)
    for (int q = 0; q < 16; ++q) a[q] = a[q] * m + c;
  double t = 0;
  for (int q = 0; q < 16; ++q) t += a[q][0];
  return t;
}
"""


def _compiled(source: str, folder: Path, name: str, argtypes):
    """The C function ``name`` of ``source``, compiled with the library's flags into ``folder``."""
    import ctypes

    from export.codegen import compile_library, find_compiler

    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{name}.c").write_text(source)
    compile_library(find_compiler(), [folder / f"{name}.c"], folder / f"lib{name}.so")
    function = getattr(ctypes.CDLL(str(folder / f"lib{name}.so")), name)
    function.restype, function.argtypes = ctypes.c_double, argtypes
    return function


def fma_peak(folder: Path) -> float:
    """FLOP per second of one core's fused multiply-adds on 8 float64 lanes, 16 independent chains
    in registers (the peak of any kernel), compiled with the library's flags; best of 5."""
    import ctypes

    chains = _compiled(_FMA_KERNEL, folder, "fma_chains", [ctypes.c_double, ctypes.c_double, ctypes.c_long])
    reps = 20_000_000
    return 16 * 8 * 2 * reps / best_time(lambda: chains(1.0000001, 1e-9, reps), 1)


def read_bandwidth(nbytes: int, folder: Path) -> float:
    """Bytes per second one core reads from an array of ``nbytes`` that stays in cache (the
    bound of a kernel that streams that many bytes of weights per call), by a vectorized sum
    compiled with the library's flags; best of 5."""
    import ctypes

    sweep = _compiled(_READ_KERNEL, folder, "sweep", [ctypes.c_void_p, ctypes.c_long, ctypes.c_long])
    count = nbytes // 256 * 32  # whole 32-double blocks
    data = np.ones(count + 8)
    start = data.ctypes.data + (-data.ctypes.data) % 64
    reps = max(1, int(2e9 // (8 * count)))
    return 8 * count * reps / best_time(lambda: sweep(start, count, reps), 1)


def alternating_best(calls, rounds: int = 7) -> list[float]:
    """Best per-call CPU time of each ``(call, number)`` in ``calls``, timed in alternating rounds
    so that load from other processes hits each alike (the ratios are then of one moment)."""
    times = [[best_time(call, number, 1) for call, number in calls] for _ in range(rounds)]
    return [min(column) for column in zip(*times)]


def random_two_dof_run(folder: Path) -> Path:
    """A run folder holding a randomly initialized model of the paper's two-dof size."""
    import torch
    from safetensors.numpy import save_file

    from llnn_sym.architecture import ModelConfig
    from training.model import LLNN, weight_arrays

    torch.manual_seed(0)
    model = LLNN(ModelConfig(n=2, m=2)).double()
    model.set_normalization([0.0, 0.0], [0.5, 0.5], 1.0)
    folder.mkdir(parents=True, exist_ok=True)
    save_file(weight_arrays(model), str(folder / "model.safetensors"))
    (folder / "config.toml").write_text("[model]\nn = 2\nm = 2\n")
    return folder


def ode_flops(f: ca.Function) -> dict:
    """Operation counts of one evaluation of an MX function without call nodes, and the bytes
    of the constant matrices (weights) its products read (``weight_bytes``)."""
    matmul = elementwise = weight_bytes = 0
    for k in range(f.n_instructions()):
        op = f.instruction_id(k)
        if op in (ca.OP_INPUT, ca.OP_OUTPUT, ca.OP_CONST, ca.OP_PARAMETER):
            continue
        node = f.instruction_MX(k)
        if op == ca.OP_MTIMES:
            x, y = node.dep(1), node.dep(2)
            matmul += 2 * x.size1() * x.size2() * y.size2()
            weight_bytes += 8 * sum(d.nnz() for d in (x, y) if d.is_constant())
        elif op not in (ca.OP_RESHAPE, ca.OP_SUBREF, ca.OP_SUBASSIGN, ca.OP_HORZCAT, ca.OP_VERTCAT,
                        ca.OP_GETNONZEROS, ca.OP_SETNONZEROS, ca.OP_ADDNONZEROS, ca.OP_TRANSPOSE,
                        ca.OP_HORZSPLIT, ca.OP_VERTSPLIT, ca.OP_ASSIGN):
            elementwise += node.nnz()
    return {"matmul": matmul, "elementwise": elementwise, "total": matmul + elementwise, "weight_bytes": weight_bytes}


def torch_ode_callables(run_dir: Path):
    """(name, callable) pairs evaluating the torch model's ode on one state."""
    import torch

    from export.reference import TorchReference, torch_model
    from llnn_sym.rom import read_model_config, read_weights

    model = torch_model(read_model_config(run_dir), read_weights(run_dir)).eval()
    m = model.cfg.m
    x = torch.tensor([[0.1, -0.2, 0.3, 0.1]], dtype=torch.float64)
    u = torch.tensor([[0.5, -0.3]], dtype=torch.float64)
    reference = TorchReference(model)
    out = [("autograd reference", lambda: reference._ode(x[0], u[0]))]
    fast = torch_fast_ode(model)
    if fast is None:
        return out
    with torch.no_grad():
        np.testing.assert_allclose(fast(x, u).numpy()[0], reference._ode(x[0], u[0]).numpy(), rtol=1e-10)
    return [("training.loss fast path", lambda: fast(x, u))] + out


def torch_fast_ode(model):
    """``(x (S, 2m), u (S, n)) -> xdot (S, 2m)`` through the trainer's hand-written derivatives
    (``training.loss``), S states as one batch; None without the training package."""
    import torch

    try:
        from training.loss import latent_force, latent_input, latent_mass
    except ImportError:
        return None
    m = model.cfg.m

    def fast(x, u):
        z, zd = x[:, :m], x[:, m:]
        rhs = latent_input(model, z, u) - latent_force(model, z, zd, torch.zeros_like(z))
        return torch.cat([zd, torch.linalg.solve(latent_mass(model, z, zd), rhs)], -1)

    return fast


def batched_speed(run_dir: Path, library: Path, batch: int) -> dict:
    """Per-state time of the library's ``ode_batch`` on its B states against the torch fast path
    evaluating the same B states as one batch (both one thread), and the FLOP rate."""
    import torch

    from export.codegen import load_library
    from export.reference import torch_model
    from llnn_sym.batched import batched_functions
    from llnn_sym.rom import read_model_config, read_weights

    config, arrays = read_model_config(run_dir), read_weights(run_dir)
    rng = np.random.default_rng(2)
    X, U = rng.uniform(-0.5, 0.5, (4, batch)), rng.uniform(-1, 1, (2, batch))
    ode_batch = BufferedFunction(load_library(library, ["ode_batch"])["ode_batch"])
    (x_rows, u_rows), (xdot_rows,) = ode_batch.inputs, ode_batch.outputs  # row j: column j of x, u, xdot
    x_rows[...], u_rows[...] = X.T, U.T
    model = torch_model(config, arrays).eval()
    fast = torch_fast_ode(model)
    xt, ut = torch.tensor(X.T), torch.tensor(U.T)
    with torch.no_grad():
        c_s, torch_s = alternating_best([(ode_batch.evaluate, 20), (lambda: fast(xt, ut), 3)])
        np.testing.assert_allclose(xdot_rows, fast(xt, ut).numpy(), rtol=1e-9, atol=1e-9 * np.abs(xdot_rows).max())
    # the same graph unchunked (llnn_sym.batched evaluates it in chunks, one call each): no call nodes
    flops = ode_flops(batched_functions(config, arrays, batch, chunk=batch)["ode_batch"])
    return {
        "batch_size": batch,
        "c_batched_ode_us_per_state": round(c_s / batch * 1e6, 2),
        "torch_batched_ode_us_per_state": round(torch_s / batch * 1e6, 2),
        "batched_ode_flops_per_state": round(flops["total"] / batch),
        "batched_speedup_vs_torch": round(torch_s / c_s, 2),
        "batched_gflops": round(flops["total"] / c_s / 1e9, 2),
    }



def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", help="run folder or pretrained:NAME (default: pretrained:two-dof"
                                      " if shipped, else a random model of that size)")
    parser.add_argument("--batch", type=int, default=1024,
                        help="batch size of the exported ode_batch that is timed (default 1024)")
    parser.add_argument("--json", action="store_true", help="print one JSON line last")
    args = parser.parse_args(argv)

    import torch

    torch.set_num_threads(1)  # one state per call: threads only add overhead; C runs on one core too
    from export.codegen import generate_c, load_library
    from export.folder import export_rom
    from llnn_sym.rom import rom_functions, rom_from_run
    from llnn_sym.specs import pretrained_names, resolve_run_dir

    tmp = Path(tempfile.mkdtemp(prefix="llnn-export-speed-"))
    if args.run:
        run, source = args.run, args.run
    elif "two-dof" in pretrained_names():
        run, source = "pretrained:two-dof", "pretrained:two-dof"
    else:
        run, source = random_two_dof_run(tmp / "run"), "random two-dof-size model (no pretrained:two-dof yet)"
    bar = tqdm(total=7, desc="export_speed", unit="step")

    tic = time.perf_counter()
    result = export_rom(run, tmp / "rom", batch=args.batch, progress=False)
    export_s = time.perf_counter() - tic
    bar.update()
    c_dir = tmp / "rom" / "c"
    c_bytes = sum(p.stat().st_size for p in c_dir.glob("rom.[ch]"))

    x, u = ca.DM([0.1, -0.2, 0.3, 0.1]), ca.DM([0.5, -0.3])
    with torch.no_grad():
        torch_calls = dict(torch_ode_callables(resolve_run_dir(run)))
        torch_times = {"autograd reference": best_time(torch_calls["autograd reference"], 20)}
    bar.update()
    vm = ca.Function.load(str(result.rom_dir / "ode.casadi"))
    vm_s = best_time(lambda: vm(x, u), 200)
    bar.update()
    ext = load_library(result.c.library, ["ode"])["ode"]
    ext_dm_s = best_time(lambda: ext(x, u), 2000)
    buffered = BufferedFunction(ext)  # CasADi's low-overhead calling path: no DM conversions
    for a, value in zip(buffered.inputs, (x, u)):
        a[...] = np.array(value).T
    X = ca.DM(np.random.default_rng(0).uniform(-0.5, 0.5, (4, STATES)))
    U = ca.DM(np.random.default_rng(1).uniform(-1, 1, (2, STATES)))
    mapped = ext.map(STATES)
    map_s = best_time(lambda: mapped(X, U), 1, repeat=5) / STATES
    bar.update()
    rom = rom_from_run(run)
    plain = generate_c({"ode": rom_functions(rom)["ode"]}, tmp / "plain", name="plain", tune=False)
    plain_s = best_time(lambda: load_library(plain.library, ["ode"])["ode"](x, u), 300)
    ad_ode = rom_functions(dataclasses.replace(rom, potential_derivatives=None))["ode"]
    ad_build = generate_c({"ode": ad_ode}, tmp / "ad", name="ad")
    ad_buffered = BufferedFunction(load_library(ad_build.library, ["ode"])["ode"])
    for a, b in zip(ad_buffered.inputs, buffered.inputs):
        a[...] = b
    calls = [(buffered.evaluate, 5000), (ad_buffered.evaluate, 5000)]
    fast_torch = torch_calls.get("training.loss fast path")
    with torch.no_grad():
        ext_s, ad_s, *fast_s = alternating_best(calls + ([(fast_torch, 20)] if fast_torch else []))
    torch_times.update({"training.loss fast path": fast_s[0]} if fast_s else {})
    xdot, ad_xdot = buffered.outputs[0].ravel(), ad_buffered.outputs[0].ravel()
    np.testing.assert_allclose(xdot, np.array(ext(x, u)).ravel(), rtol=1e-15)
    np.testing.assert_allclose(ad_xdot, xdot, rtol=1e-12)
    bar.update()
    flops, ad_flops = ode_flops(vm), ode_flops(ad_ode)
    bandwidth, peak = read_bandwidth(flops["weight_bytes"], tmp / "read"), fma_peak(tmp / "fma")
    bar.update()
    batched = batched_speed(resolve_run_dir(run), result.c.library, args.batch)
    bar.update()
    bar.close()

    torch_s = min(torch_times.values())
    report = {
        "model": source,
        "export_compile_s": round(export_s, 2),
        "export_stages_s": {k: round(v, 2) for k, v in result.seconds.items()},
        "c_source_bytes": c_bytes,
        "torch_ode_us": {k: round(v * 1e6, 1) for k, v in torch_times.items()},
        "casadi_vm_ode_us": round(vm_s * 1e6, 1),
        "c_external_ode_us": round(ext_s * 1e6, 2),
        "c_external_ode_dm_call_us": round(ext_dm_s * 1e6, 2),
        "c_external_ode_casadi_kernel_us": round(plain_s * 1e6, 2),
        "c_external_ode_ad_sweeps_us": round(ad_s * 1e6, 2),
        "fused_sweeps_speedup": round(ad_s / ext_s, 2),
        "ode_ad_sweeps_flops": ad_flops,
        "cache_read_gb_per_s": round(bandwidth / 1e9, 1),
        "core_fma_peak_gflops": round(peak / 1e9, 1),
        "ode_weight_read_bound_us": round(flops["weight_bytes"] / bandwidth * 1e6, 2),
        "c_mapped_ode_us_per_state": round(map_s * 1e6, 2),
        "ode_n_instructions": vm.n_instructions(),
        "ode_flops": flops,
        "achieved_gflops_mapped": round(flops["total"] / map_s / 1e9, 2),
        "ode_call_speedup_vs_torch": round(torch_s / ext_s, 1),
        "ode_call_speedup_vs_torch_autograd": round(torch_times["autograd reference"] / ext_s, 1),
        **batched,
        "batched_speedup_vs_mapped": round(map_s * 1e6 / batched["c_batched_ode_us_per_state"], 2),
        "max_relative_difference_torch": max(result.torch_difference.values()),
        "max_relative_difference_library": max(result.library_difference.values()),
        "compile_command": result.c.command,
    }
    for key, value in report.items():
        print(f"{key:40s} {value}")
    if args.json:
        print(json.dumps(report))
    return report


if __name__ == "__main__":
    main()
