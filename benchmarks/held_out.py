"""Held-out cases of the reach benchmark: none of them is in the training distribution.

Two kinds of specification, one per kind of training recipe (training/datasets.py RECIPES):

:class:`HeldOut` (the paper's recipes). Training starts every series from rest and forces
a few DOFs with f_i = F_i sin(omega_i t), |F_i| <= A, omega_i in [0, W]; the cases (absolute
units, 10 s at dt = 0.01 s unless ``t_end`` is given) are built from the truth's linear
model at q = 0 (K0 = d2V/dq2(0), M0 = M(0)):

``out-of-band``  from rest, force 1.5 A (sin(1.2 W t) + sin(1.5 W t + 1)) on the forced
                 DOFs: frequencies above the band, amplitudes above A
``chirp``        from rest, force A sin(phi(t)) on the forced DOFs, phi' sweeping linearly
                 from 0.1 to 2 W rad/s over the case
``static-decay`` free decay from the static deflection under a uniform load
                 (K0^-1 1), scaled to a peak displacement ``shape_peak``
``modal-decay``  free decay from a smooth combination of the first three linear modes
                 (weights 1, 0.5, 0.25, signs seeded; the first two where n = 2), peak ``shape_peak``, with the
                 velocity of the same modes at their own frequencies
``rough-decay``  (only where ``rough``) free decay from random per-DOF displacements,
                 uniform in [-shape_peak, shape_peak] (seeded): high-mode content

:class:`GlobalHeldOut` (the global-mode recipes, training/modal_data.py). Training drives
modes 1..K with loads M phi_k (multi-sines in [b0, b1] omega_k, static-equivalent levels up
to L_max) or point loads at a few x/L, and starts from rest or from shapes in the span of
modes 1..K (zero velocity, peak up to I_max scale). Units: the first linear period T1, the
recipe's dt = T1 / samples_per_period, ``periods`` x T1 long; loads are given as
static-equivalent levels (a level of 1 is the load whose linear static deflection peaks at
the displacement scale: the thickness h on a beam's w DOFs, 1 on a chain), the structure
is one-dimensional in x / L (a chain's DOF i sits at (i + 1) / n). The cases:

``out-of-band``  from rest, a transverse point load at ``point`` x / L (not a training load)
                 with level (sin(w1 t) + sin(w2 t + 1)) / 2, w = ``band_factors`` x the top
                 of the training band (b1 omega_K): above every training frequency, level
                 above L_max
``quasi-static`` the same load at ``slow_factors`` x omega_1, below every training frequency
``chirp``        from rest, a load linearly varying in x (p = x / L: modes 1 and 2 both
                 excited), level sin(phi), phi' sweeping linearly from ``chirp`` [0] omega_1
                 to ``chirp`` [1] omega_2 over the case
``static-decay`` free decay from the linear static deflection shape of a uniform load,
                 peak ``static_peak`` x scale
``modal-decay``  free decay from modes ``modal_modes`` (weights ``modal_weights``; each mode
                 signed so that the load p = x / L does positive work on it, the same shape
                 on every mesh), peak ``modal_peak`` x scale, with the velocity of the same
                 modes at their own frequencies (training initial shapes have none)

A beam's initial shapes are released with the axial DOFs in static balance with the
transverse ones (:meth:`Beam.condense_axial`, as the training recipes do).

Each case is a :class:`training.validate.Case` (force t -> (n,) a load vector times a
signal of numpy ufuncs, so CasADi can trace it and every integrator sees the same function).
Seeds: ``numpy.random.default_rng([seed, k])`` with k = 1 for the modal signs and k = 2 for
the rough displacements (paper kind).
"""
from __future__ import annotations

import dataclasses
import functools

import casadi as ca
import numpy as np
import scipy.linalg
import scipy.sparse.linalg

from llnn_sym.mechanics import MechanicalSystem
from llnn_sym.structural import ConstantMassForm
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

    def cases(self, truth: MechanicalSystem, short: bool = False) -> dict[str, Case]:
        """:func:`held_out_cases`, 10 s long (2 s if ``short``)."""
        return held_out_cases(truth, self, t_end=2.0 if short else 10.0)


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
    signs = np.random.default_rng([spec.seed, 1]).choice([-1.0, 1.0], size=3)[: omega.size]
    weights = signs * np.array([1.0, 0.5, 0.25])[: omega.size]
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


# --------------------------------------------------------------------------- global-mode recipes
@dataclasses.dataclass(frozen=True)
class GlobalHeldOut:
    """The held-out cases of a system trained on a global-mode recipe (see the module docstring).

    Attributes
    ----------
    recipe : training.modal_data.ModalRecipe
        The training recipe (its band, modes, levels and time grid).
    point : float
        x / L of the out-of-band and quasi-static point load.
    level : float
        Static-equivalent level of the out-of-band load.
    band_factors : (float, float)
        Out-of-band frequencies, multiples of the top of the training band.
    slow_level : float
        Static-equivalent level of the quasi-static load.
    slow_factors : (float, float)
        Quasi-static frequencies, multiples of omega_1.
    chirp_level : float
        Static-equivalent level of the chirp's load.
    chirp : (float, float)
        Start (x omega_1) and end (x omega_2) of the chirp's sweep.
    static_peak, modal_peak : float
        Peaks of the initial shapes, multiples of the displacement scale.
    modal_modes : tuple of int
        1-based linear modes of the modal decay.
    modal_weights : tuple of float
    periods : float
        Case length in first periods T1.
    """

    recipe: object
    point: float
    level: float
    band_factors: tuple[float, float]
    slow_level: float
    slow_factors: tuple[float, float]
    chirp_level: float
    chirp: tuple[float, float]
    static_peak: float
    modal_peak: float
    modal_modes: tuple[int, ...] = (1, 3)
    modal_weights: tuple[float, ...] = (1.0, 0.5)
    periods: float = 10.0

    def cases(self, truth: MechanicalSystem, short: bool = False) -> dict[str, Case]:
        """The cases of ``truth`` by name, :attr:`periods` x T1 long (2 T1 if ``short``)."""
        structure = Structure.of(truth)
        rec = self.recipe
        K = max(rec.modes, 2, max(self.modal_modes))
        omega, phi = structure.modes(K)
        ramp_load = structure.distributed_load(lambda x: x)
        phi = phi * np.sign(ramp_load @ phi)  # signs of the physics, not of the mesh's largest entry
        T1 = 2.0 * np.pi / omega[0]
        t_end, dt = (2.0 if short else self.periods) * T1, T1 / rec.samples_per_period
        top = rec.band[1] * omega[rec.modes - 1]
        rest = np.zeros(truth.n)
        free = LoadHistory(rest, _zero)
        point = structure.unit(structure.point_load(self.point))
        ramp = structure.unit(ramp_load)
        uniform = structure.static(structure.distributed_load(lambda x: np.ones_like(x)))
        w_hi = [f * top for f in self.band_factors]
        w_lo = [f * omega[0] for f in self.slow_factors]
        sweep = (self.chirp[0] * omega[0], self.chirp[1] * omega[1])

        index = [k - 1 for k in self.modal_modes]
        weights = np.asarray(self.modal_weights, float)
        shape, velocity = phi[:, index] @ weights, phi[:, index] @ (weights * omega[index])
        factor = self.modal_peak * structure.scale / structure.peak(shape)
        q_modal, v_modal = structure.release(factor * shape, factor * velocity)
        q_static, v_static = structure.release(
            uniform * self.static_peak * structure.scale / structure.peak(uniform), rest)

        where = f"{structure.describe(self.point)}"
        return {
            "out-of-band": Case(LoadHistory(self.level * point, _two_sines(*w_hi)), rest, rest, t_end, dt,
                                f"from rest, level {self.level:g} (sin {w_hi[0]:.4g}t + sin({w_hi[1]:.4g}t + 1))"
                                f" / 2 at {where}; training band top {top:.4g} rad/s, levels <= "
                                f"{rec.load_level[1]:g}"),
            "quasi-static": Case(LoadHistory(self.slow_level * point, _two_sines(*w_lo)), rest, rest, t_end,
                                 dt, f"from rest, level {self.slow_level:g} (sin {w_lo[0]:.4g}t + "
                                     f"sin({w_lo[1]:.4g}t + 1)) / 2 at {where}; training band bottom "
                                     f"{rec.band[0] * omega[0]:.4g} rad/s"),
            "chirp": Case(LoadHistory(self.chirp_level * ramp, _sweep(*sweep, t_end)), rest, rest, t_end, dt,
                          f"from rest, load p = x / L at level {self.chirp_level:g} sin(phi), phi' "
                          f"{sweep[0]:.4g} -> {sweep[1]:.4g} rad/s (omega_1,2 = {omega[0]:.4g}, "
                          f"{omega[1]:.4g}) linearly"),
            "static-decay": Case(free, q_static, v_static, t_end, dt,
                                 f"free decay from the static shape of a uniform load, peak "
                                 f"{self.static_peak:g} x {structure.scale:g}"),
            "modal-decay": Case(free, q_modal, v_modal, t_end, dt,
                                f"free decay from modes {list(self.modal_modes)} (weights "
                                f"{list(self.modal_weights)}), peak {self.modal_peak:g} x "
                                f"{structure.scale:g}, modal velocities"),
        }


def _two_sines(w1: float, w2: float):
    return lambda t: 0.5 * (np.sin(w1 * t) + np.sin(w2 * t + 1.0))


def _sweep(w0: float, w1: float, t_end: float):
    return lambda t: np.sin(w0 * t + 0.5 * (w1 - w0) * t**2 / t_end)


@dataclasses.dataclass(frozen=True, eq=False)
class Structure:
    """A one-dimensional structure seen by the held-out cases: a beam or a chain.

    Attributes
    ----------
    system : MechanicalSystem
    beam : llnn_sym.systems.beam.Beam or None
    scale : float
        Displacement scale of the nonlinear regime (training/modal_data.py): h or 1.
    response : (k,) int ndarray
        The DOFs the scale is measured on (a beam's w DOFs; all of a chain's).
    """

    system: MechanicalSystem
    beam: object
    scale: float
    response: np.ndarray

    @classmethod
    def of(cls, system: MechanicalSystem) -> "Structure":
        from llnn_sym.systems.beam import beam_of
        from training.modal_data import _scale  # the recipes' displacement scale, one definition

        scale, response = _scale(system)
        return cls(system, beam_of(system) if "thickness" in system.params else None, scale, response)

    @functools.cached_property
    def form(self) -> ConstantMassForm:
        return ConstantMassForm.from_system(self.system)

    @functools.cached_property
    def _stiffness(self):
        return scipy.sparse.linalg.splu(self.form.linear_stiffness.tocsc())

    def modes(self, count: int) -> tuple[np.ndarray, np.ndarray]:
        """omega (count,), phi (n, count) of the linear model at q = 0."""
        return self.form.modes(count)

    def static(self, load: np.ndarray) -> np.ndarray:
        """K0^-1 load (n,)."""
        return self._stiffness.solve(np.asarray(load, float))

    def peak(self, q: np.ndarray) -> float:
        return float(np.abs(q[self.response]).max())

    def unit(self, load: np.ndarray) -> np.ndarray:
        """``load`` scaled to a static-equivalent level of 1 (linear static peak = scale)."""
        return load * self.scale / self.peak(self.static(load))

    def point_load(self, x: float) -> np.ndarray:
        """A unit transverse point load at x / L (a chain: on the DOF nearest to x)."""
        if self.beam is not None:
            return self.beam.point_load(x * self.beam.length, "w")
        load = np.zeros(self.system.n)
        load[min(max(int(round(x * self.system.n)) - 1, 0), self.system.n - 1)] = 1.0
        return load

    def distributed_load(self, p) -> np.ndarray:
        """The load p(x / L) per unit length (a chain: p at each DOF's position)."""
        if self.beam is not None:
            return self.beam.distributed_load(lambda x: p(x / self.beam.length), "w")
        return np.asarray(p(np.arange(1, self.system.n + 1) / self.system.n), float)

    def release(self, q: np.ndarray, qdot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """An initial state with a beam's axial DOFs in balance (a chain: unchanged)."""
        if self.beam is None:
            return q, qdot
        q1, v1 = self.beam.condense_axial(q[None], qdot[None], self.system.tangent_function)
        return q1[0], v1[0]

    def describe(self, x: float) -> str:
        if self.beam is not None:
            return f"x = {x:g} L"
        return f"DOF {min(max(int(round(x * self.system.n)), 1), self.system.n)}"
