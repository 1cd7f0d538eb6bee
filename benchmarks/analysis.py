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
from safetensors.numpy import save_file
from tqdm import tqdm

from llnn_sym.architecture import ModelConfig
from llnn_sym.compare import paper_case
from llnn_sym.equilibria import equilibria
from llnn_sym.integrate import discretize, simulate
from llnn_sym.linearize import linearize
from llnn_sym.specs import load_model


def random_run_folder(path: Path, n: int = 5, m: int = 4) -> Path:
    cfg = ModelConfig(n=n, m=m)
    rng = np.random.default_rng(0)
    arrays = {}
    for net in ("encoder", "decoder", "potential", "kinetic"):
        sizes = cfg.layer_sizes(net)
        for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
            arrays[f"{net}.layers.{i}.weight"] = rng.normal(size=(b, a)) / np.sqrt(a)
            arrays[f"{net}.layers.{i}.bias"] = 0.1 * rng.normal(size=b)
    arrays.update({
        "normalization.q_shift": np.zeros(n), "normalization.q_scale": np.full(n, 0.5),
        "normalization.energy_scale": np.array(1.0),
        "damping.alpha": np.array(0.1), "damping.beta": np.array(0.05),
    })
    path.mkdir(parents=True)
    save_file(arrays, str(path / "model.safetensors"))
    lines = [f'{k} = "{v}"' if isinstance(v, str) else f"{k} = {v!r}" for k, v in cfg.to_dict().items()]
    (path / "config.toml").write_text("[model]\n" + "\n".join(lines) + "\n")
    return path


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
