"""A pendulum hanging from a cart on a spring: a 2-DOF system llnn-sym does not ship.

q = (x, theta): the cart's displacement and the pendulum's angle from the vertical.
The mass matrix depends on the configuration (the pendulum's inertia couples into the
cart through cos(theta)):

    M(q) = [[mc + mp,             mp l cos(theta)],
            [mp l cos(theta),     mp l^2         ]]
    V(q) = 1/2 k x^2 + mp g l (1 - cos(theta))
    C(q) = alpha M(q) + beta K(q)                  (Rayleigh, K = d2V/dq2)

Forces: a horizontal force on the cart and a torque on the pendulum. The stable
equilibrium is q = 0. ``make()`` is the factory ``llnn`` calls for
``--system examples/user_system/cart_pendulum.py`` (or ``...cart_pendulum.py:make``).
"""
import casadi as ca

from llnn_sym import MechanicalSystem, RayleighDamping


def make(mc=1.0, mp=2.0, l=1.0, g=9.81, k=30.0, alpha=0.2, beta=0.01):
    """The cart-pendulum with cart mass ``mc``, bob mass ``mp``, length ``l``, spring ``k``."""

    def mass(q):
        c = mp * l * ca.cos(q[1])
        return ca.vertcat(ca.horzcat(mc + mp, c), ca.horzcat(c, mp * l**2))

    def potential(q):
        return 0.5 * k * q[0] ** 2 + mp * g * l * (1 - ca.cos(q[1]))

    return MechanicalSystem(
        name="cart-pendulum", m=2, mass=mass, potential=potential,
        damping=RayleighDamping(alpha, beta), coordinate_names=("x", "theta"),
        params=dict(mc=mc, mp=mp, l=l, g=g, k=k, alpha=alpha, beta=beta),
    )
