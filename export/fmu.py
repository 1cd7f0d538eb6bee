"""An FMI 3.0 model-exchange FMU of a ROM (``llnn fmu SPEC --out FILE.fmu``).

Variables (FMI 3.0, ``structured`` naming, every one Float64):

    u[j]                  input: the physical force on DOF j (n of them), or the
                          amplitude of the input matrix's column j (force = B u)
    z[i], zdot[i]         continuous states x = [z; zdot] (2m, latent), initial
                          ``exact`` with start = lift(q0, qdot0) (default: at rest at q = 0)
    der(z[i]), der(zdot[i])   their derivatives, ode(x, B u)
    q[k], qdot[k]         outputs y = output(x) = [q; qdot], decoded (n each)

The equations are the ROM's contract functions (:func:`llnn_sym.rom.rom_functions`:
the same ``ode``, ``output`` and ``lift`` as the exported folder and its C library).
CasADi's :meth:`casadi.DaeBuilder.export_fmu` writes the FMU's sources (the model and
its forward and adjoint directional derivatives in C, the FMI 3.0 wrapper, the model
description with dependencies); the model's dense product kernel is tuned as in
``export.codegen`` (not the loop fusion of :mod:`export.fusion`: a ROM folder's library is
checked against CasADi after its build, the FMU's binary is not); the export's C build
(:func:`export.codegen.compile_library`) compiles them for this platform with flags meant for shipping (:data:`FMU_CFLAGS`,
no ``-march=native``), and the whole is zipped into the ``.fmu``, written atomically.
The unit needs neither CasADi nor torch to run; its sources are inside it
(``sources/``), so a tool or user can rebuild it for another platform.

Units: a ROM folder records none (the benchmark systems are nondimensional), so the
variables carry descriptions, not units.
"""
from __future__ import annotations

import contextlib
import dataclasses
import os
import platform
import re
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import casadi as ca
import numpy as np

import llnn_sym
from llnn_sym.errors import UserError
from llnn_sym.limits import finite
from llnn_sym.mechanics import MechanicalSystem
from llnn_sym.rom import rom_functions

from .codegen import compile_flags, compile_library, find_compiler, tune_source

#: flags of the FMU's binary: optimized, but for any processor of the platform (an FMU is shipped);
#: ``$CFLAGS`` overrides them, a compiler that rejects them gets ``-O2``
FMU_CFLAGS = "-O3 -fopenmp-simd"
#: helper variables of ``DaeBuilder.eq`` that export_fmu lists, under names that are not
#: legal in the structured naming convention; never read by an importer
_HELPER = re.compile(r"^__assign__.*__$")


@dataclasses.dataclass(frozen=True)
class FmuBuild:
    """The outcome of :func:`build_fmu`.

    Attributes
    ----------
    path : Path
        The ``.fmu`` file.
    model_identifier : str
    platform : str
        FMI 3.0 platform tuple of the binary, e.g. ``x86_64-linux``.
    command : str
        The compile commands.
    start : dict of str to float
        Start values of the states.
    seconds : dict of str to float
        Wall time of each stage: sources, compile, pack.
    """

    path: Path
    model_identifier: str
    platform: str
    command: str
    start: dict
    seconds: dict


def fmi3_headers() -> Path:
    """The folder of the FMI 3.0 headers (fmi3Functions.h, ...), the copy shipped with fmpy.

    Raises
    ------
    UserError
        If fmpy is not installed (the ``fmu`` extra).
    """
    try:
        import fmpy
    except ImportError:
        raise UserError("building an FMU needs the FMI 3.0 headers, which come with fmpy: install the "
                        "`fmu` extra (pip install 'llnn-sym[fmu]')") from None
    folder = Path(fmpy.__file__).parent / "c-code"
    if not (folder / "fmi3Functions.h").is_file():
        raise UserError(f"fmpy {fmpy.__version__} has no FMI 3.0 headers in {folder}; upgrade fmpy")
    return folder


def platform_tuple() -> tuple[str, str]:
    """(FMI 3.0 platform tuple, shared library suffix) of this machine.

    Raises
    ------
    UserError
        On a system other than Linux and macOS (gcc-built shared libraries only).
    """
    machine = {"amd64": "x86_64", "arm64": "aarch64"}.get(platform.machine().lower(), platform.machine().lower())
    if sys.platform.startswith("linux"):
        return f"{machine}-linux", ".so"
    if sys.platform == "darwin":
        return f"{machine}-darwin", ".dylib"
    raise UserError(f"building an FMU binary on {sys.platform} is not supported (Linux and macOS only); "
                    "its sources can be compiled by an FMI tool there")


def model_identifier(name: str) -> str:
    """A C identifier made of ``name`` (the FMU's modelIdentifier and its binary's name)."""
    ident = re.sub(r"\W", "_", name).strip("_") or "rom"
    return ident if not ident[0].isdigit() else f"rom_{ident}"


def build_fmu(system: MechanicalSystem, out: str | Path, *, q0=None, qdot0=None,
              inputs: list[int] | None = None) -> FmuBuild:
    """Write the FMU of the ROM ``system`` to ``out`` (see the module docstring).

    Parameters
    ----------
    system : MechanicalSystem
        A ROM (with encoder and decoder), e.g. ``llnn_sym.load_rom(ROM_DIR)``.
    out : str or Path
        The ``.fmu`` file to write (replaced atomically).
    q0, qdot0 : (n,) array_like, optional
        The physical initial state whose lift gives the states' start values; default zero.
    inputs : list of int, optional
        Actuated physical DOFs, 1-based: input u[j] is the force on DOF ``inputs[j-1]``;
        default all n.

    Raises
    ------
    UserError
        Not a ROM, bad initial state or inputs, no compiler, fmpy missing (FMI headers).
    CompileError
        If the compiler rejects the sources.
    """
    if system.encoder is None:
        raise UserError(f"{system.name} is not a ROM (no encoder/decoder): an FMU is built from a trained "
                        "or exported ROM (a ROM folder, a run folder or pretrained:NAME)")
    n, m = system.n, system.m
    q0 = _vector(q0, n, "q0")
    qdot0 = _vector(qdot0, n, "qdot0")
    dofs = list(range(1, n + 1)) if inputs is None else list(inputs)
    if not dofs or any(not 1 <= k <= n for k in dofs) or len(set(dofs)) != len(dofs):
        raise UserError(f"inputs: distinct physical DOFs 1..{n}, got {dofs}")
    out = Path(out).absolute()  # the build below runs in another current folder
    if out.is_dir() or not out.parent.is_dir():
        raise UserError(f"--out {out}: expected a file name in an existing folder")
    compiler = find_compiler()
    if compiler is None:
        raise UserError("building an FMU needs a C compiler (set CC, or install gcc)")
    headers, (plat, suffix) = fmi3_headers(), platform_tuple()
    ident = model_identifier(system.name)
    seconds, tic = {}, time.perf_counter()
    dae, start = _dae(system, ident, q0, qdot0, dofs)
    # export_fmu writes into the current folder: a private temporary one
    with tempfile.TemporaryDirectory(prefix="llnn-fmu-") as tmp, contextlib.chdir(tmp):
        files = dae.export_fmu({"no_warning": True, "with_serialization": False})
        model_c = Path(f"{ident}.c")
        model_c.write_text(tune_source(model_c.read_text(), fuse=False)[0])  # unfused: nothing here checks it
        _clean_description(Path("modelDescription.xml"), system, dofs, start)
        seconds["sources"] = time.perf_counter() - tic

        tic = time.perf_counter()
        sources = [Path(local) for local in files if local.endswith(".c")]
        binary = Path(f"{ident}{suffix}")
        command = compile_library(compiler, sources, Path(tmp) / binary, compile_flags(FMU_CFLAGS), [headers])
        seconds["compile"] = time.perf_counter() - tic

        tic = time.perf_counter()
        partial = out.with_name(f".{out.name}.partial")
        try:
            with zipfile.ZipFile(partial, "w", zipfile.ZIP_DEFLATED) as archive:
                for local, member in files.items():
                    archive.write(local, os.path.normpath(member))
                archive.write(binary, f"binaries/{plat}/{binary}")
            os.replace(partial, out)
        finally:
            partial.unlink(missing_ok=True)
        seconds["pack"] = time.perf_counter() - tic
    return FmuBuild(out, ident, plat, command, start, seconds)


def _vector(value, size: int, what: str) -> np.ndarray:
    """``value`` (default zero) as a finite (size,) array, or a UserError naming ``what``."""
    arr = np.zeros(size) if value is None else finite(value, what).ravel()
    if arr.shape != (size,):
        raise UserError(f"{what} needs {size} numbers (one per physical DOF), got {arr.size}")
    return arr


def _dae(system: MechanicalSystem, ident: str, q0, qdot0, dofs) -> tuple[ca.DaeBuilder, dict]:
    """The DaeBuilder of the FMU: inputs, states with start values, their ODE, outputs."""
    functions = rom_functions(system)
    n, m, names = system.n, system.m, system.physical_names
    dae = ca.DaeBuilder(ident)
    u = ca.vertcat(*[dae.add(f"u[{j + 1}]", "input", {"description": f"physical force on {names[k - 1]}"})
                     for j, k in enumerate(dofs)])
    force = ca.mtimes(ca.DM(np.eye(n)[:, [k - 1 for k in dofs]]), u)
    x0 = np.array(functions["lift"](q0, qdot0), float).ravel()
    state_names = [f"z[{i + 1}]" for i in range(m)] + [f"zdot[{i + 1}]" for i in range(m)]
    descriptions = [f"latent coordinate {i + 1}" for i in range(m)] + [f"latent velocity {i + 1}" for i in range(m)]
    x = ca.vertcat(*[dae.add(name, "local", {"initial": "exact", "start": float(v), "description": text})
                     for name, v, text in zip(state_names, x0, descriptions)])
    dae.eq(dae.der(x), functions["ode"](x, force))
    y = functions["output"](x)
    for k, (name, text) in enumerate([(f"q[{i + 1}]", f"position {names[i]}") for i in range(n)]
                                     + [(f"qdot[{i + 1}]", f"velocity of {names[i]}") for i in range(n)]):
        dae.eq(dae.add(name, "output", {"description": f"decoded {text}"}), y[k])
    return dae, dict(zip(state_names, x0.tolist()))


def _clean_description(path: Path, system: MechanicalSystem, dofs, start: dict) -> None:
    """Fix up CasADi's modelDescription.xml: drop DaeBuilder's helper variables, write the
    states' start values to the last bit (CasADi prints 6 digits; the binary has them
    exactly), and describe the model."""
    tree = ET.parse(path)
    root = tree.getroot()
    variables = root.find("ModelVariables")
    for var in list(variables):
        if _HELPER.match(var.get("name", "")):
            variables.remove(var)
        elif var.get("name") in start:
            var.set("start", repr(start[var.get("name")]))
    root.set("description", f"L-LNN reduced-order model {system.name} (n = {system.n} physical DOFs, "
                            f"m = {system.m} latent, inputs on DOFs {dofs}); llnn-sym {llnn_sym.__version__}")
    tree.write(path, encoding="UTF-8", xml_declaration=True)
