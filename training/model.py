"""The L-LNN as a torch module: encoder, decoder, potential V(z), kinetic T(z, zdot).

This module fixes the model's mathematics, which the symbolic rebuild
(``llnn_sym.rom``) reproduces exactly from the saved arrays:

    encode(q)  = E((q - q_shift) / q_scale)                       z (m,)
    decode(z)  = q_shift + q_scale * D(z)                         q (n,)
    V(z)       = energy_scale * P(z)
    structured T:  W(z) = energy_scale * (L(z) L(z)^T + eps I),   T = 1/2 zdot^T W(z) zdot
                   L lower triangular, filled from the m(m+1)/2 outputs of the MLP K(z)
                   in ``numpy.tril_indices(m)`` order, its diagonal through softplus
    mlp T:         T(z, zdot) = energy_scale * K([z; zdot])
    Rayleigh:      C = alpha H_T + beta H_V                        (paper eq. 13)
                   or, with damping = "reference", that matrix at z0 = encode(0), zdot = 0

Every MLP is ``Linear -> act -> ... -> Linear`` (the activation after each hidden
layer, none after the last). Saved arrays (see :func:`weight_arrays`):

    {encoder,decoder,potential,kinetic}.layers.{i}.weight   (out, in)
    {encoder,decoder,potential,kinetic}.layers.{i}.bias     (out,)
    normalization.q_shift (n,), normalization.q_scale (n,), normalization.energy_scale ()
    damping.alpha (), damping.beta ()                       effective values
"""
from __future__ import annotations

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
        # alpha = softplus(raw) >= 0 and beta likewise: Rayleigh damping dissipates where H_V >= 0.
        self.alpha_raw = nn.Parameter(torch.tensor(_inv_softplus(0.05)))
        self.beta_raw = nn.Parameter(torch.tensor(_inv_softplus(0.05)))
        rows, cols = np.tril_indices(m)
        self.register_buffer("_tril_rows", torch.as_tensor(rows), persistent=False)
        self.register_buffer("_tril_cols", torch.as_tensor(cols), persistent=False)

    # ------------------------------------------------------------------ pieces
    @property
    def alpha(self) -> torch.Tensor:
        return nn.functional.softplus(self.alpha_raw)

    @property
    def beta(self) -> torch.Tensor:
        return nn.functional.softplus(self.beta_raw)

    def set_normalization(self, q_shift, q_scale, energy_scale: float) -> None:
        """Fix the affine maps that let the networks see O(1) numbers."""
        self.q_shift.copy_(torch.as_tensor(q_shift, dtype=self.q_shift.dtype))
        self.q_scale.copy_(torch.as_tensor(q_scale, dtype=self.q_scale.dtype))
        self.energy_scale.fill_(float(energy_scale))

    def encode(self, q: torch.Tensor) -> torch.Tensor:
        """z = encode(q), (..., n) -> (..., m)."""
        return self.encoder((q - self.q_shift) / self.q_scale)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """q_hat = decode(z), (..., m) -> (..., n)."""
        return self.q_shift + self.q_scale * self.decoder(z)

    def V(self, z: torch.Tensor) -> torch.Tensor:
        """Potential energy, (..., m) -> (...)."""
        return self.energy_scale * self.potential(z)[..., 0]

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
        return self.energy_scale * (L @ L.transpose(-1, -2) + self.cfg.mass_epsilon * eye)

    def T(self, z: torch.Tensor, zdot: torch.Tensor) -> torch.Tensor:
        """Kinetic energy, (..., m), (..., m) -> (...)."""
        if self.cfg.kinetic == "structured":
            return 0.5 * torch.einsum("...i,...ij,...j->...", zdot, self.W(z), zdot)
        return self.energy_scale * self.kinetic(torch.cat([z, zdot], dim=-1))[..., 0]


def weight_arrays(model: LLNN) -> dict[str, np.ndarray]:
    """The saved arrays of a model, named as in this module's docstring (float64 copies)."""
    out: dict[str, np.ndarray] = {}
    for name in ("encoder", "decoder", "potential", "kinetic"):
        for i, lin in enumerate(linear_layers(getattr(model, name))):
            out[f"{name}.layers.{i}.weight"] = lin.weight.detach().double().numpy().copy()
            out[f"{name}.layers.{i}.bias"] = lin.bias.detach().double().numpy().copy()
    out["normalization.q_shift"] = model.q_shift.double().numpy().copy()
    out["normalization.q_scale"] = model.q_scale.double().numpy().copy()
    out["normalization.energy_scale"] = model.energy_scale.double().numpy().copy()
    out["damping.alpha"] = model.alpha.detach().double().numpy().copy()
    out["damping.beta"] = model.beta.detach().double().numpy().copy()
    return out


def _inv_softplus(y: float) -> float:
    return math.log(math.expm1(y))


def load_weight_arrays(model: LLNN, arrays: dict[str, np.ndarray]) -> LLNN:
    """Set a model's weights from :func:`weight_arrays` output (the inverse map)."""
    expected = weight_arrays(model)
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
        model.set_normalization(
            arrays["normalization.q_shift"],
            arrays["normalization.q_scale"],
            float(arrays["normalization.energy_scale"]),
        )
        model.alpha_raw.fill_(_inv_softplus(float(arrays["damping.alpha"])))
        model.beta_raw.fill_(_inv_softplus(float(arrays["damping.beta"])))
    return model
