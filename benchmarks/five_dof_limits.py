"""What limits a model of the paper's five-dof case: the damping law, not the reduction.

Every row is a model with the *exact* physics of the five-dof chain (Appendix A.2;
mass I, potential 1/2 q^T K q + 0.5/4 sum q_i^4, damping C = 0.9 K), changed in
one respect, and simulated on the paper's validation case (section 4.2) against
the true chain; the errors are Algorithm 2's. No learning is involved.

- *damping law*: the full chain with the paper's position-dependent Rayleigh law
  C(q) = beta H_V(q) (eq. 13, which an L-LNN with ``model.damping = "hessian"``
  is restricted to) instead of the constant C = 0.9 K; betas 0.9, 0.87, 0.8, as a trained
  model may lower beta to compensate. ``damping = "reference"`` represents the
  truth's law exactly.
- *reduction*: Galerkin ROMs with 4 coordinates, q = B z, B orthonormal (5, 4):
  M_z = B^T B, V_z(z) = V(B z), C_z = B^T C B, force B^T f; B the first four
  linear modes, or three modes and the forced DOF's unit vector, or the
  4-dimensional POD basis of the five-dof training series (the shipped config's
  data, 56 of 70 series). Such a ROM is an L-LNN with a linear encoder/decoder
  and reference damping, so those errors are attainable by the method.

    python benchmarks/five_dof_limits.py [--json]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from llnn_sym.compare import paper_case, relative_errors
from llnn_sym.galerkin import galerkin_rom
from llnn_sym.integrate import simulate
from llnn_sym.mechanics import MechanicalSystem, RayleighDamping
from llnn_sym.pod import PODBasis
from llnn_sym.systems import chain_matrix, get_system

PAPER = dict(e_q=[0.12, 0.10, 0.079, 0.043, 0.023], e_qdot=[0.21, 0.16, 0.094, 0.033, 0.018])
CONFIG = Path(__file__).resolve().parents[1] / "training" / "configs" / "five_dof.toml"


def galerkin(truth: MechanicalSystem, basis: np.ndarray, name: str) -> MechanicalSystem:
    """The Galerkin projection of the five-dof chain on span(basis), basis (n, k)."""
    B = np.linalg.qr(basis)[0]
    return galerkin_rom(truth, PODBasis(B, np.ones(B.shape[1]), np.zeros(truth.n)), name)


def training_pod(k: int = 4) -> np.ndarray:
    """The first k POD modes (5, k) of the training split of the shipped five-dof config."""
    from training.config import load_config
    from training.trainer import dataset_for

    cfg = load_config(CONFIG)
    train, _ = dataset_for(cfg, None, progress=False).split(cfg.data.validation_fraction, seed=cfg.data.seed)
    return np.linalg.svd(train.q.reshape(-1, train.n).T, full_matrices=False)[0][:, :k]


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    args = parser.parse_args(argv)

    truth = get_system("five-dof")
    case = paper_case(5)
    run = lambda system: simulate(system, t=case.t, u=case.force, y0=(case.q0, case.qdot0),  # noqa: E731
                                  rtol=1e-10, atol=1e-12)
    reference = run(truth)
    modes = np.linalg.eigh(chain_matrix(5, 1.0))[1]
    models = [(f"damping law: C(q) = {b} H_V(q) (eq. 13), full chain",
               dataclasses.replace(truth, damping=RayleighDamping(0.0, b))) for b in (0.9, 0.87, 0.8)]
    models += [
        ("reduction: Galerkin on linear modes 1-4", galerkin(truth, modes[:, :4], "modes")),
        ("reduction: Galerkin on modes 1-3 + the forced DOF", galerkin(truth, np.c_[modes[:, :3], np.eye(5)[:, 4]], "static")),
        ("reduction: Galerkin on POD(4) of the training data", galerkin(truth, training_pod(), "pod")),
    ]
    rows = []
    for label, system in models:
        e_q, e_v = relative_errors(run(system), reference)
        rows.append(dict(model=label, e_q=e_q.tolist(), e_qdot=e_v.tolist()))
    if args.json:
        print(json.dumps(dict(case=case.description, paper=PAPER, rows=rows), indent=2))
        return
    fmt = lambda v: ", ".join(f"{x:.3f}" for x in v)  # noqa: E731
    print(f"{case.description}; Algorithm 2 errors against the true chain\n")
    print("| model (exact physics otherwise) | e_q | e_qdot |\n|---|---|---|")
    for r in rows:
        print(f"| {r['model']} | {fmt(r['e_q'])} | {fmt(r['e_qdot'])} |")
    print(f"| for scale: the paper's trained L-LNN | {fmt(PAPER['e_q'])} | {fmt(PAPER['e_qdot'])} |")


if __name__ == "__main__":
    main()
