"""C code of the ROM's functions: generation with CasADi, compilation, loading back.

One translation unit ``NAME.c`` with header ``NAME.h`` holds every function under
its contract name (``ode``, ``encode``, ...; CasADi's calling convention, see the
header), compiled to the shared library ``libNAME.so`` that ``casadi.external``
loads and C programs link.
"""
from __future__ import annotations

import dataclasses
import os
import shlex
import shutil
import subprocess
from collections.abc import Mapping
from pathlib import Path

import casadi as ca

#: compiler flags for the shared library; CFLAGS in the environment overrides them
DEFAULT_CFLAGS = "-O3 -march=native"


@dataclasses.dataclass(frozen=True)
class CBuild:
    """The outcome of :func:`generate_c`.

    Attributes
    ----------
    source, header : Path
    library : Path or None
        None when nothing was compiled (no compiler, or compilation not asked for).
    compiler : str or None
    command : str
        The compile command that was run ('' if none).
    message : str
        What happened, one line.
    """

    source: Path
    header: Path
    library: Path | None
    compiler: str | None
    command: str
    message: str


def find_compiler() -> str | None:
    """``$CC`` if set, else the first of gcc, cc, clang on the PATH."""
    if os.environ.get("CC"):
        return shutil.which(os.environ["CC"]) or None
    return next((path for c in ("gcc", "cc", "clang") if (path := shutil.which(c))), None)


def generate_c(
    functions: Mapping[str, ca.Function], c_dir: Path, name: str = "rom", compile: bool = True
) -> CBuild:
    """Write ``c_dir/NAME.c`` and ``NAME.h`` and, if a compiler exists, ``libNAME.so``.

    Raises
    ------
    RuntimeError
        If the compiler rejects the generated code (its error output included).
    """
    c_dir = Path(c_dir)
    c_dir.mkdir(parents=True, exist_ok=True)
    cg = ca.CodeGenerator(f"{name}.c", {"with_header": True})
    for f in functions.values():
        cg.add(f)
    cg.generate(str(c_dir) + os.sep)
    source, header = c_dir / f"{name}.c", c_dir / f"{name}.h"
    if not compile:
        return CBuild(source, header, None, None, "", "C sources written; compilation skipped")
    compiler = find_compiler()
    if compiler is None:
        return CBuild(
            source, header, None, None, "",
            "no C compiler found (set CC, or install gcc); C sources written, library not compiled",
        )
    library = c_dir / f"lib{name}.so"
    flags = shlex.split(os.environ.get("CFLAGS", DEFAULT_CFLAGS))
    cmd = [compiler, *flags, "-fPIC", "-shared", source.name, "-o", library.name, "-lm"]
    run = subprocess.run(cmd, cwd=c_dir, capture_output=True, text=True)
    if run.returncode != 0:
        raise RuntimeError(f"compiling {source} failed ({shlex.join(cmd)}):\n{run.stderr[-4000:]}")
    return CBuild(source, header, library, compiler, shlex.join(cmd), f"compiled {library.name}")


def load_library(library: Path, names) -> dict[str, ca.Function]:
    """The functions ``names`` of a compiled library, through ``casadi.external``."""
    return {n: ca.external(n, str(Path(library).resolve())) for n in names}
