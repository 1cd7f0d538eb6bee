"""Second-order mechanical systems written once in CasADi.

A :class:`MechanicalSystem` is given by a kinetic energy T(q, qdot) (or a mass
matrix M(q), for T = 1/2 qdot^T M qdot), a potential V(q), a damping law and,
optionally, a map between its generalized coordinates q (m of them) and the
physical coordinates y (n of them) in which forces are applied and motion is
observed. Everything else derives from those, here and nowhere else:

    M  = d2T/dqdot2,   K = d2V/dq2,   C = damping matrix
    f(q, qdot, qddot) = M qddot + (d2T/dqdot dq) qdot - dT/dq + dV/dq + C qdot
    B(q) = (dy/dq)^T                     (virtual work: physical force -> generalized)
    ode:  x = [q; qdot],  x' = [qdot; M^-1 (B u - (f(q, qdot, 0)))]

For the true benchmark systems the coordinate map is the identity (m = n,
B = I). For a learned ROM, the encoder and decoder are the maps, and the very
same code gives its latent dynamics (paper eqs. 13-14 and Algorithm 2).

Products are formed with ``jtimes`` (directional derivatives) wherever only a
product is needed; full matrices only where the output is the matrix.
"""
from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import casadi as ca
import numpy as np

Expr = Any  # casadi.SX or casadi.MX

#: Function options: merge repeated subexpressions (e.g. V and its gradient, which
#: the potential and damping terms each build) so every network is evaluated once.
_OPTIONS = {"cse": True}
#: Internal helpers (expressions built on pure symbols, then composed) are inlined
#: where they are called, so the public functions are flat graphs without call nodes.
_INNER = {"cse": True, "always_inline": True}


# --------------------------------------------------------------------------- damping laws
@dataclasses.dataclass(frozen=True)
class ConstantDamping:
    """Viscous damping with a constant matrix C, shape (m, m)."""

    C: Any

    def matrix(self, system: "MechanicalSystem", q: Expr, qdot: Expr) -> Expr:
        return _const(q, self.C)

    def force(self, system: "MechanicalSystem", q: Expr, qdot: Expr) -> Expr:
        return ca.mtimes(_const(q, self.C), qdot)


@dataclasses.dataclass(frozen=True)
class RayleighDamping:
    """Position-dependent Rayleigh damping C = alpha M(q, qdot) + beta K(q) (paper eq. 13)."""

    alpha: float
    beta: float

    def matrix(self, system: "MechanicalSystem", q: Expr, qdot: Expr) -> Expr:
        return self.alpha * system._mass_expr(q, qdot) + self.beta * ca.hessian(
            system.potential(q), q
        )[0]

    @property
    def differentiates_potential(self) -> bool:
        """Whether the force needs K(q) qdot (:meth:`MechanicalSystem._potential_gradient`)."""
        return self.beta != 0

    def force(self, system: "MechanicalSystem", q: Expr, qdot: Expr) -> Expr:
        force = self.alpha * system._mass_times(q, qdot, qdot)
        return force + self.beta * system._stiffness_times(q, qdot) if self.beta != 0 else force


def _const(like: Expr, value) -> Expr:
    """A constant as the symbol type of ``like`` (SX constants stay sparse-aware)."""
    return type(like)(ca.DM(value)) if isinstance(like, (ca.SX, ca.MX)) else ca.DM(value)


# --------------------------------------------------------------------------- symmetry
@dataclasses.dataclass(frozen=True, eq=False)
class Mirror:
    """A mirror symmetry of a system: the signed permutation R, (R q)_i = sign_i q_perm_i, an
    involution under which the equations of motion are invariant (R M(q) R = M(R q), V(R q) = V(q),
    the damping likewise), so R q(t) is a motion under the force R f(t) whenever q(t) is one under
    f(t). Only the involution is checked here; the invariance is the system's to declare (tests
    check the shipped beams').

    Parameters
    ----------
    perm : (n,) int array
    sign : (n,) array of +-1
    """

    perm: np.ndarray
    sign: np.ndarray

    def __post_init__(self):
        perm, sign = np.asarray(self.perm, int), np.asarray(self.sign, float)
        n = perm.size
        if (perm.shape != (n,) or sign.shape != (n,) or not np.array_equal(perm, np.asarray(self.perm))
                or not np.array_equal(np.sort(perm), np.arange(n))):
            raise ValueError(f"a mirror needs a permutation of range(n) and n signs, got shapes "
                             f"{np.shape(self.perm)}, {np.shape(self.sign)}")
        if not (np.array_equal(perm[perm], np.arange(n)) and np.all(np.abs(sign) == 1)
                and np.all(sign[perm] == sign)):
            raise ValueError("a mirror must be its own inverse: perm[perm] = identity, sign +-1 with "
                             "sign[perm] = sign")
        object.__setattr__(self, "perm", perm)
        object.__setattr__(self, "sign", sign)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """R x along the last axis: (..., n) -> (..., n)."""
        return np.asarray(x)[..., self.perm] * self.sign


# --------------------------------------------------------------------------- the system
@dataclasses.dataclass(frozen=True)
class MechanicalSystem:
    """A forced, damped Lagrangian system in generalized coordinates q (m,).

    Parameters
    ----------
    name : str
    m : int
        Number of generalized coordinates (latent dimension for a ROM).
    potential : callable ``V(q) -> (1,1) expr``
    damping : ConstantDamping or RayleighDamping (or any object with
        ``matrix(system, q, qdot)`` and ``force(system, q, qdot)``)
    potential_derivatives : callable ``(q, v=None) -> (dV/dq, (d2V/dq2) v or None)``, optional
        Both (m, 1), formed together (e.g. in fused sweeps through a network,
        ``llnn_sym.nets.MLP.gradient_and_hvp``); without v the gradient alone. By
        automatic differentiation of ``potential`` if omitted. A network ROM's also takes
        ``rows``, the layout of its layers' products (:mod:`llnn_sym.batched`).
    kinetic : callable ``T(q, qdot) -> (1,1) expr``, optional
    mass : callable ``M(q) -> (m, m) expr``, optional
        Give exactly one of ``kinetic`` and ``mass``; with ``mass``,
        T = 1/2 qdot^T M(q) qdot and M is used in closed form.
    n : int, optional
        Number of physical coordinates y (default m).
    encoder : callable ``q(y)``, optional; decoder : callable ``y(q)``, optional
        Maps between physical and generalized coordinates (identity if omitted).
    sym : {"SX", "MX"}
        Symbol type of the derived functions. MX keeps network weights as
        matrix operations; SX is faster for small scalar expressions.
    coordinate_names, physical_names : tuple of str, optional
    params : dict
        Physical parameters, for metadata only.
    ode_batch : callable ``(B, rows=False) -> casadi.Function``, optional
        For a model that has one (a network ROM, :func:`llnn_sym.batched.batched_ode`): the
        ``ode`` of B states at once, ``(x (2m, B), u (n, B)) -> xdot (2m, B)``, as matrix-matrix
        products (the MPC's shooting nodes use it); ``rows``: the layout of the products.
    ode_linearization_batch : callable ``(B, input_matrix, rows=False) -> casadi.Function``, optional
        With ``ode_batch``: the ode at u = input_matrix v and its Jacobians per state,
        ``(x (2m, B), v (n_v, B)) -> (xdot, dxdot_dx (2m, 2m B), dxdot_dv (2m, n_v B))``
        (:func:`llnn_sym.batched.batched_linearization`; the MPC's real-time iteration).
    mirror : Mirror, optional
        A mirror symmetry of the system's coordinates, where it has one (a clamped-clamped
        beam's reflection about midspan); training can augment its data with the mirror
        images (``train.mirror``).
    """

    name: str
    m: int
    potential: Callable[[Expr], Expr]
    damping: Any
    potential_derivatives: Callable[[Expr, Expr], tuple[Expr, Expr]] | None = None
    kinetic: Callable[[Expr, Expr], Expr] | None = None
    mass: Callable[[Expr], Expr] | None = None
    n: int | None = None
    encoder: Callable[[Expr], Expr] | None = None
    decoder: Callable[[Expr], Expr] | None = None
    sym: str = "SX"
    coordinate_names: tuple[str, ...] | None = None
    physical_names: tuple[str, ...] | None = None
    params: dict = dataclasses.field(default_factory=dict)
    ode_batch: Callable[..., Any] | None = None
    ode_linearization_batch: Callable[..., Any] | None = None
    mirror: Mirror | None = None

    def __post_init__(self):
        if (self.kinetic is None) == (self.mass is None):
            raise ValueError(f"{self.name}: give exactly one of `kinetic` and `mass`")
        if self.sym not in ("SX", "MX"):
            raise ValueError(f"{self.name}: sym must be 'SX' or 'MX', got {self.sym!r}")
        if self.n is None:
            object.__setattr__(self, "n", self.m)
        if self.mirror is not None and (not isinstance(self.mirror, Mirror) or self.mirror.perm.size != self.n):
            raise ValueError(f"{self.name}: mirror must be a Mirror of the n = {self.n} physical coordinates, "
                             f"got {self.mirror!r:.80}")
        if (self.encoder is None) != (self.decoder is None):
            raise ValueError(f"{self.name}: give both `encoder` and `decoder`, or neither")
        if self.encoder is None and self.n != self.m:
            raise ValueError(f"{self.name}: n != m needs an encoder and a decoder")
        if self.coordinate_names is None:
            object.__setattr__(self, "coordinate_names", tuple(f"q{i+1}" for i in range(self.m)))
        if self.physical_names is None:
            names = self.coordinate_names if self.encoder is None else tuple(
                f"y{i+1}" for i in range(self.n)
            )
            object.__setattr__(self, "physical_names", names)

    # ------------------------------------------------------------------ expression builders
    @property
    def S(self):
        """The CasADi symbol class (``casadi.SX`` or ``casadi.MX``)."""
        return ca.SX if self.sym == "SX" else ca.MX

    def _kinetic_expr(self, q: Expr, qdot: Expr) -> Expr:
        if self.mass is not None:
            return 0.5 * ca.dot(qdot, ca.mtimes(self.mass(q), qdot))
        return self.kinetic(q, qdot)

    def _mass_expr(self, q: Expr, qdot: Expr) -> Expr:
        if self.mass is not None:
            return self.mass(q)
        return ca.hessian(self.kinetic(q, qdot), qdot)[0]

    def _mass_times(self, q: Expr, qdot: Expr, v: Expr) -> Expr:
        """M(q, qdot) v without forming M when T is a general network."""
        if self.mass is not None:
            return ca.mtimes(self.mass(q), v)
        return ca.jtimes(ca.gradient(self.kinetic(q, qdot), qdot), qdot, v)

    def _potential_gradient(self, q: Expr, qdot: Expr) -> Expr:
        """dV/dq (m, 1). When the damping law differentiates it along qdot (its
        ``differentiates_potential``: stiffness-proportional Rayleigh damping), it is taken
        from the same fused derivatives as :meth:`_stiffness_times` (merged into one
        evaluation), else alone."""
        if self.potential_derivatives is None:
            return ca.gradient(self.potential(q), q)
        both = getattr(self.damping, "differentiates_potential", False)
        return self.potential_derivatives(q, qdot if both else None)[0]

    def _stiffness_times(self, q: Expr, v: Expr) -> Expr:
        """K(q) v = (d2V/dq2) v (m, 1) without forming K."""
        if self.potential_derivatives is not None:
            return self.potential_derivatives(q, v)[1]
        return ca.jtimes(ca.gradient(self.potential(q), q), q, v)

    def _bias_expr(self, q: Expr, qdot: Expr) -> Expr:
        """Everything but the inertial term: (d2T/dqdot dq) qdot - dT/dq + dV/dq + C qdot."""
        T = self._kinetic_expr(q, qdot)
        p = ca.gradient(T, qdot)  # generalized momentum
        mixed = ca.jtimes(p, q, qdot)
        return (
            mixed
            - ca.gradient(T, q)
            + self._potential_gradient(q, qdot)
            + self.damping.force(self, q, qdot)
        )

    def _force_expr(self, q: Expr, qdot: Expr, qddot: Expr) -> Expr:
        return self._mass_times(q, qdot, qddot) + self._bias_expr(q, qdot)

    def _decode_expr(self, q: Expr) -> Expr:
        return q if self.decoder is None else self.decoder(q)

    def _encode_expr(self, y: Expr) -> Expr:
        return y if self.encoder is None else self.encoder(y)

    def _input_map_expr(self, q: Expr) -> Expr:
        if self.decoder is None:
            return _const(q, ca.DM.eye(self.m))
        return ca.jacobian(self.decoder(q), q).T

    def _generalized_input(self, q: Expr, u: Expr) -> Expr:
        if self.decoder is None:
            return u
        return ca.jtimes(self.decoder(q), q, u, True)  # J_dec^T u as one reverse product

    # ------------------------------------------------------------------ CasADi functions
    def _syms(self, *specs: tuple[str, int]):
        return [self.S.sym(name, size) for name, size in specs]

    def _function(self, name: str, inputs, outputs, in_names, out_names) -> ca.Function:
        return ca.Function(name, inputs, outputs, in_names, out_names, _OPTIONS)

    @functools.cached_property
    def kinetic_function(self) -> ca.Function:
        """``kinetic(q, qdot) -> T``."""
        q, qd = self._syms(("q", self.m), ("qdot", self.m))
        return self._function("kinetic", [q, qd], [self._kinetic_expr(q, qd)], ["q", "qdot"], ["T"])

    @functools.cached_property
    def potential_function(self) -> ca.Function:
        """``potential(q) -> V``."""
        (q,) = self._syms(("q", self.m))
        return self._function("potential", [q], [self.potential(q)], ["q"], ["V"])

    @functools.cached_property
    def tangent_function(self) -> ca.Function:
        """``tangent(q) -> [f_int, K]``: internal force dV/dq (m,) and its sparse Jacobian d2V/dq2."""
        (q,) = self._syms(("q", self.m))
        V = self.potential(q)
        K, f_int = ca.hessian(V, q)
        return self._function("tangent", [q], [f_int, K], ["q"], ["f_int", "K"])

    @functools.cached_property
    def mass_function(self) -> ca.Function:
        """``mass(q, qdot) -> M`` (m, m)."""
        q, qd = self._syms(("q", self.m), ("qdot", self.m))
        return self._function("mass", [q, qd], [self._mass_expr(q, qd)], ["q", "qdot"], ["M"])

    @functools.cached_property
    def stiffness_function(self) -> ca.Function:
        """``stiffness(q) -> K = d2V/dq2`` (m, m)."""
        (q,) = self._syms(("q", self.m))
        return self._function("stiffness", [q], [ca.hessian(self.potential(q), q)[0]], ["q"], ["K"])

    @functools.cached_property
    def damping_function(self) -> ca.Function:
        """``damping(q, qdot) -> C`` (m, m)."""
        q, qd = self._syms(("q", self.m), ("qdot", self.m))
        C = self.damping.matrix(self, q, qd)
        return self._function("damping", [q, qd], [C], ["q", "qdot"], ["C"])

    @functools.cached_property
    def force_function(self) -> ca.Function:
        """``force(q, qdot, qddot) -> f``: the generalized force producing a motion (m,)."""
        q, qd, qdd = self._syms(("q", self.m), ("qdot", self.m), ("qddot", self.m))
        return self._function(
            "force", [q, qd, qdd], [self._force_expr(q, qd, qdd)], ["q", "qdot", "qddot"], ["f"]
        )

    @functools.cached_property
    def input_map_function(self) -> ca.Function:
        """``input_map(q) -> B`` (m, n): generalized force = B u for a physical force u."""
        (q,) = self._syms(("q", self.m))
        return self._function("input_map", [q], [self._input_map_expr(q)], ["q"], ["B"])

    def _on_state(self, name, inner: ca.Function, in_names, out_names) -> ca.Function:
        """Wrap ``inner(q, qdot, *rest)`` as ``name(*pre, x, *rest)`` with x = [q; qdot].

        Expressions are always built on pure symbols q and qdot (MX cannot be
        differentiated with respect to a slice of x) and composed here.
        """
        x = self.S.sym("x", 2 * self.m)
        rest = [self.S.sym(n_, inner.size1_in(i + 2)) for i, n_ in enumerate(in_names[1:])]
        out = inner(x[: self.m], x[self.m :], *rest)
        out = out if isinstance(out, (list, tuple)) else [out]
        return self._function(name, [x, *rest], list(out), in_names, out_names)

    @functools.cached_property
    def ode(self) -> ca.Function:
        """``ode(x, u) -> xdot`` with x = [q; qdot] (2m,) and u the physical force (n,)."""
        q, qd, u = self._syms(("q", self.m), ("qdot", self.m), ("u", self.n))
        rhs = self._generalized_input(q, u) - self._bias_expr(q, qd)
        qdd = _solve(self._mass_expr(q, qd), rhs)
        inner = ca.Function("ode_qv", [q, qd, u], [ca.vertcat(qd, qdd)], _INNER)
        return self._on_state("ode", inner, ["x", "u"], ["xdot"])

    @functools.cached_property
    def ode_implicit(self) -> ca.Function:
        """``ode_implicit(xdot, x, u) -> res`` (2m,), zero on solutions; no inverse of M."""
        q, qd, u = self._syms(("q", self.m), ("qdot", self.m), ("u", self.n))
        v, a = self._syms(("v", self.m), ("a", self.m))  # xdot = [v; a]
        res = ca.vertcat(v - qd, self._force_expr(q, qd, a) - self._generalized_input(q, u))
        inner = ca.Function("ode_implicit_qv", [q, qd, u, v, a], [res], _INNER)
        x, u_, xd = self._syms(("x", 2 * self.m), ("u", self.n), ("xdot", 2 * self.m))
        m = self.m
        out = inner(x[:m], x[m:], u_, xd[:m], xd[m:])
        return self._function("ode_implicit", [xd, x, u_], [out], ["xdot", "x", "u"], ["res"])

    @functools.cached_property
    def energy_function(self) -> ca.Function:
        """``energy(x) -> [E, T, V]``: total, kinetic and potential energy."""
        q, qd = self._syms(("q", self.m), ("qdot", self.m))
        T, V = self._kinetic_expr(q, qd), self.potential(q)
        inner = ca.Function("energy_qv", [q, qd], [T + V, T, V], _INNER)
        return self._on_state("energy", inner, ["x"], ["E", "T", "V"])

    @functools.cached_property
    def encode_function(self) -> ca.Function:
        """``encode(y) -> q``: physical (n,) to generalized (m,) coordinates."""
        (y,) = self._syms(("y", self.n))
        return self._function("encode", [y], [self._encode_expr(y)], ["y"], ["q"])

    @functools.cached_property
    def decode_function(self) -> ca.Function:
        """``decode(q) -> y``: generalized (m,) to physical (n,) coordinates."""
        (q,) = self._syms(("q", self.m))
        return self._function("decode", [q], [self._decode_expr(q)], ["q"], ["y"])

    def round_trip(self, y: np.ndarray) -> np.ndarray:
        """``decode(encode(y))`` of physical states y (n,) or (T, n): their projection on the ROM's
        coordinates (y itself without an autoencoder). What ``y - round_trip(y)`` holds no
        trajectory of the ROM can reach."""
        y = np.asarray(y, float)
        if self.encoder is None:
            return y
        rows = np.atleast_2d(y)
        z = self.encode_function.map(rows.shape[0])(rows.T)
        return np.asarray(self.decode_function.map(rows.shape[0])(z)).T.reshape(y.shape)

    @functools.cached_property
    def lift(self) -> ca.Function:
        """``lift(y, ydot) -> x = [q(y); J_enc(y) ydot]`` (2m,) (Algorithm 2, steps 1-3)."""
        y, yd = self._syms(("y", self.n), ("ydot", self.n))
        q = self._encode_expr(y)
        return self._function("lift", [y, yd], [ca.vertcat(q, ca.jtimes(q, y, yd))], ["y", "ydot"], ["x"])

    @functools.cached_property
    def output(self) -> ca.Function:
        """``output(x) -> [y(q); J_dec(q) qdot]`` (2n,) (Algorithm 2, step 16)."""
        q, qd = self._syms(("q", self.m), ("qdot", self.m))
        y = self._decode_expr(q)
        inner = ca.Function("output_qv", [q, qd], [ca.vertcat(y, ca.jtimes(y, q, qd))], _INNER)
        return self._on_state("output", inner, ["x"], ["y"])

    @functools.cached_property
    def physical_force(self) -> ca.Function:
        """``force_q(y, ydot, yddot) -> f_y`` (n,): the physical force of a physical motion.

        Latent velocity and acceleration by the chain rule (paper eqs. 3-7), the
        generalized force (eq. 13) and its projection J_enc^T f (eq. 14).
        """
        y, yd, ydd = self._syms(("q", self.n), ("qdot", self.n), ("qddot", self.n))
        q = self._encode_expr(y)
        qd = ca.jtimes(q, y, yd)
        qdd = ca.jtimes(q, y, ydd) + ca.jtimes(ca.jtimes(q, y, yd), y, yd)
        force = self._syms(("q", self.m), ("qdot", self.m), ("qddot", self.m))
        f = ca.Function("force_qv", force, [self._force_expr(*force)], _INNER)(q, qd, qdd)
        fy = ca.jtimes(q, y, f, True)
        return self._function("force_q", [y, yd, ydd], [fy], ["q", "qdot", "qddot"], ["f_q"])

    # ------------------------------------------------------------------ conveniences
    def with_sym(self, sym: str) -> "MechanicalSystem":
        """The same system with another symbol type."""
        return dataclasses.replace(self, sym=sym)

    @property
    def state_names(self) -> tuple[str, ...]:
        return self.coordinate_names + tuple(f"{c}_dot" for c in self.coordinate_names)

    @property
    def output_names(self) -> tuple[str, ...]:
        return self.physical_names + tuple(f"{c}_dot" for c in self.physical_names)


def _solve(A: Expr, b: Expr) -> Expr:
    """A^-1 b for a small symmetric positive definite A, code-generation friendly."""
    if isinstance(A, ca.MX) or isinstance(b, ca.MX):
        return ca.solve(A, b, "qr")
    return ca.solve(A, b)
