"""Loop fusion of the elementwise code CasADi generates for MX functions.

CasADi writes every elementwise operation of an MX graph as its own loop over the whole
operand, e.g. for an activation on a (128, B) block::

    for (i=0, rr=w22, cr=wr22, cs=w25; i<16384; ++i) (*rr++)  = ((*cr++)+(*cs++));
    for (i=0, rr=w22, cs=w22; i<16384; ++i) (*rr++)  = (w05*(*cs++));
    for (i=0, rr=w27, cs=w22; i<16384; ++i) *rr++ = erf( *cs++ );

so an activation and its derivatives make a dozen passes over memory. :func:`fuse_elementwise`
rewrites each run of consecutive elementwise loops of equal length (with the fills, clears,
copies, columns copied out of a block and concatenations between them) as one ``omp simd``
loop: each element is computed through the whole run in registers, and only the buffers read
after the run are stored. Reads of buffers that hold one constant (a fill, a clear) become that
constant, and a product into a cleared accumulator (CasADi's ``mac`` of zeros) writes its result
instead of adding it, so the zeros are neither written nor copied. The operations, their
operands and their order per element are CasADi's; but with the intermediates in registers the
compiler may contract a product and a sum of two CasADi operations into one FMA (gcc does by
default, ``-ffp-contract=fast``; within one operation it did before), so results equal
CasADi's to rounding, not bit for bit: an exact cancellation (p - p = 0) can come out as the
product's rounding error, ~1e-17 relative, and flip a comparison on it. ``-ffp-contract=off``
in ``CFLAGS`` restores CasADi's rounding (slower products). Every library is checked against
CasADi after its build (``export.folder``), and FMUs are not fused.

Correctness rests on what the code generator guarantees: each loop of a run touches element i
of its buffers only (it is matched by its exact form; anything else ends a run), the work
vectors ``wN`` are disjoint parts of the work array, and ``wrN`` / ``casadi_cN`` are read-only.
Scalar and pointer assignments of constants between the loops are moved in front of the fused
loop unless the run already used the variable.
"""
from __future__ import annotations

import dataclasses
import re

_BUFFER = r"(?:w\d+|wr\d+|casadi_c\d+|casadi_zeros)"
_LOOP = re.compile(rf"for \(i=0, rr=(?P<rr>w\d+)(?:, cr=(?P<cr>{_BUFFER}))?(?:, cs=(?P<cs>{_BUFFER}))?; "
                   r"i<(?P<n>\d+); \+\+i\) (?P<body>.*);$")
_FILL = re.compile(r"casadi_fill\((?P<x>w\d+), (?P<n>\d+), (?P<v>[-+.e\d]+)\);$")
_CLEAR = re.compile(r"casadi_clear\((?P<x>w\d+), (?P<n>\d+)\);$")
_COPY = re.compile(rf"casadi_copy\((?P<x>{_BUFFER}), (?P<n>\d+), (?P<y>w\d+)\);$")
#: a contiguous part of a buffer (a column of a block, say) copied out
_SLICE = re.compile(rf"for \(rr=(?P<rr>w\d+), cs=(?P<cs>{_BUFFER})\+(?P<a>\d+); cs!=(?P=cs)\+(?P<b>\d+); cs\+=1\) "
                    r"\*rr\+\+ = \*cs;$")
#: a concatenation: the cursor set, then buffers copied one after the other
_CURSOR = re.compile(r"rr=(?P<rr>w\d+);$")
_APPEND = re.compile(rf"for \(i=0, cs=(?P<cs>{_BUFFER}); i<(?P<n>\d+); \+\+i\) \*rr\+\+ = \*cs\+\+;$")
_SETS_CURSOR = re.compile(r"^(?:for \((?:i=0, )?)?rr=")
#: a constant assigned to a scalar or a pointer (no buffer read): movable in front of a run
_CONSTANT = re.compile(r"(?P<v>w\d+|wr\d+) = (?:[-+.e\d]+|casadi_c\d+|arg\[\d+\] \? arg\[\d+\] : casadi_zeros);$")
_TARGET = re.compile(r"^\(?\*rr\+\+\)?\s*(?P<op>[-+*/]?=)\s*(?P<rhs>.*)$")
_OPERAND = {"cr": re.compile(r"\(\*cr\+\+\)|\*cr\+\+|\bcr\[i\]"), "cs": re.compile(r"\(\*cs\+\+\)|\*cs\+\+|\bcs\[i\]")}
_LEFTOVER = re.compile(r"\b(?:rr|cr|cs|ct|i|j)\b")
_TOKEN = re.compile(r"\b\w+\b")
_REFERENCE = re.compile(r"@([\w+]+)@")
_ZERO = re.compile(r"\(?0\.\)?")
_LITERAL = re.compile(r"\(?[-+.e\d]+\)?")
_PRODUCT = re.compile(r"casadi_mtimes_dense\((?P<x>\w+), (?P<nr>\d+), \d+, (?P<y>\w+), (?P<ny>\d+), (?P<z>w\d+), 0\);$")
_FUNCTION = re.compile(r"^static int casadi_f\d+\(.*\) \{$", re.M)
#: CasADi's helper functions (casadi_sq, casadi_fmin, ...), external by default: static, so that the
#: compiler inlines them into the fused loops (an external call there would not vectorize)
_HELPER = re.compile(r"^(void|casadi_real|casadi_int) (casadi_\w+\()", re.M)
#: C99's fmin and fmax (what casadi_fmin, casadi_fmax call) do not vectorize without -ffast-math, and
#: would keep a whole fused loop scalar: the same functions as selections (a NaN operand gives the
#: other one), up to the sign of a zero result
_MINMAX = """static inline casadi_real llnn_fmin(casadi_real x, casadi_real y) { return x < y || y != y ? x : y; }
static inline casadi_real llnn_fmax(casadi_real x, casadi_real y) { return x > y || y != y ? x : y; }
"""


@dataclasses.dataclass
class _Elementwise:
    """``target[i] = expr`` for i < n; ``expr`` refers to element i of a buffer X as ``@X@``.
    Buffers are named ``wN``, or ``wN+K`` for the part of wN from element K on."""

    target: str
    n: int
    expr: str
    reads: frozenset


def _parse(line: str) -> _Elementwise | None:
    """The elementwise operation of one generated statement, or None if it is not one."""
    text = line.strip()
    if m := _FILL.match(text):
        return _Elementwise(m["x"], int(m["n"]), f"({m['v']})", frozenset())
    if m := _CLEAR.match(text):
        return _Elementwise(m["x"], int(m["n"]), "0.", frozenset())
    if m := _COPY.match(text):
        return _Elementwise(m["y"], int(m["n"]), f"@{m['x']}@", frozenset([m["x"]]))
    if m := _SLICE.match(text):
        part = _part(m["cs"], int(m["a"]))
        return _Elementwise(m["rr"], int(m["b"]) - int(m["a"]), f"@{part}@", frozenset([part]))
    m = _LOOP.match(text)
    if m is None:
        return None
    body, reads = m["body"], set()
    for name in ("cr", "cs"):
        if m[name]:
            body, count = _OPERAND[name].subn(f"@{m[name]}@", body)
            reads |= {m[name]} if count else set()
    target = _TARGET.match(body)
    if target is None or _LEFTOVER.search(target["rhs"]):
        return None
    rhs = target["rhs"]
    if target["op"] != "=":
        rhs, reads = f"@{m['rr']}@ {target['op'][0]} ({rhs})", reads | {m["rr"]}
    return _Elementwise(m["rr"], int(m["n"]), rhs, frozenset(reads))


def _part(name: str, offset: int) -> str:
    return f"{name}+{offset}" if offset else name


def _base(name: str) -> str:
    return name.split("+")[0]


def _element(name: str) -> str:
    """Element l of buffer ``name`` (``wN`` or ``wN+K``) in C."""
    base, _, offset = name.partition("+")
    return f"{base}[l+{offset}]" if offset else f"{base}[l]"


def _overlap(a: str, b: str, n: int) -> bool:
    """Whether elements < n of the parts a and b of one buffer are different but overlap."""
    if _base(a) != _base(b) or a == b:
        return False
    offset = lambda name: int(name.partition("+")[2] or 0)  # noqa: E731
    return abs(offset(a) - offset(b)) < n


def _concatenations(texts: list[str]) -> list:
    """``texts`` with each concatenation (``rr=wN;`` and the copies after it) as elementwise
    copies into parts of wN, where nothing after them uses the cursor rr."""
    out, k = [], 0
    while k < len(texts):
        cursor = _CURSOR.match(texts[k].strip())
        j, copies, offset = k + 1, [], 0
        while cursor and j < len(texts) and (m := _APPEND.match(texts[j].strip())):
            copies.append(_Elementwise(_part(cursor["rr"], offset), int(m["n"]), f"@{m['cs']}@", frozenset([m["cs"]])))
            offset, j = offset + int(m["n"]), j + 1
        after = next((t.strip() for t in texts[j:] if not t.lstrip().startswith("/*")), "")
        if copies and ("rr" not in _TOKEN.findall(after) or _SETS_CURSOR.match(after)):
            out += [_statement_of(op, texts[k + 1 + c]) for c, op in enumerate(copies)]
            k = j
        else:
            out.append(_statement(texts[k]))
            k += 1
    return out


def _statements(body: str) -> list[str]:
    """The statements of a generated function body, each one or more whole lines: comments
    (possibly several lines), ``{ ... }`` blocks, single lines."""
    lines, out, k = body.split("\n"), [], 0
    while k < len(lines):
        start = k
        if lines[k].lstrip().startswith("/*"):
            while "*/" not in lines[k]:
                k += 1
        elif lines[k].rstrip().endswith("{"):
            depth = 0
            while True:
                depth += lines[k].count("{") - lines[k].count("}")
                if depth <= 0:
                    break
                k += 1
        out.append("\n".join(lines[start:k + 1]))
        k += 1
    return out


@dataclasses.dataclass
class _Statement:
    """A generated statement: its text, its elementwise operation if it is one, the names it
    mentions, and ``overwrites``: (buffer, n, buffers read) if it sets elements < n of that
    buffer without reading them (an elementwise operation, or a product into known zeros)."""

    text: str
    op: _Elementwise | None
    tokens: set
    overwrites: tuple | None = None


def _statement(text: str) -> _Statement:
    op = _parse(text) if "\n" not in text else None
    return _Statement(text, None, set(_TOKEN.findall(text))) if op is None else _statement_of(op, text)


def _statement_of(op: _Elementwise, text: str = "") -> _Statement:
    return _Statement(text, op, set(_TOKEN.findall(op.expr)) | {op.target, _base(op.target)},
                      (op.target, op.n, op.reads))


def _constant_folded(statements: list[_Statement], set_products: bool) -> list[_Statement]:
    """``statements`` with reads of buffers known to hold one constant (fills, clears, copies of
    them) replaced by that constant, and (``set_products``) each product accumulating into a
    buffer known to be zero (CasADi's ``mac`` with a cleared accumulator) by
    ``llnn_mtimes(..., set = 1)``, which writes the product instead."""
    known, out = {}, []  # buffer (part) -> (number of leading elements known, their value)

    def forget(base):
        for name in [name for name in known if _base(name) == base]:
            del known[name]

    for st in statements:
        if st.op is not None:
            op = st.op
            value = lambda m: known[m[1]][1] if known.get(m[1], (0,))[0] >= op.n else m[0]  # noqa: E731
            op = dataclasses.replace(op, expr=_REFERENCE.sub(value, op.expr),
                                     reads=frozenset(r for r in op.reads if known.get(r, (0,))[0] < op.n))
            forget(_base(op.target))
            if _LITERAL.fullmatch(op.expr):
                known[op.target] = (op.n, op.expr)
            out.append(_statement_of(op, st.text))
            continue
        product = _PRODUCT.match(st.text.strip())
        size = int(product["nr"]) * int(product["ny"]) if product else 0
        accumulator = known.get(product["z"], (0, "")) if product else (0, "")
        if set_products and product and accumulator[0] >= size and _ZERO.fullmatch(accumulator[1]):
            text = st.text.replace("casadi_mtimes_dense(", "llnn_mtimes(").replace(", 0);", ", 0, 1);")
            st = _Statement(text, None, st.tokens, (product["z"], size, frozenset([product["x"], product["y"]])))
            forget(product["z"])
        else:
            for name in st.tokens:
                forget(name)
        out.append(st)
    return out


def _live_after(name: str, n: int, rest: list[_Statement]) -> bool:
    """Whether elements < n of buffer ``name`` may be read by the statements ``rest``: no if the
    first statement naming it overwrites all of them without reading it, or none names it."""
    for st in rest:
        if _base(name) in st.tokens:
            over = st.overwrites
            return not (over is not None and over[0] == name and over[1] >= n
                        and all(_base(r) != _base(name) for r in over[2]))
    return False


def _fused_loop(run: list[_Elementwise], live, indent: str) -> str:
    """One ``omp simd`` loop doing ``run`` element by element, storing the buffers in ``live``
    ('' if none is)."""
    current, lines = {}, []
    for k, op in enumerate(run):
        expr = _REFERENCE.sub(lambda m: current.get(m[1], _element(m[1])), op.expr)
        expr = re.sub(r"\bcasadi_f(min|max)\(", r"llnn_f\1(", expr)
        lines.append(f"{indent}    casadi_real e{k} = {expr};")
        current[op.target] = f"e{k}"
    stores = [f"{indent}    {_element(name)} = {current[name]};" for name in current if name in live]
    if not stores:
        return ""
    return (f"{indent}{{ /* llnn-sym: {len(run)} elementwise loops fused */\n{indent}  casadi_int l;\n"
            f"{indent}  _Pragma(\"omp simd\")\n{indent}  for (l=0; l<{run[0].n}; ++l) {{\n"
            + "\n".join(lines + stores) + f"\n{indent}  }}\n{indent}}}")


def _fuse_body(body: str, set_products: bool) -> str:
    texts = _statements(body)
    indent = next((re.match(r"\s*", t)[0] for t in texts if t.strip()), "  ")
    statements = _constant_folded(_concatenations(texts), set_products)
    out, k = [], 0
    while k < len(statements):
        if statements[k].op is None:
            out.append(statements[k].text)
            k += 1
            continue
        run, moved, used, j = [], [], set(), k
        while j < len(statements):
            st = statements[j]
            constant = _CONSTANT.match(st.text.strip())
            n = statements[k].op.n
            if st.op is not None and st.op.n == n and not any(
                    _overlap(a, b, n) for a in st.op.reads | {st.op.target} for op in run for b in op.reads | {op.target}):
                run.append(st.op)
                used |= st.tokens
            elif st.text.lstrip().startswith("/*") or (constant and constant["v"] not in used):
                moved.append(st.text)
            else:
                break
            j += 1
        live = {op.target for op in run if _live_after(op.target, run[0].n, statements[j:])}
        out += moved + [loop for loop in [_fused_loop(run, live, indent)] if loop]
        k = j
    return "\n".join(out)


def fuse_elementwise(source: str, set_products: bool = False) -> str:
    """``source`` (C code generated by CasADi) with each run of elementwise loops of equal length
    in its functions ``casadi_fN`` fused into one vectorizable loop (see the module docstring).
    ``set_products``: the source defines ``llnn_mtimes`` (``export.codegen``), to be called with
    set = 1 for products into buffers known to be zero."""
    pieces, position = [], 0
    for k, header in enumerate(_FUNCTION.finditer(source)):
        if k == 0:
            pieces, position = [source[:header.start()], _MINMAX], header.start()
        start = header.end() + 1
        end = source.index("\n}\n", start)
        pieces += [source[position:start], _fuse_body(source[start:end], set_products)]
        position = end
    return _HELPER.sub(r"static \1 \2", "".join(pieces) + source[position:])
