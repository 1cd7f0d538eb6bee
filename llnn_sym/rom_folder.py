"""Exported ROM folders (``llnn export``): their format, integrity and loading, without torch.

    ROM_DIR/rom.json           metadata, the [model] table, sha256 of every file and of itself
    ROM_DIR/model.safetensors  the weights (a copy of the run's)
    ROM_DIR/NAME.casadi        the contract functions, for other tools (``casadi.Function.load``)
    ROM_DIR/c/                 rom.c, rom.h, the derivative units rom_F_derivatives.c/.h, librom.so

:func:`load_rom_folder` rebuilds the system from data only: the weights and the
``model`` table of rom.json through :func:`llnn_sym.rom.rom_from_arrays`, the code
that wrote the ``.casadi`` files. It never deserializes a ``.casadi`` file (a
serialized CasADi function can carry JIT options that run shell commands, or name
libraries to load, when ``casadi.Function.load`` reads it) and never loads the library.
Before that it checks the folder: rom.json's ``format`` and ``format_version``; its
content against ``content_sha256`` (so alpha, beta, n, m, ... are covered); every file
the folder must hold (the weights, each contract function, the C sources) listed in
``files`` with a matching sha256; and n, m, alpha, beta, the variants and the
normalization of rom.json against the rebuilt model. The hashes sit in the folder
they describe: they catch damage and edits, not a forger, which is why nothing the
folder carries is executed.

The compiled library is used only by :func:`load_compiled` and :func:`compiled_system`, and
by default it is not the folder's ``c/librom.so`` (code the folder carries) but one compiled
from the rebuilt ROM into a per-user cache (:mod:`llnn_sym.library_cache`). The folder's
library is loaded only with ``trust=True`` and checked by its sha256, or, rebuilt from
``c/rom*.c`` (another machine, other flags), by comparing every function, and every
derivative function it carries, with the rebuilt CasADi functions on sample states (as
the cached library is).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import casadi as ca
import numpy as np

from .architecture import ModelConfig
from .batched import BATCH_CONTRACT, batch_differences
from .errors import ModelFolderError
from .library_cache import cached_library
from .mechanics import MechanicalSystem
from .rom import (ATTRIBUTES, CONTRACT, DERIVATIVE_MAKERS, DERIVATIVES, ROM_FILE, WEIGHTS_FILE, file_sha256,
                  library_derivatives, read_weights, rom_from_arrays, rom_functions)

#: rom.json's ``format`` and the ``format_version`` this code writes and reads
FORMAT, FORMAT_VERSION = "llnn-sym rom", 2
#: a rebuilt library must agree with the CasADi functions to this relative difference
REBUILT_LIBRARY_RTOL = 1e-10
_REQUIRED = ("n", "m", "alpha", "beta", "kinetic", "model", "files")


def content_sha256(meta: dict) -> str:
    """sha256 of rom.json's content without its ``content_sha256`` (canonical JSON)."""
    body = {k: v for k, v in meta.items() if k != "content_sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def sealed(meta: dict) -> dict:
    """``meta`` with ``format``, ``format_version`` and ``content_sha256`` set, ready to write."""
    meta = {"format": FORMAT, "format_version": FORMAT_VERSION, **meta}
    return {**meta, "content_sha256": content_sha256(meta)}


def read_rom_json(rom_dir: Path) -> dict:
    """``rom_dir/rom.json``, checked for format, version, its own sha256 and the required fields.

    Raises
    ------
    ModelFolderError
        Missing, not JSON, another format, an unknown version, edited content, a missing field.
    """
    path = Path(rom_dir) / ROM_FILE
    if not path.is_file():
        raise ModelFolderError(f"{path} is missing")
    try:
        meta = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ModelFolderError(f"{path} is corrupted (not JSON): {exc}") from None
    if not isinstance(meta, dict):
        raise ModelFolderError(f"{path} is corrupted: expected a JSON object, got {type(meta).__name__}")
    version = meta.get("format_version")
    if "format" not in meta and "format_version" not in meta:
        raise ModelFolderError(
            f"{path} has no format version: an export of an older llnn-sym, which this version "
            "does not load (it kept no weights); export the run again with `llnn export`")
    if meta.get("format") != FORMAT or not isinstance(version, int) or isinstance(version, bool):
        raise ModelFolderError(f"{path}: format {meta.get('format')!r} version {version!r}; expected "
                               f"{FORMAT!r} version {FORMAT_VERSION}")
    if version != FORMAT_VERSION:
        newer = "a newer llnn-sym; upgrade llnn-sym" if version > FORMAT_VERSION else "an older llnn-sym"
        raise ModelFolderError(f"{path} has format version {version}, from {newer} (this one reads "
                               f"version {FORMAT_VERSION}); export the run again with `llnn export`")
    if meta.get("content_sha256") != content_sha256(meta):
        raise ModelFolderError(f"{path} was changed after export: its content differs from its "
                               "content_sha256; export the run again rather than edit rom.json")
    missing = [k for k in _REQUIRED if k not in meta]
    if missing:
        raise ModelFolderError(f"{path} lacks the field(s) {', '.join(missing)}")
    if not isinstance(meta["files"], dict):
        raise ModelFolderError(f"{path}: files must map file names to sha256, got {meta['files']!r}")
    return meta


def library_path(meta: dict) -> str | None:
    """The compiled library's path relative to the folder (``c/librom.so``), or None."""
    c = meta.get("c") or {}
    return f"c/{c['library']}" if c.get("library") else None


def batch_size(meta: dict) -> int | None:
    """The batch size of the folder's batched functions (``llnn_sym.batched``), None if it has none."""
    size = (meta.get("batch") or {}).get("size")
    if size is not None and (not isinstance(size, int) or isinstance(size, bool) or size < 1):
        raise ModelFolderError(f"{ROM_FILE}: batch.size = {size!r}; expected a positive integer or null")
    return size


def required_files(meta: dict) -> list[str]:
    """The files a folder of this rom.json must hold: weights, contract and batched functions, C sources."""
    c = meta.get("c") or {}
    batched = list(BATCH_CONTRACT) if batch_size(meta) else []
    sources = [f"c/{c[k]}" for k in ("source", "header", "batch_source", "batch_header") if c.get(k)]
    sources += [f"c/{name}" for k in ("derivative_sources", "derivative_headers") for name in c.get(k) or ()]
    return [WEIGHTS_FILE, *(f"{name}.casadi" for name in [*CONTRACT, *batched]), *sources]


def check_files(rom_dir: Path, meta: dict) -> None:
    """Every required file is listed in rom.json's ``files``; every listed file exists and
    matches its sha256, except the compiled library (checked by :func:`load_compiled`).

    Raises
    ------
    ModelFolderError
        Naming the first file that is unlisted, missing or changed.
    """
    rom_dir, listed = Path(rom_dir), meta["files"]
    for relative in required_files(meta):
        if relative not in listed:
            raise ModelFolderError(f"{rom_dir / ROM_FILE} does not list {relative} in its files, so "
                                   "its integrity cannot be checked; export the run again")
    for relative, expected in listed.items():
        path = rom_dir / relative
        if relative == library_path(meta):
            continue
        if not path.is_file():
            raise ModelFolderError(f"{path} is missing")
        if file_sha256(path) != expected:
            raise ModelFolderError(f"{path} is corrupted: its sha256 differs from the one in {ROM_FILE}")


def _check_against(meta: dict, system: MechanicalSystem, path: Path) -> None:
    """rom.json's n, m, variants, alpha, beta and normalization agree with the rebuilt model."""
    actual = {"n": system.n, "m": system.m, **{k: system.params[k] for k in (
        "kinetic", "activation", "mass_epsilon", "damping", "alpha", "beta", "energy_scale",
        "kinetic_scale", "q_shift", "q_scale", "damping_matrix") if k in system.params}}
    for key, value in actual.items():
        if key not in meta:
            continue
        if isinstance(value, str):
            agrees = meta[key] == value
        else:
            try:
                given = np.asarray(meta[key], dtype=float)
            except (TypeError, ValueError):
                raise ModelFolderError(f"{path}: {key} = {meta[key]!r} is not a number") from None
            agrees = given.shape == np.shape(value) and np.allclose(given, value, rtol=1e-12, atol=0)
        if not agrees:
            raise ModelFolderError(f"{path}: {key} = {meta[key]!r} does not match the model its "
                                   f"weights and [model] table describe ({key} = {np.asarray(value).tolist()!r})")
    for key, size in (("coordinate_names", system.m), ("physical_names", system.n)):
        names = meta.get(key)
        if names is not None and (not isinstance(names, list) or len(names) != size):
            raise ModelFolderError(f"{path}: {key} must be a list of {size} names, got {names!r}")


def load_rom_folder(rom_dir: str | Path, sym: str = "MX") -> MechanicalSystem:
    """The ROM of an exported folder, rebuilt from its weights and rom.json (nothing executed).

    Raises
    ------
    ModelFolderError
        Naming the file or field that is missing, changed or inconsistent.
    """
    rom_dir = Path(rom_dir)
    meta = read_rom_json(rom_dir)
    check_files(rom_dir, meta)
    if not isinstance(meta["model"], dict):
        raise ModelFolderError(f"{rom_dir / ROM_FILE}: model must be the run's [model] table")
    config = ModelConfig.from_dict(meta["model"], source=f"{rom_dir / ROM_FILE} model")
    try:
        system = rom_from_arrays(config, read_weights(rom_dir), sym, name=str(meta.get("name", rom_dir.name)))
    except ModelFolderError as exc:
        raise ModelFolderError(f"{rom_dir}: {WEIGHTS_FILE} and the model table of {ROM_FILE} disagree "
                               f"({exc})") from None
    _check_against(meta, system, rom_dir / ROM_FILE)
    names = {k: tuple(meta[k]) for k in ("coordinate_names", "physical_names") if k in meta}
    return dataclasses.replace(system, **names)


def load_compiled(rom_dir: str | Path, rtol: float = REBUILT_LIBRARY_RTOL, samples: int = 16, *,
                  trust: bool = False, derivatives: bool | None = None) -> dict[str, ca.Function]:
    """The contract functions of the ROM's compiled C library (``casadi.external``), checked.

    By default the library is ours, never the folder's: C generated from the ROM rebuilt from
    the folder's data (:func:`load_rom_folder`), compiled into the per-user cache on first use
    (:func:`llnn_sym.library_cache.cached_library`; ``$LLNN_CACHE_DIR``, else
    ``~/.cache/llnn-sym``), with the derivative functions of :func:`llnn_sym.rom.library_derivatives` if
    ``derivatives`` (default: if the folder's export has them, rom.json's ``c.derivatives``) and
    the batched functions of rom.json's ``batch``. With ``trust=True`` it is the folder's own
    ``c/librom.so``: loading a library runs its code, so trust only folders you made.

    The folder's library with the sha256 of rom.json is the one export verified. Any other
    (the cached one, or one rebuilt by the user from ``c/rom*.c``) is accepted if every
    function, and every derivative function of :data:`llnn_sym.rom.DERIVATIVES` it carries,
    agrees with the rebuilt CasADi functions within ``rtol`` (relative to the largest
    reference entry) on ``samples`` states of the training range (q_shift +- 2 q_scale and
    their lifts), and so do its batched functions against the rebuilt one-state ``ode``.
    The returned dict holds the batched functions too (``ode_batch``, ...) if the folder has
    them and the library carries them (one rebuilt without ``c/rom_batch.c`` does not).
    Functions whose derivatives the library carries can be differentiated
    (``jacobian``, ``hessian``, IPOPT) to the order it was built with.

    Raises
    ------
    ModelFolderError
        A trusted folder without a library, or a library that disagrees with the CasADi functions.
    CompilerMissingError
        Without ``trust``, if the cache has no library for this ROM and there is no C compiler.
    """
    return _checked_library(Path(rom_dir), rtol, samples, trust, derivatives)[2]


def _checked_library(rom_dir: Path, rtol: float, samples: int, trust: bool, derivatives: bool | None):
    """(the rebuilt system, the library's path, its functions) of :func:`load_compiled`."""
    system = load_rom_folder(rom_dir)
    meta = read_rom_json(rom_dir)
    if trust:
        relative = library_path(meta)
        if relative is None or not (rom_dir / relative).is_file():
            raise ModelFolderError(f"{rom_dir} holds no compiled library (c/librom.so); build it from c/rom*.c "
                                   "(see the README), or leave out --trust-library (trust=True)")
        path, exported = (rom_dir / relative).resolve(), meta["files"].get(relative)
        what, remedy = f"{path} is not the export's library (sha256 differs) and", f"rebuild it from {rom_dir / 'c'}/rom*.c"
    else:
        if derivatives is None:
            derivatives = bool((meta.get("c") or {}).get("derivatives"))
        path, exported = cached_library(rom_dir, meta["model"], derivatives, batch_size(meta)), None
        what, remedy = f"the cached library {path}", f"delete {path.parent} to compile it again"
    try:
        compiled = {name: ca.external(name, str(path)) for name in CONTRACT}
    except RuntimeError as exc:
        raise ModelFolderError(f"{path} is not a loadable library of the ROM's functions: "
                               f"{str(exc).strip().splitlines()[-1]}") from None
    if batch_size(meta):  # in a library rebuilt without c/rom_batch.c they are absent, and left out
        try:
            compiled.update({name: ca.external(name, str(path)) for name in BATCH_CONTRACT})
        except RuntimeError:
            pass
    if file_sha256(path) == exported:
        return system, path, compiled
    reference = rom_functions(system)
    arguments = sample_arguments(system, samples)
    differences = {name: _relative(compiled[name], reference[name], args) for name, args in arguments.items()}
    differences.update(derivative_differences(compiled, reference, arguments))
    if "ode_batch" in compiled:
        differences.update(batch_differences({k: compiled[k] for k in BATCH_CONTRACT}, reference["ode"],
                                             *arguments["ode"]))
    for name, worst in differences.items():
        if not worst <= rtol:
            raise ModelFolderError(f"{what} its function {name} differs from the CasADi rebuild by {worst:.1e} "
                                   f"relative (more than {rtol:g}); {remedy}")
    return system, path, compiled


def compiled_system(rom_dir: str | Path, *, trust: bool = False) -> MechanicalSystem:
    """The ROM of a folder whose functions are a compiled library's, derivatives included.

    :func:`load_rom_folder`'s system with every contract function replaced by
    :func:`load_compiled`'s with derivatives (``system.ode`` is ``casadi.external('ode',
    librom.so)``, and so on): by default the library compiled into the per-user cache from
    the rebuilt ROM (first use: a compile of minutes for a paper-size ROM), with
    ``trust=True`` the folder's own ``c/librom.so`` (runs the folder's code).
    ``params["library"]`` names the library. CasADi differentiates the functions through
    the library's own derivative functions (:func:`llnn_sym.rom.library_derivatives`), so an NLP
    built on this system evaluates the model and its derivatives in compiled code with
    nothing to generate (``llnn mpc ROM_DIR --codegen c``).

    Raises
    ------
    ModelFolderError
        A trusted folder without a library, a library that disagrees with the CasADi
        functions, or a trusted one without the derivatives of :func:`llnn_sym.rom.library_derivatives`.
    CompilerMissingError
        Without ``trust``, if the cache has no library for this ROM and there is no C compiler.
    """
    system, path, compiled = _checked_library(Path(rom_dir), REBUILT_LIBRARY_RTOL, 16, trust, True)
    for name, kinds in library_derivatives(system.n).items():
        try:
            adjoint = compiled[name].reverse(1)
            if "fwd1_adj1" in kinds:
                adjoint.forward(1)
        except RuntimeError:
            raise ModelFolderError(
                f"{path} carries no derivatives of {name} (exported with --no-derivatives, or rebuilt from "
                "rom.c alone); export again, or rebuild it from all of c/rom*.c") from None
    system = dataclasses.replace(system, params={**system.params, "library": str(path)})
    for name in CONTRACT:  # fills the cached properties (functools.cached_property)
        vars(system)[ATTRIBUTES[name]] = compiled[name]
    return system


def derivative_differences(compiled: dict[str, ca.Function], reference: dict[str, ca.Function],
                           arguments: dict[str, list[np.ndarray]], seed: int = 0) -> dict[str, float]:
    """Relative difference of each derivative function a library carries to CasADi's own.

    For every function F of :data:`llnn_sym.rom.DERIVATIVES`: ``jac_F``, ``fwd1_F``,
    ``adj1_F`` and, where its order is 2, ``fwd1_adj1_F``, evaluated on the primal
    ``arguments[F]`` (each (size, count)), their outputs, and random seeds. A derivative
    the library does not carry is skipped: one CasADi cannot form from it (a library
    rebuilt from ``rom.c`` alone), and one it forms from others (``jac_ode`` above
    :data:`llnn_sym.rom.FULL_JACOBIAN_MAX_N`, from the checked ``fwd1_ode``, ``adj1_ode``).

    Returns
    -------
    dict of str to float
        Keyed by the derivative function's name.
    """
    rng, out = np.random.default_rng(seed), {}
    for name, order in DERIVATIVES.items():
        primal, count = arguments[name], arguments[name][0].shape[1]
        values = _outputs(reference[name].map(count)(*primal))
        for derive in (make for level, make in DERIVATIVE_MAKERS.values() if level <= order):
            try:
                got = derive(compiled[name])
            except RuntimeError:  # "Derivatives cannot be calculated": not in the library
                continue
            if not got.is_a("External"):  # formed by CasADi from the library's other derivatives
                continue
            want = derive(reference[name])
            # inputs: the primal ones, their outputs, then seeds (all vectors)
            seeds = [rng.normal(size=(want.numel_in(i), count)) for i in range(len(primal) + len(values), want.n_in())]
            out[got.name()] = _relative(got, want, [*primal, *values, *seeds])
    return out


def _relative(got: ca.Function, want: ca.Function, args: list[np.ndarray]) -> float:
    """max |got - want| / max |want| over all outputs of ``map(count)`` on ``args`` (each (size, count))."""
    count = args[0].shape[1]
    g, w = _outputs(got.map(count)(*args)), _outputs(want.map(count)(*args))
    diff = max(float(np.max(np.abs(a - b), initial=0.0)) for a, b in zip(g, w))
    scale = max(float(np.max(np.abs(b), initial=0.0)) for b in w)
    return diff / max(scale, 1e-300)


def _outputs(result) -> list[np.ndarray]:
    """A casadi call's result (one DM, or a tuple of them) as a list of arrays."""
    return [np.array(r, float) for r in (result if isinstance(result, (list, tuple)) else [result])]


def sample_arguments(system: MechanicalSystem, count: int, seed: int = 0) -> dict[str, list[np.ndarray]]:
    """Inputs of every contract function, each (size, count): physical states of the
    training range and their images under the ROM's own lift and ode (``ode_implicit``'s
    ``xdot`` perturbed off it)."""
    rng = np.random.default_rng(seed)
    shift = np.asarray(system.params["q_shift"], float)[:, None]
    scale = np.asarray(system.params["q_scale"], float)[:, None]
    n = system.n
    q = shift + 2 * scale * rng.uniform(-1, 1, size=(n, count))
    qdot, qddot = (scale * rng.normal(size=(n, count)) for _ in range(2))
    u = system.params["energy_scale"] / scale * rng.normal(size=(n, count))
    x = np.array(system.lift.map(count)(q, qdot))
    xdot = np.array(system.ode.map(count)(x, u))
    m = system.m
    # ode_implicit's xdot off the ODE: on it the residual is rounding noise, no scale to compare against
    off = xdot + np.abs(xdot).max() * rng.normal(size=xdot.shape)
    by_name = dict(q=q, qdot=qdot, qddot=qddot, u=u, x=x, xdot=off,
                   z=x[:m], zdot=x[m:], zddot=xdot[m:])
    return {name: [by_name[i] for i in ins] for name, (ins, _) in CONTRACT.items()}

