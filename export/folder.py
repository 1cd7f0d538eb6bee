"""``export_rom``: a run folder -> a verified ROM folder (the contract of DESIGN.md).

    ROM_DIR/NAME.casadi        one per contract function (``llnn_sym.rom.CONTRACT``)
    ROM_DIR/model.safetensors  the run's weights, from which ``load_rom`` rebuilds the ROM
    ROM_DIR/rom.json           format version, n, m, alpha, beta, kinetic and damping variants,
                               the [model] table, the run's data.system, names, versions,
                               sha256 of every file and of its own content, verification
                               (``llnn_sym.rom_folder``)
    ROM_DIR/c/                 rom.c, rom.h, the derivative units rom_F_derivatives.c/.h, librom.so
    ROM_DIR/NAME_batch.casadi  the batched functions (``llnn_sym.batched``) for ``batch`` states,
                               also in c/rom_batch.c/.h and librom.so (skipped, with the reason in
                               rom.json's ``batch``, for model variants they do not support)

Nothing is written unless every function agrees with the torch model, and the folder
is written as a whole (``llnn_sym.folders.replacing_folder``): a failure at any stage
(verification, compiler, disk) leaves an existing ROM_DIR as it was.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import platform
import shutil
import sys
import time
from pathlib import Path

import casadi as ca
import numpy as np
from tqdm.auto import tqdm

import llnn_sym
from llnn_sym.batched import BATCH_CONTRACT, DEFAULT_BATCH, batch_differences, batch_unsupported, batched_functions
from llnn_sym.errors import UserError
from llnn_sym.folders import check_writable_folder, replacing_folder
from llnn_sym.rom import (
    CONTRACT,
    ROM_FILE,
    WEIGHTS_FILE,
    file_sha256,
    library_derivatives,
    read_model_config,
    read_weights,
    rom_from_arrays,
    rom_functions,
)
from llnn_sym.rom_folder import derivative_differences, sample_arguments, sealed
from llnn_sym.specs import recorded_system, resolve_run_dir

from .codegen import CBuild, CompileError, generate_c, load_library
from .verify import BATCH_RTOL, LIBRARY_RTOL, TORCH_RTOL, VerificationError, compare, evaluate_casadi, latent_samples, physical_samples


@dataclasses.dataclass(frozen=True)
class ExportResult:
    """What :func:`export_rom` wrote and measured.

    Attributes
    ----------
    rom_dir : Path
    torch_difference : dict of str to float
        Max relative difference of each function to torch.
    library_difference : dict of str to float
        Same for the compiled library against the CasADi functions (empty if not compiled).
    c : CBuild or None
        None with ``c=False``.
    seconds : dict of str to float
        Wall time of each stage: rebuild, verify, save, codegen_compile, library_check.
    batch_note : str
        Why no batched functions were written ('' if they were).
    """

    rom_dir: Path
    torch_difference: dict
    library_difference: dict
    c: CBuild | None
    seconds: dict
    batch_note: str = ""


def export_rom(
    run: str | Path,
    out: str | Path,
    *,
    dataset=None,
    c: bool = True,
    derivatives: bool = True,
    samples: int = 64,
    seed: int = 0,
    torch_rtol: float = TORCH_RTOL,
    library_rtol: float = LIBRARY_RTOL,
    batch: int | None = DEFAULT_BATCH,
    progress: bool = True,
) -> ExportResult:
    """Rebuild a trained run as CasADi functions, verify them, save them and their C code.

    Parameters
    ----------
    run : str or Path
        A run folder or ``pretrained:NAME``.
    out : str or Path
        The ROM folder to write (created, or replaced as a whole; files that are not
        part of a ROM folder are kept).
    dataset : training.datasets.Dataset, optional
        Samples for the verification; default: the normalization's range.
    c : bool
        Generate, compile and check C code.
    derivatives : bool
        Put the derivative functions of :func:`llnn_sym.rom.library_derivatives` into the
        library (``casadi.external`` of it is then differentiable; most of the compile time).
    samples : int
        Number of verification samples.
    batch : int or None
        Batch size B of the batched functions (``ode_batch``, ``ode_jacobian_batch``,
        ``rk4_step_batch``; :mod:`llnn_sym.batched`); None or 0: none. Verified against the
        one-state ``ode`` to :data:`BATCH_RTOL` (CasADi and compiled); skipped for model
        variants they do not support (the reason goes into rom.json's ``batch``).

    Raises
    ------
    VerificationError
        If a function differs from torch by more than ``torch_rtol`` or the compiled
        library from CasADi by more than ``library_rtol`` (nothing is written).
    UserError
        If ``out`` is an existing file or the run folder itself.
    """
    run_dir, rom_dir = resolve_run_dir(run), check_writable_folder(out, "ROM folder")
    if rom_dir.exists() and rom_dir.resolve() == run_dir.resolve():
        raise UserError(f"--out {rom_dir} is the run folder itself; export into another folder")
    from .reference import TorchReference, torch_model

    seconds = {}
    with tqdm(total=5 if c else 3, desc="export", unit="stage", disable=not progress) as stages:
        tic = time.perf_counter()
        weights = (run_dir / WEIGHTS_FILE).read_bytes()  # read once: what is verified is what is copied
        config, arrays = read_model_config(run_dir), read_weights(run_dir, weights)
        system = rom_from_arrays(config, arrays, "MX", name=run_dir.name)
        functions = rom_functions(system)
        unsupported = batch_unsupported(config) if batch else "no batched functions asked for (batch 0)"
        batched = {} if unsupported else batched_functions(config, arrays, batch)
        seconds["rebuild"] = _lap(stages, tic)

        tic = time.perf_counter()
        reference = TorchReference(torch_model(config, arrays))
        verify_samples = latent_samples(reference.evaluate, *physical_samples(arrays, samples, seed, dataset))
        flat = lambda name, args: reference.evaluate(name, *args).reshape(args[0].shape[0], -1)  # noqa: E731
        torch_difference = compare(functions, flat, verify_samples, torch_rtol, "CasADi rebuild vs torch")
        states = sample_arguments(system, samples, seed)["ode"]
        batch_difference = _checked_batch(batched, functions["ode"], states, "CasADi")
        seconds["verify"] = _lap(stages, tic)

        owned = {ROM_FILE, WEIGHTS_FILE, "c", *(f"{name}.casadi" for name in [*functions, *BATCH_CONTRACT])}
        with replacing_folder(rom_dir, owned.__contains__, "ROM folder") as tmp:
            tic = time.perf_counter()
            for name, f in {**functions, **batched}.items():
                f.save(str(tmp / f"{name}.casadi"))
            (tmp / WEIGHTS_FILE).write_bytes(weights)
            seconds["save"] = _lap(stages, tic)

            build, library_difference = None, {}
            if c:
                def checked_build(folder: Path, tune: bool):
                    tic = time.perf_counter()
                    try:
                        built = generate_c(functions, folder, derivatives=library_derivatives(system.n) if derivatives
                                           else None, batched=batched, tune=tune)
                    except CompileError as exc:  # name the sources as the user knows them, not the temporary folder
                        raise CompileError(f"export to {rom_dir} stopped, the folder is unchanged: "
                                           + str(exc).replace(f"{tmp}{os.sep}", "")) from None
                    seconds["codegen_compile"] = seconds.get("codegen_compile", 0.0) + _lap(stages, tic)
                    tic, difference = time.perf_counter(), {}
                    if built.library is not None:
                        loaded = load_library(built.library, functions)
                        symbolic = lambda name, args: evaluate_casadi(functions[name], args)  # noqa: E731
                        difference = compare(loaded, symbolic, verify_samples, library_rtol, "compiled C vs CasADi")
                        difference.update(_checked_derivatives(loaded, functions, system, samples, library_rtol))
                        difference.update(_checked_batch(load_library(built.library, batched), functions["ode"],
                                                         states, "compiled C"))
                    seconds["library_check"] = seconds.get("library_check", 0.0) + _lap(stages, tic)
                    return built, difference

                try:
                    build, library_difference = checked_build(tmp / "c", tune=True)
                except VerificationError as exc:  # a fault of our C tuning: CasADi's own C is exact
                    note = (f"the tuned C failed its check against CasADi ({exc}); built from CasADi's own C "
                            "instead (exact, slower)")
                    print(f"warning: export: {note}", file=sys.stderr)
                    stages.total += 2
                    # a fresh path: the rejected library stays loaded (dlopen) under the old one
                    build, library_difference = checked_build(tmp / "c-plain", tune=False)
                    shutil.rmtree(tmp / "c")
                    (tmp / "c-plain").rename(tmp / "c")
                    build = dataclasses.replace(_relocated(build, tmp / "c"), message=f"{build.message}; {note}")

            meta = _metadata(system, config, run_dir, torch_difference, library_difference, build, dataset)
            meta["batch"] = ({"size": None, "reason": unsupported} if unsupported else
                             {"size": batch, "functions": {k: {"inputs": list(i), "outputs": list(o)}
                                                           for k, (i, o) in BATCH_CONTRACT.items()},
                              "max_relative_difference_to_one_state_ode": batch_difference})
            meta["weights_sha256"] = hashlib.sha256(weights).hexdigest()
            meta["files"] = {p.relative_to(tmp).as_posix(): file_sha256(p) for p in _written(tmp, build, batched)}
            (tmp / ROM_FILE).write_text(json.dumps(sealed(meta), indent=2) + "\n")
        if build is not None:  # the paths of the folder's final place
            build = _relocated(build, rom_dir / "c")
        return ExportResult(rom_dir, torch_difference, library_difference, build, seconds, unsupported or "")


def _relocated(build: CBuild, folder: Path) -> CBuild:
    """``build`` with its files' paths in ``folder`` (same names)."""
    return dataclasses.replace(
        build, **{k: folder / p.name for k in ("source", "header", "library", "batch_source", "batch_header")
                  if (p := getattr(build, k))},
        **{k: tuple(folder / p.name for p in getattr(build, k)) for k in ("derivative_sources", "derivative_headers")})


def _checked_derivatives(loaded, functions, system, samples: int, rtol: float) -> dict[str, float]:
    """The library's derivative functions against CasADi's (``derivative_differences``); raise beyond rtol."""
    report = derivative_differences(loaded, functions, sample_arguments(system, samples))
    bad = {k: v for k, v in report.items() if not v <= rtol}
    if bad:
        raise VerificationError("compiled C vs CasADi: derivative function(s) "
                                + ", ".join(f"{k} differ by {v:.3g}" for k, v in bad.items())
                                + f" (relative), more than {rtol:g}")
    return report


def _checked_batch(batched, ode, states, what: str) -> dict[str, float]:
    """The batched functions against the one-state ``ode`` (:func:`batch_differences`) on the
    sample states (x, u); raise beyond :data:`BATCH_RTOL`."""
    report = batch_differences(batched, ode, *states) if batched else {}
    bad = {k: v for k, v in report.items() if not v <= BATCH_RTOL}
    if bad:
        raise VerificationError(f"{what} batched functions vs the one-state ode: "
                                + ", ".join(f"{k} differs by {v:.3g}" for k, v in bad.items())
                                + f" (relative), more than {BATCH_RTOL:g}")
    return report


def _lap(bar, tic: float) -> float:
    bar.update()
    return time.perf_counter() - tic


def _written(rom_dir: Path, build: CBuild | None, batched) -> list[Path]:
    files = [rom_dir / WEIGHTS_FILE, *(rom_dir / f"{name}.casadi" for name in [*CONTRACT, *batched])]
    if build is not None:
        files += [p for p in (build.source, build.header, build.library, build.batch_source, build.batch_header)
                  if p is not None]
        files += [*build.derivative_sources, *build.derivative_headers]
    return files


def _metadata(system, config, run_dir, torch_difference, library_difference, build, dataset) -> dict:
    import torch

    return {
        "name": system.name,
        "n": system.n,
        "m": system.m,
        "alpha": system.params["alpha"],
        "beta": system.params["beta"],
        "damping": config.damping,
        **({"damping_matrix": system.params["damping_matrix"].tolist()} if config.damping != "hessian" else {}),
        "kinetic": config.kinetic,
        "activation": config.activation,
        "mass_epsilon": config.mass_epsilon,
        "q_shift": system.params["q_shift"].tolist(),
        "q_scale": system.params["q_scale"].tolist(),
        "energy_scale": system.params["energy_scale"],
        "kinetic_scale": system.params["kinetic_scale"],
        "model": config.to_dict(),
        "system": recorded_system(run_dir),  # the run's data.system, data only ("" if none)
        "coordinate_names": list(system.coordinate_names),
        "physical_names": list(system.physical_names),
        "functions": {k: {"inputs": list(i), "outputs": list(o)} for k, (i, o) in CONTRACT.items()},
        "state": "x = [z; zdot] (2m); u = physical force (n), mapped by J_dec^T",
        "source_run": str(run_dir.resolve()),
        "versions": {
            "llnn_sym": llnn_sym.__version__,
            "casadi": ca.__version__,
            "numpy": np.__version__,
            "torch": torch.__version__,
            "python": platform.python_version(),
        },
        "verification": {
            "samples": "dataset rows" if dataset is not None else "q_shift +- 2 q_scale",
            "torch_max_relative_difference": torch_difference,
            "library_max_relative_difference": library_difference,
        },
        "c": None if build is None else {
            "source": build.source.name,
            "header": build.header.name,
            "library": None if build.library is None else build.library.name,
            "derivative_sources": [p.name for p in build.derivative_sources],
            "derivative_headers": [p.name for p in build.derivative_headers],
            "derivatives": build.derivatives,
            **({"batch_source": build.batch_source.name, "batch_header": build.batch_header.name}
               if build.batch_source is not None else {}),
            "compiler": build.compiler,
            "command": build.command,
            "message": build.message,
        },
    }
