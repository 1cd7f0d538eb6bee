"""Equilibria of a mechanical system under a constant physical force, and their stability.

An equilibrium of ``ode(x, u)`` has qdot = 0 and the static balance

    f(q, 0, 0) = B(q) u          (f = ``force_function``, B = ``input_map_function``)

which is grad V(q) = B(q) u whenever T has no static gradient (every quadratic
T). ``equilibria`` solves it by multi-start damped Newton over a box of
generalized coordinates (each step from the exact CasADi Jacobian; a Python
loop, because it can drop a start the moment it leaves the box and is ~40x
faster than ``casadi.rootfinder("newton")`` on a network ROM), deduplicates the roots and classifies each
from its static stiffness K_s = d(f - B u)/dq (= d2V/dq2 at zero force) and
the eigenvalues of the damped linearization (``llnn_sym.linearize``).
"""
from __future__ import annotations

import dataclasses
import itertools

import casadi as ca
import numpy as np
from scipy.stats import qmc

from .errors import UserError
from .limits import finite
from .linearize import state_space_matrices
from .mechanics import MechanicalSystem

#: default search boxes of the true systems, in their coordinates (lower, upper)
TRUTH_REGIONS = {"two-dof": (-2.0, 1.0)}
#: search box half-width of Duffing chains (convex V: the origin is the only equilibrium)
CHAIN_HALF_WIDTH = 2.0
#: latent box of a ROM whose training normalization is unknown
UNKNOWN_LATENT_HALF_WIDTH = 3.0


@dataclasses.dataclass(frozen=True)
class Equilibrium:
    """One equilibrium, in generalized and physical coordinates.

    Attributes
    ----------
    z : (m,) ndarray
        Generalized (latent, for a ROM) coordinates.
    q : (n,) ndarray
        Physical coordinates, decoded from z.
    u : (n,) ndarray
        The constant physical force it balances.
    V : float
        Potential energy V(z).
    stability : {"stable", "saddle", "unstable"}
    stiffness_eigenvalues : (m,) ndarray
        Eigenvalues of the static stiffness K_s, ascending.
    eigenvalues : (2m,) complex ndarray
        Eigenvalues of the linearized damped dynamics, by real part.
    residual : float
        Max-norm of the static balance at z.
    """

    z: np.ndarray
    q: np.ndarray
    u: np.ndarray
    V: float
    stability: str
    stiffness_eigenvalues: np.ndarray
    eigenvalues: np.ndarray
    residual: float

    @property
    def x(self) -> np.ndarray:
        """(2m,) the generalized state [z; 0]."""
        return np.r_[self.z, np.zeros_like(self.z)]

    def to_dict(self) -> dict:
        """JSON-ready ``{"q", "z", "stability", "V"}``."""
        return {"q": self.q.tolist(), "z": self.z.tolist(), "stability": self.stability,
                "V": float(self.V)}


def default_region(system: MechanicalSystem) -> tuple[np.ndarray, np.ndarray]:
    """The search box (lower (m,), upper (m,)) in generalized coordinates.

    A true system: ``TRUTH_REGIONS`` or, for Duffing chains, +-2 per DOF. A ROM
    whose ``params`` hold its training normalization ``q_shift``, ``q_scale``
    (n,): the bounding box of the encoded physical box q_shift +- 2 q_scale,
    widened by 10% on each side. Any other ROM: [-3, 3] per latent coordinate.
    """
    m = system.m
    if system.encoder is None:
        lo, hi = TRUTH_REGIONS.get(system.name, (-CHAIN_HALF_WIDTH, CHAIN_HALF_WIDTH))
        return np.full(m, lo), np.full(m, hi)
    if "q_shift" in system.params and "q_scale" in system.params:
        shift = np.asarray(system.params["q_shift"], float)
        scale = np.abs(np.asarray(system.params["q_scale"], float))
        unit = qmc.Halton(system.n, seed=0).random(256) * 2 - 1
        if system.n <= 8:
            unit = np.vstack([unit, list(itertools.product((-1.0, 1.0), repeat=system.n))])
        else:
            unit = np.vstack([unit, _coherent_directions(system, shift, scale)])
        z = np.array(system.encode_function.map(unit.shape[0])((shift + 2 * scale * unit).T), float)
        lo, hi = z.min(axis=1), z.max(axis=1)
        pad = 0.1 * (hi - lo)
        return lo - pad, hi + pad
    return np.full(m, -UNKNOWN_LATENT_HALF_WIDTH), np.full(m, UNKNOWN_LATENT_HALF_WIDTH)


def _coherent_directions(system: MechanicalSystem, shift: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """(2m, n) unit-rms physical directions +-d_i/rms(d_i), d_i = the decoder's i-th column (over
    q_scale) at encode(q_shift): a large model's (n > 8) responses lie along them, where a random
    point of the box q_shift +- 2 q_scale encodes to latent coordinates sqrt(n) times smaller (a
    small model's box has its corners instead)."""
    z0 = np.array(system.encode_function(shift), float).ravel()
    J = np.array(system.input_map_function(z0), float).T / scale[:, None]  # J_dec (n, m) over q_scale
    d = J / np.sqrt(np.mean(J**2, axis=0))
    return np.vstack([d.T, -d.T])


def _region(system, region) -> tuple[np.ndarray, np.ndarray]:
    if region is None:
        return default_region(system)
    lo, hi = (np.broadcast_to(finite(b, "region"), (system.m,)).copy() for b in region)
    if not np.all(hi > lo):
        raise UserError(f"region: expected lower < upper in each of the {system.m} coordinates")
    return lo, hi


def _starts(starts, lo, hi, m) -> np.ndarray:
    if np.ndim(starts) == 0:
        count = int(starts)
        if count < 1:
            raise UserError(f"starts: need at least one start, got {count}")
        unit = qmc.Halton(m, seed=0).random(count)
        return np.vstack([(lo + hi) / 2, lo + (hi - lo) * unit])
    pts = np.atleast_2d(finite(starts, "starts"))
    if pts.shape[1] != m:
        raise UserError(f"starts: expected points of {m} coordinates, got shape {pts.shape}")
    return pts


def _balance_functions(system: MechanicalSystem) -> tuple[ca.Function, ca.Function]:
    """``balance(z, u) -> (r, K_s)`` and ``residual(z, u) -> r``: static residual
    f(z, 0, 0) - B(z) u and its Jacobian, the static stiffness."""
    S = system.S
    z, u = S.sym("z", system.m), S.sym("u", system.n)
    zero = ca.DM.zeros(system.m)
    r = system.force_function(z, zero, zero) - ca.mtimes(system.input_map_function(z), u)
    return (ca.Function("balance", [z, u], [r, ca.jacobian(r, z)], ["z", "u"], ["r", "K_s"]),
            ca.Function("residual", [z, u], [r], ["z", "u"], ["r"]))


def _check_finite_balance(residual: ca.Function, points: np.ndarray, u: np.ndarray, name: str) -> None:
    """A UserError unless the static residual and its squared norm are finite at some start.

    Otherwise no Newton step could be taken and "0 equilibria" would be a silent wrong
    answer: the model computes NaN/inf (e.g. NaN weights), or the force is so large
    that |f - B u|^2 overflows.
    """
    r = np.array(residual.map(points.shape[0])(points.T, u), float)
    with np.errstate(over="ignore", invalid="ignore"):
        ok = np.isfinite(np.sum(r * r, axis=0))
    if not ok.any():
        raise UserError(f"{name}: the static balance f(z) - B(z) u is not finite at any of the "
                        f"{points.shape[0]} start points: the model computes NaN/inf, or the force "
                        f"(max |u| = {np.max(np.abs(u)):.3g}) is too large")


def _classify(stiffness_eigs, eigs) -> str:
    """stable: asymptotically stable linearization; otherwise by the count of negative stiffnesses.

    A saddle has both negative and nonnegative stiffness directions; anything
    else that is not asymptotically stable (a maximum of V, or a minimum without
    effective damping) is reported as unstable. Stiffnesses count as negative below
    -1e-9 of the largest; a pole counts as stable with a real part below -1e-9 of its own
    modulus (a stiff FE model's fastest poles are 1e9 times its slowest).
    """
    negative = int(np.sum(stiffness_eigs < -1e-9 * max(1.0, float(np.max(np.abs(stiffness_eigs))))))
    if negative == 0 and np.all(eigs.real < -1e-9 * np.maximum(1.0, np.abs(eigs))):
        return "stable"
    if 0 < negative < stiffness_eigs.size:
        return "saddle"
    return "unstable"


def _newton(balance: ca.Function, residual: ca.Function, z, u, lo, hi, tol, max_iter):
    """Damped Newton from ``z`` (backtracking on |r|); None once it leaves the widened box.

    Each iteration evaluates the residual and its exact Jacobian in one CasADi call.
    """
    width = hi - lo
    for _ in range(max_iter):
        r, K = (np.array(v, float) for v in balance(z, u))
        r = r.ravel()
        if not np.all(np.isfinite(r)) or not np.all(np.isfinite(K)):
            return None
        norm = np.linalg.norm(r)
        if np.max(np.abs(r)) <= tol:
            return z
        try:
            step = np.linalg.solve(K, -r)
        except np.linalg.LinAlgError:
            return None
        t = 1.0
        for _ in range(12):  # halve the step until |r| decreases
            trial = z + t * step
            r_trial = np.array(residual(trial, u), float).ravel()
            if np.all(np.isfinite(r_trial)) and np.linalg.norm(r_trial) < (1 - 1e-4 * t) * norm:
                break
            t /= 2
        else:
            return z  # no decrease possible: a root to rounding, or a stationary point of |r|
        if np.max(np.abs(trial - z)) <= 1e-15 * (1 + np.max(np.abs(z))):
            return trial
        z = trial
        if np.any(z < lo - width) or np.any(z > hi + width):
            return None
    return z


def equilibria(
    system: MechanicalSystem,
    u=0.0,
    region=None,
    starts=64,
    *,
    newton_tol: float = 1e-12,
    max_iter: int = 50,
    residual_tol: float = 1e-8,
    dedup_tol: float = 1e-6,
) -> list[Equilibrium]:
    """All equilibria found by multi-start Newton inside a box of generalized coordinates.

    Parameters
    ----------
    system : MechanicalSystem
    u : float or (n,) array_like
        Constant physical force (0: the unforced equilibria; else static deflection).
    region : tuple (lower, upper) of float or (m,) array_like, optional
        Search box in generalized (latent) coordinates; default
        :func:`default_region`. Roots outside the box are discarded.
    starts : int or (S, m) array_like
        Number of Newton starts (the box centre and a Halton sample, seeded) or
        the start points themselves.
    newton_tol, max_iter : Newton's residual tolerance and iteration limit.
    residual_tol : float
        A root is kept if its max-norm residual is below this.
    dedup_tol : float
        Roots closer than this (max-norm, relative to the box size) are one.

    Returns
    -------
    list of Equilibrium
        Stable first, then saddles, then unstable; within a class by V (to 1e-10),
        then by z.
    """
    u = np.broadcast_to(finite(u, "the force u"), (system.n,)).copy()
    lo, hi = _region(system, region)
    balance, residual_only = _balance_functions(system)
    matrices = state_space_matrices(system)
    width = np.max(hi - lo)
    points = _starts(starts, lo, hi, system.m)
    _check_finite_balance(residual_only, points, u, system.name)
    found: list[Equilibrium] = []
    for start in points:
        z = _newton(balance, residual_only, start, u, lo, hi, newton_tol, max_iter)
        if z is None:
            continue
        r, Ks = (np.array(v, float) for v in balance(z, u))
        residual = float(np.max(np.abs(r))) if np.all(np.isfinite(r)) else np.inf
        if not residual < residual_tol or np.any(z < lo) or np.any(z > hi):
            continue
        if any(np.max(np.abs(e.z - z)) < dedup_tol * width for e in found):
            continue
        k_eigs = np.linalg.eigvalsh(0.5 * (Ks + Ks.T))
        A = matrices(np.r_[z, np.zeros(system.m)], u, np.zeros((system.n, 1)))[0]
        eigs = np.linalg.eigvals(A)
        eigs = eigs[np.argsort(eigs.real, kind="stable")]
        found.append(Equilibrium(
            z=z,
            q=np.array(system.decode_function(z), float).ravel(),
            u=u,
            V=float(system.potential_function(z)),
            stability=_classify(k_eigs, eigs),
            stiffness_eigenvalues=k_eigs,
            eigenvalues=eigs,
            residual=residual,
        ))
    order = {"stable": 0, "saddle": 1, "unstable": 2}
    return sorted(found, key=lambda e: (order[e.stability], round(e.V, 10), tuple(np.round(e.z, 8))))
