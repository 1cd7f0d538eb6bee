"""Scale-safe error metrics and the POD basis, against direct computations."""
import numpy as np
import pytest

from llnn_sym.metrics import active_dofs, dof_errors, global_error, worst_active_error
from llnn_sym.pod import pod_basis


def test_global_and_active_errors_ignore_dofs_that_do_not_move():
    rng = np.random.default_rng(0)
    true = rng.normal(size=(2, 50, 4))
    true[..., 3] *= 1e-20  # a DOF that never moves
    pred = true * 1.03
    pred[..., 3] = 1.0  # huge relative error on the still DOF
    assert active_dofs(true).tolist() == [True, True, True, False]
    assert worst_active_error(true, true * 1.03) == pytest.approx(0.03)
    assert dof_errors(true, pred)[3] > 1e10
    direct = np.linalg.norm((true - pred).ravel()) / np.linalg.norm(true.ravel())
    assert global_error(true, pred) == pytest.approx(direct)
    assert global_error(true, np.full_like(true, np.nan)) == np.inf


def test_pod_basis_is_orthonormal_and_keeps_a_low_rank_signal():
    rng = np.random.default_rng(1)
    shapes = np.linalg.qr(rng.normal(size=(30, 3)))[0]
    X = rng.normal(size=(500, 3)) * [10.0, 3.0, 1.0] @ shapes.T
    basis = pod_basis(X, 3)
    assert np.allclose(basis.modes.T @ basis.modes, np.eye(3), atol=1e-12)
    assert basis.captured() == pytest.approx(1.0)
    assert np.allclose(basis.reconstruct(basis.project(X)), X, atol=1e-10)
    assert np.linalg.svd(shapes.T @ basis.modes, compute_uv=False) == pytest.approx(np.ones(3))  # same span
    with pytest.raises(ValueError, match="POD rank"):
        pod_basis(X, 31)
