"""The trained L-LNN rebuilt as a :class:`MechanicalSystem`, without torch.

From a run's ``[model]`` table and its weight arrays (``model.safetensors``),
:func:`rom_from_arrays` rebuilds the four networks of ``training.model`` as CasADi
expressions with the normalization folded in, so the system takes and returns
physical units:

    encoder  z = E((q - q_shift) / q_scale)          decoder  q = q_shift + q_scale D(z)
    V(z)     = energy_scale P(z)
    structured T: M(z) = energy_scale (L(z) L(z)^T + eps I) in closed form
    mlp T:        T(z, zdot) = energy_scale K([z; zdot]),  M = d2T/dzdot2
    damping       C = alpha M + beta K                       (RayleighDamping, paper eq. 13)
                  or, with model.damping = "reference", that matrix at z0 = encode(0),
                  a constant                                 (ConstantDamping)

Every derived quantity (mass, stiffness, forces, ode, lift, output) then comes
from :class:`MechanicalSystem`. :func:`rom_functions` names them as the exported
folder's contract (``encode(q) -> z``, ``ode(x, u) -> xdot``, ...), and
:func:`load_rom` rebuilds a system from an exported folder's ``.casadi`` files.
The system's ``params`` hold the metadata: ``alpha``, ``beta``, ``kinetic``
(variant), ``activation``, ``mass_epsilon``, ``damping`` (variant; ``damping_matrix``
(m, m) for ``reference``) and the training normalization
``q_shift``, ``q_scale`` ((n,) arrays, the range the model was trained on) and
``energy_scale``.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import tomllib
from collections.abc import Mapping
from pathlib import Path

import casadi as ca
import numpy as np

from .architecture import DAMPING_VARIANTS, KINETIC_VARIANTS, ModelConfig
from .errors import ConfigError, ModelFolderError
from .mechanics import ConstantDamping, MechanicalSystem, RayleighDamping
from .nets import mlp_from_arrays, softplus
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

ROM_FILE = "rom.json"
#: scalar metadata a ROM folder's rom.json carries into ``MechanicalSystem.params``
_PARAMS = ("alpha", "beta", "kinetic", "activation", "mass_epsilon", "damping", "energy_scale")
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


def _vector(arrays: Mapping[str, np.ndarray], key: str, size: int) -> np.ndarray:
    if key not in arrays:
        raise ModelFolderError(f"weights: array {key} is missing")
    value = np.asarray(arrays[key], dtype=float)
    if value.shape != (size,):
        raise ModelFolderError(f"weights: array {key} has shape {value.shape}, expected ({size},)")
    return value


def _cholesky_factor(out, m: int):
    """Lower-triangular L from the m(m+1)/2 outputs, tril order, diagonal through softplus."""
    rows, cols = np.tril_indices(m)
    entries = {(r, c): (softplus(out[k]) if r == c else out[k]) for k, (r, c) in enumerate(zip(rows, cols))}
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
    alpha, beta = _scalar(arrays, "damping.alpha"), _scalar(arrays, "damping.beta")
    enc, dec, pot, kin = (nets[k] for k in ("encoder", "decoder", "potential", "kinetic"))

    def encoder(q):
        return enc((q - ca.DM(shift)) * ca.DM(1 / scale))

    def decoder(z):
        return ca.DM(shift) + ca.DM(scale) * dec(z)

    def potential(z):
        return energy_scale * pot(z)

    kinetic_energy = mass = None
    if config.kinetic == "structured":
        eye = ca.DM.eye(m) * config.mass_epsilon

        def mass(z):
            L = _cholesky_factor(kin(z), m)
            return energy_scale * (ca.mtimes(L, L.T) + eye)

    else:

        def kinetic_energy(z, zdot):
            return energy_scale * kin(ca.vertcat(z, zdot))

    system = MechanicalSystem(
        name=name,
        m=m,
        n=n,
        potential=potential,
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
        ),
    )
    if config.damping == "reference":  # the Rayleigh matrix frozen at z0 = encode(0)
        z0 = system.encode_function(ca.DM.zeros(n))
        C0 = np.array(system.damping_function(z0, ca.DM.zeros(m)))
        system = dataclasses.replace(system, damping=ConstantDamping(C0),
                                     params={**system.params, "damping_matrix": C0})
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


def read_weights(run_dir: Path) -> dict[str, np.ndarray]:
    """The float64 arrays of ``run_dir/model.safetensors``."""
    from safetensors.numpy import load_file

    path = Path(run_dir) / WEIGHTS_FILE
    if not path.is_file():
        raise ModelFolderError(f"{path} is missing")
    try:
        return {k: np.asarray(v, dtype=float) for k, v in load_file(str(path)).items()}
    except Exception as exc:  # safetensors raises its own error types for damaged files
        raise ModelFolderError(f"{path} is corrupted: {exc}") from None


def weights_sha256(run_dir: Path) -> str:
    """sha256 of ``run_dir/model.safetensors``."""
    return hashlib.sha256((Path(run_dir) / WEIGHTS_FILE).read_bytes()).hexdigest()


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
    defaults to 0, q_scale (n,) to 0.5, energy_scale is 1.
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
def _renamed(f: ca.Function, name: str) -> ca.Function:
    """``f`` inlined under the contract's names, transposes of constant weights folded.

    Reverse-mode derivatives of ``h W^T`` need W, which MX would transpose at run
    time on every evaluation; here each transpose of a constant becomes the
    transposed constant.
    """
    ins, outs = CONTRACT[name]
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


def rom_functions(system: MechanicalSystem) -> dict[str, ca.Function]:
    """The ROM's functions under the exported folder's names (:data:`CONTRACT`)."""
    source = {
        "encode": system.encode_function,
        "decode": system.decode_function,
        "kinetic": system.kinetic_function,
        "potential": system.potential_function,
        "mass": system.mass_function,
        "stiffness": system.stiffness_function,
        "damping": system.damping_function,
        "latent_force": system.force_function,
        "force_q": system.physical_force,
        "ode": system.ode,
        "ode_implicit": system.ode_implicit,
        "lift": system.lift,
        "output": system.output,
    }
    return {name: _renamed(f, name) for name, f in source.items()}


# --------------------------------------------------------------------------- ROM folders
def file_sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def read_rom_json(rom_dir: Path) -> dict:
    """``rom_dir/rom.json``, checked to name n, m, alpha, beta, kinetic and the files."""
    path = Path(rom_dir) / ROM_FILE
    if not path.is_file():
        raise ModelFolderError(f"{path} is missing")
    try:
        meta = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ModelFolderError(f"{path} is corrupted (not JSON): {exc}") from None
    if not isinstance(meta, dict):
        raise ModelFolderError(f"{path} is corrupted: a JSON object was expected, got {type(meta).__name__}")
    missing = [k for k in ("n", "m", "alpha", "beta", "kinetic", "files") if k not in meta]
    if missing:
        raise ModelFolderError(f"{path} lacks the field(s) {', '.join(missing)}")
    _check_meta_values(meta, path)
    return meta


def _check_meta_values(meta: dict, path: Path) -> None:
    """The types and sizes of rom.json's values (n, m, alpha, beta, kinetic, files, q_shift, q_scale)."""
    def bad(key, expected):
        raise ModelFolderError(f"{path}: {key} = {meta[key]!r}; expected {expected}")

    for key in ("n", "m"):
        if not (isinstance(meta[key], int) and not isinstance(meta[key], bool) and meta[key] >= 1):
            bad(key, "a positive integer")
    if meta["m"] > meta["n"]:
        bad("m", f"at most n = {meta['n']}")
    for key in ("alpha", "beta"):
        value = meta[key]
        if not (isinstance(value, (int, float)) and not isinstance(value, bool) and 0 <= value < float("inf")):
            bad(key, "a finite number >= 0 (a Rayleigh damping coefficient)")
    if meta["kinetic"] not in KINETIC_VARIANTS:
        bad("kinetic", f"one of {', '.join(KINETIC_VARIANTS)}")
    if not (isinstance(meta["files"], dict) and all(isinstance(v, str) for v in meta["files"].values())):
        bad("files", "an object of file name -> sha256")
    for key in ("q_shift", "q_scale"):
        if key in meta:
            value = meta[key]
            ok = (isinstance(value, list) and len(value) == meta["n"]
                  and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value))
            if not ok or not np.all(np.isfinite(value)) or (key == "q_scale" and 0 in value):
                bad(key, f"a list of n = {meta['n']} finite numbers" + (", none zero" if key == "q_scale" else ""))


def check_files(rom_dir: Path, meta: dict) -> None:
    """Every contract function's file and every file listed in rom.json exists and is intact.

    Raises
    ------
    ModelFolderError
        Naming the first file that is missing or whose sha256 differs from rom.json.
    """
    rom_dir = Path(rom_dir)
    listed = dict(meta["files"])
    for name in CONTRACT:
        listed.setdefault(f"{name}.casadi", None)
    for relative, expected in listed.items():
        path = rom_dir / relative
        if not path.is_file():
            raise ModelFolderError(f"{path} is missing")
        if expected is not None and file_sha256(path) != expected:
            raise ModelFolderError(f"{path} is corrupted: its sha256 differs from the one in {ROM_FILE}")


def load_function(rom_dir: Path, name: str) -> ca.Function:
    """``rom_dir/NAME.casadi``, checked to be loadable and to follow the contract."""
    path = Path(rom_dir) / f"{name}.casadi"
    if not path.is_file():
        raise ModelFolderError(f"{path} is missing")
    try:
        f = ca.Function.load(str(path))
    except RuntimeError as exc:
        raise ModelFolderError(f"{path} is corrupted: {str(exc).splitlines()[-1]}") from None
    ins, outs = CONTRACT[name]
    if tuple(f.name_in()) != ins or tuple(f.name_out()) != outs:
        raise ModelFolderError(
            f"{path}: function has inputs {f.name_in()} and outputs {f.name_out()},"
            f" expected {list(ins)} and {list(outs)}"
        )
    return f


def load_rom(spec: str | Path, sym: str = "MX") -> MechanicalSystem:
    """The ROM of an exported folder, a run folder or ``pretrained:NAME``, without torch.

    From an exported folder, the system calls the saved base functions ``encode``,
    ``decode``, ``potential`` and ``mass`` (structured T) or ``kinetic`` (mlp T);
    every derived function follows from them again. A run folder is rebuilt from
    its weights.

    Raises
    ------
    ModelFolderError
        Naming the file that is missing or corrupted.
    """
    path = Path(str(spec))
    is_run = not (path / ROM_FILE).is_file() and (path / WEIGHTS_FILE).is_file()
    if str(spec).startswith("pretrained:") or is_run:
        return rom_from_run(spec, sym)
    if not path.is_dir():
        raise ModelFolderError(
            f"{path} does not exist; expected a ROM folder (from `llnn export`), a run folder"
            " (from `llnn train`), pretrained:NAME or truth:NAME"
        )
    meta = read_rom_json(path)
    check_files(path, meta)
    n, m = int(meta["n"]), int(meta["m"])
    f = {k: load_function(path, k) for k in ("encode", "decode", "potential")}
    if (f["encode"].size1_in(0), f["encode"].size1_out(0)) != (n, m):
        raise ModelFolderError(f"{path / ROM_FILE}: n = {n}, m = {m}, but encode.casadi maps "
                               f"{f['encode'].size1_in(0)} to {f['encode'].size1_out(0)} coordinates")
    kinetic = mass = None
    if meta["kinetic"] == "structured":
        mass_fn = load_function(path, "mass")
        zero = ca.DM.zeros(m)

        def mass(z):
            return mass_fn(z, zero)

    else:
        kinetic_fn = load_function(path, "kinetic")

        def kinetic(z, zdot):
            return kinetic_fn(z, zdot)

    params = {k: meta[k] for k in _PARAMS if k in meta}
    params.update({k: np.asarray(meta[k], float) for k in ("q_shift", "q_scale", "damping_matrix") if k in meta})
    return MechanicalSystem(
        name=meta.get("name", path.name),
        m=m,
        n=n,
        potential=lambda z: f["potential"](z),
        kinetic=kinetic,
        mass=mass,
        damping=_damping_law(meta, path, m),
        encoder=lambda q: f["encode"](q),
        decoder=lambda z: f["decode"](z),
        sym=sym,
        coordinate_names=tuple(meta.get("coordinate_names", [f"z{i + 1}" for i in range(m)])),
        physical_names=tuple(meta.get("physical_names", [f"q{i + 1}" for i in range(n)])),
        params=params,
    )


def _damping_law(meta: dict, rom_dir: Path, m: int):
    """The damping law rom.json describes: Rayleigh (alpha, beta), or with ``"damping":
    "reference"`` the constant ``damping_matrix`` (m, m)."""
    variant = meta.get("damping", "hessian")
    if variant not in DAMPING_VARIANTS:
        raise ModelFolderError(f"{Path(rom_dir) / ROM_FILE}: damping = {variant!r}; expected one of "
                               f"{', '.join(DAMPING_VARIANTS)}")
    if variant == "hessian":
        return RayleighDamping(float(meta["alpha"]), float(meta["beta"]))
    C = np.asarray(meta.get("damping_matrix", []), dtype=float)
    if C.shape != (m, m):
        raise ModelFolderError(f"{Path(rom_dir) / ROM_FILE}: damping_matrix has shape {C.shape}, "
                               f"expected ({m}, {m}) for damping = 'reference'")
    return ConstantDamping(C)
