"""The architecture of an L-LNN: the one description that training (torch) and the
symbolic rebuild (CasADi) share. Torch-free.

A run folder's ``config.toml`` holds it as its ``[model]`` table, one key per field.
"""
from __future__ import annotations

import dataclasses

from .errors import ConfigError

ACTIVATION_NAMES = ("gelu", "elu", "softplus", "tanh")
KINETIC_VARIANTS = ("structured", "mlp")
DAMPING_VARIANTS = ("hessian", "reference", "constant", "quadratic")
MANIFOLD_VARIANTS = ("linear", "quadratic")
#: most weights and biases of one L-LNN (4 bytes each in float32: 400 MB, before the
#: autograd graphs of its Hessians; the paper's models have 3e4 to 2e5)
MAX_PARAMETERS = 100_000_000


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Architecture of an L-LNN (paper Table 2).

    ``damping`` chooses the damping law: ``hessian`` is the paper's position-dependent
    Rayleigh damping C(z) = alpha H_T(z) + beta H_V(z) (eq. 13); ``reference`` is
    classical Rayleigh damping, the same combination frozen at the reference
    configuration q = 0: C = alpha H_T(z0) + beta H_V(z0) with z0 = encode(0), a
    constant matrix (H_T taken at zdot = 0 for the mlp kinetic energy; for systems
    whose viscous damping does not stiffen with the springs, such as C = c K_linear;
    it dissipates when H_V(z0) is positive semidefinite, e.g. q = 0 a stable equilibrium).
    ``quadratic`` adds to that matrix G(z)^T P G(z), G = d[z; k(z)]/dz with the quadratic
    features k(z) = [z_i z_j]_{i<=j} and a learned positive semidefinite P: exactly the
    constant damping of a finite-element model seen on a quadratic manifold, which grows with
    the amplitude where stiff DOFs follow soft ones (llnn_sym.manifold).
    ``constant`` adds a learned constant positive semidefinite P (m, m) instead (G = I): a
    damping matrix that need not be Rayleigh in the latent coordinates, as a linear structure's
    C = Phi^T C_fe Phi is not alpha M + beta K of a fitted M and K (five-dof: the fitted start
    projected on alpha, beta is 2.7 % off on the validation series, with its own D 0.6 %).

    ``manifold = "quadratic"`` adds Theta k(z) to the decoder (Theta (n, p), fixed from the
    training data's residual off the POD subspace by ``train.pod``): a quadratic manifold
    that carries slaved motion (a von Karman beam's axial displacements) which no linear
    subspace of size m holds; the linear encoder keeps E(D(z)) = z exact.

    ``potential_degree`` D > 0 adds a polynomial part to the potential network,
    V(z) = energy_scale (P(z) + sum_{d<=D} T_d[z, ..., z] / d!) with symmetric tensors T_d
    (:mod:`llnn_sym.polynomial`): exact for the quartic potentials of Duffing chains and
    von Karman structures, and what ``train.init = "fit"`` solves for by least squares.
    """

    n: int
    m: int
    kinetic: str = "structured"
    activation: str = "gelu"
    encoder_depth: int = 1
    encoder_width: int = 64
    decoder_depth: int = 1
    decoder_width: int = 64
    potential_depth: int = 3
    potential_width: int = 128
    kinetic_depth: int = 1
    kinetic_width: int = 128
    mass_epsilon: float = 1e-3
    damping: str = "hessian"
    potential_degree: int = 0
    manifold: str = "linear"

    def __post_init__(self):
        if self.activation == "relu":
            raise ConfigError(
                "model.activation = 'relu' is not allowed: its Hessian is zero, so the mass"
                " and stiffness matrices (second derivatives) would vanish; use gelu, elu,"
                " softplus or tanh"
            )
        if self.activation not in ACTIVATION_NAMES:
            raise ConfigError(
                f"model.activation = {self.activation!r}; expected one of {', '.join(ACTIVATION_NAMES)}"
            )
        if self.kinetic not in KINETIC_VARIANTS:
            raise ConfigError(
                f"model.kinetic = {self.kinetic!r}; expected one of {', '.join(KINETIC_VARIANTS)}"
            )
        if self.damping not in DAMPING_VARIANTS:
            raise ConfigError(
                f"model.damping = {self.damping!r}; expected one of {', '.join(DAMPING_VARIANTS)}"
            )
        if self.manifold not in MANIFOLD_VARIANTS:
            raise ConfigError(
                f"model.manifold = {self.manifold!r}; expected one of {', '.join(MANIFOLD_VARIANTS)}"
            )
        if self.manifold == "quadratic" and self.decoder_depth != 0:
            raise ConfigError("model.manifold = 'quadratic' corrects a linear decoder: set "
                              f"model.decoder_depth = 0 (got {self.decoder_depth}) and train.pod = true")
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            low = 0 if "depth" in f.name or "degree" in f.name else 1
            if f.type == "int" and (not isinstance(v, int) or isinstance(v, bool) or v < low):
                raise ConfigError(f"model.{f.name} must be an integer >= {low}, got {v!r}")
        if self.potential_degree not in (0, 2, 3, 4):
            raise ConfigError(f"model.potential_degree must be 0 (no polynomial part) or 2 to 4, "
                              f"got {self.potential_degree!r}")
        eps = self.mass_epsilon
        if not (isinstance(eps, (int, float)) and not isinstance(eps, bool) and 0 <= eps < float("inf")):
            raise ConfigError(f"model.mass_epsilon must be a finite number >= 0, got {eps!r}")
        if self.m > self.n:
            raise ConfigError(f"model.m = {self.m} exceeds model.n = {self.n}: the latent space of a "
                              "reduced-order model is at most as large as the physical one (E(D(z)) = z)")
        count = self.parameter_count()
        if count > MAX_PARAMETERS:
            raise ConfigError(f"model: the widths and depths give {count:.3g} weights; at most "
                              f"{MAX_PARAMETERS:.0e} (the paper's models have ~1e5)")

    @classmethod
    def from_dict(cls, table: dict, source: str = "[model]") -> "ModelConfig":
        """Build from a ``[model]`` table, naming unknown or missing keys."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(table) - names)
        if unknown:
            raise ConfigError(
                f"{source}: unknown key(s) {', '.join(unknown)}; expected some of {', '.join(sorted(names))}"
            )
        missing = [k for k in ("n", "m") if k not in table]
        if missing:
            raise ConfigError(f"{source}: missing required key(s) {', '.join(missing)}")
        return cls(**table)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @property
    def damping_size(self) -> int:
        """Size of the learned damping matrix P: m + p (``quadratic``, p = m(m+1)/2), m
        (``constant``), 0 (the Rayleigh laws)."""
        p = self.m * (self.m + 1) // 2
        return {"quadratic": self.m + p, "constant": self.m}.get(self.damping, 0)

    def parameter_count(self) -> int:
        """Weights and biases of the four networks (plus alpha and beta)."""
        total = 2 + sum(self.m**d for d in range(1, self.potential_degree + 1))
        total += self.damping_size * (self.damping_size + 1) // 2
        for net in ("encoder", "decoder", "potential", "kinetic"):
            sizes = self.layer_sizes(net)
            total += sum((a + 1) * b for a, b in zip(sizes[:-1], sizes[1:]))
        return total

    def layer_sizes(self, net: str) -> list[int]:
        """Layer widths of one network: ``encoder``, ``decoder``, ``potential`` or ``kinetic``."""
        n, m = self.n, self.m
        inputs = {"encoder": n, "decoder": m, "potential": m,
                  "kinetic": m if self.kinetic == "structured" else 2 * m}
        outputs = {"encoder": m, "decoder": n, "potential": 1,
                   "kinetic": m * (m + 1) // 2 if self.kinetic == "structured" else 1}
        depth, width = getattr(self, f"{net}_depth"), getattr(self, f"{net}_width")
        return [inputs[net], *[width] * depth, outputs[net]]
