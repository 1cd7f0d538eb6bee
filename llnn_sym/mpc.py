"""Model predictive control on a :class:`~llnn_sym.mechanics.MechanicalSystem` (truth or ROM).

:class:`MPC` builds one nonlinear program, once, and re-solves it every control
period with new parameters:

    min   sum_{k<N} |e_k|^2_Q + |u_k - u_ref|^2_R  +  terminal(x_N)
    s.t.  x_0 = x_meas,   x_{k+1} = F(x_k, B u_k)   (multiple shooting, F = discretize(...))
          u_min <= u_k <= u_max,  y_min <= output(x_k) <= y_max,  x_min <= x_k <= x_max

with e_k = output(x_k) - y_ref on the decoded physical state [q; qdot]
(``cost="physical"``) or e_k = x_k - x_ref on the model's own, latent, state
(``cost="latent"``). B is the input matrix (n, n_u): which physical DOFs the
controller pushes. The terminal cost is the stage cost (``"stage"``), nothing
(``"none"``) or the Riccati cost-to-go |x_N - x_ref|^2_P of the LQR problem of the
model linearized at the target (``"lqr"``, python-control ``dare``), which makes a
short horizon behave like an infinite one near the target.

Two methods solve it:

``method="ipopt"``  IPOPT to convergence every period, with exact Hessians (or
                    Gauss-Newton, ``hessian="gauss-newton"``, or L-BFGS,
                    ``hessian="limited-memory"``), warm-started from the previous
                    solution shifted by one period (primal and dual).
``method="rti"``    the real-time iteration (Diehl et al. 2005, acados' SQP_RTI):
                    ONE Gauss-Newton SQP step per period from the shifted plan, a
                    convex QP (CasADi's dual active-set ``daqp``) on the model
                    linearized along it, full step. The linearization is one
                    function of all N nodes (with a ROM's batched ode, one call per
                    RK4 stage on all nodes, the Jacobians by the chain rule through
                    the stages); the QP is condensed to the N n_u inputs (the states
                    eliminated by the linearized dynamics). A cold start (the first period,
                    or after a failure) iterates to convergence. The plan converges
                    over the periods while the closed loop runs, for a fraction of
                    IPOPT's cost. Every QP step is checked against the QP's own
                    bounds and linearized constraints (:data:`QP_PRIMAL_TOL`): a
                    violated or infeasible QP is a failed solve, whatever the QP
                    solver reported (CasADi's ``qrqp`` reports success on these
                    QPs while violating state bounds by 0.1, casadi issue 3141).

``codegen="c"`` runs the model from compiled code. A model whose functions are
a ROM's differentiable library (:func:`llnn_sym.rom_folder.compiled_system`: by default
compiled from the rebuilt ROM into the per-user cache; ``params["library"]``) is used as it is: CasADi differentiates its ``ode`` and
``output`` through the library's own derivative functions, and nothing is
generated or compiled. Any other model gets C generated for the functions the
method evaluates (IPOPT's NLP functions, or the RTI's QP data), compiled with gcc
and loaded as a shared library.
"""
from __future__ import annotations

import dataclasses
import tempfile
import time
from pathlib import Path

import casadi as ca
import control
import numpy as np
import scipy.linalg

from .errors import UserError
from .batched import column_jacobians
from .buffered import BufferedFunction
from .integrate import EXPLICIT_SCHEMES, discretize, explicit_steps, stable_steps
from .linearize import state_space_matrices
from .mechanics import MechanicalSystem

#: IPOPT return statuses that count as a usable solution
SUCCESS_STATUSES = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
COST_SPACES = ("physical", "latent")
TERMINAL_COSTS = ("lqr", "stage", "none")
HESSIANS = ("exact", "gauss-newton", "limited-memory")
METHODS = ("ipopt", "rti")
CODEGEN = ("none", "c")
WARM_STARTS = ("primal-dual", "primal", "none")
#: the most a decaying mode of the prediction model may grow over the horizon through the explicit
#: scheme alone when the substeps are chosen automatically: pretrained:beam-335 on beam-vibration
#: (RK4, omega_4 h = 2.9: 4.9x over 20 periods) controls better at one step (RMS 0.072x) than at
#: two (0.154x), in 0.4x the time; its m = 8 sibling needs four (one step: 1e53x)
PREDICTION_GROWTH = 10.0
#: the functions IPOPT calls (besides the oracle ``nlp``), generated as C by ``codegen="c"``
NLP_FUNCTIONS = ("nlp_f", "nlp_g", "nlp_grad", "nlp_grad_f", "nlp_jac_g", "nlp_hess_l")
#: the RTI's QP solver (a casadi ``conic`` plugin shipped in the casadi wheel)
QP_SOLVER = "daqp"
#: DAQP's exit flags that are not a solution (daqp/include/constants.h)
QP_FAILURES = {"-1": "infeasible", "-2": "cycling", "-3": "unbounded", "-4": "iteration limit",
               "-5": "nonconvex", "-6": "overdetermined initial active set", "0": "no solution"}
#: largest violation of a QP step's bounds or linearized constraints, relative to
#: max(1, |bound|), that still counts as feasible
QP_PRIMAL_TOL = 1e-8


def actuation_matrix(system: MechanicalSystem, input_matrix=None) -> np.ndarray:
    """The input matrix (n, n_u) checked against the system; identity when omitted.

    Physical force = input_matrix @ u for the controller's inputs u (n_u,).

    Raises
    ------
    UserError
        If ``input_matrix`` is not 2-D with n = ``system.n`` rows.
    """
    if input_matrix is None:
        return np.eye(system.n)
    B = np.asarray(input_matrix, dtype=float)
    if B.ndim != 2 or B.shape[0] != system.n or B.shape[1] < 1:
        raise UserError(
            f"input_matrix has shape {B.shape}; {system.name} needs (n, n_u) with n = {system.n}"
        )
    return B


@dataclasses.dataclass(frozen=True)
class MPCSettings:
    """Everything that fixes the NLP (numbers broadcast to the sizes they weigh).

    Parameters
    ----------
    horizon : int
        Number of shooting intervals N.
    period : float
        Control period = shooting interval length (s).
    scheme, substeps
        ``discretize(model, period, scheme, substeps)``; substeps None (default): the
        fewest under which no mode of the model linearized at the target grows by more than
        :data:`PREDICTION_GROWTH` over the horizon through the scheme
        (:func:`~llnn_sym.integrate.stable_steps`; the MPC's ``substeps`` is the number used).
    cost : {"physical", "latent"}
        Track decoded [q; qdot] (2n,) or the model state x (2m,).
    Q : float or (2n,) / (2m,) array_like
        Diagonal state weights in the cost space.
    R : float or (n_u,) array_like
        Diagonal input weights.
    terminal : {"lqr", "stage", "none"}
    u_min, u_max : float or (n_u,) array_like
        Input bounds (may be infinite).
    y_min, y_max : None, float or (2n,) array_like
        Bounds on the decoded physical state, as constraints; None for none.
    x_min, x_max : None, float or (2m,) array_like
        Bounds on the model state, as variable bounds; None for none.
    method : {"ipopt", "rti"}
        IPOPT to convergence, or one Gauss-Newton SQP step per period (the
        real-time iteration; needs ``hessian="gauss-newton"``). See the module docstring.
    hessian : {"exact", "gauss-newton", "limited-memory"}
        Exact Hessian of the Lagrangian; its Gauss-Newton part 2 J_r^T J_r of the
        least-squares cost (no second derivatives of the model: much cheaper per
        iteration for a network ROM); or IPOPT's L-BFGS.
    codegen : {"none", "c"}
        ``"c"``: solve from compiled code: the model's own differentiable library
        if it has one (``compiled_system``), else gcc-compiled generated C of the
        NLP functions.
    model_sym : {None, "SX", "MX"}
        Symbol type the model is rebuilt in for the prediction; None keeps the
        model's own (SX for the true systems, MX for network ROMs, whose SX
        graphs and their Hessians grow too large).
    expand : bool
        Expand the whole NLP into one SX graph: fastest for small models such
        as the true systems, too large for neural-network ROMs. By default the
        NLP calls the one-period model F (and its derivatives) N times by ``map``.
    warm_start : {"primal-dual", "primal", "none"}
        What the next solve starts from: the shifted plan with IPOPT's
        multipliers, the plan only, or a cold guess. ``rti`` uses no multipliers
        (its Hessian needs none); with ``"none"`` every RTI solve is a cold one.
    max_iter : int
        IPOPT iterations per solve; for ``rti``, SQP steps of a cold start.
    tol : float
        IPOPT tolerance; for ``rti``, a cold start has converged when no
        variable moves by more than ``tol`` in a step.
    verbose : bool
        Show IPOPT's output (``rti`` prints nothing).
    """

    horizon: int = 30
    period: float = 0.1
    scheme: str = "rk4"
    substeps: int | None = None
    cost: str = "physical"
    Q: object = 1.0
    R: object = 0.01
    terminal: str = "lqr"
    u_min: object = -np.inf
    u_max: object = np.inf
    y_min: object = None
    y_max: object = None
    x_min: object = None
    x_max: object = None
    method: str = "ipopt"
    hessian: str = "exact"
    codegen: str = "none"
    model_sym: str | None = None
    expand: bool = False
    warm_start: str = "primal-dual"
    max_iter: int = 100
    tol: float = 1e-6
    verbose: bool = False

    def __post_init__(self):
        for name, allowed in (("cost", COST_SPACES), ("terminal", TERMINAL_COSTS),
                              ("method", METHODS), ("hessian", HESSIANS), ("codegen", CODEGEN),
                              ("warm_start", WARM_STARTS)):
            if getattr(self, name) not in allowed:
                raise UserError(f"MPC {name} = {getattr(self, name)!r}; expected one of {', '.join(allowed)}")
        if self.method == "rti" and self.hessian != "gauss-newton":
            raise UserError(f"MPC method 'rti' is a Gauss-Newton scheme: set hessian='gauss-newton' "
                            f"(got {self.hessian!r}), or method='ipopt' for this Hessian "
                            "(CLI: --hessian gauss-newton, or --method ipopt)")
        if self.model_sym not in (None, "SX", "MX"):
            raise UserError(f"MPC model_sym = {self.model_sym!r}; expected None, SX or MX")
        if not (isinstance(self.horizon, int) and self.horizon >= 1):
            raise UserError(f"MPC horizon must be a positive integer, got {self.horizon!r}")
        if not self.period > 0:
            raise UserError(f"MPC period must be > 0 s, got {self.period!r}")
        if not (self.substeps is None or isinstance(self.substeps, int) and self.substeps >= 1):
            raise UserError(f"MPC substeps must be a positive integer (RK4 steps per period) or None "
                            f"(automatic), got {self.substeps!r}")
        if not (isinstance(self.max_iter, int) and self.max_iter >= 1):
            raise UserError(f"MPC max_iter must be a positive integer, got {self.max_iter!r}")
        if not (np.isfinite(self.period) and 0 < self.tol < 1):
            raise UserError(f"MPC period must be finite and tol in (0, 1), got period = {self.period!r}, "
                            f"tol = {self.tol!r}")


@dataclasses.dataclass(frozen=True)
class MPCSolution:
    """One solve.

    Attributes
    ----------
    u : (n_u,) ndarray
        First input of the plan (meaningful only if ``success``).
    U : (N, n_u) ndarray
        Planned inputs.
    X : (N+1, 2m) ndarray
        Planned model states.
    status : str
        IPOPT's return status (or the exception's message); for ``rti``, see
        :meth:`MPC.solve`.
    success : bool
    solve_time_s : float
        Wall time of the solver call.
    iterations : int
        IPOPT iterations, or SQP steps (QPs solved) for ``rti``.
    cost : float
    """

    u: np.ndarray
    U: np.ndarray
    X: np.ndarray
    status: str
    success: bool
    solve_time_s: float
    iterations: int
    cost: float


def _vector(value, size: int, name: str) -> np.ndarray:
    """A number broadcast to (size,), or an array of that shape (no NaN; +-inf allowed); a UserError otherwise."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise UserError(f"MPC {name} = {value!r}; expected a number or ({size},) numbers") from None
    if arr.ndim == 0:
        arr = np.full(size, float(arr))
    if arr.shape != (size,):
        raise UserError(f"MPC {name} has shape {arr.shape}; expected a number or ({size},)")
    if np.any(np.isnan(arr)):
        raise UserError(f"MPC {name} contains NaN: {arr.tolist()}")
    return arr.copy()


class MPC:
    """A nonlinear MPC of ``model``, built once, re-solved with :meth:`solve`.

    Parameters
    ----------
    model : MechanicalSystem
        The prediction model (the truth, or a ROM in latent coordinates).
    settings : MPCSettings
    input_matrix : (n, n_u) array_like, optional
        Physical force = input_matrix @ u; identity if omitted.
    target_q : (n,) array_like
        Physical target positions; see :meth:`set_target`.
    target_qdot, target_u : array_like, optional
        Target velocities (n,), default zero, and the input (n_u,) that holds the
        target, default zero (right for an equilibrium).
    discrete : casadi.Function, optional
        A one-period model ``F(x (2m,), u_phys (n,)) -> x_next`` to predict with
        instead of ``discretize(model, ...)``, e.g. an external library or a
        ``casadi.Callback``; it must provide the derivatives the Hessian setting needs.

    Attributes
    ----------
    discrete : casadi.Function
        ``F(x, u_phys) -> x_next``, the model over one period.
    n_u : int
    """

    def __init__(self, model: MechanicalSystem, settings: MPCSettings, target_q, *,
                 input_matrix=None, target_qdot=None, target_u=None, discrete: ca.Function | None = None):
        self.model = model
        self.settings = settings
        self.B = actuation_matrix(model, input_matrix)
        self.n_u = self.B.shape[1]
        self._predict = model if settings.model_sym is None else model.with_sym(settings.model_sym)
        self._own_discrete = discrete is None
        self.substeps = settings.substeps or (self._stable_substeps(target_q, target_qdot, target_u)
                                              if self._own_discrete else 1)
        self.discrete = discrete if discrete is not None else discretize(
            self._predict, settings.period, settings.scheme, self.substeps)
        s, m, n, nu = settings, model.m, model.n, self.n_u
        self._cost_dim = 2 * n if s.cost == "physical" else 2 * m
        self._Q = _vector(s.Q, self._cost_dim, "Q")
        self._R = _vector(s.R, nu, "R")
        if np.any(self._Q < 0) or np.any(self._R <= 0) or not np.all(np.isfinite(np.r_[self._Q, self._R])):
            raise UserError("MPC weights: Q must be finite and >= 0, R finite and > 0")
        self._u_lo, self._u_hi = _vector(s.u_min, nu, "u_min"), _vector(s.u_max, nu, "u_max")
        if np.any(self._u_lo > self._u_hi):
            raise UserError(f"MPC input bounds: u_min {self._u_lo} exceeds u_max {self._u_hi}")
        self._solver, self._sizes = self._build()
        self._bound_args = self._bounds()
        self._guess: dict | None = None
        self.set_target(target_q, target_qdot, target_u)

    def _stable_substeps(self, q, qdot, u) -> int:
        """Automatic substeps: the fewest explicit steps per period under which no mode of the
        model linearized at the target (``target_q``, ...) grows by more than
        :data:`PREDICTION_GROWTH` over the horizon (:func:`stable_steps`)."""
        if self.settings.scheme not in EXPLICIT_SCHEMES:
            return 1
        _, _, u, x = self._target_state(q, qdot, u)
        A = state_space_matrices(self._predict)(x, self.B @ u, self.B)[0]
        return stable_steps(np.linalg.eigvals(A), self.settings.period, self.settings.scheme,
                            self.settings.horizon, PREDICTION_GROWTH)

    # ------------------------------------------------------------------ NLP
    def _build(self):
        s, model, N = self.settings, self.model, self.settings.horizon
        m, n, nu = model.m, model.n, self.n_u
        X = ca.MX.sym("X", 2 * m, N + 1)
        U = ca.MX.sym("U", nu, N)
        p_sizes = dict(x0=2 * m, y_ref=2 * n, x_ref=2 * m, u_ref=nu, P=(2 * m) ** 2)
        P_all = ca.MX.sym("p", sum(p_sizes.values()))
        p, i = {}, 0
        for name, size in p_sizes.items():
            p[name], i = P_all[i:i + size], i + size
        P_root = ca.reshape(p["P"], 2 * m, 2 * m)  # S with S^T S = P

        # only the weighted cost coordinates enter the residual (a decoded physical output
        # of a large structure is 2n long, of which a few coordinates are weighted)
        weighted = np.flatnonzero(self._Q > 0)
        if s.cost == "physical":
            E = self._predict.output.map(N + 1)(X)[weighted, :] - ca.repmat(p["y_ref"][weighted], 1, N + 1)
        else:
            E = X[weighted, :] - ca.repmat(p["x_ref"][weighted], 1, N + 1)
        dU = U - ca.repmat(p["u_ref"], 1, N)
        # the cost as a sum of squares |r|^2 (its Gauss-Newton Hessian is 2 J_r^T J_r)
        Qs, Rs = ca.DM(np.sqrt(self._Q[weighted])), ca.DM(np.sqrt(self._R))
        r = [ca.vec(ca.repmat(Qs, 1, N) * E[:, :N]), ca.vec(ca.repmat(Rs, 1, N) * dU)]
        if s.terminal == "stage":
            r.append(Qs * E[:, N])
        elif s.terminal == "lqr":
            r.append(ca.mtimes(P_root, X[:, N] - p["x_ref"]))  # |S e|^2 = e^T P e
        r = ca.vertcat(*r)
        J = ca.sumsqr(r)

        self._y_bounds = None
        if s.y_min is not None or s.y_max is not None:
            lo = _vector(-np.inf if s.y_min is None else s.y_min, 2 * n, "y_min")
            hi = _vector(np.inf if s.y_max is None else s.y_max, 2 * n, "y_max")
            self._y_bounds = (np.tile(lo, N), np.tile(hi, N))

        def constraints(x_next):
            """g: the initial state, the shooting gaps (x_next (2m, N) the period map's), the output bounds."""
            g = [X[:, 0] - p["x0"], ca.vec(x_next - X[:, 1:])]
            if self._y_bounds is not None:
                g.append(ca.vec(self._predict.output.map(N)(X[:, 1:])))
            return ca.vertcat(*g)

        w = ca.vertcat(ca.vec(X), ca.vec(U))
        if s.method == "rti":
            return self._rti_functions(w, P_all, r, self._linearized_constraints(X, U, P_all, constraints))
        g = constraints(self._shooting()(X[:, :-1], U))
        sizes = dict(nx=2 * m * (N + 1), ng=g.numel())
        nlp = {"x": w, "p": P_all, "f": J, "g": g}
        opts = {
            "expand": s.expand,
            "print_time": s.verbose,
            "ipopt": {
                "print_level": 5 if s.verbose else 0,
                "sb": "yes",
                "max_iter": s.max_iter,
                "tol": s.tol,
                "hessian_approximation": "limited-memory" if s.hessian == "limited-memory" else "exact",
            },
        }
        if s.hessian == "gauss-newton":
            opts["hess_lag"] = _gauss_newton_hessian(w, P_all, r, nlp["g"].numel())
        if s.warm_start == "primal-dual":
            opts["ipopt"].update(warm_start_init_point="yes", warm_start_bound_push=1e-6,
                                 warm_start_mult_bound_push=1e-6, mu_init=1e-4)
        if s.codegen == "c" and not self._library_model:
            # Unexpanded, the generated C calls the period map F (and its derivatives)
            # in loops: far less code to compile than the unrolled SX problem.
            opts["expand"] = False
            plain = ca.nlpsol("mpc", "ipopt", nlp, opts)
            functions = {"nlp": plain.oracle()}
            functions.update({f: plain.get_function(f) for f in NLP_FUNCTIONS if plain.has_function(f)})
            solver = ca.nlpsol("mpc", "ipopt", self._compile(functions), opts)
        else:
            solver = ca.nlpsol("mpc", "ipopt", nlp, opts)
        return solver, sizes

    @property
    def _batched(self) -> bool:
        """Whether the N nodes go through the model's batched ode and its linearization
        (``model.ode_batch``, ``model.ode_linearization_batch``: a network ROM's, not a compiled
        library's) in ``discretize``'s explicit scheme (no ``discrete`` given)."""
        batched = self._predict.ode_batch is not None and self._predict.ode_linearization_batch is not None
        return (self._own_discrete and self.settings.scheme in EXPLICIT_SCHEMES and batched
                and not self._library_model)

    @property
    def _rows(self) -> bool:
        """The batched networks' form (``llnn_sym.nets._layer``): for CasADi's virtual machine
        states as rows and the products by its BLAS plugin, for compiled C columns."""
        return self.settings.codegen != "c"

    def _shooting(self) -> ca.Function:
        """``shoot(X (2m, N), V (n_u, N)) -> X_next (2m, N)``: the period map F(x, B v) on the N nodes.

        Its derivatives are taken with respect to the controller's n_u inputs v, not the n
        physical forces (n = 1002 for a beam). :attr:`_batched`: every stage of the scheme is
        one call on all N nodes, the networks' layers matrix-matrix products; otherwise the
        one-period map, mapped over the nodes.
        """
        s, N = self.settings, self.settings.horizon
        X, V = ca.MX.sym("X", 2 * self.model.m, N), ca.MX.sym("V", self.n_u, N)
        B = ca.sparsify(ca.DM(self.B))
        if self._batched:
            ode = self._predict.ode_batch(N, self._rows)
            x_next = explicit_steps(ode, X, ca.mtimes(B, V), s.period, s.scheme, self.substeps)
        else:
            x1, v1 = ca.MX.sym("x", X.size1()), ca.MX.sym("v", V.size1())
            x_next = ca.Function("step", [x1, v1], [self.discrete(x1, ca.mtimes(B, v1))]).map(N)(X, V)
        return ca.Function("shooting", [X, V], [x_next], ["X", "V"], ["X_next"])

    def _linearization(self) -> ca.Function:
        """``lin(X (2m, N), V (n_u, N)) -> (X_next (2m, N), J (2m, (2m + n_u) N))``: the period map
        on the N nodes and its Jacobians, node k's [dF/dx, dF/dv] in columns (2m + n_u) k ...

        :attr:`_batched`: by the chain rule through the scheme's stages, each stage ONE call
        on all nodes that returns the ode and its Jacobians in the coordinate directions
        (the model's ``ode_linearization_batch``; a direction that does not reach the networks,
        such as the input's, costs nothing there); otherwise the one-period map's Jacobian, mapped.
        """
        s, N, nx, nu = self.settings, self.settings.horizon, 2 * self.model.m, self.n_u
        X, V = ca.MX.sym("X", nx, N), ca.MX.sym("V", nu, N)
        B = ca.sparsify(ca.DM(self.B))
        if self._batched:
            stage = self._predict.ode_linearization_batch(N, B, self._rows)
            start = _Sensitive(X, ca.repmat(ca.DM.eye(nx + nu)[:nx, :], 1, N), stage)
            end = explicit_steps(_Sensitive.rate, start, V, s.period, s.scheme, self.substeps)
            x_next, J = end.value, end.sensitivity
        else:
            x1, v1 = ca.MX.sym("x", nx), ca.MX.sym("v", nu)
            xn = self.discrete(x1, ca.mtimes(B, v1))
            step = ca.Function("linearized_step", [x1, v1], [xn, ca.jacobian(xn, ca.vertcat(x1, v1))])
            x_next, J = step.map(N)(X, V)
        return ca.Function("rti_shooting", [X, V], [x_next, J], ["X", "V"], ["X_next", "J"])

    def _linearized_constraints(self, X: ca.MX, U: ca.MX, p: ca.MX, constraints) -> tuple[ca.MX, ca.MX]:
        """(g, A = dg/dw) at w = [vec X; vec U] from ONE call of :meth:`_linearization`: A is the
        Jacobian of ``constraints`` with the period map replaced by its linearization there."""
        N, nx, nu = X.size2() - 1, X.size1(), U.size1()
        x_next, J = self._linearization()(X[:, :-1], U)
        Js, d = ca.MX.sym("J", J.sparsity()), nx + nu
        linear = ca.horzcat(*[ca.mtimes(Js[:, d * k:d * (k + 1)], ca.vertcat(X[:, k], U[:, k])) for k in range(N)])
        w = ca.vertcat(ca.vec(X), ca.vec(U))
        assemble = ca.Function("rti_constraint_jacobian", [w, p, Js], [ca.jacobian(constraints(linear), w)])
        return constraints(x_next), assemble(w, p, J)

    def _rti_functions(self, w: ca.MX, p: ca.MX, r: ca.MX, constraints: tuple[ca.MX, ca.MX]) -> tuple:
        """((qp_data, qp, residual), sizes) of the real-time iteration.

        ``qp_data(w, p) -> (H, grad, g, A)``: the Gauss-Newton QP at the iterate w,
        H = 2 J_r^T J_r, grad = 2 J_r^T r, the constraints g and their Jacobian A (``constraints``);
        ``qp``: the :data:`QP_SOLVER` on those sparsities, for the step dw;
        ``residual(w, p) -> r``, the cost is |r|^2.
        """
        H, grad = _gauss_newton(r, w)
        data = ca.Function("rti_qp_data", [w, p], [ca.densify(v) for v in (H, grad, *constraints)],
                           ["w", "p"], ["H", "grad", "g", "A"])
        if self.settings.expand:
            data = data.expand()
        if self.settings.codegen == "c" and not self._library_model:
            data = ca.external(data.name(), self._compile({data.name(): data}))
        # the condensed QP (:func:`_condensed`) in the N n_u inputs: dense, its Hessian positive
        # definite (R > 0), its constraints the states' bounds and the rows of g past the dynamics
        inputs, ng = self.settings.horizon * self.n_u, constraints[0].numel()
        qp = ca.conic("rti_qp", QP_SOLVER, {"h": ca.Sparsity.dense(inputs, inputs), "a": ca.Sparsity.dense(ng, inputs)},
                      {"error_on_fail": False})
        sizes = dict(nx=self.model.m * 2 * (self.settings.horizon + 1), ng=ng)
        return (_DenseCall(data), qp, ca.Function("residual", [w, p], [r])), sizes

    @property
    def _library_model(self) -> bool:
        """Whether the prediction model's functions are a compiled differentiable library."""
        return "library" in self._predict.params

    def _compile(self, functions: dict) -> str:
        """Compile ``functions`` to a shared library in a folder that lives with the MPC; its path."""
        self._build_dir = tempfile.TemporaryDirectory(prefix="llnn_mpc_")
        return _compile(functions, self._build_dir.name)

    @property
    def input_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(u_min, u_max), each (n_u,)."""
        return self._u_lo.copy(), self._u_hi.copy()

    # ------------------------------------------------------------------ target
    def set_target(self, q, qdot=None, u=None) -> None:
        """Track physical positions ``q`` (n,), velocities ``qdot`` (n,) and input ``u`` (n_u,).

        The model-state target is ``model.lift(q, qdot)``; with ``terminal="lqr"`` the
        terminal weight P solves the discrete Riccati equation of the model
        linearized there (``control.dare``).
        """
        q, qdot, u, x_ref = self._target_state(q, qdot, u)
        self._target = dict(y_ref=np.r_[q, qdot], x_ref=x_ref, u_ref=u)
        self.terminal_weight = self._riccati(x_ref, u) if self.settings.terminal == "lqr" else None

    def _target_state(self, q, qdot, u) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The checked target (q (n,), qdot (n,), u (n_u,); qdot and u default to zero) and its
        model state x = ``model.lift(q, qdot)`` (2m,)."""
        n = self.model.n
        q = _vector(q, n, "target q")
        qdot = np.zeros(n) if qdot is None else _vector(qdot, n, "target qdot")
        u = np.zeros(self.n_u) if u is None else _vector(u, self.n_u, "target u")
        return q, qdot, u, np.array(self.model.lift(q, qdot), float).ravel()

    def _riccati(self, x_ref: np.ndarray, u_ref: np.ndarray) -> np.ndarray:
        """P (2m, 2m): the LQR cost-to-go of the discrete model linearized at the target."""
        x, v = ca.MX.sym("x", x_ref.size), ca.MX.sym("u", self.n_u)
        xn = self.discrete(x, ca.mtimes(ca.DM(self.B), v))
        jac = ca.Function("linearized_step", [x, v], [ca.jacobian(xn, x), ca.jacobian(xn, v)])
        A, Bd = (np.array(M, float) for M in jac(x_ref, u_ref))
        if self.settings.cost == "physical":
            C = np.array(ca.Function("C", [x], [ca.jacobian(self._predict.output(x), x)])(x_ref), float)
            Qx = C.T @ np.diag(self._Q) @ C
            Qx = 0.5 * (Qx + Qx.T)  # symmetric to the last bit, as control.dare checks
        else:
            Qx = np.diag(self._Q)
        try:
            P, _, _ = control.dare(A, Bd, Qx, np.diag(self._R))
        except (ValueError, np.linalg.LinAlgError, control.ControlArgument) as exc:
            raise UserError(f"LQR terminal cost: no stabilizing Riccati solution at the target ({exc}); "
                            "use terminal='stage'") from exc
        return np.asarray(P, float)

    # ------------------------------------------------------------------ solve
    def _parameters(self, x0: np.ndarray) -> np.ndarray:
        t = self._target
        S = np.zeros((x0.size, x0.size))
        if self.terminal_weight is not None:  # a square root S^T S = P of the PSD Riccati solution
            w, V = np.linalg.eigh(0.5 * (self.terminal_weight + self.terminal_weight.T))
            S = np.sqrt(np.clip(w, 0, None))[:, None] * V.T
        return np.concatenate([x0, t["y_ref"], t["x_ref"], t["u_ref"], S.ravel(order="F")])

    def _cold_guess(self, x0: np.ndarray) -> dict:
        N = self.settings.horizon
        u = np.clip(self._target["u_ref"], self._u_lo, self._u_hi)
        return {"x0": np.concatenate([np.tile(x0, N + 1), np.tile(u, N)])}

    def _bounds(self):
        s, N, m = self.settings, self.settings.horizon, self.model.m
        x_lo = _vector(-np.inf if s.x_min is None else s.x_min, 2 * m, "x_min")
        x_hi = _vector(np.inf if s.x_max is None else s.x_max, 2 * m, "x_max")
        lbx = np.concatenate([np.tile(x_lo, N + 1), np.tile(self._u_lo, N)])
        ubx = np.concatenate([np.tile(x_hi, N + 1), np.tile(self._u_hi, N)])
        n_eq = self._sizes["ng"] - (0 if self._y_bounds is None else self._y_bounds[0].size)
        lbg, ubg = np.zeros(n_eq), np.zeros(n_eq)
        if self._y_bounds is not None:
            lbg, ubg = np.r_[lbg, self._y_bounds[0]], np.r_[ubg, self._y_bounds[1]]
        for name, lo, hi in (("x_min / x_max", x_lo, x_hi), ("y_min / y_max", lbg, ubg)):
            if np.any(lo > hi):
                raise UserError(f"MPC bounds {name}: a lower bound exceeds its upper bound")
        return dict(lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)

    def reset(self) -> None:
        """Forget the warm start: the next solve starts cold."""
        self._guess = None

    def solve(self, x0) -> MPCSolution:
        """Solve from the model state ``x0`` (2m,); never raises for a failed solve.

        A solver exception or a non-success IPOPT status gives ``success=False``
        (and clears the warm start). A success warm-starts the next call with this
        plan shifted by one period.

        With ``method="rti"`` a warm solve is one SQP step (status ``"rti step"``);
        a cold one iterates until converged (``"converged"``) and fails after
        ``max_iter`` steps (``"not converged in max_iter = K steps"``); a QP that
        fails gives ``"QP failed: <solver status>"``, and a step that violates the
        QP's bounds or linearized constraints (an infeasible QP) gives
        ``"QP failed: infeasible (violation V)"``.
        """
        x0 = _vector(x0, 2 * self.model.m, "x0")
        guess = self._guess if self._guess is not None else self._cold_guess(x0)
        args = dict(p=self._parameters(x0), **self._bound_args, **guess)
        if self.settings.method == "rti":
            return self._solve_rti(args, warm=self._guess is not None)
        N, nx, nu = self.settings.horizon, self._sizes["nx"], self.n_u
        start = time.perf_counter()
        try:
            out = self._solver(**args)
            status = self._solver.stats()["return_status"]
        except RuntimeError as exc:
            out, status = None, f"solver error: {str(exc).strip().splitlines()[-1]}"
        elapsed = time.perf_counter() - start
        stats = self._solver.stats()
        success = status in SUCCESS_STATUSES and out is not None
        if out is None:
            w, cost = args["x0"], np.nan
        else:
            w, cost = np.array(out["x"], float).ravel(), float(out["f"])
        X = w[:nx].reshape(N + 1, -1)
        U = w[nx:].reshape(N, nu)
        self._guess = self._shifted(out, X, U) if success else None
        return MPCSolution(u=U[0].copy(), U=U, X=X, status=status, success=success,
                           solve_time_s=elapsed, iterations=int(stats.get("iter_count", 0)), cost=cost)

    def _solve_rti(self, args: dict, warm: bool) -> MPCSolution:
        """One Gauss-Newton SQP step from the warm start, or steps to convergence from a cold one."""
        data, qp, residual = self._solver
        s, N, nx, nu = self.settings, self.settings.horizon, self._sizes["nx"], self.n_u
        w, p = np.array(args["x0"], float), args["p"]
        start = time.perf_counter()
        steps, status = 0, "rti step" if warm else f"not converged in max_iter = {s.max_iter} steps"
        for steps in range(1, 2 if warm else s.max_iter + 1):
            try:
                H, grad, g, A = data(w, p)
                if not all(np.all(np.isfinite(v)) for v in (H, grad, g, A)):
                    status = "QP failed: non-finite model values"
                    break
                condensed, M, c = _condensed(H, grad, g, A, w, args, nx)
                sol = qp(**condensed)
            except RuntimeError as exc:
                status = f"solver error: {str(exc).strip().splitlines()[-1]}"
                break
            stats = qp.stats()
            if not stats["success"]:
                code = str(stats["return_status"])
                status = f"QP failed: {QP_FAILURES.get(code, code)}"
                break
            dw = M @ np.array(sol["x"], float).ravel() + c
            if not np.all(np.isfinite(dw)):
                status = "QP failed: non-finite step"
                break
            violation = _primal_violation(w + dw, g + A @ dw, args)
            if violation > QP_PRIMAL_TOL:
                status = f"QP failed: infeasible (violation {violation:.3g})"
                break
            w = w + dw
            if not warm and np.max(np.abs(dw)) <= s.tol:
                status = "converged"
                break
        elapsed = time.perf_counter() - start
        success = status in ("rti step", "converged")
        X, U = w[:nx].reshape(N + 1, -1), w[nx:].reshape(N, nu)
        cost = float(np.sum(np.array(residual(w, p), float) ** 2)) if success else np.nan
        self._guess = self._shifted(None, X, U) if success else None
        return MPCSolution(u=U[0].copy(), U=U, X=X, status=status, success=success,
                           solve_time_s=elapsed, iterations=steps, cost=cost)

    def _shifted(self, out, X: np.ndarray, U: np.ndarray) -> dict:
        """Next period's initial guess: the plan moved one period on, the last step repeated."""
        if self.settings.warm_start == "none":
            return None
        x_last = np.array(self.discrete(X[-1], self.B @ U[-1]), float).ravel()
        Xs, Us = np.vstack([X[1:], x_last]), np.vstack([U[1:], U[-1:]])
        guess = {"x0": np.concatenate([Xs.ravel(), Us.ravel()])}
        if self.settings.warm_start == "primal-dual" and out is not None:
            guess["lam_x0"] = np.array(out["lam_x"], float).ravel()
            guess["lam_g0"] = np.array(out["lam_g"], float).ravel()
        return guess


class _Sensitive:
    """States of the N nodes with their sensitivities to each node's own (x, v), under the
    arithmetic :func:`llnn_sym.integrate.explicit_steps` does (sums, products with numbers).

    ``value`` (2m, N); ``sensitivity`` (2m, d N), d = 2m + n_u, node k's d(state)/d(x_k, v_k)
    in columns d k ..; ``stage`` the model's ``ode_linearization_batch``.
    """

    def __init__(self, value: ca.MX, sensitivity: ca.MX, stage: ca.Function):
        self.value, self.sensitivity, self.stage = value, sensitivity, stage

    def __add__(self, other: "_Sensitive") -> "_Sensitive":
        return _Sensitive(self.value + other.value, self.sensitivity + other.sensitivity, self.stage)

    def __rmul__(self, c: float) -> "_Sensitive":
        return _Sensitive(c * self.value, c * self.sensitivity, self.stage)

    def rate(self, V: ca.MX) -> "_Sensitive":
        """xdot = ode(x, B v) with d(xdot) = f_x d(x) + f_v d(v), per node."""
        f, fx, fv = self.stage(self.value, V)
        nx, nu, N = f.size1(), V.size1(), f.size2()
        d, S = nx + nu, self.sensitivity
        zero = ca.DM(nx, nx)
        blocks = [ca.mtimes(fx[:, nx * k:nx * (k + 1)], S[:, d * k:d * (k + 1)]) + ca.horzcat(zero, fv[:, nu * k:nu * (k + 1)])
                  for k in range(N)]
        return _Sensitive(f, ca.horzcat(*blocks), self.stage)


class _DenseCall:
    """Calls a Function of dense inputs and outputs on numpy arrays, through a
    :class:`~llnn_sym.buffered.BufferedFunction` (no casadi.DM in between).

    ``call(*args)`` copies the arguments (rows, cols) or (rows,) in and returns the outputs as
    ndarrays, a matrix (rows, cols) or a vector (rows,) where the output is one column; they
    are overwritten by the next call.
    """

    def __init__(self, f: ca.Function):
        self._buffered = BufferedFunction(f)
        self._args = [a.reshape(-1) for a in self._buffered.inputs]  # views, column-major
        self._res = self._buffered.outputs  # (cols, rows)

    def __call__(self, *args) -> list[np.ndarray]:
        for a, value in zip(self._args, args):
            a[:] = np.ravel(value, order="F")
        self._buffered.evaluate()
        return [r[0] if r.shape[0] == 1 else r.T for r in self._res]


def _condensed(H: np.ndarray, grad: np.ndarray, g: np.ndarray, A: np.ndarray, w: np.ndarray, bounds: dict,
               nx: int) -> tuple[dict, np.ndarray, np.ndarray]:
    """The QP of a step dw (min 1/2 dw^T H dw + grad^T dw, bounds on w + dw and g + A dw) in its
    inputs dU alone: dw = M dU + c, the states eliminated by the linearized dynamics.

    The first ``nx`` constraints (initial state and shooting gaps) are equalities in the
    first ``nx`` variables (the states) with a lower-triangular Jacobian block T: forward
    substitution gives the states dX = -T^-1 (g_eq + A_u dU) exactly, and the dense QP in the
    N n_u inputs keeps the states' bounds and the remaining constraints as general rows.

    Parameters
    ----------
    H : (nw, nw) ndarray
    grad, w : (nw,) ndarray
        Gradient of the cost and the iterate (states, then inputs).
    g : (ng,) ndarray
        The constraints at the iterate.
    A : (ng, nw) ndarray
        Their Jacobian.
    bounds : dict
        ``lbx, ubx`` (nw,) and ``lbg, ubg`` (ng,), possibly infinite.
    nx : int

    Returns
    -------
    (dict, M (nw, nU), c (nw,))
        The condensed QP's ``h, g, a, lbx, ubx, lba, uba`` and the map back to dw.
    """
    inputs = A.shape[1] - nx
    Gh = scipy.linalg.solve_triangular(A[:nx, :nx], -np.column_stack([A[:nx, nx:], g[:nx]]), lower=True)
    M, c = np.vstack([Gh[:, :inputs], np.eye(inputs)]), np.r_[Gh[:, inputs], np.zeros(inputs)]
    HM = H @ M
    rows = np.vstack([M[:nx], A[nx:] @ M])  # the states, then the constraints past the dynamics
    at = np.r_[w[:nx] + c[:nx], g[nx:] + A[nx:] @ c]
    return dict(h=0.5 * (M.T @ HM + HM.T @ M), g=M.T @ (H @ c + grad), a=rows,
                lbx=bounds["lbx"][nx:] - w[nx:], ubx=bounds["ubx"][nx:] - w[nx:],
                lba=np.r_[bounds["lbx"][:nx], bounds["lbg"][nx:]] - at,
                uba=np.r_[bounds["ubx"][:nx], bounds["ubg"][nx:]] - at), M, c


def _primal_violation(w: np.ndarray, g_lin: np.ndarray, bounds: dict) -> float:
    """Largest violation of lbx <= w <= ubx and lbg <= g_lin <= ubg, relative to max(1, |bound|).

    Parameters
    ----------
    w : (nw,) ndarray
        The new iterate (variables).
    g_lin : (ng,) ndarray
        The constraints linearized at the old iterate, evaluated at the new one.
    bounds : dict
        ``lbx, ubx`` (nw,) and ``lbg, ubg`` (ng,), possibly infinite.
    """
    worst = 0.0
    for value, lo, hi in ((w, bounds["lbx"], bounds["ubx"]), (g_lin, bounds["lbg"], bounds["ubg"])):
        for excess, bound in ((lo - value, lo), (value - hi, hi)):
            finite = np.isfinite(bound)
            scaled = excess[finite] / np.maximum(1.0, np.abs(bound[finite]))
            worst = max(worst, float(scaled.max(initial=0.0)))
    return worst


def _gauss_newton_hessian(w: ca.MX, p: ca.MX, r: ca.MX, ng: int) -> ca.Function:
    """IPOPT's ``hess_lag`` for f = |r(w)|^2: lam_f 2 J_r^T J_r (upper triangle).

    The constraints' curvature (lam_g^T d2g) is dropped, so no second derivative
    of the model is ever evaluated; exact for a linear model, close to exact near
    a tracking optimum with small residuals.
    """
    lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", ng)
    H, _ = _gauss_newton(r, w)
    return ca.Function("nlp_hess_l", [w, p, lam_f, lam_g], [ca.triu(lam_f * H)],
                       ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"])


def _gauss_newton(r: ca.MX, w: ca.MX) -> tuple[ca.MX, ca.MX]:
    """(2 J_r^T J_r, 2 J_r^T r): the Gauss-Newton Hessian and the gradient of |r(w)|^2."""
    Jr = ca.jacobian(r, w)
    return 2 * ca.mtimes(Jr.T, Jr), 2 * ca.mtimes(Jr.T, r)


def _compile(functions: dict, build_dir: str) -> str:
    """Generate C for ``functions`` (name -> casadi.Function), compile it; the library's path.

    Uses the project's C build (``export.codegen.generate_c``: compiler lookup,
    flags, ``$CFLAGS`` override, and its vectorized dense product kernel, which the
    networks' matrix products of a ROM spend their time in).
    """
    from export.codegen import generate_c  # casadi-only; the export package's C toolchain

    try:
        build = generate_c(functions, Path(build_dir), name="mpc_nlp")
    except RuntimeError as exc:
        raise UserError(f"codegen='c': {exc}") from None
    if build.library is None:
        raise UserError(f"codegen='c': {build.message}")
    return str(build.library)
