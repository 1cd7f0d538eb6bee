"""The C library of a ROM folder, compiled by us from the rebuilt ROM into a per-user cache.

A ROM folder's own ``c/librom.so`` is code carried by the folder: loading it runs it. So
:func:`llnn_sym.rom_folder.load_compiled` by default never loads it; it loads the library
that :func:`cached_library` generates (``export.codegen``, as ``llnn export`` does) from the
ROM rebuilt from the folder's data (its weights and rom.json's ``model`` table) and compiles
into the cache entry

    CACHE/librom/KEY/librom.so

CACHE is ``$LLNN_CACHE_DIR``, else ``$XDG_CACHE_HOME/llnn-sym``, else ``~/.cache/llnn-sym``.
KEY is the sha256 of what determines the library: the ``model`` table, the weights' bytes,
the llnn_sym and CasADi versions, the derivatives and batch size asked for, the compiler,
its flags and the CPU (``-march=native``); never a hash the folder states. An entry is
written as a whole (``llnn_sym.folders.replacing_folder``), so a killed compile leaves none.
"""
from __future__ import annotations

import hashlib
import json
import os
import platform
import sys
from pathlib import Path

from .architecture import ModelConfig
from .batched import batch_unsupported, batched_functions
from .errors import CompilerMissingError, UserError
from .folders import replacing_folder
from .rom import WEIGHTS_FILE, library_derivatives, read_weights, rom_from_arrays, rom_functions

#: the environment variable that overrides the cache folder
CACHE_ENV = "LLNN_CACHE_DIR"
LIBRARY = "librom.so"
#: gcc's throughput on generated C at the default flags, bytes of source per CPU second (the
#: two-dof ROM's 10 MB of units with derivatives: 120 s of CPU)
_COMPILE_RATE = 0.08e6


def cache_dir() -> Path:
    """The folder of the compiled ROM libraries: ``CACHE/librom`` (see the module docstring)."""
    root = os.environ.get(CACHE_ENV) or Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "llnn-sym"
    return Path(root) / "librom"


def _private(folder: Path) -> Path:
    """``folder``, created for this user only; refused if another user could write into it."""
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    info = folder.stat()
    if info.st_uid != os.getuid() or info.st_mode & 0o022:
        raise UserError(f"{folder} (the compiled-library cache; ${CACHE_ENV} sets it) is not private: it must "
                        "belong to you and be writable by no one else, since what is there gets loaded")
    return folder


def _cpu() -> str:
    """The processor's model name (``-march=native`` compiles for it)."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return platform.processor()
    return next((line.split(":", 1)[1].strip() for line in lines if line.startswith("model name")), "")


def library_key(model: dict, weights: bytes, derivatives: bool, batch: int | None) -> str:
    """The cache key of a ROM's library (sha256 hex; see the module docstring)."""
    import casadi as ca

    import llnn_sym
    from export.codegen import compile_flags, find_compiler

    content = {"model": model, "weights_sha256": hashlib.sha256(weights).hexdigest(),
               "llnn_sym": llnn_sym.__version__, "casadi": ca.__version__,
               "derivatives": library_derivatives(int(model["n"])) if derivatives else {}, "batch": batch,
               "compiler": find_compiler(), "cflags": compile_flags(), "machine": platform.machine(), "cpu": _cpu()}
    return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()


def cached_library(rom_dir: Path, model: dict, derivatives: bool, batch: int | None) -> Path:
    """The cached library of the ROM in ``rom_dir``, compiled first if the cache has none.

    Parameters
    ----------
    rom_dir : Path
        A ROM folder, already checked (``load_rom_folder``).
    model : dict
        Its rom.json's ``model`` table.
    derivatives : bool
        Put the derivative functions of :func:`llnn_sym.rom.library_derivatives` into the library.
    batch : int or None
        Batch size of the batched functions (``llnn_sym.batched``); None: none (also for the
        model variants that have none).

    Raises
    ------
    CompilerMissingError
        If the library must be compiled and there is no C compiler.
    """
    from export.codegen import build_sources, compile_build, find_compiler, generate_c

    weights = (rom_dir / WEIGHTS_FILE).read_bytes()  # read once: what is hashed is what is compiled
    config = ModelConfig.from_dict(model, source=f"{rom_dir} model")
    batch = None if batch_unsupported(config) else batch
    entry = _private(cache_dir()) / library_key(model, weights, derivatives, batch)
    if (entry / LIBRARY).is_file():
        return entry / LIBRARY
    if find_compiler() is None:
        raise CompilerMissingError(
            f"no C compiler to compile the C of {rom_dir} into {cache_dir()}: install gcc or set CC; for a ROM "
            "folder you made yourself, --trust-library (trust=True) loads its own c/librom.so instead")
    arrays = read_weights(rom_dir, weights)
    with replacing_folder(entry, lambda name: True, "compiled-library cache entry") as tmp:
        build = generate_c(rom_functions(rom_from_arrays(config, arrays)), tmp, compile=False,
                           derivatives=library_derivatives(config.n) if derivatives else None,
                           batched=batched_functions(config, arrays, batch) if batch else None)
        sources = [p.stat().st_size for p in build_sources(build)]
        estimate = max(max(sources), sum(sources) / (os.cpu_count() or 1)) / _COMPILE_RATE
        print(f"compiling the ROM's C into {entry} (first use, ~{estimate:.0f} s)", file=sys.stderr, flush=True)
        compile_build(build)
        for source in tmp.iterdir():  # the entry keeps the library only
            if source.name != LIBRARY:
                source.unlink()
    return entry / LIBRARY
