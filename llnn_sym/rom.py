"""The trained L-LNN rebuilt as a :class:`MechanicalSystem`, without torch.

From a run's ``[model]`` table and its weight arrays (``model.safetensors``),
:func:`rom_from_arrays` rebuilds the four networks of ``training.model`` as CasADi
expressions with the normalization folded in, so the system takes and returns
physical units:

    encoder  z = E((q - q_shift) / q_scale)          decoder  q = q_shift + q_scale D(z)
                  (model.manifold = "quadratic": D(z) + Theta k(z), llnn_sym.manifold)
    V(z)     = energy_scale (P(z) + V_poly(z))   (V_poly: model.potential_degree, llnn_sym.polynomial)
    structured T: M(z) = kinetic_scale (L(z) L(z)^T + eps I) in closed form
    mlp T:        T(z, zdot) = kinetic_scale K([z; zdot]),  M = d2T/dzdot2
                  (kinetic_scale: energy_scale in runs that do not save it)
    damping       C = alpha M + beta K                       (RayleighDamping, paper eq. 13)
                  or, with model.damping = "reference", that matrix at z0 = encode(0),
                  a constant                                 (ConstantDamping)
                  or, with "quadratic", that constant + G(z)^T P G(z)  (QuadraticDamping)
                  or, with "constant", that constant + P     (ConstantDamping)

Every derived quantity (mass, stiffness, forces, ode, lift, output) then comes
from :class:`MechanicalSystem`. :func:`rom_functions` names them as the exported
folder's contract (``encode(q) -> z``, ``ode(x, u) -> xdot``, ...), and
:func:`load_rom` rebuilds a system from a run or exported folder's data (never from
its ``.casadi`` files, see :mod:`llnn_sym.rom_folder`).
The system's ``params`` hold the metadata: ``alpha``, ``beta``, ``kinetic``
(variant), ``activation``, ``mass_epsilon``, ``damping`` (variant; ``damping_matrix``
(m, m) for ``reference`` and ``quadratic``, ``damping_features`` P for ``quadratic``) and the training normalization
``q_shift``, ``q_scale`` ((n,) arrays, the range the model was trained on),
``energy_scale`` and ``kinetic_scale``.
"""
from __future__ import annotations

import dataclasses
import hashlib
import tomllib
from collections.abc import Iterable, Mapping
from pathlib import Path

import casadi as ca
import numpy as np

from .architecture import ModelConfig
from .errors import ConfigError, ModelFolderError
from .manifold import QuadraticDamping, feature_count, quadratic_features
from .mechanics import ConstantDamping, MechanicalSystem, RayleighDamping
from .nets import mlp_from_arrays, softplus
from .polynomial import array_name, polynomial_expr, polynomial_gradient_and_hvp, symmetrize
from .specs import resolve_run_dir

#: name -> (input names, output names) of every function in an exported ROM folder
CONTRACT: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "encode": (("q",), ("z",)),
    "decode": (("z",), ("q",)),
    "kinetic": (("z", "zdot"), ("T",)),
    "potential": (("z",), ("V",)),
    "mass": (("z", "zdot"), ("M",)),
    "stiffness": (("z",), ("K",)),
    "damping": (("z", "zdot"), ("C",)),
    "latent_force": (("z", "zdot", "zddot"), ("f_z",)),
    "force_q": (("q", "qdot", "qddot"), ("f_q",)),
    "ode": (("x", "u"), ("xdot",)),
    "ode_implicit": (("xdot", "x", "u"), ("res",)),
    "lift": (("q", "qdot"), ("x",)),
    "output": (("x",), ("y",)),
}

#: derivative orders of the exported C library (what it carries: :func:`library_derivatives`):
#: first order of everything a simulation, an estimator or an optimizer differentiates,
#: second order where an MPC's exact Hessian needs it (the dynamics and the decoded output)
DERIVATIVES: dict[str, int] = {"ode": 2, "output": 2, "ode_implicit": 1, "force_q": 1, "lift": 1}
#: above this many physical DOFs the library leaves out force_q's derivatives: its Jacobian is
#: n x 3n (3 million entries at n = 1002: a 48 MB C file that gcc had not compiled after 25 min)
FORCE_Q_DERIVATIVES_MAX_N = 200
#: above this many physical DOFs the library carries no full Jacobian of the functions that take the
#: n-sized force u (:data:`WIDE_INPUT_FUNCTIONS`): at n = 1002, m = 8 they took the compiler from 15
#: to 65 s of CPU; CasADi then forms their Jacobians from ``fwd1_F`` / ``adj1_F``, as fast for a few
#: input columns (an actuator's; benchmarks/RESULTS.md, "Export at n = 1002"), 1.7x slower for all n
FULL_JACOBIAN_MAX_N = 200
WIDE_INPUT_FUNCTIONS = ("ode", "ode_implicit")
#: the derivative functions of a function F, by prefix: (order, how it is made from F), under the
#: names ``casadi.external`` looks up: ``jac_F``, ``fwd1_F``, ``adj1_F``, ``fwd1_adj1_F``
DERIVATIVE_MAKERS = {"jac": (1, lambda f: f.jacobian()), "fwd1": (1, lambda f: f.forward(1)),
                     "adj1": (1, lambda f: f.reverse(1)), "fwd1_adj1": (2, lambda f: f.reverse(1).forward(1))}


def library_derivatives(n: int) -> dict[str, list[str]]:
    """The derivative functions (prefixes of :data:`DERIVATIVE_MAKERS`) the C library of a ROM with n
    physical DOFs carries, per function: those of :data:`DERIVATIVES`' orders, without ``force_q``'s
    above :data:`FORCE_Q_DERIVATIVES_MAX_N` and the full Jacobians of ``ode`` and ``ode_implicit``
    above :data:`FULL_JACOBIAN_MAX_N`."""
    out = {}
    for name, order in DERIVATIVES.items():
        if name == "force_q" and n > FORCE_Q_DERIVATIVES_MAX_N:
            continue
        no_jacobian = name in WIDE_INPUT_FUNCTIONS and n > FULL_JACOBIAN_MAX_N
        out[name] = [k for k, (level, _) in DERIVATIVE_MAKERS.items()
                     if level <= order and not (no_jacobian and k == "jac")]
    return out


ROM_FILE = "rom.json"
WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.toml"


# --------------------------------------------------------------------------- rebuild
def _scalar(arrays: Mapping[str, np.ndarray], key: str) -> float:
    if key not in arrays:
        raise ModelFolderError(f"weights: array {key} is missing")
    value = np.asarray(arrays[key], dtype=float)
    if value.size != 1:
        raise ModelFolderError(f"weights: array {key} has shape {value.shape}, expected a scalar")
    return float(value.reshape(()))


def _array(arrays: Mapping[str, np.ndarray], key: str, shape: tuple[int, ...]) -> np.ndarray:
    if key not in arrays:
        raise ModelFolderError(f"weights: array {key} is missing")
    value = np.asarray(arrays[key], dtype=float)
    if value.shape != shape:
        raise ModelFolderError(f"weights: array {key} has shape {value.shape}, expected {shape}")
    return value


def _vector(arrays: Mapping[str, np.ndarray], key: str, size: int) -> np.ndarray:
    return _array(arrays, key, (size,))


def potential_tensors(config: ModelConfig, arrays: Mapping[str, np.ndarray]) -> list[np.ndarray]:
    """The tensors of V's polynomial part (:mod:`llnn_sym.polynomial`): ``tensors[d - 1]`` is
    T_d (m,) * d, d = 1 .. ``config.potential_degree`` (none for 0), symmetrized (saved so
    already) as the closed-form derivatives and the fit assume.

    Raises
    ------
    ModelFolderError
        If an array ``potential.polynomial.{d}`` is missing or not (m,) * d.
    """
    return [symmetrize(_array(arrays, array_name(d), (config.m,) * d)) for d in range(1, config.potential_degree + 1)]


def cholesky_entries(out, m: int) -> dict:
    """L's nonzero entries {(r, c): expr} from the m(m+1)/2 output rows, tril order, diagonal
    through softplus; for outputs (m(m+1)/2, B) of B states each entry is a (1, B) row."""
    rows, cols = np.tril_indices(m)
    return {(r, c): (softplus(out[k, :]) if r == c else out[k, :]) for k, (r, c) in enumerate(zip(rows, cols))}


def _cholesky_factor(out, m: int):
    """Lower-triangular L from the m(m+1)/2 outputs (:func:`cholesky_entries`)."""
    entries = cholesky_entries(out, m)
    zero = type(out)(1, 1)  # a structural zero
    return ca.vertcat(*[ca.horzcat(*[entries.get((r, c), zero) for c in range(m)]) for r in range(m)])


def rom_from_arrays(
    config: ModelConfig, arrays: Mapping[str, np.ndarray], sym: str = "MX", name: str = "rom"
) -> MechanicalSystem:
    """Rebuild a trained L-LNN as a mechanical system in latent coordinates.

    Parameters
    ----------
    config : ModelConfig
        The run's ``[model]`` table.
    arrays : mapping of str to ndarray
        The saved arrays, named as in ``training.model`` (float64).
    sym : {"MX", "SX"}
        Symbol type of the derived functions.
    name : str

    Returns
    -------
    MechanicalSystem
        m latent coordinates z, n physical coordinates q, with encoder/decoder,
        Rayleigh damping (``config.damping``: on the Hessians, or frozen at z0 = encode(0))
        and, for the structured T, the closed-form mass matrix.

    Raises
    ------
    ModelFolderError
        If an array is missing or does not have the shape the config implies.
    """
    n, m = config.n, config.m
    nets = {
        net: mlp_from_arrays(arrays, net, config.layer_sizes(net), config.activation)
        for net in ("encoder", "decoder", "potential", "kinetic")
    }
    shift = _vector(arrays, "normalization.q_shift", n)
    scale = _vector(arrays, "normalization.q_scale", n)
    if not np.all(scale != 0):
        raise ModelFolderError("weights: array normalization.q_scale has a zero entry")
    energy_scale = _scalar(arrays, "normalization.energy_scale")
    kinetic_scale = (_scalar(arrays, "normalization.kinetic_scale")
                     if "normalization.kinetic_scale" in arrays else energy_scale)  # older runs
    alpha, beta = _scalar(arrays, "damping.alpha"), _scalar(arrays, "damping.beta")
    enc, dec, pot, kin = (nets[k] for k in ("encoder", "decoder", "potential", "kinetic"))

    def encoder(q):
        return enc((q - ca.DM(shift)) * ca.DM(1 / scale))

    p = feature_count(m)
    theta = _array(arrays, "decoder.manifold", (n, p)) if config.manifold == "quadratic" else None

    def decoder(z):
        out = dec(z)
        if theta is not None:
            out = out + ca.mtimes(ca.DM(theta), quadratic_features(z))
        return ca.DM(shift) + ca.DM(scale) * out

    tensors = potential_tensors(config, arrays)

    def potential(z):
        return energy_scale * (pot(z) + polynomial_expr(tensors, z))

    def potential_derivatives(z, v=None, rows=False):  # the network's sweeps fused (nets.MLP.gradient_and_hvp)
        grad, hvp = pot.gradient_and_hvp(z, v, rows)  # z, v (m, B): column by column, layers in either layout
        if tensors:
            poly, poly_hvp = polynomial_gradient_and_hvp(tensors, z, v)
            grad = grad + poly
            hvp = None if v is None else hvp + poly_hvp
        return energy_scale * grad, None if v is None else energy_scale * hvp

    kinetic_energy = mass = None
    if config.kinetic == "structured":
        eye = ca.DM.eye(m) * config.mass_epsilon

        def mass(z):
            L = _cholesky_factor(kin(z), m)
            return kinetic_scale * (ca.mtimes(L, L.T) + eye)

    else:

        def kinetic_energy(z, zdot):
            return kinetic_scale * kin(ca.vertcat(z, zdot))

    system = MechanicalSystem(
        name=name,
        m=m,
        n=n,
        potential=potential,
        potential_derivatives=potential_derivatives,
        kinetic=kinetic_energy,
        mass=mass,
        damping=RayleighDamping(alpha, beta),
        encoder=encoder,
        decoder=decoder,
        sym=sym,
        coordinate_names=tuple(f"z{i + 1}" for i in range(m)),
        physical_names=tuple(f"q{i + 1}" for i in range(n)),
        params=dict(
            alpha=alpha,
            beta=beta,
            kinetic=config.kinetic,
            activation=config.activation,
            mass_epsilon=config.mass_epsilon,
            damping=config.damping,
            q_shift=shift,
            q_scale=scale,
            energy_scale=energy_scale,
            kinetic_scale=kinetic_scale,
        ),
    )
    from .batched import batch_unsupported, batched_linearization, batched_ode  # built on this module

    if batch_unsupported(config) is None:
        system = dataclasses.replace(
            system, ode_batch=lambda batch, rows=False: batched_ode(config, arrays, batch, rows=rows),
            ode_linearization_batch=lambda batch, input_matrix, rows=False: batched_linearization(
                config, arrays, batch, input_matrix, rows))
    if config.damping != "hessian":  # the Rayleigh matrix frozen at z0 = encode(0)
        z0 = system.encode_function(ca.DM.zeros(n))
        C0 = np.array(system.damping_function(z0, ca.DM.zeros(m)))
        law, params = ConstantDamping(C0), {**system.params, "damping_matrix": C0}
        if config.damping_size:
            s = config.damping_size
            L = np.tril(_array(arrays, "damping.factor", (s, s)))
            P = _scalar(arrays, "normalization.damping_scale") * (L @ L.T)
            if config.damping == "constant":  # + P
                law, params = ConstantDamping(C0 + P), {**params, "damping_matrix": C0 + P}
            else:  # + G(z)^T P G(z)
                law, params = QuadraticDamping(C0, P), {**params, "damping_features": P}
        system = dataclasses.replace(system, damping=law, params=params)
    return system


# --------------------------------------------------------------------------- run folders
def read_model_config(run_dir: Path) -> ModelConfig:
    """The ``[model]`` table of ``run_dir/config.toml``."""
    path = Path(run_dir) / CONFIG_FILE
    try:
        table = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ModelFolderError(f"{path} is missing") from None
    except tomllib.TOMLDecodeError as exc:
        raise ModelFolderError(f"{path} is not valid TOML: {exc}") from None
    if not isinstance(table.get("model"), dict):
        raise ConfigError(f"{path}: no [model] table")
    return ModelConfig.from_dict(table["model"], source=f"{path} [model]")


def read_weights(run_dir: Path, data: bytes | None = None) -> dict[str, np.ndarray]:
    """The float64 arrays of ``run_dir/model.safetensors`` (or of its bytes ``data``, read before)."""
    from safetensors.numpy import load

    path = Path(run_dir) / WEIGHTS_FILE
    if data is None and not path.is_file():
        raise ModelFolderError(f"{path} is missing")
    try:
        return {k: np.asarray(v, dtype=float) for k, v in load(path.read_bytes() if data is None else data).items()}
    except Exception as exc:  # safetensors raises its own error types for damaged files
        raise ModelFolderError(f"{path} is corrupted: {exc}") from None


def file_sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def write_random_run(
    path: str | Path,
    config: ModelConfig,
    seed: int = 0,
    q_shift=None,
    q_scale=None,
    alpha: float = 0.1,
    beta: float = 0.05,
) -> Path:
    """A run folder (config.toml + model.safetensors) with random weights, torch-free.

    For tests and benchmarks that need a model of a given architecture but not a
    trained one. Weights ~ N(0, 1/fan_in), biases ~ N(0, 0.01); q_shift (n,)
    defaults to 0, q_scale (n,) to 0.5, energy_scale is 1; the polynomial tensors T_d
    (symmetric), a learned damping's factor L and a quadratic manifold's Theta
    ~ N(0, 0.01 .. 0.09) where the architecture has them.
    """
    from safetensors.numpy import save_file

    path, n, rng = Path(path), config.n, np.random.default_rng(seed)
    arrays = {}
    for net in ("encoder", "decoder", "potential", "kinetic"):
        sizes = config.layer_sizes(net)
        for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
            arrays[f"{net}.layers.{i}.weight"] = rng.normal(size=(b, a)) / np.sqrt(a)
            arrays[f"{net}.layers.{i}.bias"] = 0.1 * rng.normal(size=b)
    arrays.update({
        "normalization.q_shift": np.zeros(n) if q_shift is None else np.asarray(q_shift, float),
        "normalization.q_scale": np.full(n, 0.5) if q_scale is None else np.asarray(q_scale, float),
        "normalization.energy_scale": np.array(1.0),
        "damping.alpha": np.array(alpha), "damping.beta": np.array(beta),
    })
    m, p = config.m, feature_count(config.m)
    for d in range(1, config.potential_degree + 1):
        arrays[array_name(d)] = symmetrize(0.1 * rng.normal(size=(m,) * d))
    if config.damping_size:
        arrays["damping.factor"] = np.tril(0.3 * rng.normal(size=(config.damping_size,) * 2))
        arrays["normalization.damping_scale"] = np.array(1.0)
    if config.manifold == "quadratic":
        arrays["decoder.manifold"] = 0.1 * rng.normal(size=(n, p))
    path.mkdir(parents=True)
    save_file(arrays, str(path / WEIGHTS_FILE))
    lines = [f'{k} = "{v}"' if isinstance(v, str) else f"{k} = {v!r}"
             for k, v in config.to_dict().items()]
    (path / "config.toml").write_text("[model]\n" + "\n".join(lines) + "\n")
    return path


def rom_from_run(run_dir: str | Path, sym: str = "MX") -> MechanicalSystem:
    """Rebuild the model of a run folder (``config.toml`` + ``model.safetensors``)."""
    run_dir = resolve_run_dir(run_dir)
    return rom_from_arrays(read_model_config(run_dir), read_weights(run_dir), sym, name=run_dir.name)


# --------------------------------------------------------------------------- contract
def renamed(f: ca.Function, name: str, signature=None) -> ca.Function:
    """``f`` inlined under the contract's names (or ``signature`` = (input names, output
    names)), transposes of constant weights folded.

    Reverse-mode derivatives of ``h W^T`` need W, which MX would transpose at run
    time on every evaluation; here each transpose of a constant becomes the
    transposed constant.
    """
    ins, outs = CONTRACT[name] if signature is None else signature
    if not f.is_a("MXFunction"):
        args = f.sx_in()
        return ca.Function(name, args, f.call(args, True, False), list(ins), list(outs))
    args = f.mx_in()
    nodes = [
        node
        for k in range(f.n_instructions())
        if f.instruction_id(k) == ca.OP_TRANSPOSE and (node := f.instruction_MX(k)).dep(0).is_constant()
    ]
    out = f.call(args, True, False)
    if nodes:
        out = ca.graph_substitute(out, nodes, [ca.MX(ca.evalf(node)) for node in nodes])
    return ca.Function(name, args, out, list(ins), list(outs), {"cse": True})


#: the :class:`~llnn_sym.mechanics.MechanicalSystem` attribute of each contract function
ATTRIBUTES: dict[str, str] = {
    "encode": "encode_function",
    "decode": "decode_function",
    "kinetic": "kinetic_function",
    "potential": "potential_function",
    "mass": "mass_function",
    "stiffness": "stiffness_function",
    "damping": "damping_function",
    "latent_force": "force_function",
    "force_q": "physical_force",
    "ode": "ode",
    "ode_implicit": "ode_implicit",
    "lift": "lift",
    "output": "output",
}


def derivative_functions(f: ca.Function, kinds: Iterable[str]) -> list[ca.Function]:
    """The derivatives of ``f`` that ``casadi.external`` finds by name, of the ``kinds`` given
    (prefixes of :data:`DERIVATIVE_MAKERS`).

    ``jac_F`` is the full Jacobian, ``fwd1_F`` and ``adj1_F`` one forward and one reverse
    direction (CasADi maps them for more directions, and forms a Jacobian from them where
    ``jac_F`` is missing); ``fwd1_adj1_F``, the forward derivative of the reverse one, is the
    second order that ``casadi.hessian``, ``jacobian`` of a gradient and IPOPT's exact Hessian use.
    """
    unknown = sorted(set(kinds) - set(DERIVATIVE_MAKERS))
    if unknown:
        raise ValueError(f"derivative kinds {unknown}: expected some of {list(DERIVATIVE_MAKERS)}")
    return [make(f) for kind, (_, make) in DERIVATIVE_MAKERS.items() if kind in kinds]


def rom_functions(system: MechanicalSystem) -> dict[str, ca.Function]:
    """The ROM's functions under the exported folder's names (:data:`CONTRACT`)."""
    return {name: renamed(getattr(system, attribute), name) for name, attribute in ATTRIBUTES.items()}


# --------------------------------------------------------------------------- loading
def load_rom(spec: str | Path, sym: str = "MX") -> MechanicalSystem:
    """The ROM of an exported folder, a run folder or ``pretrained:NAME``, without torch.

    Either way the system is rebuilt from data by :func:`rom_from_arrays`: a run's
    config.toml and weights, or an exported folder's rom.json and weights
    (:func:`llnn_sym.rom_folder.load_rom_folder`, which checks the folder and never
    deserializes its ``.casadi`` files). Nothing a folder carries is executed.

    Raises
    ------
    ModelFolderError
        Naming the file or field that is missing, corrupted or inconsistent.
    """
    path = Path(str(spec))
    if str(spec).startswith("pretrained:") or (
            not (path / ROM_FILE).is_file() and any((path / f).exists() for f in (WEIGHTS_FILE, CONFIG_FILE))):
        return rom_from_run(spec, sym)
    if not path.is_dir():
        raise ModelFolderError(
            f"{path} does not exist; expected a ROM folder (from `llnn export`), a run folder"
            " (from `llnn train`), pretrained:NAME or truth:NAME"
        )
    if not (path / ROM_FILE).is_file():
        raise ModelFolderError(f"{path} is neither a ROM folder (no {ROM_FILE}) nor a run folder "
                               f"(no {CONFIG_FILE}, {WEIGHTS_FILE})")
    from .rom_folder import load_rom_folder

    return load_rom_folder(path, sym)
