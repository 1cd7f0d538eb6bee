"""Multilayer perceptrons as CasADi expressions, rebuilt from plain weight arrays.

Each network is ``Linear -> act -> ... -> Linear`` exactly as in ``training.model``:
the activation follows every hidden layer, none follows the last. The activations
reproduce torch's definitions (``nn.GELU(approximate="none")``, ``nn.ELU()``,
``nn.Softplus()`` with beta = 1 and threshold = 20, ``nn.Tanh()``) so that the
symbolic networks agree with the trained ones to rounding.

Weights enter as constant matrices, so with MX every layer stays one matrix-vector
product (small graphs, compact C); with SX they are expanded into scalar operations.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import os
from collections.abc import Callable, Mapping
from typing import Any

import casadi as ca
import numpy as np

from .errors import ModelFolderError

Expr = Any  # casadi.SX or casadi.MX

_SOFTPLUS_THRESHOLD = 20.0  # torch.nn.Softplus default: linear above beta * x > 20


# One thread for CasADi's OpenBLAS unless the environment says otherwise (read when the plugin
# loads, below): its threads on products this small cost 2.4x the CPU time of one (five-dof RTI)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
#: CasADi's BLAS plugin for the virtual machine's products (:func:`_layer`): "classic", the
#: OpenBLAS built into CasADi (>= 3.7), None where the build has none (CasADi's own kernel)
VM_BLAS = "classic" if getattr(ca, "has_blas", lambda name: False)("classic") else None


def gelu(x: Expr) -> Expr:
    """Exact GELU, 0.5 x (1 + erf(x / sqrt 2))."""
    return 0.5 * x * (1 + ca.erf(x * (1 / math.sqrt(2))))


def elu(x: Expr) -> Expr:
    """ELU with alpha = 1: x for x > 0, exp(x) - 1 otherwise (no overflow in either branch)."""
    return ca.if_else(x > 0, x, ca.expm1(ca.fmin(x, 0)), False)


def softplus(x: Expr) -> Expr:
    """log(1 + exp(x)), and x itself above torch's threshold of 20."""
    return ca.if_else(
        x > _SOFTPLUS_THRESHOLD, x, ca.log1p(ca.exp(ca.fmin(x, _SOFTPLUS_THRESHOLD))), False
    )


def tanh(x: Expr) -> Expr:
    return ca.tanh(x)


ACTIVATIONS: dict[str, Callable[[Expr], Expr]] = {
    "gelu": gelu,
    "elu": elu,
    "softplus": softplus,
    "tanh": tanh,
}


def _gelu_slopes(x: Expr) -> tuple[Expr, Expr, Expr]:
    phi = ca.exp(-0.5 * x * x) * (1 / math.sqrt(2 * math.pi))
    Phi = 0.5 * (1 + ca.erf(x * (1 / math.sqrt(2))))
    return Phi + x * phi, phi * (2 - x * x), x * phi * (x * x - 4)


def _elu_slopes(x: Expr) -> tuple[Expr, Expr, Expr]:
    e = ca.exp(ca.fmin(x, 0))
    second = ca.if_else(x > 0, 0, e, False)
    return ca.if_else(x > 0, 1, e, False), second, second


def _softplus_slopes(x: Expr) -> tuple[Expr, Expr, Expr]:
    capped = ca.fmin(x, _SOFTPLUS_THRESHOLD)
    s, rest = 1 / (1 + ca.exp(-capped)), 1 / (1 + ca.exp(capped))  # sigmoid(x), 1 - sigmoid(x)
    linear = x > _SOFTPLUS_THRESHOLD
    return (ca.if_else(linear, 1, s, False), ca.if_else(linear, 0, s * rest, False),
            ca.if_else(linear, 0, s * rest * (rest - s), False))


def _tanh_slopes(x: Expr) -> tuple[Expr, Expr, Expr]:
    t = ca.tanh(x)
    return 1 - t * t, -2 * t * (1 - t * t), (6 * t * t - 2) * (1 - t * t)


#: name -> x -> (first, second, third derivative of the activation at x), elementwise, in
#: closed form (torch's derivatives)
SLOPES: dict[str, Callable[[Expr], tuple[Expr, Expr, Expr]]] = {
    "gelu": _gelu_slopes,
    "elu": _elu_slopes,
    "softplus": _softplus_slopes,
    "tanh": _tanh_slopes,
}


@dataclasses.dataclass(frozen=True)
class MLP:
    """A dense network ``x -> W_k act(... act(W_0 x + b_0) ...) + b_k``.

    Parameters
    ----------
    weights : tuple of (out_i, in_i) ndarray
    biases : tuple of (out_i,) ndarray
    activation : str
        A key of :data:`ACTIVATIONS`.
    """

    weights: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    activation: str

    @functools.cached_property
    def _mx_layers(self) -> list[tuple[ca.MX, ca.MX]]:
        """Per layer (W^T, b^T) as MX nodes shared by every call, W^T as a transpose of W.

        Row vectors times W^T read W^T contiguously in the generated C; the
        transpose of ``W^T`` that reverse-mode AD needs simplifies to the constant
        W, and sharing the nodes lets common subexpressions merge across calls.
        (``llnn_sym.rom`` folds the remaining transpose of W into a constant.)
        """
        return [(ca.MX(ca.DM(w)).T, ca.MX(ca.DM(b)).T) for w, b in zip(self.weights, self.biases)]

    def __call__(self, x: Expr, rows: bool = False) -> Expr:
        """The outputs (out, B) of the inputs x (in, B): one state (B = 1) as row vectors times
        W^T, several as W times the (in, B) matrix (each layer one matrix-matrix product), or
        with ``rows`` as the (B, in) matrix of states times W^T (:func:`_layer`)."""
        act = ACTIVATIONS[self.activation]
        if x.shape[1] > 1:
            h = x.T if rows else x
            for i, (w, b) in enumerate(zip(self.weights, self.biases)):
                h = _layer(w, h, rows) + _broadcast(b, h, rows)
                if i < len(self.weights) - 1:
                    h = act(h)
            return h.T if rows else h
        if isinstance(x, ca.MX):
            layers = self._mx_layers
        else:
            layers = [(ca.DM(w.T), ca.DM(b).T) for w, b in zip(self.weights, self.biases)]
        last = len(layers) - 1
        h = x.T
        for i, (wt, bt) in enumerate(layers):
            h = ca.mtimes(h, wt) + bt
            if i < last:
                h = act(h)
        return h.T

    def gradient_and_hvp(self, x: Expr, v: Expr | None = None, rows: bool = False) -> tuple[Expr, Expr | None]:
        """Gradient of a scalar network at the columns of x (in, B) and its Hessian times the
        columns of v (in, B): (in, B) each, column j for state j; without v the gradient alone
        (and None). ``rows``: for B > 1, the sweeps act on the states as rows (:func:`_layer`).

        Forward over reverse written out, value and tangent through the same product per
        layer, W [x, v], and the gradient and its tangent through one product with W^T on
        the way back (:func:`_pair`): for one state, each weight matrix is read twice per
        evaluation instead of four times (the separate sweeps of CasADi's AD: value,
        gradient, and the tangents of both).
        """
        act, slopes, count = ACTIVATIONS[self.activation], SLOPES[self.activation], x.shape[1]
        rows = rows and count > 1
        if rows:
            x, v = x.T, None if v is None else v.T
        const, tape = type(x), []
        for w, b in zip(self.weights[:-1], self.biases[:-1]):
            h, h_dot = _pair(w, x, v, rows)
            h = h + _broadcast(b, h, rows)
            s1, s2, _ = slopes(h)
            tape.append((s1, None if v is None else s2 * h_dot))
            x, v = act(h), None if v is None else s1 * h_dot
        last = self.weights[-1] if rows else self.weights[-1].T  # d output / d last activation
        g = ca.repmat(const(ca.DM(last)), *((count, 1) if rows else (1, count)))
        g_dot = None  # its tangent, zero
        for w, (s1, s2_dh) in zip(reversed(self.weights[:-1]), reversed(tape)):
            tangent = None if s2_dh is None else g * s2_dh if g_dot is None else g_dot * s1 + g * s2_dh
            g, g_dot = _pair(w.T, g * s1, tangent, rows)
        if rows:
            return g.T, None if g_dot is None else g_dot.T
        return g, g_dot


    def hessian_tangents(self, x: Expr, v: Expr | None = None, rows: bool = False) -> tuple:
        """The gradient, Hessian-vector product and their tangents along each input coordinate,
        for a scalar network at the columns of x, v (in, B) (``rows``: :func:`_layer`):
        ``(g, K v, [K e_k], [(dK/dx_k) v])`` with K the Hessian, k = 0 .. in - 1, each (in, B);
        without v: ``(g, None, [K e_k], None)``.

        Taylor mode written out: the value, its tangents along e_k and their tangents along v
        forward, the gradient and the same tangents back. What is linear in v comes from the
        e_k tangents without a product (a tangent along v is sum_j v_j times the one along
        e_j), so a layer costs 1 + 2 in products each way (1 + in without v), where CasADi's
        forward derivative of :meth:`gradient_and_hvp` along the e_k costs 2 + 2 in.
        """
        slopes, count, dim = SLOPES[self.activation], x.shape[1], x.shape[0]
        rows = rows and count > 1
        if rows:
            x, v = x.T, None if v is None else v.T
        along = lambda terms: sum(_coordinate(v, j, t, rows) * t for j, t in enumerate(terms))  # noqa: E731
        act, tape = ACTIVATIONS[self.activation], []
        dx = dx_v = None  # the layer input's tangents along e_k, and theirs along v (zero at the input)
        for i, (w, b) in enumerate(zip(self.weights[:-1], self.biases[:-1])):
            a = _layer(w, x, rows) + _broadcast(b, x, rows)
            # first layer: the tangent along e_k is column k of w, for every state
            da = [_broadcast(w[:, k], x, rows) for k in range(dim)] if i == 0 else [_layer(w, d, rows) for d in dx]
            a_v = None if v is None else along(da)
            da_v = None if v is None or i == 0 else [_layer(w, d, rows) for d in dx_v]
            s1, s2, s3 = slopes(a)
            tape.append((s1, s2, s3, da, a_v, da_v))
            x, dx = act(a), [s1 * d for d in da]
            if v is not None:
                dx_v = [s2 * d * a_v + (0 if da_v is None else s1 * e) for d, e in zip(da, da_v or da)]
        last = self.weights[-1] if rows else self.weights[-1].T
        g = ca.repmat(type(x)(ca.DM(last)), *((count, 1) if rows else (1, count)))
        dg = dg_v = g_v = None  # zero at the output
        for w, (s1, s2, s3, da, a_v, da_v) in zip(reversed(self.weights[:-1]), reversed(tape)):
            dga = [g * s2 * d if dg is None else e * s1 + g * s2 * d for d, e in zip(da, dg or da)]
            dga_v = None
            if v is not None:
                dga_v = []
                for k, d in enumerate(da):
                    term = g * s3 * d * a_v + (0 if da_v is None else g * s2 * da_v[k])
                    if dg is not None:
                        term = term + dg_v[k] * s1 + g_v * s2 * d + dg[k] * s2 * a_v
                    dga_v.append(term)
            g, dg = _layer(w.T, g * s1, rows), [_layer(w.T, d, rows) for d in dga]
            if v is not None:
                dg_v, g_v = [_layer(w.T, d, rows) for d in dga_v], along(dg)
        if not rows:
            return g, g_v, dg, dg_v
        return g.T, None if g_v is None else g_v.T, [d.T for d in dg], None if dg_v is None else [d.T for d in dg_v]


def _coordinate(v: Expr, j: int, like: Expr, rows: bool) -> Expr:
    """Coordinate j of each state of v (rows: (B, in), else (in, B)) repeated over the width of ``like``."""
    return ca.repmat(v[:, j], 1, like.shape[1]) if rows else ca.repmat(v[j, :], like.shape[0], 1)


def _layer(w: np.ndarray, a: Expr, rows: bool) -> Expr:
    """The product of the weights w (out, in) with a batch a: w a for a (in, B) (columns), or
    the virtual machine's form (``rows``): a w^T for a (B, in), states as rows, evaluated by
    :data:`VM_BLAS`. CasADi's own kernel multiplies the rows form about twice as fast as
    columns (4.1 against 2.0 GFLOP/s at 128 x 128, B = 10: its innermost loop then runs over a
    contiguous column of a), OpenBLAS ~2.5x faster again (9.2 GFLOP/s, including the loop's
    elementwise scaling). Generated C of a BLAS product calls ``dgemm_``, so the compiled paths
    use columns (``export.codegen``'s dense kernel, which prefers them)."""
    if rows:
        return ca.mtimes(a, type(a)(ca.DM(w.T)), *([VM_BLAS] if isinstance(a, ca.MX) and VM_BLAS else []))
    return ca.mtimes(type(a)(ca.DM(w)), a)


def _broadcast(b: np.ndarray, like: Expr, rows: bool) -> Expr:
    """The bias b (out,) repeated over the states of ``like`` (rows or columns)."""
    return ca.repmat(ca.DM(b).T, like.shape[0], 1) if rows else ca.repmat(ca.DM(b), 1, like.shape[1])


def _pair(w: np.ndarray, a: Expr, b: Expr | None, rows: bool = False) -> tuple[Expr, Expr | None]:
    """The layer w (:func:`_layer`) on a and on b, or (w a, None) without b. One product with
    [a, b] for single columns, so that w is read once for both; two products for batches,
    where each weight is read once per batch anyway and joining the blocks would cost copies."""
    if b is None:
        return _layer(w, a, rows), None
    if a.shape[1] == 1 and not rows:
        both = _layer(w, ca.horzcat(a, b), rows)
        return both[:, 0], both[:, 1]
    return _layer(w, a, rows), _layer(w, b, rows)


def mlp_from_arrays(
    arrays: Mapping[str, np.ndarray], prefix: str, sizes: list[int], activation: str
) -> MLP:
    """The network whose layers are ``{prefix}.layers.{i}.weight`` / ``.bias``.

    Raises
    ------
    ModelFolderError
        If an array is missing or its shape does not match ``sizes``.
    """
    weights, biases = [], []
    for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        for kind, shape, store in (("weight", (n_out, n_in), weights), ("bias", (n_out,), biases)):
            key = f"{prefix}.layers.{i}.{kind}"
            if key not in arrays:
                raise ModelFolderError(f"weights: array {key} is missing")
            value = np.asarray(arrays[key], dtype=float)
            if value.shape != shape:
                raise ModelFolderError(
                    f"weights: array {key} has shape {value.shape}, the config implies {shape}"
                )
            store.append(value)
    return MLP(tuple(weights), tuple(biases), activation)
