"""Held-out cases of the reach benchmark: none of them is in a training distribution.

The training recipes (training/datasets.py) start every series from rest and force
a few DOFs with f_i = F_i sin(omega_i t), |F_i| <= A, omega_i in [0, W]. Every case
here differs from that in kind, and each is built from the truth's own linear
model at q = 0 (K0 = d2V/dq2(0), M0 = M(0)), so the same definitions serve any
system (duffing-N, five-dof, an FE beam):

``out-of-band``  from rest, force 1.5 A (sin(1.2 W t) + sin(1.5 W t + 1)) on the forced
                 DOFs: frequencies above the band, amplitudes above A
``chirp``        from rest, force A sin(phi(t)) on the forced DOFs, phi' sweeping linearly
                 from 0.1 to 2 W rad/s over the case
``static-decay`` free decay from the static deflection under a uniform load
                 (K0^-1 1), scaled to a peak displacement ``shape_peak``
``modal-decay``  free decay from a smooth combination of the first three linear modes
                 (weights 1, 0.5, 0.25, signs seeded), peak ``shape_peak``, with the
                 velocity of the same modes at their own frequencies
``rough-decay``  (only where ``rough``) free decay from random per-DOF displacements,
                 uniform in [-shape_peak, shape_peak] (seeded): high-mode content

Each case is a :class:`training.validate.Case` (force t -> (n,) a load vector times a
signal of numpy ufuncs, so CasADi can trace it and every integrator sees the same function),
10 s at dt = 0.01 s unless ``t_end`` is given. Seeds: ``numpy.random.default_rng([seed, k])``
with k = 1 for the modal signs and k = 2 for the rough displacements.
"""
from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import scipy.linalg

from llnn_sym.mechanics import MechanicalSystem
from training.validate import Case


@dataclasses.dataclass(frozen=True)
class HeldOut:
    """What a system's held-out cases are made of.

    Attributes
    ----------
    forced : tuple of int
        DOFs the out-of-band force and the chirp act on (0-based, negative from the end).
    band : float
        Training forcing frequencies lie in [0, band] rad/s.
    amplitude : float
        Training force amplitudes are at most this.
    shape_peak : float
        Peak displacement of the initial shapes.
    rough : bool
        Add the ``rough-decay`` case.
    seed : int
    """

    forced: tuple[int, ...]
    band: float
    amplitude: float
    shape_peak: float
    rough: bool = False
    seed: int = 0


@dataclasses.dataclass(frozen=True)
class LoadHistory:
    """A force ``load * signal(t)`` (n,): a fixed spatial load vector times a scalar signal."""

    load: np.ndarray
    signal: object

    def __call__(self, t):
        s = self.signal(t)
        return ca.DM(self.load) * s if isinstance(s, (ca.SX, ca.MX)) else self.load * s


def _multisine(amplitude: float, band: float):
    return lambda t: 1.5 * amplitude * (np.sin(1.2 * band * t) + np.sin(1.5 * band * t + 1.0))


def _chirp(amplitude: float, band: float, t_end: float):
    w0, w1 = 0.1, 2.0 * band
    return lambda t: amplitude * np.sin(w0 * t + 0.5 * (w1 - w0) * t**2 / t_end)


def _zero(t):
    return 0.0 * t


def held_out_cases(truth: MechanicalSystem, spec: HeldOut, t_end: float = 10.0,
                   dt: float = 0.01) -> dict[str, Case]:
    """The held-out cases of ``truth`` by name (see the module docstring)."""
    n = truth.n
    zero = np.zeros(n)
    K0 = np.array(truth.stiffness_function(zero), float)
    M0 = np.array(truth.mass_function(zero, zero), float)
    load = np.zeros(n)
    load[[d % n for d in spec.forced]] = 1.0
    rest = np.zeros(n)
    free = LoadHistory(zero, _zero)

    static = np.linalg.solve(K0, np.ones(n))
    omega2, modes = scipy.linalg.eigh(K0, M0)
    omega = np.sqrt(np.maximum(omega2[:3], 0.0))
    signs = np.random.default_rng([spec.seed, 1]).choice([-1.0, 1.0], size=3)
    weights = signs * np.array([1.0, 0.5, 0.25])[: modes.shape[1]]
    shape = modes[:, :3] @ weights
    scale = spec.shape_peak / np.abs(shape).max()
    modal_v = modes[:, :3] @ (weights * omega)

    def peak(v):
        return spec.shape_peak * v / np.abs(v).max()

    A, W = spec.amplitude, spec.band
    cases = {
        "out-of-band": Case(LoadHistory(load, _multisine(A, W)), rest, rest, t_end, dt,
                            f"from rest, F = {1.5 * A:g} (sin {1.2 * W:g}t + sin({1.5 * W:g}t + 1)) "
                            f"on DOF(s) {_dofs(spec, n)}"),
        "chirp": Case(LoadHistory(load, _chirp(A, W, t_end)), rest, rest, t_end, dt,
                      f"from rest, F = {A:g} sin(phi), phi' 0.1 -> {2 * W:g} rad/s linearly, "
                      f"on DOF(s) {_dofs(spec, n)}"),
        "static-decay": Case(free, peak(static), rest, t_end, dt,
                             f"free decay from K0^-1 1 scaled to peak {spec.shape_peak:g}"),
        "modal-decay": Case(free, scale * shape, scale * modal_v, t_end, dt,
                            f"free decay from modes 1-3 (weights {np.round(weights, 2).tolist()}), "
                            f"peak {spec.shape_peak:g}, modal velocities"),
    }
    if spec.rough:
        rough = np.random.default_rng([spec.seed, 2]).uniform(-1.0, 1.0, n)
        cases["rough-decay"] = Case(free, spec.shape_peak * rough, rest, t_end, dt,
                                    f"free decay from random per-DOF q0 in [-{spec.shape_peak:g}, "
                                    f"{spec.shape_peak:g}] (seed {spec.seed})")
    return cases


def _dofs(spec: HeldOut, n: int) -> str:
    return ", ".join(str(d % n + 1) for d in spec.forced)
