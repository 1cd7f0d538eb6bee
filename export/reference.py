"""The exported functions computed independently in torch, the reference for verification.

Every function of the exported folder's contract (``llnn_sym.rom.CONTRACT``) is
evaluated here from the torch :class:`training.model.LLNN` with automatic
differentiation (``torch.func``), batched over samples, in float64:

    mass = d2T/dzdot2,  stiffness = d2V/dz2,  damping = alpha M + beta K
        (for model.damping = "reference" at z0 = encode(0), zdot = 0;
         "quadratic" adds G^T P G, G = d[z; z_i z_j]/dz)
    latent_force = d/dt dT/dzdot - dT/dz + dV/dz + C zdot          (paper eq. 13)
    force_q = J_enc^T latent_force(z, J_enc qdot, J_enc qddot + (dJ_enc/dt) qdot)  (eq. 14)
    ode: zddot = M^-1 (J_dec^T u - latent_force(z, zdot, 0))          (Algorithm 2)

These are written from the model's own methods and share no code with the
symbolic rebuild. Import only where torch is wanted.
"""
from __future__ import annotations

import numpy as np
import torch
from torch.func import grad, hessian, jacfwd, jvp, vmap

from training.model import LLNN


class TorchReference:
    """Batched float64 evaluations of the contract functions of one model.

    Every method takes arrays with a leading sample axis, e.g. ``z : (S, m)``,
    and returns an ndarray with the same leading axis.
    """

    def __init__(self, model: LLNN):
        self.model = model.double().eval()
        self.m = model.cfg.m

    # ------------------------------------------------------------------ single samples
    def _T(self, z, zd):
        return self.model.T(z, zd)

    def _V(self, z):
        return self.model.V(z)

    def _mass(self, z, zd):
        return hessian(self._T, argnums=1)(z, zd)

    def _stiffness(self, z):
        return hessian(self._V)(z)

    def _damping(self, z, zd):
        z_law, zd_law = z, zd
        if self.model.cfg.damping != "hessian":  # frozen at z0 = encode(0), zdot = 0
            z_law, zd_law = self.model.encode(torch.zeros(self.model.cfg.n, dtype=z.dtype)), torch.zeros_like(zd)
        C = self.model.alpha * self._mass(z_law, zd_law) + self.model.beta * self._stiffness(z_law)
        if self.model.cfg.damping == "constant":
            C = C + self.model.damping_P()
        elif self.model.cfg.damping == "quadratic":  # + G^T P G, G = d[z; k(z)]/dz
            G = jacfwd(lambda v: torch.cat([v, self.model.features(v)]))(z)
            C = C + G.T @ self.model.damping_P() @ G
        return C

    def _latent_force(self, z, zd, zdd):
        momentum = grad(self._T, argnums=1)
        d_momentum_dz = jacfwd(momentum, argnums=0)(z, zd)
        inertial = self._mass(z, zd) @ zdd + d_momentum_dz @ zd
        return (
            inertial
            - grad(self._T, argnums=0)(z, zd)
            + grad(self._V)(z)
            + self._damping(z, zd) @ zd
        )

    def _force_q(self, q, qd, qdd):
        J = jacfwd(self.model.encode)(q)
        # (dJ/dt) qdot as a second directional derivative: n-sized work, not n^2 tangents
        dJ_qd_qd = jvp(lambda p: jvp(self.model.encode, (p,), (qd,))[1], (q,), (qd,))[1]
        z, zd, zdd = self.model.encode(q), J @ qd, J @ qdd + dJ_qd_qd
        return J.T @ self._latent_force(z, zd, zdd)

    def _ode(self, x, u):
        z, zd = x[: self.m], x[self.m :]
        Jd = jacfwd(self.model.decode)(z)
        rhs = Jd.T @ u - self._latent_force(z, zd, torch.zeros_like(zd))
        return torch.cat([zd, torch.linalg.solve(self._mass(z, zd), rhs)])

    def _ode_implicit(self, xdot, x, u):
        z, zd = x[: self.m], x[self.m :]
        v, a = xdot[: self.m], xdot[self.m :]
        Jd = jacfwd(self.model.decode)(z)
        return torch.cat([v - zd, self._latent_force(z, zd, a) - Jd.T @ u])

    def _lift(self, q, qd):
        z, zd = jvp(self.model.encode, (q,), (qd,))
        return torch.cat([z, zd])

    def _output(self, x):
        z, zd = x[: self.m], x[self.m :]
        return torch.cat([self.model.decode(z), jacfwd(self.model.decode)(z) @ zd])

    # ------------------------------------------------------------------ batched
    def evaluate(self, name: str, *args: np.ndarray) -> np.ndarray:
        """The contract function ``name`` on a batch: args ``(S, k_i)`` -> ``(S, ...)``."""
        single = {
            "encode": self.model.encode,
            "decode": self.model.decode,
            "kinetic": self._T,
            "potential": self._V,
            "mass": self._mass,
            "stiffness": self._stiffness,
            "damping": self._damping,
            "latent_force": self._latent_force,
            "force_q": self._force_q,
            "ode": self._ode,
            "ode_implicit": self._ode_implicit,
            "lift": self._lift,
            "output": self._output,
        }[name]
        tensors = [torch.as_tensor(np.asarray(a, dtype=np.float64)) for a in args]
        with torch.no_grad():
            return vmap(single)(*tensors).detach().numpy()


def torch_model(config, arrays) -> LLNN:
    """A float64 :class:`LLNN` holding the given arrays."""
    from training.model import load_weight_arrays

    return load_weight_arrays(LLNN(config).double(), arrays)
