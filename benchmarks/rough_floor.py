"""five-dof rough-decay: how far its start takes the latent coordinates beyond the training data.

The fitted L-LNN (training/configs/five_dof_fit.toml, trained here in seconds) and POD-Galerkin
with the true physics on the same 4-mode POD basis of the training displacements, simulated
from benchmarks/held_out.py's rough-decay start scaled by each factor, per-DOF e_q against the
truth; ``ratio`` is each latent coordinate's largest |z - z(0)| over the case divided by its
largest one in the training data (z(0): the equilibrium's), ``goal`` whether every DOF is within
issue 13's 1.25 x POD-Galerkin + 0.01. The fitted quartic potential is known only where the data go.

    python benchmarks/rough_floor.py [--scales 1,0.5,0.2] [--json]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np

from held_out import HeldOut
from llnn_sym.galerkin import galerkin_rom
from llnn_sym.metrics import dof_errors
from llnn_sym.pod import pod_basis
from llnn_sym.specs import load_model
from llnn_sym.systems import get_system
from reach import ROM_TOLERANCES, SYSTEMS, cvodes
from training.config import load_config
from training.datasets import generate
from training.trainer import train

CONFIG = Path(__file__).resolve().parents[1] / "training" / "configs" / "five_dof_fit.toml"


def measure(scales=(1.0, 0.5, 0.2, 0.1)) -> list[dict]:
    """One row per scale: ratio (m,), llnn and pod_galerkin per-DOF e_q (n,), goal (bool)."""
    cfg = load_config(CONFIG)
    data = generate(cfg.data.system, recipe=cfg.data.recipe, series=cfg.data.series, seed=cfg.data.seed,
                    progress=False)
    train_split, _ = data.split(cfg.data.validation_fraction, seed=cfg.data.seed)
    truth = get_system(cfg.data.system)
    spec = SYSTEMS[cfg.data.system].held_out
    assert isinstance(spec, HeldOut) and spec.rough
    case = spec.cases(truth)["rough-decay"]
    with tempfile.TemporaryDirectory() as run:
        train(cfg, run, data=data, progress=False)
        rom = load_model(run)
    x = ca.SX.sym("x", truth.n)
    encoder = ca.Function("encoder", [x], [rom.encoder(x)])
    E = np.array(encoder(np.eye(truth.n))) - np.array(encoder(np.zeros(truth.n)))  # affine: z - z(0) = E q
    Q = train_split.q.reshape(-1, truth.n)
    extent = np.abs(Q @ E.T).max(axis=0)
    galerkin = galerkin_rom(truth, pod_basis(Q, rom.m))
    rows = []
    for scale in scales:
        scaled = dataclasses.replace(case, q0=scale * case.q0)
        q_true = cvodes(truth, scaled)[0]
        e_llnn = dof_errors(q_true, cvodes(rom, scaled, ROM_TOLERANCES)[0])
        e_pod = dof_errors(q_true, cvodes(galerkin, scaled, ROM_TOLERANCES)[0])
        rows.append(dict(scale=scale, ratio=(np.abs(q_true @ E.T).max(axis=0) / extent).tolist(),
                         llnn=e_llnn.tolist(), pod_galerkin=e_pod.tolist(),
                         goal=bool(np.all(e_llnn <= 1.25 * e_pod + 0.01))))
    return rows


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scales", default="1,0.5,0.2,0.1", help="factors of the rough start, comma-separated")
    parser.add_argument("--json", action="store_true", help="print the rows as JSON")
    args = parser.parse_args(argv)
    rows = measure(tuple(float(s) for s in args.scales.split(",")))
    if args.json:
        print(json.dumps(rows, indent=1))
        return
    fmt = lambda v: " ".join(f"{x:.3f}" for x in v)  # noqa: E731
    print("| start x | max |z| / training max, z1..z4 | L-LNN e_q, DOFs 1-5 | POD-Galerkin e_q | goal |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['scale']:g} | {' '.join(f'{x:.2f}' for x in r['ratio'])} | {fmt(r['llnn'])} | "
              f"{fmt(r['pod_galerkin'])} | {'met' if r['goal'] else 'not met'} |")


if __name__ == "__main__":
    main()
