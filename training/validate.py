"""Algorithm 2: simulate a trained L-LNN against the true system and compare.

The learned model is integrated in its latent space, in torch float64:

    z(0) = encode(q0),  zdot(0) = J_enc(q0) qdot0                        (steps 1-3)
    H_T zddot = J_dec(z)^T f_q(t) - f_z(z, zdot, 0)                      (steps 5-13)
    q = decode(z),  qdot = J_dec(z) zdot                                  (step 16)

with f_z of eq. 13 (:func:`training.loss.latent_force`, at zero acceleration),
by ``scipy.integrate.solve_ivp`` (DOP853, rtol 1e-8, atol 1e-10). The truth is
``llnn_sym.systems.get_system(name).ode`` by DOP853 with rtol 1e-11, atol 1e-12.
Both are sampled every ``dt`` on [0, t_end]; the relative errors of step 20 are

    e_q_i = ||q_i_true - q_i_NN|| / ||q_i_true||   (and likewise e_v_i for qdot_i).

On recorded data (:func:`validate_data`) the truth is the record: the model is integrated on
each series' own grid under its force rebuilt between samples (:mod:`llnn_sym.recorded`), a
cubic spline in one solve, linear or held forces one sample interval at a time (their kinks
would otherwise stall the step-size control; slower).

A :class:`Case` holds the force history and initial state. ``paper_case`` gives
the paper's validation cases; :mod:`llnn_sym.inputs` turns command-line items into forces
and initial states.
"""
from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable

import numpy as np
from scipy.integrate import solve_ivp

from llnn_sym.compare import PAPER_CASES
from llnn_sym.compare import paper_case as symbolic_paper_case
from llnn_sym.errors import SimulationError, UserError
from llnn_sym.limits import time_grid
from llnn_sym.metrics import active_dofs, global_error
from llnn_sym.recorded import SampledForce
from llnn_sym.systems import get_system

#: Integrator settings (documented in the module docstring and the README).
MODEL_TOLERANCES = dict(method="DOP853", rtol=1e-8, atol=1e-10)
TRUTH_TOLERANCES = dict(method="DOP853", rtol=1e-11, atol=1e-12)
#: Step budget of one integration: right-hand-side evaluations per output sample (DOP853
#: takes 12 per step; the paper cases need < 20 per sample), and at least MIN_EVALUATIONS
EVALUATIONS_PER_SAMPLE = 2000
MIN_EVALUATIONS = 200_000


@dataclasses.dataclass(frozen=True)
class Case:
    """A validation experiment.

    Attributes
    ----------
    force : callable ``t -> (n,) ndarray``
        Physical force history.
    q0, qdot0 : (n,) ndarray
        Initial state.
    t_end, dt : float
        Simulated time and sampling step.
    description : str
    times : (N,) ndarray, optional
        The sample times instead of 0, dt, ..., t_end (a recorded series' own grid).
    """

    force: Callable[[float], np.ndarray]
    q0: np.ndarray
    qdot0: np.ndarray
    t_end: float = 10.0
    dt: float = 0.01
    description: str = "custom"
    times: np.ndarray | None = None

    @property
    def n(self) -> int:
        return len(self.q0)

    @property
    def t(self) -> np.ndarray:
        """Sample times (N,)."""
        return time_grid(self.t_end, self.dt, "--t-end / --dt") if self.times is None else self.times


def paper_case(system: str) -> Case:
    """The paper's validation case of ``two-dof`` (section 4.1) or ``five-dof`` (section 4.2).

    The force and initial state are those of :func:`llnn_sym.compare.paper_case`, the one
    definition both validation paths use.
    """
    n = PAPER_CASES.get(system)
    if n is None:
        raise UserError(f"there is no paper validation case for {system!r} (only two-dof and "
                        "five-dof); give a force and initial state (--force, --q0)")
    case = symbolic_paper_case(n)
    return Case(force=case.force, q0=case.q0, qdot0=case.qdot0, t_end=float(case.t[-1]),
                dt=float(case.t[1] - case.t[0]), description=case.description)


# --------------------------------------------------------------------------- simulation
@dataclasses.dataclass(frozen=True)
class ValidationResult:
    """Trajectories (N, n) sampled at t (N,) and the relative errors (n,) of Algorithm 2."""

    t: np.ndarray
    q_true: np.ndarray
    qdot_true: np.ndarray
    q_pred: np.ndarray
    qdot_pred: np.ndarray
    e_q: np.ndarray
    e_v: np.ndarray
    case: Case

    @property
    def global_e_q(self) -> float:
        """||Q - Q_hat||_F / ||Q||_F over all DOFs and samples."""
        return global_error(self.q_true, self.q_pred)

    @property
    def global_e_v(self) -> float:
        return global_error(self.qdot_true, self.qdot_pred)

    @property
    def active(self) -> np.ndarray:
        """DOFs whose true rms is >= 1 % of the largest (n,) bool."""
        return active_dofs(self.q_true)

    @property
    def worst_active_e_q(self) -> float:
        return float(self.e_q[self.active].max()) if self.active.any() else 0.0

    def to_json(self) -> dict:
        return {"e_q": self.e_q.tolist(), "e_v": self.e_v.tolist(), "global_e_q": self.global_e_q,
                "global_e_qdot": self.global_e_v, "worst_active_e_q": self.worst_active_e_q,
                "active_dofs": int(self.active.sum())}


def simulate_latent(model, case: Case) -> tuple[np.ndarray, np.ndarray]:
    """The trained model's latent response (Algorithm 2, steps 1-15): z, zdot (N, m)."""
    import torch

    model = _float64(model)
    m = model.cfg.m
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one-sample evaluations: extra threads only add overhead
    try:
        return _integrate_latent(model, case, m)
    finally:
        torch.set_num_threads(threads)


def _integrate_latent(model, case: Case, m: int):
    import torch

    from .loss import latent_force, latent_input, latent_kinematics, latent_mass

    as_t = lambda a: torch.as_tensor(np.asarray(a, dtype=float)[None, :])
    with torch.no_grad():
        z0, zd0, _, _ = latent_kinematics(model, as_t(case.q0), as_t(case.qdot0), as_t(np.zeros(case.n)))

        def rhs(t, x):
            z, zd = as_t(x[:m]), as_t(x[m:])
            f_in = latent_input(model, z, as_t(case.force(t)))
            rest = latent_force(model, z, zd, torch.zeros_like(z))
            try:
                zdd = torch.linalg.solve(latent_mass(model, z, zd), f_in - rest)
            except torch.linalg.LinAlgError:
                raise SimulationError(f"simulating the learned model: its mass H_T is singular at t = {t:.6g}") from None
            return np.concatenate([x[m:], zdd[0].numpy()])

        sol = _solve(rhs, torch.cat([z0, zd0], -1)[0].numpy(), case, MODEL_TOLERANCES, "the learned model")
    return sol[:, :m], sol[:, m:]


def simulate_model(model, case: Case) -> tuple[np.ndarray, np.ndarray]:
    """The trained model's decoded response (Algorithm 2, steps 1-16): q, qdot (N, n)."""
    import torch

    from .loss import decode_state

    model = _float64(model)
    z, zd = simulate_latent(model, case)
    with torch.no_grad():
        q, qd = decode_state(model, torch.as_tensor(z), torch.as_tensor(zd))
    return q.numpy(), qd.numpy()


def _float64(model):
    """The model itself if float64, else a float64 copy (the caller's model is untouched)."""
    import torch

    if model.q_scale.dtype == torch.float64:
        return model
    return copy.deepcopy(model).to(torch.float64)


def simulate_truth(system: str, case: Case) -> tuple[np.ndarray, np.ndarray]:
    """The true system's response: q, qdot (N, n)."""
    try:
        sysm = get_system(system)
    except ValueError as exc:
        raise UserError(f"--system: {exc}") from None
    if sysm.n != case.n:
        raise UserError(f"the case has n = {case.n}, the system {system} has n = {sysm.n}")
    ode = sysm.ode
    sol = _solve(lambda t, x: np.asarray(ode(x, case.force(t))).ravel(),
                 np.concatenate([case.q0, case.qdot0]), case, TRUTH_TOLERANCES, f"the true {system}")
    return sol[:, : sysm.m], sol[:, sysm.m:]


def _solve(rhs, x0, case: Case, tolerances: dict, what: str) -> np.ndarray:
    """solve_ivp on the case's grid within a step budget; a non-finite derivative stops it at once."""
    t = case.t
    budget = max(MIN_EVALUATIONS, EVALUATIONS_PER_SAMPLE * t.size)
    calls = 0

    def checked(tk, x):
        nonlocal calls
        calls += 1
        if calls > budget:
            raise SimulationError(f"simulating {what}: {budget} right-hand-side evaluations spent by "
                                  f"t = {tk:.6g} of {t[-1]:g} (a stiff or exploding response)")
        xdot = rhs(tk, x)
        if not np.all(np.isfinite(xdot)):
            raise SimulationError(f"simulating {what}: the state derivative is not finite at t = {tk:.6g} "
                                  "(the model or the force gives NaN/inf)")
        return xdot

    if not np.all(np.isfinite(x0)):
        raise SimulationError(f"simulating {what}: the initial state {np.asarray(x0).tolist()} is not finite")
    if isinstance(case.force, SampledForce) and case.force.kind != "cubic":  # kinks at the samples: piece by piece
        states = [np.asarray(x0, float)]
        for a, b in zip(t[:-1], t[1:]):
            sol = solve_ivp(checked, (a, b), states[-1], first_step=b - a, **tolerances)
            if sol.status != 0 or not np.all(np.isfinite(sol.y[:, -1])):
                raise SimulationError(f"simulating {what} failed at t = {a:.6g}: {sol.message}")
            states.append(sol.y[:, -1])
        return np.array(states)
    sol = solve_ivp(checked, (t[0], t[-1]), x0, t_eval=t, **tolerances)
    if sol.status != 0 or sol.y.shape[1] != t.size or not np.all(np.isfinite(sol.y)):
        raise SimulationError(f"simulating {what} failed before t = {t[-1]}: {sol.message}")
    return sol.y.T


def relative_errors(true: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """||true_i - pred_i|| / ||true_i|| per column, (N, n) -> (n,)."""
    return np.linalg.norm(true - pred, axis=0) / np.linalg.norm(true, axis=0)


def validate(model, system: str, case: Case) -> ValidationResult:
    """Algorithm 2 for a trained model and a true system name."""
    if model.cfg.n != case.n:
        raise UserError(f"the case has n = {case.n} DOFs, the model has n = {model.cfg.n}")
    q_true, v_true = simulate_truth(system, case)
    q_pred, v_pred = simulate_model(model, case)
    return ValidationResult(case.t, q_true, v_true, q_pred, v_pred,
                            relative_errors(q_true, q_pred), relative_errors(v_true, v_pred), case)


def validate_data(model, data, source: str, interpolation: str = "cubic", series=None):
    """Algorithm 2 on recorded series: the model replayed on every series of ``data`` (a Dataset)
    from its first sample under its recorded force (:func:`llnn_sym.recorded.validate_recorded`).

    Returns
    -------
    llnn_sym.recorded.RecordedValidation
    """
    from llnn_sym.recorded import validate_recorded

    if model.cfg.n != data.n:
        raise UserError(f"{source}: the data have n = {data.n} DOFs, the model has n = {model.cfg.n}")

    def simulate(t, force, q0, qdot0):
        return simulate_model(model, Case(force, q0, qdot0, description=source, times=t))

    return validate_recorded(simulate, data, source, interpolation, series)


def plot(result: ValidationResult, path) -> None:
    """True vs predicted q_i and qdot_i per DOF (the paper's Figs. 4-5), saved to ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = result.q_true.shape[1]
    fig, axes = plt.subplots(2, n, figsize=(3.2 * n + 1, 5.5), squeeze=False, sharex=True)
    rows = (("q", result.q_true, result.q_pred, result.e_q),
            ("qdot", result.qdot_true, result.qdot_pred, result.e_v))
    for r, (label, true, pred, err) in enumerate(rows):
        for i in range(n):
            ax = axes[r, i]
            ax.plot(result.t, true[:, i], "k-", lw=1.5, label="true")
            ax.plot(result.t, pred[:, i], "r--", lw=1.2, label="L-LNN")
            ax.set_title(f"{label}{i + 1}: e = {err[i]:.3g}", fontsize=9)
            if r == 1:
                ax.set_xlabel("t [s]")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(result.case.description, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
