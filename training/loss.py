"""The force-supervised loss of the L-LNN (paper eq. 17), computed two ways.

``physical_force`` (the fast path, used for training) forms every derivative as
the cheapest product that is needed, batched over samples:

* z, zdot = J qdot and zddot = J qddot + qdot^T (d2z/dq2) qdot come from one
  forward-mode jvp-of-jvp of the encoder: zddot is the directional derivative of
  (q, v) -> J(q) v along (qdot, qddot), so the m x n x n encoder Hessian is
  never formed;
* grad V and H_V zdot come from one jvp of grad V (forward-over-reverse);
* structured T: H_T = W(z) in closed form, the mixed term (d2T/dzdot dz) zdot
  = (dW[zdot]) zdot from one jvp of the Cholesky network, dT/dz from one vjp;
* mlp T: with x = [z; zdot] and g = grad_x T, the jvp of g along [zdot; zddot]
  gives H_T zddot + (d2T/dzdot dz) zdot and the jvp along [0; zdot] gives
  H_T zdot (both in one call, the two tangents stacked along the batch);
* f_q = J^T f_z is one vjp of the encoder.

``physical_force_literal`` is Algorithm 1 as written (full J, full encoder
Hessian, full H_T, H_V and d2T/dzdot dz through ``torch.autograd``). It is
kept for the tests and the throughput benchmark only; both agree to ~1e-12 in
float64.

Every function here works on batches: q, qdot, qddot (B, n), z (B, m). The
networks act row by row, so summing over the batch before a gradient gives the
per-sample gradients.
"""
from __future__ import annotations

import dataclasses
import math

import torch

from .model import LLNN, linear_layers


# --------------------------------------------------------------------------- MLP jets
def _activation_derivatives(name: str):
    """(sigma, sigma', sigma'') of an activation of ``model.ACTIVATIONS``, elementwise."""
    if name == "gelu":
        def d(h):
            phi = torch.exp(-0.5 * h * h) * _INV_SQRT_2PI
            Phi = 0.5 * (1.0 + torch.erf(h * _INV_SQRT_2))
            return h * Phi, Phi + h * phi, phi * (2.0 - h * h)
    elif name == "elu":
        def d(h):
            e = torch.exp(torch.clamp(h, max=0.0))
            pos = h > 0
            return torch.where(pos, h, e - 1.0), torch.where(pos, 1.0, e), torch.where(pos, 0.0, e)
    elif name == "softplus":  # torch's default beta = 1, threshold = 20
        def d(h):
            s = torch.sigmoid(h)
            lin = h > 20.0
            return (torch.where(lin, h, torch.nn.functional.softplus(h)),
                    torch.where(lin, 1.0, s), torch.where(lin, 0.0, s * (1.0 - s)))
    elif name == "tanh":
        def d(h):
            t = torch.tanh(h)
            return t, 1.0 - t * t, -2.0 * t * (1.0 - t * t)
    else:
        raise ValueError(f"no derivatives for activation {name!r}")
    return d


_INV_SQRT_2 = 0.5**0.5
_INV_SQRT_2PI = (2.0 * math.pi) ** -0.5


@dataclasses.dataclass(frozen=True)
class _Jet:
    """An MLP evaluated along a curve x + t dx + t^2/2 ddx: the output's Taylor
    coefficients y, dy, ddy, and per hidden layer what the manual reverse passes
    need: sigma'(h) (``slopes``) and sigma''(h) dh (``curvatures``)."""

    y: torch.Tensor
    dy: torch.Tensor
    ddy: torch.Tensor | None
    slopes: list
    curvatures: list


def _mlp_jet(net, act, x, dx, ddx=None) -> _Jet:
    """Forward-mode (Taylor) propagation through ``Linear -> act -> ... -> Linear``."""
    layers = linear_layers(net)
    slopes, curvatures = [], []
    for lin in layers[:-1]:
        h = x @ lin.weight.T + lin.bias
        dh = dx @ lin.weight.T
        x, s1, s2 = act(h)
        dx = s1 * dh
        if ddx is not None:
            ddx = s2 * dh * dh + s1 * (ddx @ lin.weight.T)
        slopes.append(s1)
        curvatures.append(s2 * dh)
    W, b = layers[-1].weight, layers[-1].bias
    return _Jet(x @ W.T + b, dx @ W.T, None if ddx is None else ddx @ W.T, slopes, curvatures)


def _mlp_pullback(net, jet: _Jet, cotangent):
    """Vector-Jacobian product c^T dy/dx of an evaluated MLP, (B, out) -> (B, in)."""
    layers = linear_layers(net)
    g = cotangent @ layers[-1].weight
    for lin, s1 in zip(reversed(layers[:-1]), reversed(jet.slopes)):
        g = (g * s1) @ lin.weight
    return g


def _mlp_grad_hvp(net, act, x, v):
    """Gradient of a scalar MLP and its Hessian-vector product along v, (B, in) each.

    Forward-over-reverse by hand: the reverse pass of the gradient, differentiated
    along the forward tangent v.
    """
    layers = linear_layers(net)
    jet = _mlp_jet(net, act, x, v)
    g = layers[-1].weight.expand(x.shape[0], -1)
    dg = torch.zeros_like(g)
    for lin, s1, s2_dh in zip(reversed(layers[:-1]), reversed(jet.slopes), reversed(jet.curvatures)):
        g, dg = (g * s1) @ lin.weight, (dg * s1 + g * s2_dh) @ lin.weight
    return g, dg


def potential_grad_hvp(model: LLNN, act, z, v):
    """grad V / energy_scale and its Hessian times v, (B, m) each: the network P and the
    polynomial part (``model.potential_degree``) together."""
    g, hv = _mlp_grad_hvp(model.potential, act, z, v)
    if model.cfg.potential_degree:
        pg, phv = model.polynomial_grad_hvp(z, v)
        g, hv = g + pg, hv + phv
    return g, hv


# --------------------------------------------------------------------------- fast path
def latent_kinematics(model: LLNN, q, qdot, qddot):
    """z, zdot = J qdot and zddot = J qddot + qdot^T (d2z/dq2) qdot (eqs. 3-7).

    Returns
    -------
    z, zdot, zddot : (B, m) tensors
    jet : the encoder's evaluation, for :func:`project_force`
    """
    act = _activation_derivatives(model.cfg.activation)
    s = model.q_scale
    jet = _mlp_jet(model.encoder, act, (q - model.q_shift) / s, qdot / s, qddot / s)
    return jet.y, jet.dy, jet.ddy, jet


def project_force(model: LLNN, jet: _Jet, f_z):
    """f_q = J^T f_z (paper eq. 14), one reverse pass of the encoder, (B, m) -> (B, n)."""
    return _mlp_pullback(model.encoder, jet, f_z) / model.q_scale


def latent_force(model: LLNN, z, zdot, zddot):
    """The latent force f_z of paper eq. 13, (B, m) each -> (B, m)."""
    act = _activation_derivatives(model.cfg.activation)
    es = model.energy_scale
    dV, HV_zdot = potential_grad_hvp(model, act, z, zdot)
    if model.cfg.kinetic == "structured":
        inertial_mixed, HT_zdot, dT_dz = _structured_kinetic_terms(model, act, z, zdot, zddot)
    else:
        inertial_mixed, HT_zdot, dT_dz = _mlp_kinetic_terms(model, act, z, zdot, zddot)
    if model.cfg.damping == "hessian":
        damping = model.alpha * HT_zdot + es * model.beta * HV_zdot
    else:
        damping = zdot @ reference_damping(model)
        if model.cfg.damping_size:
            damping = damping + model.learned_damping_force(z, zdot)
    return inertial_mixed - dT_dz + es * dV + damping


def reference_matrices(model: LLNN):
    """H_T and H_V at the reference configuration z0 = encode(0), zdot = 0: (m, m) each,
    symmetric (the latent mass and linear stiffness there)."""
    act = _activation_derivatives(model.cfg.activation)
    m = model.cfg.m
    z0 = model.encode(model.q_shift.new_zeros(1, model.cfg.n))
    _, HV = potential_grad_hvp(model, act, z0.expand(m, m), torch.eye(m, dtype=z0.dtype, device=z0.device))
    return latent_mass(model, z0, torch.zeros_like(z0))[0], model.energy_scale * 0.5 * (HV + HV.T)


def reference_damping(model: LLNN):
    """C0 = alpha H_T(z0) + beta H_V(z0), z0 = encode(0): the constant damping matrix of
    ``model.damping = "reference"`` (and the paper's law at z0), (m, m), symmetric."""
    HT, HV = reference_matrices(model)
    return model.alpha * HT + model.beta * HV


def _structured_kinetic_terms(model: LLNN, act, z, zdot, zddot):
    """H_T zddot + (d2T/dzdot dz) zdot, H_T zdot and dT/dz for T = 1/2 zdot^T W(z) zdot.

    W = ks (L L^T + eps I) in closed form (ks = kinetic_scale); dL/dt = dL[zdot] from one jvp of the
    Cholesky network; dT/dz from one reverse pass of it.
    """
    es, eps, m = model.kinetic_scale, model.cfg.mass_epsilon, model.cfg.m
    rows, cols = model._tril_rows, model._tril_cols
    diag = rows == cols
    jet = _mlp_jet(model.kinetic, act, z, zdot)
    sig = torch.sigmoid(jet.y)
    l = torch.where(diag, torch.nn.functional.softplus(jet.y), jet.y)
    dl = torch.where(diag, sig * jet.dy, jet.dy)
    L = l.new_zeros(*l.shape[:-1], m, m)
    L[..., rows, cols] = l
    dL = dl.new_zeros(*dl.shape[:-1], m, m)
    dL[..., rows, cols] = dl

    def mv(A, v):
        return (A @ v[..., None])[..., 0]

    def mtv(A, v):
        return (v[..., None, :] @ A)[..., 0, :]

    Lt_zdot = mtv(L, zdot)
    inertial = mv(L, mtv(L, zddot)) + eps * zddot
    HT_zdot = mv(L, Lt_zdot) + eps * zdot
    mixed = mv(dL, Lt_zdot) + mv(L, mtv(dL, zdot))  # (dW/dt) zdot / es
    # T = es/2 |L^T zdot|^2 + const(z): dT/dL_ij = es zdot_i (L^T zdot)_j
    dT_dl = (zdot[..., :, None] * Lt_zdot[..., None, :])[..., rows, cols]
    dT_dz = _mlp_pullback(model.kinetic, jet, torch.where(diag, sig * dT_dl, dT_dl))
    return es * (inertial + mixed), es * HT_zdot, es * dT_dz


def _mlp_kinetic_terms(model: LLNN, act, z, zdot, zddot):
    """The same three terms for an unconstrained T(z, zdot) network.

    With x = [z; zdot] and g = grad_x T, the Hessian-vector product along
    [zdot; zddot] gives H_T zddot + (d2T/dzdot dz) zdot in its lower half, the one
    along [0; zdot] gives H_T zdot; both in one call, stacked along the batch.
    """
    m, B = model.cfg.m, z.shape[0]
    x = torch.cat([z, zdot], dim=-1)
    tangents = torch.cat(
        [torch.cat([zdot, zddot], dim=-1), torch.cat([torch.zeros_like(zdot), zdot], dim=-1)]
    )
    g, Hx = _mlp_grad_hvp(model.kinetic, act, torch.cat([x, x]), tangents)
    es = model.kinetic_scale
    return es * Hx[:B, m:], es * Hx[B:, m:], es * g[:B, :m]


def physical_force(model: LLNN, q, qdot, qddot):
    """Reconstruction and predicted physical force of a batch (fast path).

    Parameters
    ----------
    q, qdot, qddot : (B, n) tensors

    Returns
    -------
    q_hat : (B, n) tensor
        decode(encode(q)).
    f_q : (B, n) tensor
        J^T f_z (paper eq. 14).
    """
    z, zdot, zddot, jet = latent_kinematics(model, q, qdot, qddot)
    f_q = project_force(model, jet, latent_force(model, z, zdot, zddot))
    return model.decode(z), f_q


# --------------------------------------------------------------------------- literal Algorithm 1
def _rows_jacobian(y, x):
    """Per-sample Jacobian dy/dx of a row-wise map, y (B, k), x (B, l) -> (B, k, l)."""
    rows = [torch.autograd.grad(y[:, i].sum(), x, create_graph=True)[0] for i in range(y.shape[1])]
    return torch.stack(rows, dim=1)


def physical_force_literal(model: LLNN, q, qdot, qddot):
    """Algorithm 1, steps 3-12, with every matrix formed; same outputs as :func:`physical_force`."""
    q = q.detach().clone().requires_grad_(True)
    z = model.encode(q)  # 3
    q_hat = model.decode(z)  # 4
    J = _rows_jacobian(z, q)  # 5: (B, m, n)
    H = torch.stack([_rows_jacobian(J[:, i, :], q) for i in range(J.shape[1])], dim=1)  # (B, m, n, n)
    zdot = torch.einsum("bij,bj->bi", J, qdot)  # 6
    zddot = torch.einsum("bij,bj->bi", J, qddot) + torch.einsum("bijk,bj,bk->bi", H, qdot, qdot)  # 7
    T = model.T(z, zdot).sum()  # 8
    V = model.V(z).sum()
    dT_dzdot, dT_dz = torch.autograd.grad(T, (zdot, z), create_graph=True)  # 9
    dV = torch.autograd.grad(V, z, create_graph=True)[0]
    H_T = _rows_jacobian(dT_dzdot, zdot)
    H_V = _rows_jacobian(dV, z)
    T_zdot_z = _rows_jacobian(dT_dzdot, z)  # [i, j] = d2T / dzdot_i dz_j
    mv = lambda A, v: torch.einsum("bij,bj->bi", A, v)
    C = model.alpha * H_T + model.beta * H_V
    if model.cfg.damping != "hessian":  # the same combination at z0 = encode(0), zdot = 0
        z0 = model.encode(q.new_zeros(1, q.shape[1]))
        zd0 = z0.new_zeros(z0.shape).requires_grad_(True)
        dV0 = torch.autograd.grad(model.V(z0).sum(), z0, create_graph=True)[0]
        dT0 = torch.autograd.grad(model.T(z0, zd0).sum(), zd0, create_graph=True)[0]
        C = model.alpha * _rows_jacobian(dT0, zd0) + model.beta * _rows_jacobian(dV0, z0)
    if model.cfg.damping == "constant":
        C = C + model.damping_P()
    elif model.cfg.damping == "quadratic":  # + G^T P G with G = d[z; k(z)]/dz formed
        G = _rows_jacobian(torch.cat([z, model.features(z)], dim=-1), z)
        C = C + G.transpose(1, 2) @ model.damping_P() @ G
    f_z = (  # 10
        mv(H_T, zddot)
        + mv(C.expand(H_T.shape), zdot)
        + dV
        + mv(T_zdot_z, zdot)
        - dT_dz
    )
    f_q = torch.einsum("bij,bi->bj", J, f_z)  # 11-12
    return q_hat, f_q


# --------------------------------------------------------------------------- the loss
@dataclasses.dataclass(frozen=True)
class LossScales:
    """Residual normalization of eq. 17 (a training choice, not part of the model).

    The reconstruction residual of DOF i is divided by ``q_scale[i]`` and the force
    residual by the scalar ``f_scale`` (a scalar, since a DOF may carry no force at
    all, e.g. DOFs 1-4 of five-dof). ``q_scale = 1, f_scale = 1`` is eq. 17 in
    physical units. Both terms are means over the batch and the DOFs.
    """

    q_scale: torch.Tensor  # (n,)
    f_scale: float

    @classmethod
    def unit(cls, n: int, dtype=torch.float64) -> "LossScales":
        return cls(torch.ones(n, dtype=dtype), 1.0)


@dataclasses.dataclass(frozen=True)
class LossTerms:
    """total = recon + lam * force (paper eq. 17), scalar tensors."""

    total: torch.Tensor
    recon: torch.Tensor
    force: torch.Tensor


def consistent_force(model: LLNN, q, f):
    """J_enc^T J_dec^T f at z = encode(q), (B, n) each -> (B, n), not differentiated.

    The physical force as the latent ODE of Algorithm 2 sees it (J_dec^T f), brought
    back to the DOFs the way eq. 14 brings f_z (J_enc^T), so that the force term of
    ``projection = "consistent"`` fits the model that is simulated.
    """
    with torch.no_grad():
        s = model.q_scale
        jet = _mlp_jet(model.encoder, _activation_derivatives(model.cfg.activation),
                       (q - model.q_shift) / s, torch.zeros_like(q))
        return project_force(model, jet, latent_input(model, jet.y, f))


def loss_terms(
    model: LLNN, q, qdot, qddot, f, lam: float, scales: LossScales, literal: bool = False,
    projection: str = "paper",
) -> LossTerms:
    """Eq. 17 on a batch (B, n); ``literal=True`` uses :func:`physical_force_literal`;
    ``projection = "consistent"`` fits f_q to :func:`consistent_force` instead of f."""
    q_hat, f_q = (physical_force_literal if literal else physical_force)(model, q, qdot, qddot)
    if projection == "consistent":
        f = consistent_force(model, q, f)
    recon = (((q_hat - q) / scales.q_scale) ** 2).mean()
    force = (((f_q - f) / scales.f_scale) ** 2).mean()
    return LossTerms(recon + lam * force, recon, force)


# --------------------------------------------------------------------------- latent dynamics
def latent_mass(model: LLNN, z, zdot):
    """H_T = d2T/dzdot2, (B, m), (B, m) -> (B, m, m): W(z) in closed form, or m HVPs."""
    if model.cfg.kinetic == "structured":
        return model.W(z)
    m, B = model.cfg.m, z.shape[0]
    act = _activation_derivatives(model.cfg.activation)
    x = torch.cat([z, zdot], dim=-1).repeat(m, 1)
    eye = torch.eye(m, dtype=z.dtype, device=z.device)
    tangents = torch.cat([torch.zeros(m * B, m, dtype=z.dtype), eye.repeat_interleave(B, 0)], -1)
    _, Hx = _mlp_grad_hvp(model.kinetic, act, x, tangents)
    return model.kinetic_scale * Hx[:, m:].reshape(m, B, m).permute(1, 2, 0)


def decode_state(model: LLNN, z, zdot):
    """q = decode(z) and qdot = J_dec zdot (Algorithm 2, step 16), (B, m) -> (B, n) each."""
    jet = _mlp_jet(model.decoder, _activation_derivatives(model.cfg.activation), z, zdot)
    y, dy = jet.y, jet.dy
    if model.cfg.manifold == "quadratic":
        y, dy = y + model.features(z) @ model.manifold.T, dy + model.features_tangent(z, zdot) @ model.manifold.T
    return model.q_shift + model.q_scale * y, model.q_scale * dy


def latent_input(model: LLNN, z, f_q):
    """f_z = J_dec^T f_q (Algorithm 2, step 10), (B, m), (B, n) -> (B, m)."""
    jet = _mlp_jet(model.decoder, _activation_derivatives(model.cfg.activation), z, torch.zeros_like(z))
    g = model.q_scale * f_q
    f_z = _mlp_pullback(model.decoder, jet, g)
    if model.cfg.manifold == "quadratic":
        f_z = f_z + model.features_pullback(z, g @ model.manifold)
    return f_z
