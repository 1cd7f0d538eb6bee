"""export.fusion: CasADi's elementwise loops fused, against CasADi's own evaluation."""
import casadi as ca
import numpy as np
import pytest

from export.codegen import find_compiler, generate_c
from export.fusion import fuse_elementwise

needs_cc = pytest.mark.skipif(find_compiler() is None, reason="no C compiler")


def _elementwise_function(width: int) -> ca.Function:
    """A layer and the elementwise forms CasADi generates (binary, scalar-times, in-place,
    unary calls, if_else, fmin / fmax, comparisons, fills, columns copied out, concatenations),
    on (width, 3) blocks, with products into zeros and into a live accumulator between runs."""
    x, y = ca.MX.sym("x", width, 3), ca.MX.sym("y", width, 3)
    W = ca.MX(ca.DM(np.random.default_rng(0).normal(size=(width, width))))
    a = ca.mtimes(W, x) + 0.5
    b = ca.erf(a * 0.7) * ca.exp(-a * a) + ca.fmin(a, 0.3) - ca.fmax(y, -0.2) / (1 + y * y)
    c = ca.if_else(a > 0, ca.log1p(ca.exp(ca.fmin(a, 20))), ca.tanh(b), False) + ca.sqrt(ca.fabs(y))
    d = ca.mac(W, c, b)  # adds to b, which stays live
    both = ca.mtimes(W, ca.horzcat(ca.erf(d[:, 1]), c[:, 2] * d[:, 0]))  # columns out, concatenated in
    return ca.Function("f", [x, y], [d * c + ca.DM.ones(width, 3), ca.sum1(b), a >= y, both[:, 0] * both[:, 1]])


@needs_cc
@pytest.mark.parametrize("width", [5, 40])
def test_fused_code_equals_casadi(tmp_path, width):
    f = _elementwise_function(width)
    build = generate_c({"f": f}, tmp_path, name="fused")
    source = build.source.read_text()
    assert "elementwise loops fused" in source and f"[l+{width}]" in source  # a part of a buffer
    rng = np.random.default_rng(1)
    x, y = rng.normal(scale=3, size=(width, 3)), rng.normal(size=(width, 3))
    y[0, 0] = np.nan  # fmax(nan, -0.2) is -0.2 in C99 and in the fused selection
    compiled = ca.external("f", str(build.library))
    for want, got in zip(f(x, y), compiled(x, y)):
        np.testing.assert_allclose(np.array(got), np.array(want), rtol=1e-13, atol=1e-13, equal_nan=True)


def test_only_buffers_read_later_are_stored():
    """A run's intermediates stay in registers: a buffer overwritten before any read is not
    stored, one read later is, a loop whose result nothing reads goes; a constant between the
    loops moves in front."""
    body = """static int casadi_f0(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem) {
  casadi_int i;
  casadi_real *rr, *w0=w+0, *w1=w+8, *w2=w+16, w3;
  const casadi_real *cr, *cs;
  for (i=0, rr=w1, cr=w0, cs=w0; i<8; ++i) (*rr++)  = ((*cr++)*(*cs++));
  w3 = 2.;
  for (i=0, rr=w2, cs=w1; i<8; ++i) (*rr++)  = (w3*(*cs++));
  for (i=0, rr=w1, cs=w2; i<8; ++i) *rr++ = exp( *cs++ );
  casadi_copy(w1, 8, res[0]);
  for (i=0, rr=w2, cs=w0; i<8; ++i) *rr++ = erf( *cs++ );
  return 0;
}
"""
    fused = fuse_elementwise(body)
    loop = fused[fused.index("3 elementwise loops fused"):fused.index("casadi_copy")]
    assert "w1[l] = e2;" in loop  # read by the copy
    assert "w2[l] =" not in loop  # overwritten by the erf loop before any read
    assert fused.index("w3 = 2.;") < fused.index("3 elementwise loops fused")
    assert "erf(" not in fused[fused.index("casadi_copy"):]  # nothing reads w2 after it


@needs_cc
def test_contraction_across_fused_operations_is_rounding_and_off_restores_casadis(tmp_path, monkeypatch):
    """d = a y - (a y through a product) is exactly 0 in CasADi; fused, gcc may merge the product
    and the difference into one FMA (the product's rounding error), and -ffp-contract=off undoes it."""
    n = 8
    x, y = ca.MX.sym("x", n, 2), ca.MX.sym("y", n, 2)
    a = ca.sin(x)
    through = ca.mtimes(ca.DM.eye(n), a * y)  # the rounded product, stored
    d = ca.fmax(a, through - 1e300) * y - through  # fmax(...) is a, computed after the product
    f = ca.Function("f", [x, y], [d])
    rng = np.random.default_rng(0)
    X, Y = rng.normal(size=(n, 2)), rng.normal(size=(n, 2))
    assert not np.any(np.array(f(X, Y)))
    fused = np.array(ca.external("f", str(generate_c({"f": f}, tmp_path / "a", name="f").library))(X, Y))
    assert np.abs(fused).max() < 1e-15  # at most the rounding of a product of O(1) numbers
    from export.codegen import DEFAULT_CFLAGS, vector_math_flags

    monkeypatch.setenv("CFLAGS", f"{DEFAULT_CFLAGS} {vector_math_flags()} -ffp-contract=off")
    exact = np.array(ca.external("f", str(generate_c({"f": f}, tmp_path / "b", name="f").library))(X, Y))
    assert not np.any(exact)
