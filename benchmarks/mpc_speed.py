"""MPC solve time: the ROM as native CasADi expressions vs the ROM as a casadi.Callback around torch.

The second is what a user without this project would do: wrap the torch model's
one-period step (RK4 over the latent ODE, written with the torch functions of
``training.loss``) in a ``casadi.Callback`` with a torch-autograd Jacobian, and
hand that to the same MPC. Both run the snap-through scenario in closed loop on
the true two-dof plant, in the same process, with identical MPC settings: the
scenario's (real-time iteration, 10 x 0.3 s, LQR terminal cost) with latent
tracking, so that every model evaluation goes through the Callback; the median
solve time per MPC step is compared. Also timed: the CasADi ROM's RTI from
gcc-compiled C (which the Callback cannot offer), and IPOPT to convergence with
L-BFGS (both models: the Callback has no second derivatives), Gauss-Newton and
exact Hessians.

Without ``--run`` the ROM is a random ``training.model.LLNN`` of the paper's
two-dof size (Table 2), rebuilt by ``llnn_sym.rom.rom_from_arrays``: solve
times depend on the network's size, not on how well it was trained.

    python benchmarks/mpc_speed.py [--steps 10] [--horizon N] [--run RUN_DIR] [--five-dof K] [--json]

``--five-dof K`` also runs K periods of the vibration-suppression scenario with
``pretrained:five-dof`` as the RTI model on the true five-dof plant, through the CasADi VM and
from compiled C. With ``--json`` the last line carries ``rti_step_ms_vm``,
``rti_step_ms_compiled`` (median RTI step, CasADi VM and compiled C) and, with ``--five-dof``,
``five_dof_rti_real_time_factor`` (VM) and ``five_dof_rti_real_time_factor_compiled``.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import time

import casadi as ca
import numpy as np
import torch
from tqdm import tqdm

from llnn_sym.architecture import ModelConfig
from llnn_sym.closed_loop import get_scenario, run_closed_loop
from llnn_sym.integrate import discretize
from llnn_sym.mpc import MPC
from llnn_sym.rom import read_model_config, read_weights, rom_from_arrays
from llnn_sym.systems import get_system
from training.loss import latent_force, latent_input, latent_mass
from training.model import LLNN, load_weight_arrays, weight_arrays


def torch_step(net: LLNN, dt: float):
    """x_next = RK4 over one period of the torch latent ODE, x (2m,), u (n,) -> (2m,)."""
    m = net.cfg.m

    def ode(x, u):
        z, zd = x[None, :m], x[None, m:]
        bias = latent_force(net, z, zd, torch.zeros_like(zd))
        zdd = torch.linalg.solve(latent_mass(net, z, zd), (latent_input(net, z, u[None]) - bias)[..., None])
        return torch.cat([zd[0], zdd[0, :, 0]])

    def step(x, u):
        k1 = ode(x, u)
        k2 = ode(x + dt / 2 * k1, u)
        k3 = ode(x + dt / 2 * k2, u)
        k4 = ode(x + dt * k3, u)
        return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    return step


def _t(a) -> torch.Tensor:
    return torch.as_tensor(np.array(a, float).ravel(), dtype=torch.float64)


class TorchStep(ca.Callback):
    """``F(x, u) -> x_next`` evaluated by torch, with a torch-autograd Jacobian."""

    def __init__(self, name: str, step, nx: int, nu: int, opts=None):
        ca.Callback.__init__(self)
        self.step, self.nx, self.nu = step, nx, nu
        self.construct(name, opts or {})

    def get_n_in(self):
        return 2

    def get_n_out(self):
        return 1

    def get_sparsity_in(self, i):
        return ca.Sparsity.dense(self.nx if i == 0 else self.nu, 1)

    def get_sparsity_out(self, i):
        return ca.Sparsity.dense(self.nx, 1)

    def eval(self, arg):
        with torch.no_grad():
            return [ca.DM(self.step(_t(arg[0]), _t(arg[1])).numpy())]

    def has_jacobian(self):
        return True

    def get_jacobian(self, name, inames, onames, opts):
        self._jac = TorchStepJacobian(name, self.step, self.nx, self.nu, opts)
        return self._jac


class TorchStepJacobian(ca.Callback):
    """(x, u, x_next) -> (dx_next/dx, dx_next/du) by ``torch.autograd.functional.jacobian``."""

    def __init__(self, name, step, nx, nu, opts):
        ca.Callback.__init__(self)
        self.step, self.nx, self.nu = step, nx, nu
        self.construct(name, opts)

    def get_n_in(self):
        return 3

    def get_n_out(self):
        return 2

    def get_sparsity_in(self, i):
        return ca.Sparsity.dense((self.nx, self.nu, self.nx)[i], 1)

    def get_sparsity_out(self, i):
        return ca.Sparsity.dense(self.nx, self.nx if i == 0 else self.nu)

    def eval(self, arg):
        jx, ju = torch.autograd.functional.jacobian(self.step, (_t(arg[0]), _t(arg[1])))
        return [ca.DM(jx.numpy()), ca.DM(ju.numpy())]


def random_model(seed: int) -> tuple[ModelConfig, LLNN]:
    torch.manual_seed(seed)
    cfg = ModelConfig(n=2, m=2)  # the paper's two-dof sizes are the defaults
    return cfg, LLNN(cfg).double()


def trained_model(run_dir: str) -> tuple[ModelConfig, LLNN]:
    cfg = read_model_config(run_dir)
    return cfg, load_weight_arrays(LLNN(cfg).double(), read_weights(run_dir))


def time_variant(label, model, settings, steps, discrete=None) -> dict:
    sc = get_scenario("snap-through")
    t0 = time.perf_counter()
    mpc = MPC(model, settings, sc.target_q, discrete=discrete)
    build = time.perf_counter() - t0
    res = run_closed_loop(mpc, get_system(sc.plant), sc.q0, steps=steps, progress=True)
    s = res.summary()
    return dict(variant=label, build_s=build, solve_time_median_s=s["solve_time_median_s"],
                solve_time_max_s=s["solve_time_max_s"], real_time_factor=s["real_time_factor"],
                failed_solves=s["failed_solves"], iterations_median=float(np.median(res.iterations)),
                final_q=s["final_q"])


def five_dof_rti(steps: int, codegen: str) -> dict:
    """The vibration-suppression scenario's summary with pretrained:five-dof as the RTI model."""
    from llnn_sym.closed_loop import run_scenario
    from llnn_sym.specs import load_model

    return run_scenario(load_model("pretrained:five-dof"), "vibration-suppression", steps=steps, method="rti",
                        hessian="gauss-newton", codegen=codegen)[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=10, help="closed-loop MPC steps per variant")
    ap.add_argument("--horizon", type=int, help="shooting intervals (default: the scenario's)")
    ap.add_argument("--run", help="a trained two-dof run folder instead of a random model")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-extras", action="store_true",
                    help="only the RTI variants (skip IPOPT)")
    ap.add_argument("--five-dof", type=int, default=0, metavar="K",
                    help="also K periods of vibration-suppression with pretrained:five-dof (RTI)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)

    cfg, net = trained_model(args.run) if args.run else random_model(args.seed)
    rom = rom_from_arrays(cfg, weight_arrays(net), sym="MX", name="rom")
    scenario = get_scenario("snap-through").settings
    base = dataclasses.replace(scenario, horizon=args.horizon or scenario.horizon, cost="latent", Q=10.0)
    ipopt = dataclasses.replace(base, method="ipopt", max_iter=500)
    callback = TorchStep("torch_step", torch_step(net, base.period), 2 * cfg.m, cfg.n)
    x, u = np.array(rom.lift([0.1, -0.2], [0.3, 0.1])).ravel(), np.array([0.5, -1.0])
    same = np.array(discretize(rom, base.period)(x, u)).ravel()
    np.testing.assert_allclose(np.array(callback(x, u)).ravel(), same, rtol=1e-9, atol=1e-12)  # one model
    rows = []
    for label, settings, discrete in tqdm([
        ("casadi-rom, RTI", base, None),
        ("torch-callback, RTI", base, callback),
        ("casadi-rom, RTI, compiled C", dataclasses.replace(base, codegen="c"), None),
        *([] if args.no_extras else [
            ("casadi-rom, IPOPT L-BFGS", dataclasses.replace(ipopt, hessian="limited-memory"), None),
            ("torch-callback, IPOPT L-BFGS", dataclasses.replace(ipopt, hessian="limited-memory"), callback),
            ("casadi-rom, IPOPT Gauss-Newton", ipopt, None),
            ("casadi-rom, IPOPT Gauss-Newton, compiled C", dataclasses.replace(ipopt, codegen="c"), None),
            ("casadi-rom, IPOPT exact Hessian", dataclasses.replace(ipopt, hessian="exact"), None),
        ]),
    ], desc="variants", unit="variant"):
        rows.append(time_variant(label, rom, settings, args.steps, discrete))
    median = {r["variant"]: r["solve_time_median_s"] for r in rows}
    ratios = {"callback_over_casadi_rti": median["torch-callback, RTI"] / median["casadi-rom, RTI"],
              "callback_over_compiled_rti": median["torch-callback, RTI"] / median["casadi-rom, RTI, compiled C"]}
    if not args.no_extras:
        ratios["callback_over_casadi_ipopt_lbfgs"] = (median["torch-callback, IPOPT L-BFGS"]
                                                     / median["casadi-rom, IPOPT L-BFGS"])
    five = {codegen: five_dof_rti(args.five_dof, codegen) for codegen in ("none", "c")} if args.five_dof else None
    out = dict(benchmark="mpc_speed", scenario="snap-through", model="random" if not args.run else args.run,
               horizon=base.horizon, period_s=base.period, steps=args.steps, variants=rows,
               median_ratios=ratios, torch_threads=1,
               rti_step_ms_vm=1e3 * median["casadi-rom, RTI"], rti_step_ms_compiled=1e3 * median["casadi-rom, RTI, compiled C"],
               five_dof_rti_real_time_factor=five and five["none"]["real_time_factor"],
               five_dof_rti_real_time_factor_compiled=five and five["c"]["real_time_factor"],
               five_dof=five and five["none"], five_dof_compiled=five and five["c"],
               machine=f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} torch thread")
    for r in rows:
        print(f"{r['variant']:42s} median {r['solve_time_median_s'] * 1e3:9.1f} ms  max "
              f"{r['solve_time_max_s'] * 1e3:9.1f} ms  RTF {r['real_time_factor']:7.2f}  "
              f"iters {r['iterations_median']:5.0f}  build {r['build_s']:6.1f} s  failed {r['failed_solves']}")
    for key, value in ratios.items():
        print(f"median solve time ratio {key}: {value:.2f}x")
    for codegen, run in (five or {}).items():
        print(f"five-dof vibration-suppression, pretrained:five-dof RTI{', compiled C' if codegen == 'c' else ''}: median "
              f"{run['solve_time_median_s'] * 1e3:.1f} ms per {run['control_period_s']} s period (real-time factor "
              f"{run['real_time_factor']:.3f}), RMS {run['rms_controlled']:.4f} vs {run['rms_uncontrolled']:.4f} "
              f"uncontrolled, {run['failed_solves']} failed")
    if args.json:
        print(json.dumps(out))


if __name__ == "__main__":
    main()
