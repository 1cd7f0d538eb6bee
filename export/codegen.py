"""C code of the ROM's functions: generation with CasADi, compilation, loading back.

One translation unit ``NAME.c`` with header ``NAME.h`` holds every function under
its contract name (``ode``, ``encode``, ...; CasADi's calling convention, see the
header), compiled to the shared library ``libNAME.so`` that ``casadi.external``
loads and C programs link.

The networks' cost is in CasADi's dense matrix product kernel
``casadi_mtimes_dense``, whose generic loops accumulate into memory through a
run-time stride and do not vectorize. :func:`generate_c` replaces that one
kernel's body by an equivalent one (same arguments, same result up to the order
of summation) that accumulates in registers over contiguous memory, with
``omp simd`` reductions that ``-fopenmp-simd`` turns into vector instructions
(without it the pragmas are ignored). Every compiled library is checked against
the CasADi functions before it is accepted (``export.folder``).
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

from llnn_sym.errors import UserError

#: compiler flags for the shared library; CFLAGS in the environment overrides them
DEFAULT_CFLAGS = "-O3 -march=native -mprefer-vector-width=512 -fopenmp-simd"
#: the fallback when a compiler rejects DEFAULT_CFLAGS
PORTABLE_CFLAGS = "-O2"

_KERNEL_SIGNATURE = (
    "void casadi_mtimes_dense(const casadi_real* x, casadi_int nrow_x, casadi_int ncol_x,\n"
    "    const casadi_real* y, casadi_int ncol_y, casadi_real* z, casadi_int tr) {\n"
)
_KERNEL_BODY = """  casadi_int i, j, k;
  casadi_real s;
  /* llnn-sym: z += x y (tr = 0) or z += x' y (tr = 1), dense column-major */
  if (tr) {
    for (i=0; i<ncol_y; ++i) {
      for (j=0; j<ncol_x; ++j) {
        const casadi_real *xj = x + j*nrow_x, *yi = y + i*nrow_x;
        s = 0;
        _Pragma("omp simd reduction(+:s)")
        for (k=0; k<nrow_x; ++k) s += xj[k] * yi[k];
        z[j + i*ncol_x] += s;
      }
    }
  } else if (nrow_x == 1) {
    /* row vector times matrix: four dot products at a time hide the FMA latency */
    for (i=0; i+4<=ncol_y; i+=4) {
      const casadi_real *y0 = y + i*ncol_x, *y1 = y0 + ncol_x, *y2 = y1 + ncol_x, *y3 = y2 + ncol_x;
      casadi_real s0 = 0, s1 = 0, s2 = 0, s3 = 0;
      _Pragma("omp simd reduction(+:s0,s1,s2,s3)")
      for (k=0; k<ncol_x; ++k) {
        s0 += x[k] * y0[k];
        s1 += x[k] * y1[k];
        s2 += x[k] * y2[k];
        s3 += x[k] * y3[k];
      }
      z[i] += s0;
      z[i+1] += s1;
      z[i+2] += s2;
      z[i+3] += s3;
    }
    for (; i<ncol_y; ++i) {
      const casadi_real *yi = y + i*ncol_x;
      s = 0;
      _Pragma("omp simd reduction(+:s)")
      for (k=0; k<ncol_x; ++k) s += x[k] * yi[k];
      z[i] += s;
    }
  } else {
    for (i=0; i<ncol_y; ++i) {
      casadi_real *zi = z + i*nrow_x;
      for (k=0; k<ncol_x; ++k) {
        const casadi_real *xk = x + k*nrow_x, a = y[k + i*ncol_x];
        for (j=0; j<nrow_x; ++j) zi[j] += xk[j] * a;
      }
    }
  }
}
"""


def tune_dense_product(source: str) -> tuple[str, bool]:
    """``source`` with the body of ``casadi_mtimes_dense`` replaced; False if it was not found."""
    start = source.find(_KERNEL_SIGNATURE)
    if start < 0:
        return source, False
    body = start + len(_KERNEL_SIGNATURE)
    end = source.index("\n}\n", body) + 3
    return source[:body] + _KERNEL_BODY + source[end:], True


class CompileError(UserError):
    """The C compiler failed on the generated sources."""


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
    functions: Mapping[str, ca.Function],
    c_dir: Path,
    name: str = "rom",
    compile: bool = True,
    tune: bool = True,
) -> CBuild:
    """Write ``c_dir/NAME.c`` and ``NAME.h`` and, if a compiler exists, ``libNAME.so``.

    With ``tune``, the dense product kernel is replaced (see the module docstring).

    Raises
    ------
    CompileError
        If the compiler rejects the generated code (its error output included).
    """
    c_dir = Path(c_dir)
    c_dir.mkdir(parents=True, exist_ok=True)
    cg = ca.CodeGenerator(f"{name}.c", {"with_header": True})
    for f in functions.values():
        cg.add(f)
    cg.generate(str(c_dir) + os.sep)
    source, header = c_dir / f"{name}.c", c_dir / f"{name}.h"
    if tune:
        text, _ = tune_dense_product(source.read_text())
        source.write_text(text)
    if not compile:
        return CBuild(source, header, None, None, "", "C sources written; compilation skipped")
    compiler = find_compiler()
    if compiler is None:
        return CBuild(
            source, header, None, None, "",
            "no C compiler found (set CC, or install gcc); C sources written, library not compiled",
        )
    library = c_dir / f"lib{name}.so"
    # the default flags are x86-minded; a compiler that rejects them gets a portable -O2
    attempts = [os.environ["CFLAGS"]] if "CFLAGS" in os.environ else [DEFAULT_CFLAGS, PORTABLE_CFLAGS]
    for flags in attempts:
        cmd = [compiler, *shlex.split(flags), "-fPIC", "-shared", source.name, "-o", library.name, "-lm"]
        run = subprocess.run(cmd, cwd=c_dir, capture_output=True, text=True)
        if run.returncode == 0:
            return CBuild(source, header, library, compiler, shlex.join(cmd), f"compiled {library.name}")
    raise CompileError(f"compiling {source} failed ({shlex.join(cmd)}):\n{run.stderr[-4000:]}")


def load_library(library: Path, names) -> dict[str, ca.Function]:
    """The functions ``names`` of a compiled library, through ``casadi.external``."""
    return {n: ca.external(n, str(Path(library).resolve())) for n in names}
