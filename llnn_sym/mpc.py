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

IPOPT solves it with exact Hessians (or Gauss-Newton, ``hessian="gauss-newton"``, or
L-BFGS, ``hessian="limited-memory"``),
warm-started from the previous solution shifted by one period (primal and dual).
``codegen="c"`` generates C for all NLP functions, compiles it with gcc and loads
the shared library, so the same problem runs from compiled code.
"""
from __future__ import annotations

import dataclasses
import tempfile
import time
from pathlib import Path

import casadi as ca
import control
import numpy as np

from .errors import UserError
from .integrate import discretize
from .mechanics import MechanicalSystem

#: IPOPT return statuses that count as a usable solution
SUCCESS_STATUSES = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
COST_SPACES = ("physical", "latent")
TERMINAL_COSTS = ("lqr", "stage", "none")
HESSIANS = ("exact", "gauss-newton", "limited-memory")
CODEGEN = ("none", "c")
WARM_STARTS = ("primal-dual", "primal", "none")
#: the functions IPOPT calls (besides the oracle ``nlp``), generated as C by ``codegen="c"``
NLP_FUNCTIONS = ("nlp_f", "nlp_g", "nlp_grad", "nlp_grad_f", "nlp_jac_g", "nlp_hess_l")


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
        ``discretize(model, period, scheme, substeps)``.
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
    hessian : {"exact", "gauss-newton", "limited-memory"}
        Exact Hessian of the Lagrangian; its Gauss-Newton part 2 J_r^T J_r of the
        least-squares cost (no second derivatives of the model: much cheaper per
        iteration for a network ROM); or IPOPT's L-BFGS.
    codegen : {"none", "c"}
        ``"c"``: solve from gcc-compiled generated C of the NLP functions.
    model_sym : {None, "SX", "MX"}
        Symbol type the model is rebuilt in for the prediction; None keeps the
        model's own (SX for the true systems, MX for network ROMs, whose SX
        graphs and their Hessians grow too large).
    expand : bool
        Expand the whole NLP into one SX graph: fastest for small models such
        as the true systems, too large for neural-network ROMs. By default the
        NLP calls the one-period model F (and its derivatives) N times by ``map``.
    warm_start : {"primal-dual", "primal", "none"}
    max_iter : int
    tol : float
        IPOPT tolerance.
    verbose : bool
        Show IPOPT's output.
    """

    horizon: int = 30
    period: float = 0.1
    scheme: str = "rk4"
    substeps: int = 1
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
                              ("hessian", HESSIANS), ("codegen", CODEGEN),
                              ("warm_start", WARM_STARTS)):
            if getattr(self, name) not in allowed:
                raise UserError(f"MPC {name} = {getattr(self, name)!r}; expected one of {', '.join(allowed)}")
        if self.model_sym not in (None, "SX", "MX"):
            raise UserError(f"MPC model_sym = {self.model_sym!r}; expected None, SX or MX")
        if not (isinstance(self.horizon, int) and self.horizon >= 1):
            raise UserError(f"MPC horizon must be a positive integer, got {self.horizon!r}")
        if not self.period > 0:
            raise UserError(f"MPC period must be > 0 s, got {self.period!r}")
        if not (isinstance(self.max_iter, int) and self.max_iter >= 1):
            raise UserError(f"MPC max_iter must be a positive integer, got {self.max_iter!r}")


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
        IPOPT's return status (or the exception's message).
    success : bool
    solve_time_s : float
        Wall time of the solver call.
    iterations : int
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
    """A number broadcast to (size,), or an array of that shape; a UserError otherwise."""
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        return np.full(size, float(arr))
    if arr.shape != (size,):
        raise UserError(f"MPC {name} has shape {arr.shape}; expected a number or ({size},)")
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
        self.discrete = discrete if discrete is not None else discretize(
            self._predict, settings.period, settings.scheme, settings.substeps)
        s, m, n, nu = settings, model.m, model.n, self.n_u
        self._cost_dim = 2 * n if s.cost == "physical" else 2 * m
        self._Q = _vector(s.Q, self._cost_dim, "Q")
        self._R = _vector(s.R, nu, "R")
        if np.any(self._Q < 0) or np.any(self._R <= 0):
            raise UserError("MPC weights: Q must be >= 0 and R > 0")
        self._u_lo, self._u_hi = _vector(s.u_min, nu, "u_min"), _vector(s.u_max, nu, "u_max")
        if np.any(self._u_lo > self._u_hi):
            raise UserError(f"MPC input bounds: u_min {self._u_lo} exceeds u_max {self._u_hi}")
        self._solver, self._sizes = self._build()
        self._guess: dict | None = None
        self.set_target(target_q, target_qdot, target_u)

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

        F = self.discrete.map(N)
        x_next = F(X[:, :-1], ca.mtimes(ca.DM(self.B), U))
        if s.cost == "physical":
            E = self._predict.output.map(N + 1)(X) - ca.repmat(p["y_ref"], 1, N + 1)
        else:
            E = X - ca.repmat(p["x_ref"], 1, N + 1)
        dU = U - ca.repmat(p["u_ref"], 1, N)
        # the cost as a sum of squares |r|^2 (its Gauss-Newton Hessian is 2 J_r^T J_r)
        Qs, Rs = ca.DM(np.sqrt(self._Q)), ca.DM(np.sqrt(self._R))
        r = [ca.vec(ca.repmat(Qs, 1, N) * E[:, :N]), ca.vec(ca.repmat(Rs, 1, N) * dU)]
        if s.terminal == "stage":
            r.append(Qs * E[:, N])
        elif s.terminal == "lqr":
            r.append(ca.mtimes(P_root, X[:, N] - p["x_ref"]))  # |S e|^2 = e^T P e
        r = ca.vertcat(*r)
        J = ca.sumsqr(r)

        g = [X[:, 0] - p["x0"], ca.vec(x_next - X[:, 1:])]
        self._y_bounds = None
        if s.y_min is not None or s.y_max is not None:
            lo = _vector(-np.inf if s.y_min is None else s.y_min, 2 * n, "y_min")
            hi = _vector(np.inf if s.y_max is None else s.y_max, 2 * n, "y_max")
            g.append(ca.vec(self._predict.output.map(N)(X[:, 1:])))
            self._y_bounds = (np.tile(lo, N), np.tile(hi, N))
        w = ca.vertcat(ca.vec(X), ca.vec(U))
        nlp = {"x": w, "p": P_all, "f": J, "g": ca.vertcat(*g)}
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
        if s.codegen == "c":
            # Unexpanded, the generated C calls the period map F (and its derivatives)
            # in loops: far less code to compile than the unrolled SX problem.
            opts["expand"] = False
            self._build_dir = tempfile.TemporaryDirectory(prefix="llnn_mpc_")  # lives with the MPC
            solver = ca.nlpsol("mpc", "ipopt", _compile(ca.nlpsol("mpc", "ipopt", nlp, opts), self._build_dir.name), opts)
        else:
            solver = ca.nlpsol("mpc", "ipopt", nlp, opts)
        sizes = dict(nx=2 * m * (N + 1), ng=nlp["g"].numel())
        return solver, sizes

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
        n = self.model.n
        q = _vector(q, n, "target q")
        qdot = np.zeros(n) if qdot is None else _vector(qdot, n, "target qdot")
        u = np.zeros(self.n_u) if u is None else _vector(u, self.n_u, "target u")
        x_ref = np.array(self.model.lift(q, qdot), float).ravel()
        self._target = dict(y_ref=np.r_[q, qdot], x_ref=x_ref, u_ref=u)
        self.terminal_weight = self._riccati(x_ref, u) if self.settings.terminal == "lqr" else None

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
        return dict(lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)

    def reset(self) -> None:
        """Forget the warm start: the next solve starts cold."""
        self._guess = None

    def solve(self, x0) -> MPCSolution:
        """Solve from the model state ``x0`` (2m,); never raises for a failed solve.

        A solver exception or a non-success IPOPT status gives ``success=False``
        (and clears the warm start). A success warm-starts the next call with this
        plan shifted by one period.
        """
        x0 = _vector(x0, 2 * self.model.m, "x0")
        N, nx, nu = self.settings.horizon, self._sizes["nx"], self.n_u
        guess = self._guess if self._guess is not None else self._cold_guess(x0)
        args = dict(p=self._parameters(x0), **self._bounds(), **guess)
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

    def _shifted(self, out, X: np.ndarray, U: np.ndarray) -> dict:
        """Next period's initial guess: the plan moved one period on, the last step repeated."""
        if self.settings.warm_start == "none":
            return None
        x_last = np.array(self.discrete(X[-1], self.B @ U[-1]), float).ravel()
        Xs, Us = np.vstack([X[1:], x_last]), np.vstack([U[1:], U[-1:]])
        guess = {"x0": np.concatenate([Xs.ravel(), Us.ravel()])}
        if self.settings.warm_start == "primal-dual":
            guess["lam_x0"] = np.array(out["lam_x"], float).ravel()
            guess["lam_g0"] = np.array(out["lam_g"], float).ravel()
        return guess


def _gauss_newton_hessian(w: ca.MX, p: ca.MX, r: ca.MX, ng: int) -> ca.Function:
    """IPOPT's ``hess_lag`` for f = |r(w)|^2: lam_f 2 J_r^T J_r (upper triangle).

    The constraints' curvature (lam_g^T d2g) is dropped, so no second derivative
    of the model is ever evaluated; exact for a linear model, close to exact near
    a tracking optimum with small residuals.
    """
    lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", ng)
    Jr = ca.jacobian(r, w)
    H = 2 * lam_f * ca.mtimes(Jr.T, Jr)
    return ca.Function("nlp_hess_l", [w, p, lam_f, lam_g], [ca.triu(H)],
                       ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"])


def _compile(solver: ca.Function, build_dir: str) -> str:
    """Generate C for the NLP functions of ``solver`` and compile it; the library's path.

    Uses the project's C build (``export.codegen.generate_c``: compiler lookup,
    flags, ``$CFLAGS`` override, and its vectorized dense product kernel, which the
    networks' matrix products of a ROM spend their time in).
    """
    from export.codegen import generate_c  # casadi-only; the export package's C toolchain

    functions = {"nlp": solver.oracle()}
    functions.update({name: solver.get_function(name) for name in NLP_FUNCTIONS if solver.has_function(name)})
    try:
        build = generate_c(functions, Path(build_dir), name="mpc_nlp")
    except RuntimeError as exc:
        raise UserError(f"codegen='c': {exc}") from None
    if build.library is None:
        raise UserError(f"codegen='c': {build.message}")
    return str(build.library)
