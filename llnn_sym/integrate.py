"""Time integration of a :class:`~llnn_sym.mechanics.MechanicalSystem`.

``simulate``    integrate ``ode(x, u)`` on an output grid with ``casadi.integrator``
                (cvodes, rk or collocation) and decode the motion (Algorithm 2)
``discretize``  a CasADi Function x_{k+1} = F(x_k, u_k), the building block of MPC

The force u is always the physical force (n,), mapped to generalized
coordinates inside ``ode`` (B(q) u, virtual work), so one call serves a true
system and a ROM alike.
"""
from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable

import casadi as ca
import numpy as np

from .errors import SimulationError, UserError
from .limits import MAX_SAMPLES, finite
from .implicit import integrate_implicit
from .mechanics import MechanicalSystem
from .structural import ConstantMassForm, structural_form

#: casadi integrator plugins ``simulate`` accepts
CASADI_METHODS = ("cvodes", "idas", "rk", "collocation")
#: ``simulate``'s methods: auto (generalized-alpha for a large structure, else cvodes), the
#: casadi plugins, and generalized-alpha (:func:`llnn_sym.implicit.integrate_implicit`)
METHODS = ("auto", *CASADI_METHODS, "generalized-alpha")
#: generalized-alpha steps per first linear period T1 = 2 pi / omega_1 of a structure (the beams'
#: data and held-out truths: T1 / 50 per sample x 32 substeps)
STEPS_PER_PERIOD = 1600
#: Newton's absolute tolerance of generalized-alpha, in the units of q (1e-9 of a beam's h): an
#: absolute floor keeps a nearly single-mode motion through q ~ 0 from failing on round-off
IMPLICIT_ATOL = 1e-12


def implicit_substeps(form: ConstantMassForm, interval: float) -> int:
    """Generalized-alpha steps over ``interval`` s: steps of at most T1 / :data:`STEPS_PER_PERIOD`."""
    T1 = 2 * np.pi / form.modes(1)[0][0]
    return max(1, int(np.ceil(interval * STEPS_PER_PERIOD / T1 - 1e-9)))
#: explicit one-step schemes ``discretize`` writes out symbolically
EXPLICIT_SCHEMES = ("rk4", "euler")


@dataclasses.dataclass(frozen=True)
class Trajectory:
    """A simulated motion on an output grid.

    Attributes
    ----------
    t : (N,) ndarray
    x : (N, 2m) ndarray
        Generalized state [q; qdot] (latent for a ROM).
    y : (N, 2n) ndarray
        Physical state [y; ydot], decoded by ``system.output``.
    u : (N, n) ndarray
        The physical force at the grid points.
    """

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    u: np.ndarray

    @property
    def q(self) -> np.ndarray:
        """(N, n) physical positions."""
        return self.y[:, : self.u.shape[1]]

    @property
    def qdot(self) -> np.ndarray:
        """(N, n) physical velocities."""
        return self.y[:, self.u.shape[1] :]


def initial_state(system: MechanicalSystem, x0=None, y0=None) -> np.ndarray:
    """The generalized initial state (2m,), given directly or lifted from physical ``y0``.

    Parameters
    ----------
    x0 : (2m,) array_like, optional
    y0 : tuple ``(q0, qdot0)`` of (n,) array_like, optional
        Physical positions and velocities, lifted by ``system.lift``
        (encoder and its Jacobian, Algorithm 2 steps 1-3).
    """
    if (x0 is None) == (y0 is None):
        raise UserError("give exactly one of x0 (generalized state) and y0 (physical q0, qdot0)")
    if y0 is not None:
        q0, qd0 = (finite(v, f"y0: {label}").ravel() for v, label in zip(y0, ("q0", "qdot0")))
        for label, v in (("q0", q0), ("qdot0", qd0)):
            if v.size != system.n:
                raise UserError(f"y0: {label} has {v.size} entries, expected n = {system.n}")
        x0 = np.array(system.lift(q0, qd0), float).ravel()
        if not np.all(np.isfinite(x0)):
            raise SimulationError(f"{system.name}: lifting y0 = ({q0.tolist()}, {qd0.tolist()}) gives a "
                                  f"non-finite state {x0.tolist()}")
        return x0
    x0 = finite(x0, "x0").ravel()
    if x0.size != 2 * system.m:
        raise UserError(f"x0 has {x0.size} entries, expected 2m = {2 * system.m}")
    return x0


def simulate(
    system: MechanicalSystem,
    x0=None,
    t=None,
    u=None,
    *,
    method: str = "auto",
    y0=None,
    rtol: float = 1e-8,
    atol: float = 1e-10,
    options: dict | None = None,
) -> Trajectory:
    """Integrate the system on the output grid ``t``.

    Parameters
    ----------
    system : MechanicalSystem
    x0 : (2m,) array_like, optional
        Generalized initial state [q; qdot]; or give ``y0``.
    t : (N,) array_like
        Strictly increasing output times, t[0] the initial time.
    u : None, callable, (n,) or (N, n) array_like
        The physical force. ``None``: zero. A callable ``u(t) -> (n,)`` is traced
        once with a CasADi symbol for t (write it with numpy ufuncs or casadi
        functions) and integrated as an exact function of time. An (n,) array
        is a constant force. An (N, n) array is a zero-order hold: u[k] acts on
        [t[k], t[k+1]) (its last row is only recorded). A recorded force
        (:class:`llnn_sym.recorded.SampledForce`, sampled at exactly the times ``t``) is
        integrated as an exact function of time if smooth (a cubic spline), else piece by
        piece, its polynomial exact on each interval (the integrator restarts at every sample).
    method : {"auto", "cvodes", "idas", "rk", "collocation", "generalized-alpha"}
        A casadi integrator plugin (``rk`` and ``collocation`` are fixed-step; set their
        ``number_of_finite_elements`` per output interval in ``options``), or
        ``generalized-alpha``: :func:`llnn_sym.implicit.integrate_implicit` for a full-order
        constant-mass structure (sparse and stiff-stable; uniform ``t``; steps of T1 /
        :data:`STEPS_PER_PERIOD`, or ``options={"substeps": k}`` per output interval; Newton
        tolerance 1e-10 of max |q| + :data:`IMPLICIT_ATOL`; ``rtol``, ``atol`` are cvodes'). ``auto``: generalized-alpha for
        a structure of n >= 100 DOFs (:func:`llnn_sym.structural.structural_form`), cvodes
        otherwise.
    y0 : tuple ``(q0, qdot0)`` of (n,) array_like, optional
        Physical initial state, lifted by ``system.lift``.
    rtol, atol : float
        Tolerances of the adaptive plugins (cvodes, idas).
    options : dict, optional
        Further casadi integrator options (override the defaults).

    Returns
    -------
    Trajectory

    Raises
    ------
    SimulationError
        If the integrator fails (cvodes/idas: at most their ``max_num_steps``
        steps, default 10000, per output interval) or the state is not finite
        (a model that blows up): never a NaN trajectory.
    """
    if method not in METHODS:
        raise UserError(f"method {method!r}: expected one of {', '.join(METHODS)}")
    x_init = initial_state(system, x0, y0)
    grid = _grid(t)
    form = structural_form(system)
    if method == "generalized-alpha" or (method == "auto" and form is not None):
        return _simulate_structure(system, form, x_init, grid, u, options or {})
    method = "cvodes" if method == "auto" else method
    opts = dict(options or {})
    if method in ("cvodes", "idas"):
        opts = {"reltol": rtol, "abstol": atol, **opts}
    try:
        if hasattr(u, "coefficients"):  # a SampledForce: a smooth spline in one run, else piece by piece
            pieces = _pieces(system, u, grid)
            x = (_simulate_timed(system, x_init, grid, u.expression, method, opts, ca.MX) if u.smooth
                 else _simulate_pieces(system, x_init, grid, pieces, method, opts))
            u_grid = np.array([u(tk) for tk in grid])
        elif callable(u):
            x = _simulate_timed(system, x_init, grid, u, method, opts)
            u_grid = np.array([np.asarray(u(tk), float).ravel() for tk in grid]).reshape(grid.size, system.n)
        else:
            u_grid = _force_samples(system, u, grid.size)
            x = _simulate_pieces(system, x_init, grid, u_grid[:-1, None, :], method, opts)
    except RuntimeError as exc:  # the casadi integrator's failure, e.g. CV_TOO_MUCH_WORK
        lines = [line for line in str(exc).strip().splitlines() if line.strip()] or [repr(exc)]
        reason = lines[-1].rsplit(".cpp:", 1)[-1].split(":", 1)[-1].replace("Consult CVODES documentation.", "")
        raise SimulationError(f"simulating {system.name} ({method}) failed: {reason.strip()} (a model that "
                              "blows up, or a force too large for the step budget)") from None
    y = np.array(system.output.map(grid.size)(x.T), float).T
    bad = ~np.all(np.isfinite(y), axis=1)
    if bad.any():
        k = int(np.argmax(bad))
        raise SimulationError(f"simulating {system.name} ({method}): the state is not finite at t = {grid[k]:g} "
                              f"(sample {k} of {grid.size}): the model blows up")
    return Trajectory(t=grid, x=x, y=y, u=u_grid)


def _simulate_structure(system, form, x_init, grid, u, options: dict) -> Trajectory:
    """:func:`simulate` by generalized-alpha (see its ``method``)."""
    if form is None:
        try:
            form = ConstantMassForm.from_system(system)
        except ValueError as exc:
            raise UserError(f"method generalized-alpha: {exc}") from None
    dt = grid[1] - grid[0]
    if not np.allclose(np.diff(grid), dt, rtol=1e-9, atol=0):
        raise UserError("method generalized-alpha: t must be a uniform grid")
    unknown = sorted(set(options) - {"substeps"})
    if unknown:
        raise UserError(f"method generalized-alpha: unknown option(s) {', '.join(unknown)} (only substeps)")
    substeps = int(options.get("substeps") or implicit_substeps(form, dt))
    if callable(u):  # a function of time, a recorded SampledForce or a parsed Force
        u_grid = np.array([np.asarray(u(tk), float).ravel() for tk in grid]).reshape(grid.size, system.n)
        force = lambda tk: np.asarray(u(tk), float).reshape(1, system.n)  # noqa: E731
    else:
        u_grid = _force_samples(system, u, grid.size)
        # u[k] on (t[k], t[k+1]]: an implicit step ending at t[k+1] still belongs to interval k
        index = lambda tk: int(np.searchsorted(grid, tk - 1e-9 * dt, "right")) - 1  # noqa: E731
        force = lambda tk: u_grid[min(max(index(tk), 0), grid.size - 2)][None]  # noqa: E731
    n = system.n
    try:
        sol = integrate_implicit(form, force, grid, x_init[None, :n], x_init[None, n:], substeps=substeps,
                                 atol=IMPLICIT_ATOL)
    except ValueError as exc:
        raise UserError(f"method generalized-alpha: {exc}") from None
    x = np.hstack([sol.q[0], sol.qdot[0]])
    return Trajectory(t=grid, x=x, y=x.copy(), u=u_grid)


def _grid(t) -> np.ndarray:
    if t is None:
        raise UserError("t: give the output grid (N,) of times")
    grid = finite(t, "t: the output times").ravel()
    if grid.size < 2 or not np.all(np.diff(grid) > 0):
        raise UserError("t: expected at least two strictly increasing times")
    if grid.size > MAX_SAMPLES:
        raise UserError(f"t: {grid.size} output times; at most {MAX_SAMPLES:.0e}")
    return grid


def _force_samples(system: MechanicalSystem, u, N: int) -> np.ndarray:
    if u is None:
        return np.zeros((N, system.n))
    arr = finite(u, "u: the force")
    if arr.shape == (system.n,):
        return np.tile(arr, (N, 1))
    if arr.shape == (N, system.n):
        return arr
    raise UserError(
        f"u: expected None, a callable u(t), shape ({system.n},) or ({N}, {system.n}); got {arr.shape}"
    )


def _trace_force(system: MechanicalSystem, u: Callable, t_sym) -> ca.SX | ca.MX:
    """``u(t)`` as a CasADi expression of the symbol t."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)  # numpy ufuncs on casadi symbols
        try:
            value = u.symbolic(t_sym) if hasattr(u, "symbolic") else u(t_sym)  # llnn_sym.inputs.Force
        except Exception as exc:  # any failure of user code to trace symbolically
            raise UserError(
                f"u(t) could not be evaluated on a CasADi symbol ({exc}); write it with numpy "
                "ufuncs or casadi functions, or pass its samples as an (N, n) array"
            ) from exc
    parts = value.ravel().tolist() if isinstance(value, np.ndarray) else [value]
    expr = ca.vertcat(*[t_sym * 0 + p for p in parts])
    if expr.numel() != system.n:
        raise UserError(f"u(t) returned {expr.numel()} entries, expected n = {system.n}")
    return expr


def _simulate_timed(system, x_init, grid, u, method, opts, S=None) -> np.ndarray:
    """``u(t)`` traced with a symbol t of type ``S`` (default the system's)."""
    S = S or system.S
    x, t = S.sym("x", 2 * system.m), S.sym("t")
    dae = {"x": x, "t": t, "ode": system.ode(x, _trace_force(system, u, t))}
    F = ca.integrator("simulate", method, dae, grid[0], grid[1:], opts)
    xf = np.array(F(x0=x_init)["xf"], float)
    return np.vstack([x_init, xf.T])


def _pieces(system: MechanicalSystem, u, grid: np.ndarray) -> np.ndarray:
    """The (N - 1, d + 1, n) polynomial coefficients of a SampledForce on ``grid``, checked."""
    if u.t.shape != grid.shape or not np.allclose(u.t, grid, rtol=0, atol=1e-12 * max(1.0, abs(grid).max())):
        raise UserError("u: a sampled force is integrated on its own sample times; give t = u.t")
    if u.coefficients.shape[2] != system.n:
        raise UserError(f"u: the sampled force has {u.coefficients.shape[2]} entries, expected n = {system.n}")
    return u.coefficients


def _simulate_pieces(system, x_init, grid, coefficients, method, opts) -> np.ndarray:
    """A force polynomial per interval, u = sum_j c_j (t - t_k)^j (degree 0: zero-order hold):
    one integrator over the unit interval, time scaled by h, mapped along the intervals."""
    S = system.S
    degree, n = coefficients.shape[1] - 1, system.n
    x, p, tau = S.sym("x", 2 * system.m), S.sym("p", (degree + 1) * n + 1), S.sym("tau")  # p = [c_0; ...; c_d; h]
    h = p[-1]
    u = p[:n]
    for j in range(1, degree + 1):
        u = u + p[j * n:(j + 1) * n] * (h * tau) ** j
    dae = {"x": x, "p": p, "ode": h * system.ode(x, u)}
    if degree:
        dae["t"] = tau
    F = ca.integrator("simulate", method, dae, 0.0, 1.0, opts)
    xm, pm = ca.MX.sym("x", 2 * system.m), ca.MX.sym("p", p.numel())
    step = ca.Function("step", [xm, pm], [F(x0=xm, p=pm)["xf"]])
    params = np.vstack([coefficients.reshape(grid.size - 1, -1).T, np.diff(grid)[None, :]])
    xf = np.array(step.mapaccum(grid.size - 1)(x_init, params), float)
    return np.vstack([x_init, xf.T])


def explicit_steps(f, x, u, dt: float, method: str = "rk4", steps: int = 1):
    """x after ``steps`` equal steps of an explicit scheme over dt of xdot = f(x, u), u held.

    Parameters
    ----------
    f : callable ``f(x, u) -> xdot``
        On one state (2m,), (n,) or on B states as columns (2m, B), (n, B) (a batched ode).
    x, u : casadi expressions
    dt : float
    method : {"rk4", "euler"}
    steps : int
    """
    h = dt / steps
    for _ in range(steps):
        if method == "euler":
            x = x + h * f(x, u)
        else:
            k1 = f(x, u)
            k2 = f(x + h / 2 * k1, u)
            k3 = f(x + h / 2 * k2, u)
            k4 = f(x + h * k3, u)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


#: the amplification factor R(z) of one explicit step on xdot = lambda x, z = lambda h
STABILITY_POLYNOMIALS = {"rk4": (1, 1, 1 / 2, 1 / 6, 1 / 24), "euler": (1, 1)}


def stable_steps(eigenvalues, dt: float, method: str = "rk4", periods: int = 1, max_growth: float = 1.0,
                 max_steps: int = 100_000) -> int:
    """The fewest equal steps of an explicit scheme over dt under which no decaying mode
    e^(lambda t) of a linearization grows by more than ``max_growth`` over ``periods``
    intervals dt: |R(lambda dt / k)|^(k periods) <= max_growth for all ``eigenvalues``
    (R: :data:`STABILITY_POLYNOMIALS`; with the defaults, plain stability: RK4 holds an
    undamped mode up to omega h = 2.83). Modes that grow in the model itself are not counted."""
    lam = np.asarray(eigenvalues, complex).ravel()
    lam = lam[lam.real <= 0]
    coeffs = STABILITY_POLYNOMIALS[method][::-1]
    for k in range(1, max_steps + 1):
        if lam.size == 0 or np.max(np.abs(np.polyval(coeffs, lam * dt / k))) ** (k * periods) <= max_growth:
            return k
    raise UserError(f"no step count up to {max_steps} keeps {method} stable over {dt:g} s "
                    f"(fastest mode |lambda| = {np.max(np.abs(lam)):.3g} 1/s)")


def discretize(
    system: MechanicalSystem, dt: float, method: str = "rk4", steps: int = 1
) -> ca.Function:
    """A discrete-time model ``F(x, u) -> x_next`` over one interval dt, u held constant.

    Parameters
    ----------
    system : MechanicalSystem
    dt : float
        Sampling interval.
    method : {"rk4", "euler"} or a casadi integrator plugin ("cvodes", "idas", "rk", "collocation")
        ``rk4`` and ``euler`` are written out symbolically (differentiable,
        code-generation friendly); a plugin name wraps ``casadi.integrator``.
    steps : int
        Number of equal sub-steps of the explicit schemes within dt.

    Returns
    -------
    casadi.Function
        ``F(x (2m,), u (n,)) -> x_next (2m,)``, input names ``x``, ``u``, output ``x_next``.
    """
    if dt <= 0 or steps < 1:
        raise UserError(f"discretize: need dt > 0 and steps >= 1, got dt={dt}, steps={steps}")
    S = system.S
    x, u = S.sym("x", 2 * system.m), S.sym("u", system.n)
    if method in EXPLICIT_SCHEMES:
        x_next = explicit_steps(system.ode, x, u, dt, method, steps)
    elif method in METHODS:
        F = ca.integrator("discrete_step", method, {"x": x, "p": u, "ode": system.ode(x, u)}, 0.0, dt)
        x, u = ca.MX.sym("x", 2 * system.m), ca.MX.sym("u", system.n)  # integrators take MX only
        x_next = F(x0=x, p=u)["xf"]
    else:
        raise UserError(f"discretize: method {method!r}: expected one of "
                        f"{', '.join(EXPLICIT_SCHEMES + METHODS)}")
    return ca.Function("discrete", [x, u], [x_next], ["x", "u"], ["x_next"])
