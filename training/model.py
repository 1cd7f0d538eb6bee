"""The L-LNN as a torch module: encoder, decoder, potential V(z), kinetic T(z, zdot).

This module fixes the model's mathematics, which the symbolic rebuild
(``llnn_sym.rom``) reproduces exactly from the saved arrays:

    encode(q)  = E((q - q_shift) / q_scale)                       z (m,)
    decode(z)  = q_shift + q_scale * D(z)                         q (n,)
    V(z)       = energy_scale * (P(z) + V_poly(z)),  V_poly = sum_{d<=D} T_d[z, ..., z] / d!
                 (D = potential_degree; none for D = 0; T_d symmetric, llnn_sym.polynomial)
    structured T:  W(z) = kinetic_scale * (L(z) L(z)^T + eps I),  T = 1/2 zdot^T W(z) zdot
                   L lower triangular, filled from the m(m+1)/2 outputs of the MLP K(z)
                   in ``numpy.tril_indices(m)`` order, its diagonal through softplus
    mlp T:         T(z, zdot) = kinetic_scale * K([z; zdot])
                   (kinetic_scale = energy_scale unless train.init = "fit" sets it from
                   the fitted mass, so that L is of order one for fast structures)
    Rayleigh:      C = alpha H_T + beta H_V                        (paper eq. 13)
                   or, with damping = "reference", that matrix at z0 = encode(0), zdot = 0
    manifold = "quadratic":  D(z) = D_lin(z) + Theta k(z), k(z) = [z_i z_j]_{i<=j} (p,)
                   (llnn_sym.manifold; Theta fixed from the training data with train.pod)
    damping = "quadratic":   C(z) = C_ref + G(z)^T P G(z), G = d[z; k(z)]/dz,
                   C_ref the "reference" matrix, P = damping_scale * L L^T ((m+p, m+p), L
                   lower triangular)
    damping = "constant":    C = C_ref + P, P = damping_scale * L L^T (m, m) (G = I)

Every MLP is ``Linear -> act -> ... -> Linear`` (the activation after each hidden
layer, none after the last). Saved arrays (see :func:`weight_arrays`):

    {encoder,decoder,potential,kinetic}.layers.{i}.weight   (out, in)
    {encoder,decoder,potential,kinetic}.layers.{i}.bias     (out,)
    potential.polynomial.{d} (m,)*d                         T_d, d = 1..D, symmetric
    normalization.q_shift (n,), normalization.q_scale (n,), normalization.energy_scale (),
    normalization.kinetic_scale () (optional in saved folders: energy_scale if absent)
    damping.alpha (), damping.beta ()                       effective values
    decoder.manifold (n, p)                                 Theta (manifold = "quadratic")
    damping.factor (s, s), normalization.damping_scale ()   L, its scale (damping = "quadratic": s = m+p;
                                                            "constant": s = m)
"""
from __future__ import annotations

import itertools
import math

import numpy as np
import torch
from torch import nn

from llnn_sym.architecture import ModelConfig
from llnn_sym.errors import ConfigError

ACTIVATIONS = {
    "gelu": lambda: nn.GELU(approximate="none"),
    "elu": nn.ELU,
    "softplus": nn.Softplus,  # beta = 1, threshold = 20
    "tanh": nn.Tanh,
}


def mlp(sizes: list[int], activation: str) -> nn.Sequential:
    """``Linear(sizes[0], sizes[1]) -> act -> ... -> Linear(.., sizes[-1])``, Xavier-uniform."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        lin = nn.Linear(a, b)
        nn.init.xavier_uniform_(lin.weight)
        nn.init.zeros_(lin.bias)
        layers.append(lin)
        if i < len(sizes) - 2:
            layers.append(ACTIVATIONS[activation]())
    return nn.Sequential(*layers)


def linear_layers(net: nn.Sequential) -> list[nn.Linear]:
    return [l for l in net if isinstance(l, nn.Linear)]


class LLNN(nn.Module):
    """Latent-Lagrangian neural network (paper section 2).

    Batched calls take leading batch dimensions: q (..., n), z (..., m).
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        for net in ("encoder", "decoder", "potential", "kinetic"):
            setattr(self, net, mlp(cfg.layer_sizes(net), cfg.activation))
        n, m = cfg.n, cfg.m
        self.register_buffer("q_shift", torch.zeros(n))
        self.register_buffer("q_scale", torch.ones(n))
        self.register_buffer("energy_scale", torch.tensor(1.0))
        self.register_buffer("kinetic_scale", torch.tensor(1.0))
        # alpha = softplus(raw) >= 0 and beta likewise: Rayleigh damping dissipates where H_V >= 0.
        self.alpha_raw = nn.Parameter(torch.tensor(_inv_softplus(0.05)))
        self.beta_raw = nn.Parameter(torch.tensor(_inv_softplus(0.05)))
        # the polynomial part of V, raw tensors (used symmetrized), zero at initialization
        self.polynomial = nn.ParameterList(
            [nn.Parameter(torch.zeros((m,) * d)) for d in range(1, cfg.potential_degree + 1)])
        rows, cols = np.tril_indices(m)
        self.register_buffer("_tril_rows", torch.as_tensor(rows), persistent=False)
        self.register_buffer("_tril_cols", torch.as_tensor(cols), persistent=False)
        rows, cols = np.triu_indices(m)
        self.register_buffer("_quad_rows", torch.as_tensor(rows), persistent=False)
        self.register_buffer("_quad_cols", torch.as_tensor(cols), persistent=False)
        p = rows.size
        if cfg.manifold == "quadratic":
            self.register_buffer("manifold", torch.zeros(n, p))
        if cfg.damping_size:
            self.damping_factor = nn.Parameter(torch.zeros(cfg.damping_size, cfg.damping_size))
            self.register_buffer("damping_scale", torch.tensor(1.0))

    # ------------------------------------------------------------------ pieces
    @property
    def alpha(self) -> torch.Tensor:
        return nn.functional.softplus(self.alpha_raw)

    @property
    def beta(self) -> torch.Tensor:
        return nn.functional.softplus(self.beta_raw)

    def set_normalization(self, q_shift, q_scale, energy_scale: float, kinetic_scale: float | None = None) -> None:
        """Fix the affine maps that let the networks see O(1) numbers."""
        self.q_shift.copy_(torch.as_tensor(q_shift, dtype=self.q_shift.dtype))
        self.q_scale.copy_(torch.as_tensor(q_scale, dtype=self.q_scale.dtype))
        self.energy_scale.fill_(float(energy_scale))
        self.kinetic_scale.fill_(float(energy_scale if kinetic_scale is None else kinetic_scale))

    def encode(self, q: torch.Tensor) -> torch.Tensor:
        """z = encode(q), (..., n) -> (..., m)."""
        return self.encoder((q - self.q_shift) / self.q_scale)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """q_hat = decode(z), (..., m) -> (..., n)."""
        out = self.decoder(z)
        if self.cfg.manifold == "quadratic":
            out = out + self.features(z) @ self.manifold.T
        return self.q_shift + self.q_scale * out

    # the quadratic features k(z) = [z_i z_j]_{i <= j} of the manifold and the damping law
    def features(self, z: torch.Tensor) -> torch.Tensor:
        """k(z), (..., m) -> (..., p)."""
        return z[..., self._quad_rows] * z[..., self._quad_cols]

    def features_tangent(self, z: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """(dk/dz) v, (..., m) each -> (..., p)."""
        r, c = self._quad_rows, self._quad_cols
        return z[..., r] * v[..., c] + v[..., r] * z[..., c]

    def features_pullback(self, z: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        """(dk/dz)^T g, (..., m), (..., p) -> (..., m)."""
        r, c = self._quad_rows, self._quad_cols
        out = torch.zeros_like(z)
        return out.index_add(-1, r, g * z[..., c]).index_add(-1, c, g * z[..., r])

    def damping_P(self) -> torch.Tensor:
        """P = damping_scale * L L^T, (s, s) (``cfg.damping_size``); "quadratic" and "constant" only."""
        L = torch.tril(self.damping_factor)
        return self.damping_scale * (L @ L.T)

    def learned_damping_force(self, z: torch.Tensor, zdot: torch.Tensor) -> torch.Tensor:
        """G(z)^T P G(z) zdot, (..., m) each -> (..., m): G = d[z; k(z)]/dz ("quadratic"), I ("constant")."""
        if self.cfg.damping == "constant":
            return zdot @ self.damping_P()
        m = self.cfg.m
        y = torch.cat([zdot, self.features_tangent(z, zdot)], dim=-1) @ self.damping_P()
        return y[..., :m] + self.features_pullback(z, y[..., m:])

    def V(self, z: torch.Tensor) -> torch.Tensor:
        """Potential energy, (..., m) -> (...)."""
        return self.energy_scale * (self.potential(z)[..., 0] + self.polynomial_value(z))

    def polynomial_tensors(self) -> list[torch.Tensor]:
        """The symmetric tensors T_1..T_D of the polynomial part of V (in energy_scale units)."""
        return [symmetrize(T) for T in self.polynomial]

    def polynomial_value(self, z: torch.Tensor) -> torch.Tensor:
        """V_poly(z) / energy_scale, (..., m) -> (...); 0 without a polynomial part."""
        out = z.new_zeros(z.shape[:-1])
        letters = "ijkl"
        for d, T in enumerate(self.polynomial_tensors(), start=1):
            spec = ",".join(f"...{c}" for c in letters[:d]) + f",{letters[:d]}->..."
            out = out + torch.einsum(spec, *([z] * d), T) / math.factorial(d)
        return out

    def polynomial_grad_hvp(self, z: torch.Tensor, v: torch.Tensor):
        """Gradient of V_poly / energy_scale and its Hessian times v, (B, m) each -> (B, m) each."""
        g, hv = torch.zeros_like(z), torch.zeros_like(z)
        for d, T in enumerate(self.polynomial_tensors(), start=1):
            if d == 1:
                g = g + T
            elif d == 2:
                g, hv = g + z @ T, hv + v @ T
            elif d == 3:
                g = g + 0.5 * torch.einsum("bi,bj,ijk->bk", z, z, T)
                hv = hv + torch.einsum("bi,bj,ijk->bk", z, v, T)
            else:
                g = g + torch.einsum("bi,bj,bk,ijkl->bl", z, z, z, T) / 6
                hv = hv + 0.5 * torch.einsum("bi,bj,bk,ijkl->bl", z, z, v, T)
        return g, hv

    def cholesky(self, z: torch.Tensor) -> torch.Tensor:
        """Lower-triangular factor L(z), (..., m) -> (..., m, m); structured T only."""
        m = self.cfg.m
        out = self.kinetic(z)
        diag = self._tril_rows == self._tril_cols
        out = torch.where(diag, nn.functional.softplus(out), out)
        L = out.new_zeros(*out.shape[:-1], m, m)
        L[..., self._tril_rows, self._tril_cols] = out
        return L

    def W(self, z: torch.Tensor) -> torch.Tensor:
        """Latent mass matrix W(z) (..., m, m), symmetric positive definite; structured T only."""
        L = self.cholesky(z)
        eye = torch.eye(self.cfg.m, dtype=z.dtype, device=z.device)
        return self.kinetic_scale * (L @ L.transpose(-1, -2) + self.cfg.mass_epsilon * eye)

    def T(self, z: torch.Tensor, zdot: torch.Tensor) -> torch.Tensor:
        """Kinetic energy, (..., m), (..., m) -> (...)."""
        if self.cfg.kinetic == "structured":
            return 0.5 * torch.einsum("...i,...ij,...j->...", zdot, self.W(z), zdot)
        return self.kinetic_scale * self.kinetic(torch.cat([z, zdot], dim=-1))[..., 0]


def weight_arrays(model: LLNN) -> dict[str, np.ndarray]:
    """The saved arrays of a model, named as in this module's docstring (float64 copies)."""
    out: dict[str, np.ndarray] = {}
    for name in ("encoder", "decoder", "potential", "kinetic"):
        for i, lin in enumerate(linear_layers(getattr(model, name))):
            out[f"{name}.layers.{i}.weight"] = lin.weight.detach().double().numpy().copy()
            out[f"{name}.layers.{i}.bias"] = lin.bias.detach().double().numpy().copy()
    for d, T in enumerate(model.polynomial_tensors(), start=1):
        out[f"potential.polynomial.{d}"] = T.detach().double().numpy().copy()
    out["normalization.q_shift"] = model.q_shift.double().numpy().copy()
    out["normalization.q_scale"] = model.q_scale.double().numpy().copy()
    out["normalization.energy_scale"] = model.energy_scale.double().numpy().copy()
    out["normalization.kinetic_scale"] = model.kinetic_scale.double().numpy().copy()
    out["damping.alpha"] = model.alpha.detach().double().numpy().copy()
    out["damping.beta"] = model.beta.detach().double().numpy().copy()
    if model.cfg.manifold == "quadratic":
        out["decoder.manifold"] = model.manifold.double().numpy().copy()
    if model.cfg.damping_size:
        out["damping.factor"] = torch.tril(model.damping_factor).detach().double().numpy().copy()
        out["normalization.damping_scale"] = model.damping_scale.double().numpy().copy()
    return out


def symmetrize(T: torch.Tensor) -> torch.Tensor:
    """The mean of T over all permutations of its axes."""
    perms = list(itertools.permutations(range(T.dim())))
    return sum(T.permute(p) for p in perms) / len(perms)


def _inv_softplus(y: float) -> float:
    return math.log(math.expm1(y))


def load_weight_arrays(model: LLNN, arrays: dict[str, np.ndarray]) -> LLNN:
    """Set a model's weights from :func:`weight_arrays` output (the inverse map)."""
    expected = weight_arrays(model)
    arrays = {"normalization.kinetic_scale": arrays.get("normalization.energy_scale"), **arrays}  # older runs
    missing = sorted(set(expected) - set(arrays))
    if missing:
        raise ConfigError(f"weights are missing arrays: {', '.join(missing)}")
    for key, ref in expected.items():
        if np.shape(arrays[key]) != ref.shape:
            raise ConfigError(
                f"weight {key} has shape {np.shape(arrays[key])}, the config implies {ref.shape}"
            )
        if not np.all(np.isfinite(arrays[key])):
            raise ConfigError(f"weight {key} has non-finite values (NaN or inf)")
    for key in ("damping.alpha", "damping.beta"):  # softplus outputs: inverted below
        if not float(arrays[key]) > 0:
            raise ConfigError(f"weight {key} = {float(arrays[key]):g}: an L-LNN's Rayleigh damping "
                              "coefficients are positive")
    with torch.no_grad():
        for name in ("encoder", "decoder", "potential", "kinetic"):
            for i, lin in enumerate(linear_layers(getattr(model, name))):
                lin.weight.copy_(torch.as_tensor(arrays[f"{name}.layers.{i}.weight"]))
                lin.bias.copy_(torch.as_tensor(arrays[f"{name}.layers.{i}.bias"]))
        for d, T in enumerate(model.polynomial, start=1):
            T.copy_(torch.as_tensor(arrays[f"potential.polynomial.{d}"]))
        model.set_normalization(
            arrays["normalization.q_shift"],
            arrays["normalization.q_scale"],
            float(arrays["normalization.energy_scale"]),
            float(arrays["normalization.kinetic_scale"]),
        )
        model.alpha_raw.fill_(_inv_softplus(float(arrays["damping.alpha"])))
        model.beta_raw.fill_(_inv_softplus(float(arrays["damping.beta"])))
        if model.cfg.manifold == "quadratic":
            model.manifold.copy_(torch.as_tensor(arrays["decoder.manifold"]))
        if model.cfg.damping_size:
            model.damping_factor.copy_(torch.as_tensor(arrays["damping.factor"]))
            model.damping_scale.fill_(float(arrays["normalization.damping_scale"]))
    return model
