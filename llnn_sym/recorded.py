"""Validation on recorded series: a model against measured (or simulated) data, no truth model.

Each series of a dataset (t (S, N), q, qdot, f (S, N, n); the .npz format of
``training/datasets.py``) is replayed on the model from its first sample (q0, qdot0) under its
recorded force, and the response is compared with the recorded q, qdot by Algorithm 2's
relative errors and the global error of :mod:`llnn_sym.metrics`.

Between samples the force is rebuilt by :class:`SampledForce`, one of :data:`INTERPOLATIONS`:

``cubic`` (default)
    the not-a-knot cubic spline through the samples (``scipy.interpolate.CubicSpline``):
    for a smooth force sampled well above its frequencies, as every recipe of ``llnn data``
    writes it (f evaluated at the sample times), the error is at most 5 dt^4 max|f''''| / 384 --
    8e-8 of the amplitude for sin(5 t) at dt = 0.01 -- where linear interpolation's is
    dt^2 max|f''| / 8, 3e-4;
``linear``
    straight lines between samples (no overshoot for a force with kinks or steps);
``hold``
    zero-order hold, f[k] on [t_k, t_k+1) (forces applied by a sample-and-hold actuator,
    e.g. a logged digital controller).
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence

import numpy as np

from .compare import Case, Validation
from .errors import UserError
from .integrate import Trajectory
from .metrics import active_dofs, dof_errors, global_error

INTERPOLATIONS = ("cubic", "linear", "hold")


@dataclasses.dataclass(frozen=True, eq=False)
class SampledForce:
    """A force recorded at times t, rebuilt between samples as a piecewise polynomial.

    Attributes
    ----------
    t : (N,) ndarray
        Strictly increasing sample times.
    coefficients : (N - 1, d + 1, n) ndarray
        On [t_k, t_k+1]: f(t) = sum_j coefficients[k, j] (t - t_k)^j.
    kind : str
        One of :data:`INTERPOLATIONS`.
    spline : scipy.interpolate.BSpline or None
        The same force as one B-spline (cubic and linear), for :meth:`expression`.
    """

    t: np.ndarray
    coefficients: np.ndarray
    kind: str
    spline: object = None

    @property
    def smooth(self) -> bool:
        """True for the cubic spline (C2): integrators may step across samples; else the force
        has kinks or jumps at the samples and is integrated one sample interval at a time."""
        return self.kind == "cubic"

    def expression(self, t):
        """f(t) (n,) as a CasADi expression of the MX symbol ``t`` (``casadi.bspline``)."""
        import casadi as ca

        b = self.spline
        return ca.bspline(t, ca.DM(b.c.ravel()), [list(b.t)], [b.k], b.c.shape[1], {})

    def __call__(self, time: float) -> np.ndarray:
        """f(time) (n,); the first and last pieces extend beyond the record."""
        k = int(np.clip(np.searchsorted(self.t, time, side="right") - 1, 0, self.t.size - 2))
        powers = (time - self.t[k]) ** np.arange(self.coefficients.shape[1])
        return powers @ self.coefficients[k]


def sampled_force(t, f, kind: str = "cubic") -> SampledForce:
    """The :class:`SampledForce` of samples f (N, n) at times t (N,), by ``kind`` (see the module docstring)."""
    if kind not in INTERPOLATIONS:
        raise UserError(f"force interpolation {kind!r}: expected one of {', '.join(INTERPOLATIONS)}")
    from scipy.interpolate import make_interp_spline

    t, f = np.asarray(t, float), np.asarray(f, float)
    if kind == "hold":
        return SampledForce(t, np.ascontiguousarray(f[:-1, None, :]), kind)
    degree = 3 if kind == "cubic" and t.size >= 4 else 1  # a not-a-knot cubic needs 4 samples
    spline = make_interp_spline(t, f, k=degree)  # cubic: not-a-knot, the spline of scipy's CubicSpline
    # each interval's Taylor coefficients at its start (a B-spline is evaluated from the right at a knot)
    c = np.stack([spline.derivative(j)(t[:-1]) / math.factorial(j) if j else spline(t[:-1])
                  for j in range(degree + 1)], axis=1)
    return SampledForce(t, np.ascontiguousarray(c), kind, spline)


#: ``simulate(t (N,), force, q0 (n,), qdot0 (n,)) -> (q (N, n), qdot (N, n))``: the model's response
Simulator = Callable[[np.ndarray, SampledForce, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


@dataclasses.dataclass(frozen=True)
class RecordedValidation:
    """A model replayed on every series of a dataset.

    Attributes
    ----------
    series : tuple of Validation
        One per series: ``truth`` is the recorded response, ``rom`` the model's, both on the
        series' own grid (their ``x`` is the physical state [q, qdot]); ``e_q``, ``e_qdot`` (n,).
    numbers : tuple of int
        The series' 1-based numbers in the dataset.
    interpolation : str
        How the force was rebuilt between samples.
    source : str
        The dataset file.
    """

    series: tuple[Validation, ...]
    numbers: tuple[int, ...]
    interpolation: str
    source: str

    def _stacked(self, which: str, attribute: str) -> np.ndarray:
        return np.vstack([getattr(getattr(v, which), attribute) for v in self.series])

    @property
    def e_q(self) -> np.ndarray:
        """Per-DOF relative error of q over all series and samples (n,)."""
        return dof_errors(self._stacked("truth", "q"), self._stacked("rom", "q"))

    @property
    def e_qdot(self) -> np.ndarray:
        return dof_errors(self._stacked("truth", "qdot"), self._stacked("rom", "qdot"))

    @property
    def global_e_q(self) -> float:
        """||Q - Q_model||_F / ||Q||_F over all series, samples and DOFs."""
        return global_error(self._stacked("truth", "q"), self._stacked("rom", "q"))

    @property
    def global_e_qdot(self) -> float:
        return global_error(self._stacked("truth", "qdot"), self._stacked("rom", "qdot"))

    @property
    def active(self) -> np.ndarray:
        """DOFs whose recorded rms is >= 1 % of the largest (n,) bool."""
        return active_dofs(self._stacked("truth", "q"))

    @property
    def worst_active_e_q(self) -> float:
        return float(self.e_q[self.active].max()) if self.active.any() else 0.0

    def per_series(self) -> list[dict]:
        """Per series: its number, e_q and e_qdot (n,) and global errors."""
        return [dict(series=k, e_q=v.e_q.tolist(), e_qdot=v.e_qdot.tolist(),
                     global_e_q=global_error(v.truth.q, v.rom.q), global_e_qdot=global_error(v.truth.qdot, v.rom.qdot))
                for k, v in zip(self.numbers, self.series)]

    def to_json(self) -> dict:
        return dict(data=self.source, interpolation=self.interpolation, series=self.per_series(),
                    e_q=self.e_q.tolist(), e_qdot=self.e_qdot.tolist(), global_e_q=self.global_e_q,
                    global_e_qdot=self.global_e_qdot, worst_active_e_q=self.worst_active_e_q,
                    active_dofs=int(self.active.sum()))


def validate_recorded(simulate: Simulator, data, source: str, interpolation: str = "cubic",
                      series: Sequence[int] | None = None) -> RecordedValidation:
    """Replay ``simulate`` on the series of ``data`` (anything with t (S, N), q, qdot, f (S, N, n)).

    Parameters
    ----------
    simulate : Simulator
        The model's response to a force from an initial state on a grid.
    data : training.datasets.Dataset or alike
    source : str
        Names the data in results and errors.
    interpolation : str
        One of :data:`INTERPOLATIONS`.
    series : sequence of int, optional
        0-based series to replay (default all).
    """
    S = data.q.shape[0]
    chosen = range(S) if series is None else series
    results = []
    for s in chosen:
        if not 0 <= s < S:
            raise UserError(f"{source}: there is no series {s + 1}; the data have {S} (1..{S})")
        t = data.t[s]
        force = sampled_force(t, data.f[s], interpolation)
        q, qdot = simulate(t, force, data.q[s, 0], data.qdot[s, 0])
        truth, rom = (_trajectory(t, a, b, data.f[s]) for a, b in ((data.q[s], data.qdot[s]), (q, qdot)))
        case = Case(f"series {s + 1} of {source}", t, force, data.q[s, 0], data.qdot[s, 0],
                    f"recorded series {s + 1}, force interpolated ({interpolation})")
        results.append(Validation(case, rom, truth, dof_errors(data.q[s], q), dof_errors(data.qdot[s], qdot)))
    return RecordedValidation(tuple(results), tuple(s + 1 for s in chosen), interpolation, source)


def _trajectory(t, q, qdot, f) -> Trajectory:
    y = np.hstack([q, qdot])
    return Trajectory(t=t, x=y, y=y, u=f)
