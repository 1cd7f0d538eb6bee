"""The paper's benchmark systems (Appendix A) as :class:`MechanicalSystem` objects.

``two-dof``  a mass on two linear springs with large-displacement geometry (A.1)
``five-dof`` a fixed-free Duffing chain of five masses (A.2); ``duffing_chain(n)``
             gives the same chain with any number of masses.

Defaults are the parameters of the paper's section 3.2. The paper does not give
the springs' free lengths L0x, L0y of the two-dof system; we take both as 1.0,
which puts the two stable equilibria at q = (0, 0) and q = (-1, -1).
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from .limits import MAX_CHAIN_DOFS
from .mechanics import ConstantDamping, MechanicalSystem


def two_dof(
    m: float = 1.0,
    kx: float = 1.0,
    ky: float = 1.0,
    cx: float = 0.1,
    cy: float = 0.1,
    L0x: float = 1.0,
    L0y: float = 1.0,
) -> MechanicalSystem:
    """Mass on two springs, eqs. (A.1)-(A.8): nonconvex V with several equilibria.

    V = 1/2 kx (Lx - L0x)^2 + 1/2 ky (Ly - L0y)^2,
    Lx = sqrt((L0x + q1)^2 + q2^2),  Ly = sqrt(q1^2 + (L0y + q2)^2).
    """

    def potential(q):
        Lx = ca.sqrt((L0x + q[0]) ** 2 + q[1] ** 2)
        Ly = ca.sqrt(q[0] ** 2 + (L0y + q[1]) ** 2)
        return 0.5 * kx * (Lx - L0x) ** 2 + 0.5 * ky * (Ly - L0y) ** 2

    return MechanicalSystem(
        name="two-dof",
        m=2,
        potential=potential,
        mass=lambda q: m * ca.DM.eye(2),
        damping=ConstantDamping(np.diag([cx, cy])),
        params=dict(m=m, kx=kx, ky=ky, cx=cx, cy=cy, L0x=L0x, L0y=L0y),
    )


def chain_matrix(n: int, value: float) -> np.ndarray:
    """``value * tridiag(-1, 2, -1)``, shape (n, n), exactly as written in the paper's A.2.

    Every diagonal entry is 2, so the last mass is also tied to ground (fixed-fixed
    in effect, natural frequencies 2 sin(k pi / (2n + 2)) for unit m and k); the
    paper's figure suggests a free end, but we follow its equations.
    """
    return value * (2 * np.eye(n) - np.eye(n, k=1) - np.eye(n, k=-1))


def duffing_chain(
    n: int = 5, m: float = 1.0, k: float = 1.0, c: float = 0.9, alpha: float = 0.5
) -> MechanicalSystem:
    """Chain of n masses, eqs. (A.9)-(A.13): V = 1/2 q^T K q + alpha/4 sum q_i^4."""
    K = chain_matrix(n, k)

    def potential(q):
        return 0.5 * ca.dot(q, ca.mtimes(K, q)) + 0.25 * alpha * ca.sum1(q**4)

    return MechanicalSystem(
        name="five-dof" if n == 5 else f"duffing-{n}",
        m=n,
        potential=potential,
        mass=lambda q: m * ca.DM.eye(n),
        damping=ConstantDamping(chain_matrix(n, c)),
        params=dict(n=n, m=m, k=k, c=c, alpha=alpha),
    )


def five_dof(**params) -> MechanicalSystem:
    """The paper's 5-DOF Duffing chain (A.2)."""
    return duffing_chain(5, **params)


SYSTEMS = {"two-dof": two_dof, "five-dof": five_dof}


def get_system(name: str, **params) -> MechanicalSystem:
    """A benchmark system by name (``two-dof``, ``five-dof`` or ``duffing-N``)."""
    if name in SYSTEMS:
        return SYSTEMS[name](**params)
    if name.startswith("duffing-") and name[8:].isdigit():
        n = int(name[8:])
        if not 1 <= n <= MAX_CHAIN_DOFS:
            raise ValueError(f"{name}: a Duffing chain needs 1 to {MAX_CHAIN_DOFS} masses, got {n}")
        return duffing_chain(n, **params)
    raise ValueError(
        f"unknown system {name!r}; expected one of {', '.join(SYSTEMS)} or duffing-N"
    )
