"""BufferedFunction: CasADi's buffer API on numpy arrays, against the plain DM call."""
import casadi as ca
import numpy as np

from llnn_sym.buffered import BufferedFunction


def _function() -> ca.Function:
    """f(x (3,), A (2, 2)) -> (y (3,) dense, K (3, 3) sparse: diagonal and one off-diagonal entry)."""
    x, A = ca.SX.sym("x", 3), ca.SX.sym("A", 2, 2)
    K = ca.SX(3, 3)
    for i in range(3):
        K[i, i] = x[i] ** 2
    K[2, 0] = A[0, 1] * x[0]
    return ca.Function("f", [x, A], [ca.sin(x) * ca.trace(A), K])


def test_mapped_rows_are_the_columns_of_the_dm_call_and_written_in_place():
    S = 4
    f = _function().map(S)
    buffered = BufferedFunction(f)
    (x_rows, A_cols), (y_rows, K_nz) = buffered.inputs, buffered.outputs
    assert [a.shape for a in buffered.inputs] == [(S, 3), (2 * S, 2)]  # (cols, rows) of dense inputs
    assert y_rows.shape == (S, 3) and K_nz.shape == (4 * S,)  # sparse: its nonzeros
    rng = np.random.default_rng(0)
    for _ in range(2):  # the second call overwrites the first's outputs in the same arrays
        X, A = rng.normal(size=(3, S)), rng.normal(size=(2, 2 * S))
        x_rows[...], A_cols[...] = X.T, A.T
        buffered.evaluate()
        y, K = f(X, A)
        np.testing.assert_array_equal(y_rows, np.array(y).T)
        np.testing.assert_array_equal(K_nz, np.array(K.nonzeros()))
    assert buffered.outputs[0] is y_rows and buffered.outputs[1] is K_nz


def test_one_call_has_the_analytic_values_in_column_major_order():
    buffered = BufferedFunction(_function())
    buffered.inputs[0][...] = [1.0, 2.0, 3.0]
    buffered.inputs[1][...] = np.array([[1.0, 5.0], [0.0, 1.0]]).T  # A's columns are the rows
    buffered.evaluate()
    np.testing.assert_allclose(buffered.outputs[0], [2 * np.sin([1.0, 2.0, 3.0])], rtol=1e-15)
    np.testing.assert_array_equal(buffered.outputs[1], [1.0, 5.0, 4.0, 9.0])  # K[0,0], K[2,0], K[1,1], K[2,2]
