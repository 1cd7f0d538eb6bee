"""C code of the ROM's functions: generation with CasADi, compilation, loading back.

The translation unit ``NAME.c`` with header ``NAME.h`` holds every function under
its contract name (``ode``, ``encode``, ...; CasADi's calling convention, see the
header). With ``derivatives``, each differentiated function F gets a second unit
``NAME_F_derivatives.c`` (and ``.h``) with the derivative functions under the names
``casadi.external`` looks up (:func:`llnn_sym.rom.derivative_functions`): ``jac_F``, ``fwd1_F``,
``adj1_F`` and, at order 2, ``fwd1_adj1_F`` (forward over reverse, what ``hessian``
and IPOPT's exact Hessian evaluate); which of them a ROM's library carries is
:func:`llnn_sym.rom.library_derivatives` (no ``jac_ode``, ``jac_ode_implicit`` above
n = 200). The units are compiled side by side, one per core, and linked into the
shared library ``libNAME.so`` that ``casadi.external`` loads and C programs link;
``NAME.c`` alone still builds the functions without derivatives.

The networks' cost is in CasADi's dense matrix product kernel
``casadi_mtimes_dense``, whose generic loops accumulate into memory through a
run-time stride and do not vectorize. :func:`generate_c` replaces that one
kernel's body by a call of an equivalent one, ``llnn_mtimes`` (same arguments, same
result up to the order of summation), that accumulates in register blocks over contiguous
memory (32 x 6 blocks for many columns, 64-row panels for one or two), with ``omp simd``
loops that ``-fopenmp-simd`` turns into vector instructions (without it the pragmas are
ignored). CasADi's elementwise loops are fused, one loop per run of them, and products into
cleared accumulators write instead of adding (:mod:`export.fusion`). Where the toolchain has
glibc's vector math library, the activations' ``erf``, ``exp``, ... are declared to have SIMD
variants, so the elementwise loops evaluate 8 of them per call (:func:`vector_math_flags`;
libmvec's functions are accurate to 4 ulp). Every compiled library is checked against the
CasADi functions before it is accepted (``export.folder``).
"""
from __future__ import annotations

import dataclasses
import functools
import os
import shlex
import shutil
import subprocess
import tempfile
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import casadi as ca

from llnn_sym.errors import UserError
from llnn_sym.rom import derivative_functions

from .fusion import fuse_elementwise

#: compiler flags for the shared library; CFLAGS in the environment overrides them
DEFAULT_CFLAGS = "-O3 -march=native -mprefer-vector-width=512 -fopenmp-simd"
#: the fallback when a compiler rejects DEFAULT_CFLAGS
PORTABLE_CFLAGS = "-O2"

_KERNEL_SIGNATURE = (
    "void casadi_mtimes_dense(const casadi_real* x, casadi_int nrow_x, casadi_int ncol_x,\n"
    "    const casadi_real* y, casadi_int ncol_y, casadi_real* z, casadi_int tr) {\n"
)
#: the replacement kernel, ``llnn_mtimes``: ``casadi_mtimes_dense``'s arguments and ``set``: z = x y
#: instead of z += x y (:func:`export.fusion.fuse_elementwise` calls it so where z is known zero)
_KERNEL = """static void llnn_mtimes(const casadi_real* x, casadi_int nrow_x, casadi_int ncol_x,
    const casadi_real* y, casadi_int ncol_y, casadi_real* z, casadi_int tr, int set) {
  casadi_int i, j, k;
  casadi_real s;
  /* llnn-sym: z += x y (tr = 0) or z += x' y (tr = 1), dense column-major; z = ... with set */
#define LLNN_ADD(dst, value) ((dst) = set ? (value) : (dst) + (value))
  if (tr) {
    for (i=0; i<ncol_y; ++i) {
      for (j=0; j<ncol_x; ++j) {
        const casadi_real *xj = x + j*nrow_x, *yi = y + i*nrow_x;
        s = 0;
        _Pragma("omp simd reduction(+:s)")
        for (k=0; k<nrow_x; ++k) s += xj[k] * yi[k];
        LLNN_ADD(z[j + i*ncol_x], s);
      }
    }
  } else if (nrow_x == 1 && ncol_x < 16) {
    /* row vector times a matrix of few rows (a first layer): all columns in parallel, with a
       constant stride for two or three rows (vector permutations instead of gathers) */
    if (set) for (i=0; i<ncol_y; ++i) z[i] = 0;
    if (ncol_x == 2) {
      const casadi_real a = x[0], b = x[1];
      _Pragma("omp simd")
      for (i=0; i<ncol_y; ++i) z[i] += a * y[2*i] + b * y[2*i+1];
    } else if (ncol_x == 3) {
      const casadi_real a = x[0], b = x[1], c = x[2];
      _Pragma("omp simd")
      for (i=0; i<ncol_y; ++i) z[i] += a * y[3*i] + b * y[3*i+1] + c * y[3*i+2];
    } else {
      for (k=0; k<ncol_x; ++k) {
        const casadi_real a = x[k], *yk = y + k;
        _Pragma("omp simd")
        for (i=0; i<ncol_y; ++i) z[i] += a * yk[i*ncol_x];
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
      LLNN_ADD(z[i], s0);
      LLNN_ADD(z[i+1], s1);
      LLNN_ADD(z[i+2], s2);
      LLNN_ADD(z[i+3], s3);
    }
    for (; i<ncol_y; ++i) {
      const casadi_real *yi = y + i*ncol_x;
      s = 0;
      _Pragma("omp simd reduction(+:s)")
      for (k=0; k<ncol_x; ++k) s += x[k] * yi[k];
      LLNN_ADD(z[i], s);
    }
  } else {
    /* matrix times matrix (a network layer on a batch of states, or on a value and its tangent): blocks of 16 rows x 4 columns
       of z accumulate in eight vector registers (GCC/clang vector extensions), x's 16-row panel
       stays in L1 */
    casadi_int j0 = 0;
#if defined(__GNUC__)
    typedef double v8 __attribute__((vector_size(64), aligned(8)));
    if (ncol_y <= 2) {
      /* one or two columns (a layer on a value and its tangent): 64-row panels, each column of
         x loaded once for both columns of y, sixteen accumulators */
      const casadi_real *c0 = y, *c1 = ncol_y > 1 ? y + ncol_x : y;
      int q;
      for (; j0+64<=nrow_x; j0+=64) {
        const casadi_real *xk = x + j0;
        v8 a[8] = {{0}}, b[8] = {{0}};
        for (k=0; k<ncol_x; ++k, xk += nrow_x) {
          for (q=0; q<8; ++q) __builtin_prefetch(xk + 8*nrow_x + 8*q);  /* 8 columns ahead: +6 % from L2 */
          for (q=0; q<8; ++q) {
            v8 p = *(const v8*)(xk + 8*q);
            a[q] += p * c0[k];
            b[q] += p * c1[k];
          }
        }
        for (q=0; q<8; ++q) LLNN_ADD(((v8*)(z + j0))[q], a[q]);
        if (ncol_y > 1) for (q=0; q<8; ++q) LLNN_ADD(((v8*)(z + j0 + nrow_x))[q], b[q]);
      }
    }
    /* many columns (a layer on a batch): blocks of 32 rows x 6 columns of z in 24 accumulators,
       each loaded column of x's 32-row panel (in L1) used for six columns of y */
    casadi_int i6 = ncol_y >= 6 ? ncol_y - ncol_y % 6 : 0, r32 = i6 ? nrow_x - nrow_x % 32 : 0;
    casadi_int jj;
    for (jj=0; jj<r32; jj+=32) {  /* j0 is 0 here: the one- or two-column path did nothing */
      for (i=0; i<i6; i+=6) {
        const casadi_real *xk = x + jj, *y0 = y + i*ncol_x;
        const casadi_real *y1 = y0 + ncol_x, *y2 = y1 + ncol_x, *y3 = y2 + ncol_x, *y4 = y3 + ncol_x, *y5 = y4 + ncol_x;
        v8 a0 = {0}, a1 = {0}, a2 = {0}, a3 = {0}, a4 = {0}, a5 = {0};
        v8 b0 = {0}, b1 = {0}, b2 = {0}, b3 = {0}, b4 = {0}, b5 = {0};
        v8 c0 = {0}, c1 = {0}, c2 = {0}, c3 = {0}, c4 = {0}, c5 = {0};
        v8 d0 = {0}, d1 = {0}, d2 = {0}, d3 = {0}, d4 = {0}, d5 = {0};
        for (k=0; k<ncol_x; ++k, xk += nrow_x) {
          v8 p = *(const v8*)xk, q = *(const v8*)(xk + 8), r = *(const v8*)(xk + 16), t = *(const v8*)(xk + 24);
          casadi_real s0 = y0[k], s1 = y1[k], s2 = y2[k], s3 = y3[k], s4 = y4[k], s5 = y5[k];
          a0 += p * s0; b0 += q * s0; c0 += r * s0; d0 += t * s0;
          a1 += p * s1; b1 += q * s1; c1 += r * s1; d1 += t * s1;
          a2 += p * s2; b2 += q * s2; c2 += r * s2; d2 += t * s2;
          a3 += p * s3; b3 += q * s3; c3 += r * s3; d3 += t * s3;
          a4 += p * s4; b4 += q * s4; c4 += r * s4; d4 += t * s4;
          a5 += p * s5; b5 += q * s5; c5 += r * s5; d5 += t * s5;
        }
#define LLNN_STORE(c, A, B, C, D) { casadi_real *zc = z + jj + (i+c)*nrow_x; \
          LLNN_ADD(*(v8*)zc, A); LLNN_ADD(*(v8*)(zc + 8), B); LLNN_ADD(*(v8*)(zc + 16), C); LLNN_ADD(*(v8*)(zc + 24), D); }
        LLNN_STORE(0, a0, b0, c0, d0) LLNN_STORE(1, a1, b1, c1, d1) LLNN_STORE(2, a2, b2, c2, d2)
        LLNN_STORE(3, a3, b3, c3, d3) LLNN_STORE(4, a4, b4, c4, d4) LLNN_STORE(5, a5, b5, c5, d5)
#undef LLNN_STORE
      }
    }
    for (; j0+16<=nrow_x; j0+=16) {
      for (i=j0<r32 ? i6 : 0; i<ncol_y; i+=4) {  /* the columns left over in the 32-row panels */
        casadi_int c, nc = ncol_y-i < 4 ? ncol_y-i : 4;
        const casadi_real *y0 = y + i*ncol_x, *xk = x + j0;
        const casadi_real *y1 = nc > 1 ? y0 + ncol_x : y0, *y2 = nc > 2 ? y0 + 2*ncol_x : y0;
        const casadi_real *y3 = nc > 3 ? y0 + 3*ncol_x : y0;
        v8 a0 = {0}, b0 = {0}, a1 = {0}, b1 = {0}, a2 = {0}, b2 = {0}, a3 = {0}, b3 = {0};
        for (k=0; k<ncol_x; ++k, xk += nrow_x) {
          v8 lo = *(const v8*)xk, hi = *(const v8*)(xk + 8);
          a0 += lo * y0[k]; b0 += hi * y0[k];
          a1 += lo * y1[k]; b1 += hi * y1[k];
          a2 += lo * y2[k]; b2 += hi * y2[k];
          a3 += lo * y3[k]; b3 += hi * y3[k];
        }
        for (c=0; c<nc; ++c) {
          v8 *zc = (v8*)(z + j0 + (i+c)*nrow_x);
          LLNN_ADD(zc[0], c == 0 ? a0 : c == 1 ? a1 : c == 2 ? a2 : a3);
          LLNN_ADD(zc[1], c == 0 ? b0 : c == 1 ? b1 : c == 2 ? b2 : b3);
        }
      }
    }
#endif
    if (j0 == 0 && nrow_x < 16 && nrow_x*ncol_x <= 4096 && (ncol_y > nrow_x || ncol_x >= 16)) {
      /* few rows (an output layer): dot products of x's rows, transposed once, with y's columns */
      casadi_real xt[4096];
      for (k=0; k<ncol_x; ++k) for (j=0; j<nrow_x; ++j) xt[j*ncol_x + k] = x[j + k*nrow_x];
      for (i=0; i<ncol_y; ++i) {
        const casadi_real *yi = y + i*ncol_x;
        for (j=0; j<nrow_x; ++j) {
          const casadi_real *xj = xt + j*ncol_x;
          s = 0;
          _Pragma("omp simd reduction(+:s)")
          for (k=0; k<ncol_x; ++k) s += xj[k] * yi[k];
          LLNN_ADD(z[j + i*nrow_x], s);
        }
      }
      return;
    }
    for (i=0; i<ncol_y; ++i) {  /* the rows left over */
      casadi_real *zi = z + i*nrow_x;
      if (set) for (j=j0; j<nrow_x; ++j) zi[j] = 0;
      for (k=0; k<ncol_x; ++k) {
        const casadi_real *xk = x + k*nrow_x, a = y[k + i*ncol_x];
        for (j=j0; j<nrow_x; ++j) zi[j] += xk[j] * a;
      }
    }
  }
#undef LLNN_ADD
}
"""
_KERNEL_BODY = "  llnn_mtimes(x, nrow_x, ncol_x, y, ncol_y, z, tr, 0);\n}\n"


#: the elementwise math of the activations declared vectorizable (glibc's libmvec has SIMD
#: variants of each), so that CasADi's elementwise loops call 8 lanes at a time; active only
#: when compiled with -D:data:`VECTOR_MATH_MACRO` (:func:`vector_math_flags`)
VECTOR_MATH_MACRO = "LLNN_VECTOR_MATH"
_VECTOR_MATH_DECLARATIONS = f"""
#ifdef {VECTOR_MATH_MACRO}
""" + "".join(f'__attribute__((simd("notinbranch"))) extern double {f}(double);\n'
              for f in ("erf", "exp", "expm1", "log1p", "tanh")) + "#endif\n"
_MATH_INCLUDE = "#include <math.h>\n"


def tune_source(source: str, fuse: bool = True) -> tuple[str, bool]:
    """``source`` with the body of ``casadi_mtimes_dense`` replaced, the vector math declared
    (:data:`VECTOR_MATH_MACRO`) and, with ``fuse``, the elementwise loops fused
    (:mod:`export.fusion`); False (and ``source`` unchanged) if the kernel was not found."""
    start = source.find(_KERNEL_SIGNATURE)
    if start < 0:
        return source, False
    body = start + len(_KERNEL_SIGNATURE)
    end = source.index("\n}\n", body) + 3
    source = source[:start] + _KERNEL + source[start:body] + _KERNEL_BODY + source[end:]
    source = source.replace(_MATH_INCLUDE, _MATH_INCLUDE + _VECTOR_MATH_DECLARATIONS, 1)
    return (fuse_elementwise(source, set_products=True) if fuse else source), True


class CompileError(UserError):
    """The C compiler failed on the generated sources."""


@dataclasses.dataclass(frozen=True)
class CBuild:
    """The outcome of :func:`generate_c`.

    Attributes
    ----------
    source, header : Path
        The contract functions' translation unit and header.
    library : Path or None
        None when nothing was compiled (no compiler, or compilation not asked for).
    compiler : str or None
    command : str
        The compile commands that were run ('' if none).
    message : str
        What happened, one line.
    derivative_sources, derivative_headers : tuple of Path
        The units of the derivative functions, one per differentiated function.
    batch_source, batch_header : Path or None
        The unit ``NAME_batch.c`` of the batched functions (``llnn_sym.batched``), if any.
    derivatives : dict of str to list of str
        The derivative functions in the library (prefixes ``jac``, ``fwd1``, ...), per function.
    """

    source: Path
    header: Path
    library: Path | None
    compiler: str | None
    command: str
    message: str
    derivative_sources: tuple[Path, ...] = ()
    derivative_headers: tuple[Path, ...] = ()
    derivatives: dict = dataclasses.field(default_factory=dict)
    batch_source: Path | None = None
    batch_header: Path | None = None


def find_compiler() -> str | None:
    """``$CC`` if set, else the first of gcc, cc, clang on the PATH."""
    if os.environ.get("CC"):
        return shutil.which(os.environ["CC"]) or None
    return next((path for c in ("gcc", "cc", "clang") if (path := shutil.which(c))), None)


def _write_unit(functions, c_dir: Path, name: str, tune: bool) -> tuple[Path, Path]:
    """``c_dir/NAME.c`` and ``NAME.h`` of ``functions`` (the dense kernel replaced with ``tune``)."""
    cg = ca.CodeGenerator(f"{name}.c", {"with_header": True})
    for f in functions:
        cg.add(f)
    cg.generate(str(c_dir) + os.sep)
    source, header = c_dir / f"{name}.c", c_dir / f"{name}.h"
    if tune:
        text, _ = tune_source(source.read_text())
        source.write_text(text)
    return source, header


def generate_c(
    functions: Mapping[str, ca.Function],
    c_dir: Path,
    name: str = "rom",
    compile: bool = True,
    tune: bool = True,
    derivatives: Mapping[str, Sequence[str]] | None = None,
    batched: Mapping[str, ca.Function] | None = None,
) -> CBuild:
    """Write ``c_dir/NAME.c`` and ``NAME.h`` and, if a compiler exists, ``libNAME.so``.

    With ``tune``, the dense product kernel is replaced and the elementwise loops are fused (see the
    module docstring).
    ``derivatives`` maps names of ``functions`` to the derivative functions the library carries
    for them (prefixes such as ``jac``, ``fwd1``: :func:`llnn_sym.rom.derivative_functions`),
    each function's in its own unit ``NAME_F_derivatives.c``. ``batched`` functions (``llnn_sym.batched``) go into the unit
    ``NAME_batch.c`` of the same library.

    Raises
    ------
    CompileError
        If the compiler rejects the generated code (its error output included).
    """
    c_dir = Path(c_dir)
    c_dir.mkdir(parents=True, exist_ok=True)
    derivatives = dict(derivatives or {})
    unknown = sorted(set(derivatives) - set(functions))
    if unknown:
        raise ValueError(f"derivatives of {', '.join(unknown)} asked for, but no such function is generated")
    source, header = _write_unit(functions.values(), c_dir, name, tune)
    units = [_write_unit(derivative_functions(functions[f], kinds), c_dir, f"{name}_{f}_derivatives", tune)
             for f, kinds in derivatives.items()]
    parts = dict(derivative_sources=tuple(s for s, _ in units), derivative_headers=tuple(h for _, h in units),
                 derivatives=derivatives)
    if batched:
        parts["batch_source"], parts["batch_header"] = _write_unit(batched.values(), c_dir, f"{name}_batch", tune)
    build = CBuild(source, header, None, None, "", "C sources written; compilation skipped", **parts)
    return compile_build(build, name) if compile else build


def build_sources(build: CBuild) -> list[Path]:
    """The translation units of ``build``: the contract's, the derivative units, the batched one."""
    return [build.source, *build.derivative_sources, *([build.batch_source] if build.batch_source else [])]


def compile_build(build: CBuild, name: str = "rom") -> CBuild:
    """``build`` (sources written by :func:`generate_c` with ``compile=False``) compiled into
    ``libNAME.so`` beside them; unchanged but for its message if there is no C compiler.

    Raises
    ------
    CompileError
        If the compiler rejects the generated code (its error output included).
    """
    compiler = find_compiler()
    if compiler is None:
        return dataclasses.replace(
            build, message="no C compiler found (set CC, or install gcc); C sources written, library not compiled")
    library = build.source.parent / f"lib{name}.so"
    command = compile_library(compiler, build_sources(build), library)
    return dataclasses.replace(build, library=library, compiler=compiler, command=command,
                               message=f"compiled {library.name}")


def compile_flags(default: str = DEFAULT_CFLAGS) -> list[str]:
    """The flag sets to try, in order: ``$CFLAGS`` alone if set, else ``default`` (with
    :func:`vector_math_flags` where the toolchain has them) then :data:`PORTABLE_CFLAGS` (the
    default flags are x86-minded; a compiler that rejects them gets a portable -O2)."""
    if "CFLAGS" in os.environ:
        return [os.environ["CFLAGS"]]
    vector = vector_math_flags() if default == DEFAULT_CFLAGS else ""
    return [f"{default} {vector}".strip(), PORTABLE_CFLAGS]


@functools.cache
def vector_math_flags() -> str:
    """``-DLLNN_VECTOR_MATH -fno-math-errno`` if the compiler, with :data:`DEFAULT_CFLAGS`, compiles, links
    (``-lmvec``: glibc >= 2.35 on x86-64) and runs a loop of the declared functions, else ''.
    Probed once per process."""
    compiler = find_compiler()
    if compiler is None:
        return ""
    probe = ("#include <stdio.h>\n" + _MATH_INCLUDE + _VECTOR_MATH_DECLARATIONS
             + "int main(void) { double x[64], y[64]; int i; for (i=0; i<64; ++i) x[i] = 0.01*i;\n"
               "  for (i=0; i<64; ++i) y[i] = erf(x[i]) + exp(x[i]) + expm1(x[i]) + log1p(x[i]) + tanh(x[i]);\n"
               "  printf(\"%.3f\\n\", y[63]); return 0; }\n")
    wanted = f"-D{VECTOR_MATH_MACRO} -fno-math-errno"
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "probe.c").write_text(probe)
        cmd = [compiler, *shlex.split(DEFAULT_CFLAGS), *shlex.split(wanted), "probe.c", "-o", "probe", "-lmvec", "-lm"]
        built = subprocess.run(cmd, cwd=tmp, capture_output=True).returncode == 0
        ran = built and subprocess.run(["./probe"], cwd=tmp, capture_output=True).returncode == 0
    return wanted if ran else ""


def compile_library(compiler: str, sources, library: Path, flag_sets=None, include_dirs=()) -> str:
    """Compile C ``sources`` (in ``library``'s folder) to the shared ``library``; the commands run.

    Each source is compiled to an object file by its own compiler process, as many at
    a time as there are cores, then linked; the objects are removed. The flag sets
    (default :func:`compile_flags`) are tried in order until one compiles every source.

    Raises
    ------
    CompileError
        With the failing command and the compiler's error output, if every flag set fails.
    """
    folder, includes = Path(library).parent, [f"-I{d}" for d in include_dirs]
    objects = [folder / f"{Path(s).stem}.o" for s in sources]
    for flags in flag_sets or compile_flags():
        commands = [[compiler, *shlex.split(flags), "-fPIC", *includes, "-c", Path(s).name, "-o", o.name]
                    for s, o in zip(sources, objects)]
        with ThreadPoolExecutor(max_workers=min(len(commands), os.cpu_count() or 1)) as pool:
            runs = list(pool.map(lambda cmd: subprocess.run(cmd, cwd=folder, capture_output=True, text=True),
                                 commands))
        failed = next(((f"compiling {s}", r) for s, r in zip(sources, runs) if r.returncode != 0), None)
        if failed is None:
            vector_math = ["-lmvec"] if f"-D{VECTOR_MATH_MACRO}" in flags else []
            link = [compiler, *shlex.split(flags), "-shared", *(o.name for o in objects),
                    "-o", Path(library).name, *vector_math, "-lm"]
            run = subprocess.run(link, cwd=folder, capture_output=True, text=True)
            failed = None if run.returncode == 0 else (f"linking {library}", run)
        for o in objects:
            o.unlink(missing_ok=True)
        if failed is None:
            return "; ".join(shlex.join(c) for c in [*commands, link])
    what, run = failed
    raise CompileError(f"{what} failed ({shlex.join(run.args)}):\n{run.stderr[-4000:]}")


def load_library(library: Path, names) -> dict[str, ca.Function]:
    """The functions ``names`` of a compiled library, through ``casadi.external``."""
    return {n: ca.external(n, str(Path(library).resolve())) for n in names}
