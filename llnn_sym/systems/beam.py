"""A geometrically nonlinear (von Karman) planar Euler-Bernoulli beam of finite elements.

N equal two-node elements; each node carries the axial displacement u, the
transverse displacement w and the rotation theta = w'. Axial displacement is
interpolated linearly, w by Hermite cubics. The strain energy is

    V = int_0^L [ EA/2 (u' + w'^2/2)^2 + EI/2 (w'')^2 ] dx,

integrated exactly by 5-point Gauss-Legendre quadrature per element (the
integrand is a polynomial of degree 8 in x). The mass is the constant consistent
mass of the same shape functions (rho A, no rotary inertia), the damping is
Rayleigh, C = a M + b K(0), with a and b set by two modal damping ratios on
the linear modes 1 and 2.

Defaults (SI units): L = 1 m, h = 1 mm, b = 1 m, E = 70 GPa, rho = 2700 kg/m^3
(aluminium), the von Karman beam of SSMTool's example ``examples/vonKarmanBeam``
(Jain & Haller; FE code: YetAnotherFEcode, Jain, Marconi & Tiso 2020; the
clamped-clamped beam of Jain, Tiso & Haller, J. Sound Vib. 423, 2018, is of this
kind). Clamped-clamped: omega_1 = 4.7300^2 sqrt(EI / (rho A L^4)) = 32.9 rad/s
(5.23 Hz); the geometric nonlinearity matters once the midspan deflection is of
the order of the thickness h. Modal damping 2 % on modes 1 and 2 by default.

The potential is written once, vectorized over elements: a sparse selection
matrix G (6N, n) gathers every element's six DOFs, the field derivatives at the
Gauss points are constant (5, 6) matrices times those, and the energy is one sum;
the expression graph grows linearly in N (no per-element Python loop).
"""
from __future__ import annotations

import dataclasses
import functools

import casadi as ca
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg

from ..mechanics import ConstantDamping, MechanicalSystem, Mirror
from ..structural import linear_modes, to_casadi, to_scipy

#: Name prefix of :func:`llnn_sym.systems.get_system` -> boundary conditions.
SUPPORTS = {"beam": "clamped-clamped", "cantilever": "clamped-free"}
#: Nodal DOFs in their order within a node.
KINDS = ("u", "w", "theta")

_GAUSS_X, _GAUSS_W = np.polynomial.legendre.leggauss(5)
#: Gauss points s in [0, 1] on an element and their weights (summing to 1).
GAUSS_S, GAUSS_W = (_GAUSS_X + 1.0) / 2.0, _GAUSS_W / 2.0


def shape_functions(s, le: float) -> dict[str, np.ndarray]:
    """Element shape functions at local coordinates s in [0, 1], element length ``le``.

    Local DOF order (u1, w1, theta1, u2, w2, theta2).

    Returns
    -------
    dict of (len(s), 6) ndarray
        ``u`` and ``du`` (axial displacement and du/dx), ``w``, ``dw`` and ``ddw``
        (transverse displacement and its first and second x-derivatives).
    """
    s = np.atleast_1d(np.asarray(s, float))
    z, one = np.zeros_like(s), np.ones_like(s)
    rows = dict(
        u=[1 - s, z, z, s, z, z],
        du=[-one / le, z, z, one / le, z, z],
        w=[z, 1 - 3 * s**2 + 2 * s**3, le * (s - 2 * s**2 + s**3), z, 3 * s**2 - 2 * s**3,
           le * (s**3 - s**2)],
        dw=[z, (6 * s**2 - 6 * s) / le, 1 - 4 * s + 3 * s**2, z, (6 * s - 6 * s**2) / le,
            3 * s**2 - 2 * s],
        ddw=[z, (12 * s - 6) / le**2, (6 * s - 4) / le, z, (6 - 12 * s) / le**2, (6 * s - 2) / le],
    )
    return {k: np.stack(v, axis=1) for k, v in rows.items()}


@dataclasses.dataclass(frozen=True, eq=False)
class Beam:
    """A von Karman finite-element beam; :attr:`system` is its :class:`MechanicalSystem`.

    Parameters
    ----------
    elements : int
        Number of elements N (>= 2 clamped-clamped, >= 1 cantilever).
    support : {"clamped-clamped", "clamped-free"}
        Clamped-clamped: n = 3(N - 1) DOFs; clamped-free (cantilever, clamped at x = 0): n = 3N.
    length, width, thickness : float
        L, b, h in m (rectangular section: A = b h, I = b h^3 / 12).
    youngs_modulus, density : float
        E in Pa, rho in kg/m^3.
    damping_ratios : (float, float)
        Modal damping ratios of the linear modes 1 and 2; Rayleigh C = a M + b K(0).
    sym : {"SX", "MX"}
        Symbol type of the system's functions (SX measured fastest, see the README).
    """

    elements: int = 50
    support: str = "clamped-clamped"
    length: float = 1.0
    width: float = 1.0
    thickness: float = 1e-3
    youngs_modulus: float = 70e9
    density: float = 2700.0
    damping_ratios: tuple[float, float] = (0.02, 0.02)
    sym: str = "SX"

    def __post_init__(self):
        if self.support not in SUPPORTS.values():
            raise ValueError(f"support must be one of {', '.join(SUPPORTS.values())}, "
                             f"got {self.support!r}")
        minimum = 2 if self.support == "clamped-clamped" else 1
        if int(self.elements) != self.elements or self.elements < minimum:
            raise ValueError(f"a {self.support} beam needs an integer number of elements "
                             f">= {minimum}, got {self.elements}")
        for name in ("length", "width", "thickness", "youngs_modulus", "density"):
            if not getattr(self, name) > 0:
                raise ValueError(f"beam {name} must be positive, got {getattr(self, name)}")
        if len(self.damping_ratios) != 2 or min(self.damping_ratios) < 0:
            raise ValueError(f"damping_ratios must be two ratios >= 0 (modes 1 and 2), got "
                             f"{self.damping_ratios}")
        object.__setattr__(self, "elements", int(self.elements))
        object.__setattr__(self, "damping_ratios", tuple(float(z) for z in self.damping_ratios))

    # ------------------------------------------------------------------ geometry and DOFs
    @property
    def name(self) -> str:
        prefix = {v: k for k, v in SUPPORTS.items()}[self.support]
        return f"{prefix}-{self.elements}"

    @property
    def element_length(self) -> float:
        return self.length / self.elements

    @property
    def nodes(self) -> np.ndarray:
        """Node positions x (N + 1,) in m."""
        return np.linspace(0.0, self.length, self.elements + 1)

    @functools.cached_property
    def free_dofs(self) -> np.ndarray:
        """Indices (n,) of the free DOFs in the full node-major vector (3 (N + 1),)."""
        last = self.elements if self.support == "clamped-clamped" else self.elements + 1
        return np.arange(3, 3 * last)

    @property
    def n(self) -> int:
        return self.free_dofs.size

    def dofs(self, kind: str) -> np.ndarray:
        """Indices into q of the free DOFs of one kind (``u``, ``w`` or ``theta``), by node."""
        if kind not in KINDS:
            raise ValueError(f"DOF kind must be one of {', '.join(KINDS)}, got {kind!r}")
        return np.flatnonzero(self.free_dofs % 3 == KINDS.index(kind))

    def field(self, q: np.ndarray, kind: str = "w") -> np.ndarray:
        """Nodal values of one DOF kind, zeros at the supports: (..., n) -> (..., N + 1)."""
        q = np.asarray(q, float)
        full = np.zeros(q.shape[:-1] + (3 * (self.elements + 1),))
        full[..., self.free_dofs] = q
        return full[..., KINDS.index(kind)::3]

    @functools.cached_property
    def gather(self) -> sp.csr_matrix:
        """G (6N, n): row 6e + k picks local DOF k of element e from q (empty if fixed)."""
        full = (3 * np.arange(self.elements)[:, None] + np.arange(6)[None, :]).ravel()
        column = np.full(3 * (self.elements + 1), -1)
        column[self.free_dofs] = np.arange(self.n)
        cols = column[full]
        rows = np.flatnonzero(cols >= 0)
        return sp.csr_matrix((np.ones(rows.size), (rows, cols[rows])), shape=(full.size, self.n))

    # ------------------------------------------------------------------ section and physics
    @property
    def EA(self) -> float:
        return self.youngs_modulus * self.width * self.thickness

    @property
    def EI(self) -> float:
        return self.youngs_modulus * self.width * self.thickness**3 / 12.0

    @property
    def rhoA(self) -> float:
        return self.density * self.width * self.thickness

    @functools.cached_property
    def _gauss_shapes(self) -> dict[str, np.ndarray]:
        return shape_functions(GAUSS_S, self.element_length)

    def potential(self, q):
        """Strain energy V(q) (1, 1) of q (n,) SX or MX, vectorized over the elements."""
        sh, le = self._gauss_shapes, self.element_length
        Q = ca.reshape(ca.mtimes(to_casadi(self.gather), q), 6, self.elements)  # (6, N)
        strain = ca.mtimes(ca.DM(sh["du"]), Q) + 0.5 * ca.mtimes(ca.DM(sh["dw"]), Q) ** 2
        curvature = ca.mtimes(ca.DM(sh["ddw"]), Q)
        density = 0.5 * self.EA * strain**2 + 0.5 * self.EI * curvature**2  # (5, N)
        return le * ca.sum2(ca.mtimes(ca.DM(GAUSS_W).T, density))

    def _assemble(self, element: np.ndarray) -> sp.csc_matrix:
        """G^T (I_N kron k_e) G: the global (n, n) matrix of one (6, 6) element matrix."""
        G = self.gather
        return sp.csc_matrix(G.T @ sp.kron(sp.eye(self.elements), element) @ G)

    @functools.cached_property
    def mass_matrix(self) -> sp.csc_matrix:
        """Consistent mass (n, n): rho A int (N_u^T N_u + N_w^T N_w) dx, exact by the Gauss rule."""
        sh = self._gauss_shapes
        me = self.rhoA * self.element_length * sum(
            wg * (np.outer(sh["u"][g], sh["u"][g]) + np.outer(sh["w"][g], sh["w"][g]))
            for g, wg in enumerate(GAUSS_W))
        return self._assemble(me)

    @functools.cached_property
    def linear_stiffness(self) -> sp.csc_matrix:
        """K(0) = d2V/dq2 at q = 0 (n, n), from the potential."""
        q = ca.SX.sym("q", self.n)
        V = self.potential(q)
        return to_scipy(ca.Function("K0", [q], [ca.hessian(V, q)[0]])(np.zeros(self.n)))

    def modes(self, count: int) -> tuple[np.ndarray, np.ndarray]:
        """The ``count`` lowest linear modes: omega (count,) rad/s, mass-normalized phi (n, count)."""
        return linear_modes(self.linear_stiffness, self.mass_matrix, count)

    @functools.cached_property
    def rayleigh(self) -> tuple[float, float]:
        """(a, b) of C = a M + b K(0) giving ``damping_ratios`` on the linear modes 1 and 2.

        zeta_k = a / (2 omega_k) + b omega_k / 2 for k = 1, 2, solved for a and b.
        """
        omega = self.modes(2)[0]
        A = np.array([[1 / (2 * omega[0]), omega[0] / 2], [1 / (2 * omega[1]), omega[1] / 2]])
        a, b = np.linalg.solve(A, np.array(self.damping_ratios))
        return float(a), float(b)

    @functools.cached_property
    def damping_matrix(self) -> sp.csc_matrix:
        """C = a M + b K(0), (n, n)."""
        a, b = self.rayleigh
        return sp.csc_matrix(a * self.mass_matrix + b * self.linear_stiffness)

    def condense_axial(self, q: np.ndarray, qdot: np.ndarray,
                       tangent: ca.Function | None = None) -> tuple[np.ndarray, np.ndarray]:
        """States (S, n) with the axial DOFs in static balance with the transverse ones.

        V is quadratic in u, so u = argmin_u V(u, w, theta) is one exact Newton step
        K_uu du = -dV/du; the axial velocity follows by differentiating that balance,
        K_uu udot = -K_u,(w,theta) (wdot, thetadot). A displaced shape in the span of
        the bending modes is thus released without exciting the (stiff) axial modes.
        ``tangent``: the beam system's ``tangent_function`` if one is built already
        (default: :attr:`system`'s; building it takes ~2 s at n = 1000).
        """
        q, qdot = np.array(q, float), np.array(qdot, float)
        u = self.dofs("u")
        bending = np.setdiff1d(np.arange(self.n), u)
        tangent = self.system.tangent_function if tangent is None else tangent
        for s in range(q.shape[0]):
            f_int, K = tangent(q[s])
            K = to_scipy(K)
            lu = scipy.sparse.linalg.splu(sp.csc_matrix(K[u][:, u]))
            q[s, u] -= lu.solve(np.asarray(f_int).ravel()[u])
            qdot[s, u] = -lu.solve(K[u][:, bending] @ qdot[s, bending])
        return q, qdot

    # ------------------------------------------------------------------ loads
    def point_load(self, x: float, direction: str = "w") -> np.ndarray:
        """Consistent nodal load (n,) of a unit point force at x (m), transverse or axial.

        Parameters
        ----------
        x : float in [0, L]
        direction : {"w", "u"}
        """
        if direction not in ("u", "w"):
            raise ValueError(f"point load direction must be 'w' or 'u', got {direction!r}")
        if not 0.0 <= x <= self.length:
            raise ValueError(f"point load position must be in [0, {self.length}] m, got {x}")
        e = min(int(x / self.element_length), self.elements - 1)
        s = x / self.element_length - e
        local = shape_functions([s], self.element_length)[direction][0]  # (6,)
        return np.asarray(self.gather[6 * e: 6 * e + 6].T @ local)

    def distributed_load(self, p=None, direction: str = "w") -> np.ndarray:
        """Consistent nodal load (n,) of a load per unit length p(x) (N/m).

        Parameters
        ----------
        p : callable (k,) -> (k,), optional
            The load density at positions x; default uniform, 1 N/m.
        direction : {"w", "u"}
        """
        if direction not in ("u", "w"):
            raise ValueError(f"load direction must be 'w' or 'u', got {direction!r}")
        le = self.element_length
        x = (np.arange(self.elements)[:, None] + GAUSS_S[None, :]) * le  # (N, 5)
        density = np.ones_like(x) if p is None else np.asarray(p(x.ravel()), float).reshape(x.shape)
        shapes = self._gauss_shapes[direction]  # (5, 6)
        element_loads = le * np.einsum("g,eg,gk->ek", GAUSS_W, density, shapes)  # (N, 6)
        return np.asarray(self.gather.T @ element_loads.ravel())

    # ------------------------------------------------------------------ the system
    @property
    def params(self) -> dict:
        """The constructor arguments (JSON-friendly): ``Beam(**params)`` rebuilds the beam."""
        return {f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v)
                for f in dataclasses.fields(self) if f.name != "sym"}

    @functools.cached_property
    def system(self) -> MechanicalSystem:
        """The beam as a MechanicalSystem (constant mass and Rayleigh damping matrices)."""
        M, C = to_casadi(self.mass_matrix), to_casadi(self.damping_matrix)
        node = self.free_dofs // 3
        names = tuple(f"{KINDS[d % 3]}{k}" for d, k in zip(self.free_dofs, node))
        a, b = self.rayleigh
        return MechanicalSystem(
            name=self.name,
            m=self.n,
            potential=self.potential,
            mass=lambda q: M,
            damping=ConstantDamping(C),
            sym=self.sym,
            coordinate_names=names,
            params=dict(self.params, rayleigh_a=a, rayleigh_b=b),
            mirror=self.mirror,
        )

    @functools.cached_property
    def mirror(self) -> Mirror | None:
        """The reflection x -> L - x of a clamped-clamped beam (node k to node N - k; u and theta
        change sign, w does not); None for a cantilever."""
        if self.support != "clamped-clamped":
            return None
        node = self.free_dofs // 3
        kind = self.free_dofs % 3
        image = np.searchsorted(self.free_dofs, 3 * (self.elements - node) + kind)  # index of the mirrored DOF
        return Mirror(image, np.where(kind == KINDS.index("w"), 1.0, -1.0))


def beam_of(system: MechanicalSystem) -> Beam:
    """The :class:`Beam` a beam system was built from (from its ``params``). One per process for
    equal params, so that its matrices and modes are computed once: shared, not to be mutated."""
    params = {k: v for k, v in system.params.items() if not k.startswith("rayleigh_")}
    key = tuple(sorted((k, tuple(v) if isinstance(v, list) else v) for k, v in params.items()))
    try:  # TypeError: params no Beam takes, or unhashable ones (no beam's)
        return _beam(key)
    except TypeError:
        raise ValueError(f"{system.name} is not a finite-element beam") from None


@functools.lru_cache(maxsize=8)
def _beam(params: tuple) -> Beam:
    return Beam(**dict(params))
