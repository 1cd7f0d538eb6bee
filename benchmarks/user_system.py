"""The goal of issue 14 on a user-defined system: the shipped two-dof recipe, only n, m and the
system changed, on forcings it was not trained on, on free decay, and at the stable equilibrium.

    PYTHONPATH=$PWD python benchmarks/user_system.py --run RUN_DIR --system FILE.py[:FACTORY] [--json OUT]
    PYTHONPATH=$PWD python benchmarks/user_system.py --train --run RUN_DIR   # train first (the config below)

``--train`` runs ``llnn train CONFIG --out RUN_DIR`` (default config: the worked example,
examples/user_system/cart_pendulum.toml = training/configs/two_dof.toml with ``[data] system``
changed). Training forces every DOF with one harmonic F_i sin(omega_i t), |F_i| <= A = 5,
omega_i in [0, W = 5] rad/s, from rest. The held-out cases (10 s, dt = 0.01 s, each a
``training.validate.Case``, validated by Algorithm 2 as ``llnn validate`` does):

``paper-pattern``  from rest, F = (0.5, 1, 1, ...) (sin 2t + sin 4t): the paper's two-dof case force
``two-tone``       from rest, F_i = 0.4 A (sin(0.3 W t + i) + sin(0.7 W t)): two tones, phase per DOF
``chirp``          from rest, F_i = +-0.6 A sin(phi(t)), phi' sweeping 0.1 -> W over the case,
                   alternating signs over the DOFs
``decay-same``     free decay from q0 = 1.5 q_scale (the run's per-DOF training std), at rest
``decay-opposed``  free decay from q0 = 1.5 q_scale with alternating signs
``decay-large``    free decay from q0 = 2.5 q_scale (the example: theta0 = 0.45 rad)

Goal: worst per-DOF e_q <= 1.5 % over the forced cases and <= 3 % over the free decays; natural
frequencies and damping ratios of the linearization at the stable equilibrium nearest q = 0
(``llnn_sym.compare.compare``) within 1 % and 5 % of the truth's.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from llnn_sym.compare import compare  # noqa: E402
from llnn_sym.specs import load_model as load_rom  # noqa: E402
from training.run_folder import load_model  # noqa: E402
from training.validate import Case, validate  # noqa: E402

EXAMPLE = ROOT / "examples" / "user_system"
AMPLITUDE, BAND, T_END, DT = 5.0, 5.0, 10.0, 0.01
GOAL = dict(forced_e_q=0.015, decay_e_q=0.03, wn=0.01, zeta=0.05)


def cases(n: int, q_scale: np.ndarray) -> dict[str, Case]:
    """The held-out cases of an n-DOF system (module docstring)."""
    rest = np.zeros(n)
    idx = np.arange(n)
    sign = np.where(idx % 2 == 0, 1.0, -1.0)
    pattern = np.where(idx == 0, 0.5, 1.0)
    sweep = lambda t: 0.1 * t + 0.5 * (BAND - 0.1) * t**2 / T_END  # noqa: E731  phi(t)
    forced = {
        "paper-pattern": lambda t: pattern * (np.sin(2 * t) + np.sin(4 * t)),
        "two-tone": lambda t: 0.4 * AMPLITUDE * (np.sin(0.3 * BAND * t + idx) + np.sin(0.7 * BAND * t)),
        "chirp": lambda t: 0.6 * AMPLITUDE * sign * np.sin(sweep(t)),
    }
    out = {name: Case(f, rest, rest, T_END, DT, name) for name, f in forced.items()}
    free = lambda t: rest  # noqa: E731
    out["decay-same"] = Case(free, 1.5 * q_scale, rest, T_END, DT, "decay-same")
    out["decay-opposed"] = Case(free, 1.5 * q_scale * sign, rest, T_END, DT, "decay-opposed")
    out["decay-large"] = Case(free, 2.5 * q_scale, rest, T_END, DT, "decay-large")
    return out


def stable_modes(run: Path, system: str) -> dict:
    """Frequencies and damping ratios at the true stable equilibrium nearest q = 0, truth and ROM."""
    rom, truth = load_rom(run), load_rom(f"truth:{system}")
    matches = [m for m in compare(rom, truth).matches if m.truth.stability == "stable" and m.rom_modes]
    if not matches:
        return dict(found=False)
    m = min(matches, key=lambda m: np.abs(m.truth.q).max())
    tm, rm = m.truth_modes, m.rom_modes
    k = min(tm.wn.size, rm.wn.size)
    return dict(found=True, q=m.truth.q.tolist(), wn_true=tm.wn.tolist(), wn_rom=rm.wn.tolist(),
                zeta_true=tm.zeta.tolist(), zeta_rom=rm.zeta.tolist(),
                wn_rel=(np.abs(rm.wn[:k] / tm.wn[:k] - 1)).tolist(),
                zeta_rel=(np.abs(rm.zeta[:k] / tm.zeta[:k] - 1)).tolist())


def evaluate(run: Path, system: str) -> dict:
    model, cfg = load_model(run)
    q_scale = model.q_scale.detach().numpy().astype(float)
    results = {}
    for name, case in cases(cfg.model.n, q_scale).items():
        r = validate(model, system, case)
        results[name] = dict(e_q=r.e_q.tolist(), e_qdot=r.e_v.tolist(), q0=case.q0.tolist(),
                             max_abs_q=np.abs(r.q_true).max(0).tolist())
    forced = max(max(v["e_q"]) for k, v in results.items() if not k.startswith("decay"))
    decay = max(max(v["e_q"]) for k, v in results.items() if k.startswith("decay"))
    modes = stable_modes(run, system)
    summary = dict(worst_forced_e_q=forced, worst_decay_e_q=decay,
                   worst_wn_rel=max(modes["wn_rel"]) if modes["found"] else None,
                   worst_zeta_rel=max(modes["zeta_rel"]) if modes["found"] else None)
    summary["goal_met"] = bool(modes["found"] and forced <= GOAL["forced_e_q"] and decay <= GOAL["decay_e_q"]
                               and summary["worst_wn_rel"] <= GOAL["wn"]
                               and summary["worst_zeta_rel"] <= GOAL["zeta"])
    return dict(run=str(run), system=system, cases=results, modes=modes, summary=summary, goal=GOAL)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--run", type=Path, required=True, help="run folder (written with --train)")
    parser.add_argument("--system", help="the true system (default: the run's data.system)")
    parser.add_argument("--train", action="store_true", help="train the run first")
    parser.add_argument("--config", type=Path, default=EXAMPLE / "cart_pendulum.toml")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="TABLE.KEY=VALUE")
    parser.add_argument("--json", type=Path, help="write the results here")
    args = parser.parse_args(argv)
    if args.train:
        from training.config import load_config
        from training.trainer import train

        tic = time.perf_counter()
        result = train(load_config(args.config, args.overrides), args.run, progress=False)
        print(f"trained {args.run} in {time.perf_counter() - tic:.0f} s: {result.metrics['epochs']} epochs, "
              f"best epoch {result.metrics['best_epoch']}")
    from training.run_folder import read_config

    system = args.system or read_config(args.run).data.system  # this script runs the file the run names
    out = evaluate(args.run, system)
    for name, r in out["cases"].items():
        print(f"{name:>14}: e_q = {', '.join(f'{e:.4f}' for e in r['e_q'])}   "
              f"e_qdot = {', '.join(f'{e:.4f}' for e in r['e_qdot'])}   max|q| = "
              f"{', '.join(f'{e:.3f}' for e in r['max_abs_q'])}")
    md = out["modes"]
    if md["found"]:
        print(f"stable equilibrium q = {np.round(md['q'], 6).tolist()}: wn truth {np.round(md['wn_true'], 5).tolist()} "
              f"ROM {np.round(md['wn_rom'], 5).tolist()}; zeta truth {np.round(md['zeta_true'], 5).tolist()} "
              f"ROM {np.round(md['zeta_rom'], 5).tolist()}")
    else:
        print("no stable ROM equilibrium matched the truth's")
    print(json.dumps(out["summary"]))
    if args.json:
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0 if out["summary"]["goal_met"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
