"""Checks an exported ROM must pass: the CasADi functions against torch, and the
compiled library against the CasADi functions.

Samples are physical states from the training data's range: rows of the dataset
when one is given, else q uniform in q_shift +- 2 q_scale (the normalization the
model was trained with), with qdot and qddot of the same scale and forces of
scale energy_scale / q_scale. Latent samples (z, zdot, zddot, x, xdot) are their
images under the torch model's own lift, so every function sees the states it
meets in use.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping

import casadi as ca
import numpy as np

from llnn_sym.errors import UserError
from llnn_sym.rom import CONTRACT

#: default tolerances: CasADi vs torch (float64), compiled C vs CasADi
TORCH_RTOL = 1e-9
LIBRARY_RTOL = 1e-12
#: the batched functions (llnn_sym.batched) must agree with the one-state ode to this (relative)
BATCH_RTOL = 1e-12


class VerificationError(UserError):
    """An exported function that does not reproduce its reference."""


@dataclasses.dataclass(frozen=True)
class Samples:
    """Physical samples ``q, qdot, qddot, u`` (S, n) and their latent images (S, m)."""

    q: np.ndarray
    qdot: np.ndarray
    qddot: np.ndarray
    u: np.ndarray
    z: np.ndarray
    zdot: np.ndarray
    zddot: np.ndarray

    @property
    def x(self) -> np.ndarray:
        return np.hstack([self.z, self.zdot])

    @property
    def xdot(self) -> np.ndarray:
        return np.hstack([self.zdot, self.zddot])

    def arguments(self, name: str) -> tuple[np.ndarray, ...]:
        """The batch of inputs of contract function ``name``, each (S, size)."""
        by_name = dict(
            q=self.q, qdot=self.qdot, qddot=self.qddot, u=self.u, z=self.z, zdot=self.zdot,
            zddot=self.zddot, x=self.x, xdot=self.xdot,
        )
        return tuple(by_name[i] for i in CONTRACT[name][0])


def physical_samples(arrays: Mapping[str, np.ndarray], count: int, seed: int = 0, dataset=None):
    """``(q, qdot, qddot, u)``, each (count, n): dataset rows, or the normalization's range."""
    rng = np.random.default_rng(seed)
    if dataset is not None:
        flat = [np.asarray(a, float).reshape(-1, a.shape[-1]) for a in
                (dataset.q, dataset.qdot, dataset.qddot, dataset.f)]
        rows = rng.choice(flat[0].shape[0], size=min(count, flat[0].shape[0]), replace=False)
        return tuple(a[rows] for a in flat)
    shift = np.asarray(arrays["normalization.q_shift"], float)
    scale = np.abs(np.asarray(arrays["normalization.q_scale"], float))
    force = float(np.abs(arrays["normalization.energy_scale"])) / scale
    draw = lambda c, s: c + s * rng.uniform(-2, 2, size=(count, shift.size))  # noqa: E731
    return draw(shift, scale), draw(0, scale), draw(0, scale), draw(0, force)


def latent_samples(evaluate: Callable, q, qdot, qddot, u) -> Samples:
    """Complete physical samples with their latent images, via ``evaluate("lift", ...)``."""
    x = evaluate("lift", q, qdot)
    m = x.shape[1] // 2
    zddot = evaluate("lift", q, qddot)[:, m:]  # J_enc(q) qddot
    return Samples(q, qdot, qddot, u, x[:, :m], x[:, m:], zddot)


def evaluate_casadi(f: ca.Function, args: tuple[np.ndarray, ...]) -> np.ndarray:
    """``f`` on a batch of S samples (rows of ``args``) -> (S, numel of output) row-major."""
    S = args[0].shape[0]
    out = f.map(S)(*[a.T for a in args])
    rows, cols = f.size_out(0)
    return np.array(out, float).reshape(rows, S, cols).transpose(1, 0, 2).reshape(S, -1)


def relative_difference(got: np.ndarray, ref: np.ndarray) -> float:
    """max |got - ref| / max |ref| (normwise over all samples; absolute if ref is zero)."""
    scale = float(np.max(np.abs(ref))) if ref.size else 0.0
    diff = float(np.max(np.abs(got - ref))) if ref.size else 0.0
    if not np.all(np.isfinite(got)):
        return float("inf")
    return diff / scale if scale > 0 else diff


def compare(
    functions: Mapping[str, ca.Function],
    reference: Callable[[str, tuple[np.ndarray, ...]], np.ndarray],
    samples: Samples,
    rtol: float,
    what: str,
) -> dict[str, float]:
    """The relative difference of every function to ``reference``; raise if one exceeds rtol.

    Raises
    ------
    VerificationError
        Naming the worst function and its difference.
    """
    report = {}
    for name, f in functions.items():
        args = samples.arguments(name)
        try:
            got = evaluate_casadi(f, args)
        except RuntimeError as exc:
            raise VerificationError(
                f"{what}: function {name} failed on the samples (a singular mass matrix?):"
                f" {str(exc).strip().splitlines()[-1]}"
            ) from None
        report[name] = relative_difference(got, reference(name, args))
    worst = max(report, key=report.get)
    if not report[worst] <= rtol:
        raise VerificationError(
            f"{what}: function {worst} differs by {report[worst]:.3g} (relative), more than {rtol:g}"
            f" (all: {', '.join(f'{k} {v:.1e}' for k, v in report.items())})"
        )
    return report
