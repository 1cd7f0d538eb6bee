"""Forces and initial states from the command line: one parser for every command.

An input is a vector over the n DOFs, given by one or more items (repeatable options):

``K=EXPR``, ``K1:K2=EXPR``, ``NAME=EXPR``
    DOF K (1-based), DOFs K1..K2 (inclusive) or the DOF of that name (``q3``, when the system
    names its DOFs); every DOF not named is zero. Several such items may be given
    (``--force 3="sin(t)" --force 7="0.5*cos(2*t)"``), each DOF at most once.
``EXPR``
    One expression for every DOF, evaluated with ``i`` = the DOF index (1..n) and ``n``:
    ``--q0 "0.1*sin(pi*i/n)"``, ``--force "where(i == n, sin(t), 0)"``, ``--force 0.5``.
``EXPR1, ..., EXPRn`` (or n separate items)
    One expression per DOF, in order (the original form).

Expressions are evaluated by :class:`Expression`: numbers, arithmetic, comparisons, the variables
(``t`` in forces; ``i`` and ``n`` everywhere) and the numpy functions and constants of
:data:`NAMES`; the tree is checked with ``ast`` and nothing else is evaluated. Every number is
a float (``9**9**9`` overflows at once instead of computing a huge integer); a value that cannot
be computed or is not finite is a UserError naming the item (and t).
"""
from __future__ import annotations

import ast
import re
from collections.abc import Sequence

import numpy as np

from .errors import UserError

#: functions and constants an expression may use
NAMES = {name: getattr(np, name) for name in (
    "sin", "cos", "tan", "exp", "log", "sqrt", "abs", "tanh", "sinh", "cosh", "arctan",
    "sign", "heaviside", "minimum", "maximum", "where", "clip", "pi", "e")}
_FUNCTIONS = {name for name, value in NAMES.items() if callable(value)}


def _casadi_names() -> dict:
    """:data:`NAMES` as CasADi functions, so a force can be traced with a symbol t (:meth:`Force.symbolic`)."""
    import casadi as ca

    return {**{k: getattr(ca, k) for k in ("sin", "cos", "tan", "exp", "log", "sqrt", "tanh", "sinh", "cosh",
                                             "sign")},
            "abs": ca.fabs, "arctan": ca.atan, "minimum": ca.fmin, "maximum": ca.fmax,
            "heaviside": lambda x, h0: ca.if_else(x > 0, 1, ca.if_else(x < 0, 0, h0)),
            "where": ca.if_else, "clip": lambda x, lo, hi: ca.fmin(ca.fmax(x, lo), hi),
            "pi": np.pi, "e": np.e}
MAX_CHARACTERS = 10_000
_NODES = (ast.Expression, ast.Tuple, ast.BinOp, ast.UnaryOp, ast.Call, ast.Name, ast.Load,
          ast.Constant, ast.Compare, ast.operator, ast.unaryop, ast.cmpop)
#: ``K=``, ``K1:K2=`` or ``NAME=`` at the start of an item (not ``==``)
_TARGET = re.compile(r"^\s*(\d+\s*:\s*\d+|\d+|[A-Za-z_]\w*)\s*=(?!=)(.*)$", re.S)


class Expression:
    """A checked arithmetic expression in the given variables (see the module docstring).

    Parameters
    ----------
    text : str
    variables : tuple of str
        The names it may use besides :data:`NAMES`, e.g. ``("t", "i", "n")``.
    what : str
        How errors name it, e.g. ``"--force '3=sin(t)'"``.
    """

    def __init__(self, text: str, variables: Sequence[str], what: str):
        self.what = what
        tree = _parse(text, what)
        _check(tree, set(variables), what)
        self.listed = isinstance(tree.body, ast.Tuple)  # comma-separated, even a single "x,"
        parts = tree.body.elts if self.listed else [tree.body]
        self.parts = [compile(ast.Expression(p), "<input>", "eval") for p in parts]

    def __call__(self, part: int = 0, **values) -> np.ndarray:
        """The value of component ``part`` at the given variables, a float array."""
        try:
            with np.errstate(all="raise"):
                out = np.asarray(eval(self.parts[part], {"__builtins__": {}}, {**NAMES, **values}),  # names checked
                                 dtype=float)
        except (ArithmeticError, TypeError, ValueError) as exc:
            reason = "the value overflows" if isinstance(exc, OverflowError) else str(exc)
            raise UserError(f"{self.what} cannot be evaluated{_at(values)}: {reason}") from None
        if not np.all(np.isfinite(out)):
            raise UserError(f"{self.what} is not finite{_at(values)}: {out.tolist()}")
        return out

    def symbolic(self, part: int = 0, **values):
        """Component ``part`` with CasADi functions for :data:`NAMES` (values may be CasADi symbols)."""
        return eval(self.parts[part], {"__builtins__": {}}, {**_casadi_names(), **values})  # names checked


#: how the items of --force / --q0 / --qdot0 are written (help text)
ITEMS = ("K=EXPR for DOF K (1-based; K1:K2=EXPR for a range), the other DOFs zero, repeatable; "
         "or one EXPR for every DOF, in i (the DOF index 1..n) and n; or n comma-separated EXPRs")


def add_case_arguments(parser, t_end_help: str = "simulated time [s] (default 10)") -> None:
    """``--force``, ``--q0``, ``--qdot0`` (items of :func:`parse_force` / :func:`parse_values`) and
    ``--t-end`` on an argparse parser: a case given on the command line."""
    parser.add_argument("--force", metavar="ITEM", nargs="+", action="extend",
                        help=f"the physical force, expressions in t with numpy functions: {ITEMS}; e.g. "
                             "--force 50='sin(t)' or 503='2.24*(t < 0.3)' (default 0)")
    parser.add_argument("--q0", metavar="ITEM", nargs="+", action="extend",
                        help="initial displacement (default 0), items as --force without t, e.g. 0.3,0.4 "
                             "or '0.1*sin(pi*i/n)' or 7=0.2")
    parser.add_argument("--qdot0", metavar="ITEM", nargs="+", action="extend",
                        help="initial velocity (default 0), as --q0")
    parser.add_argument("--t-end", type=float, default=10.0, help=t_end_help)


def parse_force(items, n: int, names: Sequence[str] | None = None, what: str = "--force") -> "Force":
    """A force ``t -> (n,)`` from items in ``t``, ``i`` and ``n`` (see the module docstring).

    ``None`` or no items is zero; checked by an evaluation at t = 0.
    """
    force = Force(_DofVector(items, n, ("t", "i", "n"), names, what))
    force(0.0)
    return force


class Force:
    """``force(t) -> (n,)`` ndarray of a parsed force; ``force.symbolic(t)`` the same as a CasADi
    expression of a symbol t (what ``llnn_sym.integrate.simulate`` traces)."""

    def __init__(self, vector: "_DofVector"):
        self.vector = vector

    def __call__(self, t) -> np.ndarray:
        return self.vector(t=float(t))

    def symbolic(self, t):
        """(n, 1) CasADi expression of the symbol ``t`` (the DOF index i and n enter as numbers)."""
        import casadi as ca

        out = [ca.DM(0.0)] * self.vector.n
        for dofs, expr, part in self.vector.pieces:
            for k in dofs:
                out[k] = ca.DM(0.0) + expr.symbolic(part, t=t, i=float(k + 1), n=float(self.vector.n))
        return ca.vertcat(*out)


def parse_values(items, n: int, what: str, names: Sequence[str] | None = None) -> np.ndarray:
    """A constant vector (n,) from items in ``i`` and ``n``: an initial state or a static force.

    ``None`` or no items is zero.
    """
    return _DofVector(items, n, ("i", "n"), names, what)()


class _DofVector:
    """Items -> a function of the variables returning (n,): pieces (DOF indices, expression, part)."""

    def __init__(self, items, n: int, variables, names, what: str):
        items = [] if items is None else [items] if isinstance(items, str) else list(items)
        self.n = n
        self.pieces: list[tuple[np.ndarray, Expression, int]] = []
        targeted = [_TARGET.match(item) for item in items]
        if len(items) > 1 and not all(targeted) and any(targeted):
            raise UserError(f"{what}: {', '.join(repr(x) for x in items)} mixes DOF=EXPR items with plain ones; "
                            "give either DOF=EXPR items (the rest zero) or one value per DOF")
        if items and all(targeted):
            seen = np.zeros(n, bool)
            for item, match in zip(items, targeted):
                label = f"{what} {item!r}"
                dofs = _dofs(match.group(1), n, names, label)
                if seen[dofs].any():
                    raise UserError(f"{label}: DOF {int(dofs[seen[dofs]][0]) + 1} is given twice")
                seen[dofs] = True
                self._add(dofs, Expression(match.group(2), variables, label), label)
        elif len(items) == 1:
            expr = Expression(items[0], variables, f"{what} {items[0]!r}")
            if not expr.listed:
                self.pieces.append((np.arange(n), expr, 0))
            else:
                self._add_listed(expr, what, items)
        elif items:  # one item per DOF
            exprs = [Expression(item, variables, f"{what} {item!r}") for item in items]
            if any(e.listed for e in exprs) or len(exprs) != n:
                raise UserError(f"{what}: {len(items)} separate values; give n = {n} (one per DOF), "
                                "one expression for every DOF, or DOF=EXPR items")
            self.pieces += [(np.array([k]), e, 0) for k, e in enumerate(exprs)]

    def _add(self, dofs, expr: Expression, label: str) -> None:
        if expr.listed:
            raise UserError(f"{label}: one expression per DOF=EXPR item, got {len(expr.parts)} "
                            "(repeat the option for more DOFs)")
        self.pieces.append((dofs, expr, 0))

    def _add_listed(self, expr: Expression, what: str, items) -> None:
        if len(expr.parts) != self.n:
            raise UserError(f"{what} {items[0]!r} has {len(expr.parts)} component(s); the system has "
                            f"n = {self.n} (or give one expression for every DOF, or DOF=EXPR items)")
        self.pieces += [(np.array([k]), expr, k) for k in range(self.n)]

    def __call__(self, **values) -> np.ndarray:
        out = np.zeros(self.n)
        for dofs, expr, part in self.pieces:
            i = dofs + 1.0 if dofs.size > 1 else float(dofs[0] + 1)
            value = expr(part, **values, i=i, n=float(self.n))
            if value.size not in (1, dofs.size):
                raise UserError(f"{expr.what} gives {value.size} values for {dofs.size} DOF(s)")
            out[dofs] = value
        return out


def _dofs(target: str, n: int, names, label: str) -> np.ndarray:
    """0-based DOF indices of ``K``, ``K1:K2`` or a DOF name."""
    if target[0].isdigit():
        bounds = [int(x) for x in target.split(":")]
        lo, hi = bounds[0], bounds[-1]
        if not 1 <= lo <= hi <= n:
            raise UserError(f"{label}: DOF {target.replace(' ', '')} is out of range; DOFs are 1-based, "
                            f"1..{n} (n = {n})" + (", and a range K1:K2 needs K1 <= K2" if lo > hi else ""))
        return np.arange(lo - 1, hi)
    names = list(names or ())
    if target not in names:
        known = f"the DOF names are {', '.join(names[:10])}{', ...' if len(names) > 10 else ''}" if names \
            else "this model has no DOF names"
        raise UserError(f"{label}: unknown DOF {target!r}; give a 1-based index 1..{n} ({known})")
    return np.array([names.index(target)])


def _parse(text: str, what: str) -> ast.Expression:
    if len(text) > MAX_CHARACTERS:
        raise UserError(f"{what}: {len(text)} characters; at most {MAX_CHARACTERS}")
    try:
        return ast.parse(text.strip(), mode="eval")
    except (SyntaxError, ValueError, RecursionError, MemoryError) as exc:
        raise UserError(f"{what} is not a valid expression list: "
                        f"{getattr(exc, 'msg', None) or type(exc).__name__}") from None


def _check(tree: ast.Expression, variables: set, what: str) -> None:
    """Only the allowed nodes, names and calls; every number made a float (in place)."""
    for node in ast.walk(tree):
        if not isinstance(node, _NODES):
            raise UserError(f"{what}: {type(node).__name__} is not allowed "
                            f"(only arithmetic, {', '.join(sorted(variables))} and numpy functions)")
        if isinstance(node, ast.Name) and node.id in ("nan", "inf"):
            raise UserError(f"{what} must be finite, got {node.id}")
        if isinstance(node, ast.Name) and node.id not in variables and node.id not in NAMES:
            raise UserError(f"{what}: unknown name {node.id!r}; allowed: {', '.join(sorted(variables))}, "
                            + ", ".join(sorted(NAMES)))
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and not (isinstance(node.func, ast.Name) and node.func.id in _FUNCTIONS):
            raise UserError(f"{what}: only calls of the numpy functions {', '.join(sorted(_FUNCTIONS))} are allowed")
        if isinstance(node, ast.Constant):
            if isinstance(node.value, bool) or not isinstance(node.value, (int, float)):
                raise UserError(f"{what}: {node.value!r} is not a real number")
            node.value = float(node.value)


def _at(values: dict) -> str:
    return f" at t = {values['t']:g}" if "t" in values else ""
