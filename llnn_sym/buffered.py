"""A casadi.Function evaluated in place on numpy arrays, through its buffer API.

``Function.buffer()`` is CasADi's low-overhead calling path: no casadi.DM is made for the
inputs or the outputs, the function reads and writes memory it is given. The hot loops that
call one function many times (the RTI's QP data in :mod:`llnn_sym.mpc`, the tangents of
:mod:`llnn_sym.structural`, the RK4 of ``training.datasets``) go through :class:`BufferedFunction`.
"""
from __future__ import annotations

import casadi as ca
import numpy as np


class BufferedFunction:
    """``function`` evaluated on float64 arrays it keeps, in place (no copies, no DM).

    ``inputs[i]`` and ``outputs[j]`` hold the nonzeros of the function's input i and output j
    in CasADi's column-major order: a (cols, rows) C-contiguous array for a dense (rows, cols)
    matrix, so a row-major (S, k) array is the column-major (k, S) matrix of ``f.map(S)``,
    and an (nnz,) array for a sparse one. Write the inputs in place (``inputs[0][...] = x``),
    call :attr:`evaluate`, read the outputs; the next call overwrites them.

    Parameters
    ----------
    function : casadi.Function

    Attributes
    ----------
    function : casadi.Function
    inputs, outputs : tuple of ndarray
    evaluate : callable
        ``evaluate()`` runs the function on the arrays: CasADi's own evaluator, no Python frame
        in between (0.1 us less per call than a method). It needs this object alive: keep the
        object, not the evaluator alone.
    """

    def __init__(self, function: ca.Function):
        self.function = function
        self._buffer, self.evaluate = function.buffer()
        self.inputs = tuple(_nonzeros(function.sparsity_in(i)) for i in range(function.n_in()))
        self.outputs = tuple(_nonzeros(function.sparsity_out(i)) for i in range(function.n_out()))
        for i, a in enumerate(self.inputs):
            self._buffer.set_arg(i, memoryview(a))
        for i, r in enumerate(self.outputs):
            self._buffer.set_res(i, memoryview(r))


def _nonzeros(pattern: ca.Sparsity) -> np.ndarray:
    """Zeros for the nonzeros of ``pattern``: (cols, rows) if it is dense, else (nnz,)."""
    return np.zeros((pattern.size2(), pattern.size1()) if pattern.is_dense() else pattern.nnz())
