"""Datasets that excite a structure's global modes (FE beams, and Duffing chains as a whole).

A :class:`ModalRecipe` drives the K lowest linear modes (phi_k, omega_k of M and K(0)):

- loads ``modal``: f(t) = sum_k M phi_k u_k(t), each load exciting one mode (linearly);
  ``points``: transverse point loads at positions x / L (beams only);
  ``none``: free motion;
- u_j(t) = A_j sum_c sin(omega_jc t + phase_jc) / C, a random multi-sine of C components,
  frequencies uniform in [band_lo, band_hi] x omega_k for the modal load of mode k and in
  [band_lo omega_1, band_hi omega_K] for point loads, phases uniform in [0, 2 pi);
- amplitudes in the nonlinear regime: A_j is ``load_level`` (uniform per series and load) times
  the load whose static linear response peaks at the displacement scale (beams: the thickness h,
  on the transverse DOFs; Duffing chains: 1);
- initial displacement: a random combination of the K modes (coefficients standard normal,
  each mode normalized to unit peak), scaled to a peak of ``initial_level`` x scale
  (uniform per series; (0, 0) starts from rest); zero velocity. A beam's axial DOFs are then
  put in static balance with the transverse ones (:meth:`Beam.condense_axial`);
- grid relative to the first period T1 = 2 pi / omega_1: dt = T1 / samples_per_period,
  ``periods`` x T1 long; integrated by :func:`llnn_sym.implicit.integrate_implicit` with
  ``substeps`` steps per sample.

Draws, all from ``numpy.random.default_rng([seed, 0])`` in this order: load levels (S, J),
multi-sine frequencies (S, J, C), phases (S, J, C), initial levels (S,), modal coefficients (S, K).
"""
from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse.linalg

from llnn_sym.implicit import DEFAULT_RHO_INF, integrate_implicit
from llnn_sym.mechanics import MechanicalSystem
from llnn_sym.structural import ConstantMassForm
from llnn_sym.systems.beam import Beam, beam_of

LOADS = ("modal", "points", "none")


@dataclasses.dataclass(frozen=True)
class ModalRecipe:
    """How the series of a global-mode dataset are excited (see the module docstring)."""

    series: int
    modes: int
    loads: str
    load_level: tuple[float, float]
    initial_level: tuple[float, float]
    band: tuple[float, float]
    components: int
    periods: float
    samples_per_period: int
    substeps: int
    source: str
    points: tuple[float, ...] = ()

    def __post_init__(self):
        if self.loads not in LOADS:
            raise ValueError(f"loads must be one of {LOADS}, got {self.loads!r}")


@dataclasses.dataclass(frozen=True)
class MixedRecipe:
    """Several global-mode recipes on one time grid, their series concatenated in order
    (each part drawn with the dataset's seed, as if generated alone)."""

    parts: tuple[ModalRecipe, ...]
    source: str

    @property
    def series(self) -> int:
        return sum(part.series for part in self.parts)


def _is_beam(system: MechanicalSystem) -> bool:
    return "thickness" in system.params


def _scale(system: MechanicalSystem) -> tuple[float, np.ndarray]:
    """Displacement scale of the nonlinear regime and the DOFs it is measured on."""
    if _is_beam(system):
        beam = beam_of(system)
        return beam.thickness, beam.dofs("w")
    return 1.0, np.arange(system.m)


def _load_shapes(system: MechanicalSystem, form: ConstantMassForm, rec: ModalRecipe,
                 omega: np.ndarray, phi: np.ndarray, scale: float, response: np.ndarray):
    """Load vectors (n, J), unit amplitudes (J,) and frequency bands (J, 2) of the J loads."""
    if rec.loads == "none":
        return np.zeros((form.n, 0)), np.zeros(0), np.zeros((0, 2))
    if rec.loads == "modal":
        shapes = form.M @ phi
        unit = scale * omega**2 / np.abs(phi[response]).max(axis=0)
        bands = np.outer(omega, rec.band)
        return shapes, unit, bands
    if not _is_beam(system):
        raise ValueError(f"point loads need a beam system, got {system.name}")
    beam: Beam = beam_of(system)
    shapes = np.stack([beam.point_load(x * beam.length) for x in rec.points], axis=1)
    static = scipy.sparse.linalg.splu(form.linear_stiffness.tocsc()).solve(shapes)  # (n, J)
    unit = scale / np.abs(static[response]).max(axis=0)
    bands = np.tile([rec.band[0] * omega[0], rec.band[1] * omega[-1]], (len(rec.points), 1))
    return shapes, unit, bands


def generate_modal(system: MechanicalSystem, rec: ModalRecipe, S: int, seed: int,
                   duration: float | None, dt: float | None, progress: bool) -> dict:
    """Simulate S series of ``rec``; the arrays and meta of a dataset (see the module docstring)."""
    form = ConstantMassForm.from_system(system)
    omega, phi = form.modes(rec.modes)
    scale, response = _scale(system)
    shapes, unit, bands = _load_shapes(system, form, rec, omega, phi, scale, response)
    J, Cn = shapes.shape[1], rec.components

    rng = np.random.default_rng([seed, 0])
    level = rng.uniform(*rec.load_level, size=(S, J))
    freq = bands[None, :, :1] + (bands[None, :, 1:] - bands[None, :, :1]) * rng.uniform(
        size=(S, J, Cn))
    phase = rng.uniform(0.0, 2 * np.pi, size=(S, J, Cn))
    initial = rng.uniform(*rec.initial_level, size=S)
    coeff = rng.standard_normal((S, rec.modes))

    shape0 = (coeff / np.abs(phi[response]).max(axis=0)) @ phi.T  # (S, n)
    peak = np.abs(shape0[:, response]).max(axis=1)
    q0 = shape0 * (initial * scale / np.where(peak > 0, peak, 1.0))[:, None]
    qdot0 = np.zeros_like(q0)
    if _is_beam(system) and rec.initial_level[1] > 0:
        q0, qdot0 = beam_of(system).condense_axial(q0, qdot0, system.tangent_function)

    amplitude = level * unit[None, :]  # (S, J)

    def signals(t):
        """u (S, J) at time t."""
        return amplitude * np.sin(freq * t + phase).mean(axis=2)

    def force(t):
        return signals(t) @ shapes.T

    T1 = 2 * np.pi / omega[0]
    dt = T1 / rec.samples_per_period if dt is None else dt
    duration = rec.periods * T1 if duration is None else duration
    steps = int(round(duration / dt))
    t = np.arange(steps + 1) * dt
    sol = integrate_implicit(form, force, t, q0, qdot0, substeps=rec.substeps, progress=progress,
                             desc=f"{system.name} implicit")
    f = np.stack([force(tk) for tk in t], axis=1)  # (S, N, n)
    details = dict(
        modes=rec.modes, omega=omega.tolist(), first_period=T1, loads=rec.loads,
        load_level=list(rec.load_level), initial_level=list(rec.initial_level),
        band=list(rec.band), components=Cn, points=list(rec.points), displacement_scale=scale,
        substeps=rec.substeps, source=rec.source,
        signal_amplitude=amplitude.tolist(), signal_frequency=freq.tolist(),
        signal_phase=phase.tolist(), initial_peak=(initial * scale).tolist(),
        forcing="f(t) = sum_j b_j u_j(t), u_j a random multi-sine (see training/modal_data.py)",
    )
    return dict(t=t, q=sol.q, qdot=sol.qdot, qddot=sol.qddot, f=f, dt=float(dt),
                duration=float(t[-1]), details=details,
                initial_state="modal" if rec.initial_level[1] > 0 else "rest",
                integrator=f"generalized-alpha, rho_inf {DEFAULT_RHO_INF} (llnn_sym.implicit), "
                           f"{rec.substeps} steps per sample, Newton rtol 1e-10")
