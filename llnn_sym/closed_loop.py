"""MPC in closed loop with the TRUE plant, and the documented control scenarios.

Each control period :func:`run_closed_loop` measures the true physical state
(q, qdot), lifts it to the prediction model's state with ``model.lift``
(encoder and its Jacobian for a ROM), solves the MPC, applies the first input
to the true plant, which cvodes integrates over the period (with the
disturbance as an exact function of time; see :func:`plant_step`), and records everything. A failed
solve never stops the loop: the fallback input (the last applied one, or zero)
is applied and the failure is counted.

Scenarios (:data:`SCENARIOS`, run by :func:`run_scenario` and ``llnn mpc``):

``snap-through``           two-dof: from rest at q = (0, 0) to the other stable
                           equilibrium q = (-1, -1) and hold, |F_i| <= 2 on both DOFs.
``vibration-suppression``  five-dof: a multi-sine force on DOF 5; the controller
                           pushes DOF 5 only, |F| <= 0.5, to cut mass 5's RMS
                           displacement relative to no control.
``beam-vibration``         beam-335 (n = 1002 finite-element DOFs): a multi-sine point
                           load at x = 0.35 L near the first two bending frequencies; one
                           transverse force at midspan, |F| <= 0.5 N, to cut the RMS of the
                           midspan deflection w relative to no control.

A large full-order constant-mass structure (n >= 100, such as the beam) is integrated
by the project's generalized-alpha integrator (sparse, banded) instead of cvodes on its
dense ode, in the closed loop and in the uncontrolled reference alike.
"""
from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np

from .errors import UserError
from .implicit import integrate_implicit
from .integrate import IMPLICIT_ATOL, implicit_substeps, simulate
from .mechanics import MechanicalSystem
from .mpc import MPC, MPCSettings, actuation_matrix
from .structural import ConstantMassForm, structural_form
from .systems import get_system
from .systems.beam import Beam

FALLBACKS = ("hold", "zero")
#: the beam-vibration actuator's node: x = 168 / 335 L (an odd mesh has no midspan node)
BEAM_MIDSPAN_NODE = 168


@dataclasses.dataclass(frozen=True)
class MultiSine:
    """A force s(t) b with s(t) = sum_i a_i sin(w_i t + phi_i) and a fixed load shape b.

    Parameters
    ----------
    amplitudes, frequencies, phases : tuple of float
        a_i, w_i (rad/s), phi_i (rad); same lengths.
    dof : int, optional
        0-based index of the one physical coordinate pushed (b its unit vector), or
    load : tuple of float, optional
        The (n,) load shape b, e.g. a beam's consistent nodal load of a point force.
        Give exactly one of ``dof`` and ``load``.
    """

    amplitudes: tuple
    frequencies: tuple
    phases: tuple
    dof: int | None = None
    load: tuple | None = None

    def __post_init__(self):
        if (self.dof is None) == (self.load is None):
            raise ValueError("MultiSine: give exactly one of dof and load")

    def shape(self, n: int) -> np.ndarray:
        """The (n,) load shape b."""
        if self.load is None:
            b = np.zeros(n)
            b[self.dof] = 1.0
            return b
        b = np.asarray(self.load, float)
        if b.shape != (n,):
            raise UserError(f"the disturbance's load has {b.size} entries, the plant n = {n}")
        return b

    def signal(self, t, sin=ca.sin):
        """s(t) at time ``t``: a float or a CasADi symbol (``sin=ca.sin``), or at times (N,) -> (N,)
        (``sin=np.sin``)."""
        return sum(a * sin(w * t + p) for a, w, p in zip(self.amplitudes, self.frequencies, self.phases))

    def force(self, t, n: int):
        """The (n,) force at time ``t`` (a float or a CasADi symbol)."""
        return self.signal(t) * ca.sparsify(ca.DM(self.shape(n)))

    def samples(self, t: np.ndarray, n: int) -> np.ndarray:
        """(N, n) force on the times ``t`` (N,)."""
        t = np.ravel(np.asarray(t, float))
        return np.asarray(self.signal(t, np.sin))[:, None] * self.shape(n)[None, :]


def plant_step(plant: MechanicalSystem, period: float, disturbance: MultiSine | None = None,
               rtol: float = 1e-8, atol: float = 1e-10):
    """``step(x, u, t0) -> x_next``: the plant over one period.

    u (n,) is the control force, held over [t0, t0 + period]; the disturbance is
    added as an exact function of time. A large full-order constant-mass structure
    (:func:`structural_form`) is integrated by generalized-alpha
    (:func:`implicit_step`), any other plant by cvodes (``rtol``, ``atol``) and
    the step is a ``casadi.Function``.
    """
    form = structural_form(plant)
    if form is not None:
        return implicit_step(form, period, disturbance)
    sx = plant.with_sym("SX")
    x, u, t0, tau = ca.SX.sym("x", 2 * sx.m), ca.SX.sym("u", sx.n), ca.SX.sym("t0"), ca.SX.sym("tau")
    force = u if disturbance is None else u + disturbance.force(t0 + tau, sx.n)
    dae = {"x": x, "p": ca.vertcat(u, t0), "t": tau, "ode": sx.ode(x, force)}
    F = ca.integrator("plant", "cvodes", dae, 0.0, period, {"reltol": rtol, "abstol": atol})
    xm, um, tm = ca.MX.sym("x", 2 * sx.m), ca.MX.sym("u", sx.n), ca.MX.sym("t0")
    return ca.Function("plant_step", [xm, um, tm], [F(x0=xm, p=ca.vertcat(um, tm))["xf"]],
                       ["x", "u", "t0"], ["x_next"])


def implicit_step(form: ConstantMassForm, period: float, disturbance: MultiSine | None = None):
    """``step(x, u, t0) -> x_next`` (2n,) of a constant-mass structure by generalized-alpha.

    Each period is one :func:`llnn_sym.implicit.integrate_implicit` run from the
    measured state (its acceleration consistent with the force at t0, the new held
    u included), :func:`implicit_substeps` steps, Newton atol :data:`IMPLICIT_ATOL`.
    """
    n, substeps = form.n, implicit_substeps(form, period)
    signal, shape = _signal_and_shape(disturbance, n)

    def step(x, u, t0):
        x, u = np.asarray(x, float).ravel(), np.asarray(u, float).ravel()
        sol = integrate_implicit(form, lambda t: (u + signal(t) * shape)[None], np.array([t0, t0 + period]),
                                 x[None, :n], x[None, n:], substeps=substeps, atol=IMPLICIT_ATOL)
        return np.r_[sol.q[0, -1], sol.qdot[0, -1]]

    return step


def _signal_and_shape(disturbance: MultiSine | None, n: int):
    """(s(t), b (n,)) of the disturbance s(t) b, zero for none."""
    if disturbance is None:
        return (lambda t: 0.0), np.zeros(n)
    return disturbance.signal, disturbance.shape(n)


def free_response(plant: MechanicalSystem, t: np.ndarray, q0, disturbance: MultiSine | None) -> np.ndarray:
    """(N, n) positions of the uncontrolled plant from rest at ``q0`` on the grid ``t`` (N,), by
    ``simulate`` (generalized-alpha on a structure, as :func:`plant_step`; cvodes otherwise)."""
    n = plant.n
    u = None if disturbance is None else (lambda tk: disturbance.force(tk, n))
    return simulate(plant, t=t, y0=(np.asarray(q0, float), np.zeros(n)), u=u).q


@dataclasses.dataclass(frozen=True)
class ClosedLoopResult:
    """A closed-loop run of K control periods.

    Attributes
    ----------
    t : (K+1,) ndarray
    y : (K+1, 2n) ndarray
        The TRUE plant's physical state [q; qdot].
    u : (K, n_u) ndarray
        Applied controller inputs (physical force = input_matrix @ u).
    force : (K, n) ndarray
        Applied physical control force.
    solve_time_s : (K,) ndarray
    iterations : (K,) ndarray
    success : (K,) bool ndarray
    status : tuple of str
        IPOPT return status per period.
    period : float
    """

    t: np.ndarray
    y: np.ndarray
    u: np.ndarray
    force: np.ndarray
    solve_time_s: np.ndarray
    iterations: np.ndarray
    success: np.ndarray
    status: tuple
    period: float

    @property
    def q(self) -> np.ndarray:
        """(K+1, n) true positions."""
        return self.y[:, : self.force.shape[1]]

    def summary(self) -> dict:
        """The numbers a report needs (plain floats and lists, JSON-ready)."""
        median = float(np.median(self.solve_time_s))
        return dict(
            steps=int(self.u.shape[0]),
            control_period_s=self.period,
            final_q=self.q[-1].tolist(),
            final_qdot=self.y[-1, self.force.shape[1]:].tolist(),
            max_abs_u=float(np.max(np.abs(self.u))),
            solve_time_median_s=median,
            solve_time_max_s=float(np.max(self.solve_time_s)),
            real_time_factor=median / self.period,
            failed_solves=int(np.sum(~self.success)),
            failed_statuses=sorted({s for s, ok in zip(self.status, self.success) if not ok}),
        )


def run_closed_loop(mpc: MPC, plant: MechanicalSystem, q0, qdot0=None, *, steps: int,
                    disturbance: MultiSine | None = None, fallback: str = "hold",
                    progress: bool = False) -> ClosedLoopResult:
    """Control the TRUE ``plant`` with ``mpc`` for ``steps`` periods.

    Parameters
    ----------
    mpc : MPC
        Built on a prediction model (truth or ROM) with ``model.n == plant.n``.
    plant : MechanicalSystem
        The true system, integrated by :func:`plant_step` (cvodes, or generalized-alpha for a large structure).
    q0, qdot0 : (n,) array_like
        Initial physical state (qdot0 default zero).
    steps : int
    disturbance : MultiSine, optional
        Unmeasured force on the plant (the MPC does not know it).
    fallback : {"hold", "zero"}
        Input applied after a failed solve: the last applied input, or zero.
    progress : bool
        Show a tqdm bar.

    Returns
    -------
    ClosedLoopResult
    """
    if fallback not in FALLBACKS:
        raise UserError(f"fallback {fallback!r}: expected one of {', '.join(FALLBACKS)}")
    if mpc.model.n != plant.n:
        raise UserError(f"the MPC model has n = {mpc.model.n} physical coordinates, "
                        f"the plant {plant.name} has n = {plant.n}")
    n, period = plant.n, mpc.settings.period
    q0 = np.asarray(q0, float).ravel()
    qdot0 = np.zeros(n) if qdot0 is None else np.asarray(qdot0, float).ravel()
    step = plant_step(plant, period, disturbance)
    lo, hi = mpc.input_bounds
    x_true = np.array(plant.lift(q0, qdot0), float).ravel()
    ys, us, times, iters, oks, statuses = [np.array(plant.output(x_true), float).ravel()], [], [], [], [], []
    v_last = np.zeros(mpc.n_u)
    loop = range(steps)
    if progress:
        from tqdm import tqdm

        loop = tqdm(loop, desc=f"MPC {plant.name}", unit="step")
    for k in loop:
        y = ys[-1]
        sol = mpc.solve(np.array(mpc.model.lift(y[:n], y[n:]), float).ravel())
        if sol.success:
            v = sol.u
        else:
            v = v_last if fallback == "hold" else np.zeros(mpc.n_u)
        v = np.clip(v, lo, hi)  # IPOPT may relax bounds by ~1e-8; the actuator never does
        x_true = np.array(step(x_true, mpc.B @ v, k * period), float).ravel()
        v_last = v
        ys.append(np.array(plant.output(x_true), float).ravel())
        us.append(v)
        times.append(sol.solve_time_s)
        iters.append(sol.iterations)
        oks.append(sol.success)
        statuses.append(sol.status)
    u = np.array(us).reshape(steps, mpc.n_u)
    return ClosedLoopResult(
        t=period * np.arange(steps + 1), y=np.array(ys), u=u, force=u @ mpc.B.T,
        solve_time_s=np.array(times), iterations=np.array(iters), success=np.array(oks, bool),
        status=tuple(statuses), period=period,
    )


# --------------------------------------------------------------------------- scenarios
@dataclasses.dataclass(frozen=True)
class Scenario:
    """A control task on a true benchmark system, with its documented defaults."""

    name: str
    plant: str
    description: str
    q0: tuple
    target_q: tuple
    settings: MPCSettings
    steps: int
    input_matrix: tuple | None = None
    disturbance: MultiSine | None = None
    rms_dof: int | None = None


def _beam_vibration() -> Scenario:
    """beam-335: a multi-sine point load at x = 0.35 L; one force at midspan, |F| <= 0.5 N."""
    beam = Beam(elements=335)  # the plant's mesh: n = 1002, omega_1 = 32.9 rad/s (T1 = 0.191 s)
    n = beam.n
    mid = int(beam.dofs("w")[BEAM_MIDSPAN_NODE - 1])  # inner nodes 1 .. 334 carry the free DOFs
    Q = np.ones(2 * n)  # a small weight on the whole beam's motion keeps the QP's Hessian definite
    Q[mid], Q[n + mid] = 1e6, 1e3  # midspan w in mm^2 and its velocity in (mm / 31.6 ms)^2
    return Scenario(
        name="beam-vibration",
        plant="beam-335",
        description="multi-sine point load at x = 0.35 L near modes 1 and 2; one force at midspan, "
                    "|F| <= 0.5 N; RMS of the midspan w",
        q0=(0.0,) * n,
        target_q=(0.0,) * n,
        # 10 ms periods (T1 / 19) over a 0.2 s horizon (one T1), the real-time iteration. The
        # stage cost as terminal cost: the LQR cost-to-go of the lightly damped modes has a
        # condition number of 1e9, and with it DAQP's steps leave gaps of 1e-6 and no cold
        # start converges (measured: RMS 1.6x the uncontrolled one; with "stage" 0.07x)
        settings=MPCSettings(horizon=20, period=0.01, Q=tuple(Q), R=0.01, terminal="stage",
                             u_min=-0.5, u_max=0.5, method="rti", hessian="gauss-newton"),
        steps=300,
        input_matrix=tuple((float(i == mid),) for i in range(n)),
        # 0.15 N near mode 1 (1.1 N static at midspan deflects it by h = 1 mm), 0.1 N near mode 2
        disturbance=MultiSine(amplitudes=(0.15, 0.1), frequencies=(31.0, 88.0), phases=(0.0, 1.0),
                              load=tuple(beam.point_load(0.35 * beam.length))),
        rms_dof=mid,
    )


SCENARIOS = {
    "snap-through": Scenario(
        name="snap-through",
        plant="two-dof",
        description="from rest at q = (0, 0) to the other stable equilibrium q = (-1, -1), |F_i| <= 2",
        q0=(0.0, 0.0),
        target_q=(-1.0, -1.0),
        # 3 s horizon (about half the well's natural period) in 10 periods of 0.3 s, LQR terminal
        # cost, the real-time iteration (one Gauss-Newton SQP step per period): a paper-size ROM
        # runs at a real-time factor ~0.2 (compiled C ~0.07); 9 s (it settles in ~2 s).
        settings=MPCSettings(horizon=10, period=0.3, Q=(10.0, 10.0, 1.0, 1.0), R=0.1,
                             terminal="lqr", u_min=-2.0, u_max=2.0, method="rti", hessian="gauss-newton"),
        steps=30,
    ),
    "vibration-suppression": Scenario(
        name="vibration-suppression",
        plant="five-dof",
        description="multi-sine force on DOF 5; control on DOF 5 only, |F| <= 0.5; RMS of q5",
        q0=(0.0,) * 5,
        target_q=(0.0,) * 5,
        # 4 s horizon at 5 Hz; displacements weighted, mass 5 most.
        settings=MPCSettings(horizon=20, period=0.2, Q=(1, 1, 1, 1, 10) + (0.1,) * 5, R=0.01,
                             terminal="lqr", u_min=-0.5, u_max=0.5),
        steps=300,
        input_matrix=((0.0,), (0.0,), (0.0,), (0.0,), (1.0,)),
        disturbance=MultiSine(dof=4, amplitudes=(0.6, 0.4, 0.3), frequencies=(0.3, 0.9, 1.6),
                              phases=(0.0, 1.0, 2.0)),
        rms_dof=4,
    ),
    "beam-vibration": _beam_vibration(),
}


def get_scenario(name: str) -> Scenario:
    """A scenario by name, or a UserError listing the known ones."""
    if name not in SCENARIOS:
        raise UserError(f"unknown scenario {name!r}; expected one of {', '.join(SCENARIOS)}")
    return SCENARIOS[name]


def run_scenario(model: MechanicalSystem, name: str, *, steps: int | None = None, fallback: str = "hold",
                 progress: bool = False, plant: str | None = None, q0=None, target_q=None,
                 **settings) -> tuple[ClosedLoopResult, dict]:
    """Run a scenario with ``model`` as the MPC's prediction model on the scenario's TRUE plant.

    Parameters
    ----------
    model : MechanicalSystem
        Truth or ROM, with as many physical coordinates as the plant.
    name : str
        A key of :data:`SCENARIOS`.
    steps : int, optional
        Override the number of control periods.
    fallback, progress
        As in :func:`run_closed_loop`.
    plant : str, optional
        Another true plant (a built-in name or ``FILE.py[:FACTORY]``, which runs that file)
        with the scenario's n; its weights, bounds and horizon are kept.
    q0, target_q : (n,) array_like, optional
        Override the scenario's initial and target displacements.
    **settings
        Overrides of the scenario's :class:`MPCSettings` fields.

    Returns
    -------
    (ClosedLoopResult, dict)
        The run and its summary; a scenario with an ``rms_dof`` (vibration-suppression,
        beam-vibration) adds ``rms_dof`` (0-based), its name ``rms_coordinate``,
        ``rms_controlled`` and ``rms_uncontrolled`` (that coordinate's RMS over the whole
        run, with the MPC and with no control under the same disturbance) and
        ``peak_controlled``, ``peak_uncontrolled`` (its largest magnitude).
    """
    sc = get_scenario(name)
    if structural_form(model) is not None:
        raise UserError(f"{model.name} (n = {model.n}) as the MPC's prediction model: the dense symbolic ode "
                        "of a full-order finite-element model costs O(n^3) to build; predict with a ROM of it "
                        "(e.g. pretrained:beam-335), the plant stays the true model")
    plant_name = plant or sc.plant
    plant = get_system(plant_name)
    if model.n != plant.n:
        raise UserError(f"scenario {name} controls {plant_name} (n = {plant.n}); the model has n = {model.n}")
    if plant.n != len(sc.q0):
        raise UserError(f"scenario {name} is set up for n = {len(sc.q0)} DOFs, the plant {plant_name} has "
                        f"n = {plant.n}")
    q0, target_q = (sc_value if value is None else _vector(value, plant.n, label)
                    for value, sc_value, label in ((q0, sc.q0, "q0"), (target_q, sc.target_q, "target")))
    unknown = sorted(set(settings) - {f.name for f in dataclasses.fields(MPCSettings)})
    if unknown:
        raise UserError(f"unknown MPC setting(s) {', '.join(unknown)}")
    opts = dataclasses.replace(sc.settings, **settings)
    B = actuation_matrix(plant, sc.input_matrix)
    mpc = MPC(model, opts, target_q, input_matrix=B)
    result = run_closed_loop(mpc, plant, q0, steps=steps or sc.steps, disturbance=sc.disturbance,
                             fallback=fallback, progress=progress)
    summary = dict(scenario=name, model=model.name, plant=plant.name, substeps=mpc.substeps, **result.summary())
    if q0 is not sc.q0 or target_q is not sc.target_q:
        summary.update(q0=list(map(float, q0)), target_q=list(map(float, target_q)))
    if sc.rms_dof is not None:
        free = free_response(plant, result.t, q0, sc.disturbance)
        summary["rms_dof"] = sc.rms_dof
        summary["rms_coordinate"] = plant.coordinate_names[sc.rms_dof]
        summary["rms_controlled"] = float(np.sqrt(np.mean(result.q[:, sc.rms_dof] ** 2)))
        summary["rms_uncontrolled"] = float(np.sqrt(np.mean(free[:, sc.rms_dof] ** 2)))
        summary["peak_controlled"] = float(np.max(np.abs(result.q[:, sc.rms_dof])))
        summary["peak_uncontrolled"] = float(np.max(np.abs(free[:, sc.rms_dof])))
    return result, summary


def _vector(value, n: int, label: str) -> tuple:
    v = np.asarray(value, float).ravel()
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise UserError(f"--{label}: expected {n} finite numbers, got {np.asarray(value).tolist()}")
    return tuple(v)
