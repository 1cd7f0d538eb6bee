"""Rollout error on held-out series: a model-selection metric closer to Algorithm 2 than the loss.

The loss of eq. 17 scores one sample at a time; what the paper reports is the error of a
simulated response. :func:`rollout_error` simulates the learned latent ODE of Algorithm 2,
    H_T zddot = J_dec^T f_q(t) - f_z(z, zdot, 0),
from the first sample of every given series, all series at once, by classical RK4 on the
series' own time grid, with as many substeps per sample interval as keep the model's
fastest linear mode at z0 = encode(0) resolved (omega dt <= 0.5 per substep; one on the
paper's grids), the force linearly interpolated between samples,
decodes q and qdot, and scores the first ``seconds`` of the series by one of
(:mod:`llnn_sym.metrics`):

``active``  the mean over series and active DOFs (rms >= 1 % of the largest) of
            (||q_i - q_i_NN|| / ||q_i|| + ||qdot_i - qdot_i_NN|| / ||qdot_i||) / 2;
``global``  (||Q - Q_NN||_F / ||Q||_F + ||Qdot - Qdot_NN||_F / ||Qdot||_F) / 2 over all
            series, samples and DOFs.

It runs in float64 on a copy of the model. A learned mass H_T that is singular or not finite
somewhere on the way, or a response that blows up, scores inf and never raises:
:func:`rollout` says which (:class:`RolloutScore`).
"""
from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np
import torch

from llnn_sym.metrics import active_dofs, global_error

from .datasets import Dataset
from .loss import (decode_state, latent_force, latent_input, latent_kinematics, latent_mass,
                   reference_damping, reference_matrices)


@dataclasses.dataclass(frozen=True)
class RolloutScore:
    """A rollout's score and, when it is inf, why (``problem``; None for a finite score)."""

    value: float
    problem: str | None = None


def rollout_error(model, series: Dataset, seconds: float, metric: str = "active") -> float:
    """Relative rollout error of ``model`` on the first ``seconds`` of every series (see :func:`rollout`)."""
    return rollout(model, series, seconds, metric).value


def rollout(model, series: Dataset, seconds: float, metric: str = "active") -> RolloutScore:
    """Relative rollout error of ``model`` on the first ``seconds`` of every series, and its problem.

    Parameters
    ----------
    model : training.model.LLNN
    series : Dataset
        Held-out series (t (S, N), q, qdot, f (S, N, n)) on a uniform time grid.
    seconds : float
        Horizon; at least two samples are used. A response that blows up scores inf.
    metric : {"active", "global"}
        See the module docstring.

    Returns
    -------
    RolloutScore
        inf with a ``problem`` (singular or non-finite learned mass, at which time; a response
        that blows up) instead of an exception.
    """
    model = copy.deepcopy(model).to(torch.float64)
    t = series.t[0]
    dt = float(t[1] - t[0])
    steps = max(1, min(len(t) - 1, int(round(seconds / dt))))
    as_t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float64)
    f = as_t(series.f[:, : steps + 1])
    m = model.cfg.m

    def rhs(z, zd, f_q):
        W = latent_mass(model, z, zd)
        if not torch.isfinite(W).all():
            raise _MassProblem("is not finite")
        try:
            zdd = torch.linalg.solve(W, (latent_input(model, z, f_q) - latent_force(model, z, zd, torch.zeros_like(z)))
                                     .unsqueeze(-1)).squeeze(-1)
        except torch.linalg.LinAlgError:
            raise _MassProblem("is singular") from None
        return zd, zdd

    with torch.no_grad():
        q0, qd0 = as_t(series.q[:, 0]), as_t(series.qdot[:, 0])
        z, zd, _, _ = latent_kinematics(model, q0, qd0, torch.zeros_like(q0))
        zs, zds = [z], [zd]
        sub = substeps(model, dt)
        h = dt / sub
        try:
            for k in range(steps):
                for j in range(sub):  # the force at fractions a of the sample interval, linear in a
                    fa = lambda a: f[:, k] + ((j + a) / sub) * (f[:, k + 1] - f[:, k])  # noqa: E731
                    f0, fh, f1 = fa(0.0), fa(0.5), fa(1.0)
                    k1 = rhs(z, zd, f0)
                    k2 = rhs(z + 0.5 * h * k1[0], zd + 0.5 * h * k1[1], fh)
                    k3 = rhs(z + 0.5 * h * k2[0], zd + 0.5 * h * k2[1], fh)
                    k4 = rhs(z + h * k3[0], zd + h * k3[1], f1)
                    z = z + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
                    zd = zd + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
                zs.append(z)
                zds.append(zd)
        except _MassProblem as exc:
            return RolloutScore(math.inf, f"the learned mass H_T {exc} at t = {t[len(zs) - 1]:.4g} s "
                                          "of the validation rollout")
        z_all, zd_all = torch.stack(zs, 1).reshape(-1, m), torch.stack(zds, 1).reshape(-1, m)
        q, qd = (x.reshape(series.series, steps + 1, -1).numpy() for x in decode_state(model, z_all, zd_all))
    pairs = [(series.q[:, : steps + 1], q), (series.qdot[:, : steps + 1], qd)]
    with np.errstate(over="ignore", invalid="ignore"):  # a blown-up response scores inf, silently
        if metric == "global":
            value = float(np.mean([global_error(true, pred) for true, pred in pairs]))
        else:
            value = float(np.mean([_relative(true, pred)[:, active_dofs(true)].mean() for true, pred in pairs]))
    if np.isfinite(value):
        return RolloutScore(value)
    return RolloutScore(math.inf, "the simulated response is not finite (the learned dynamics blow up)")


class _MassProblem(Exception):
    """Raised inside a rollout's right-hand side: the learned mass cannot be inverted."""


def substeps(model, dt: float, limit: int = 64) -> int:
    """RK4 substeps per sample interval dt so that omega_max dt / substeps <= 0.5, omega_max
    the largest of the model's linear frequencies and damping rates at z0 = encode(0)
    (eigenvalues of W^-1 H_V and W^-1 C), at most ``limit``; 1 if they are not finite."""
    with torch.no_grad():  # C = alpha W + beta K at z0 under both damping laws
        W, K = reference_matrices(model)
        C = reference_damping(model)
        if model.cfg.damping_size:  # + G^T P G at z0, column by column
            m = model.cfg.m
            z0 = model.encode(model.q_shift.new_zeros(1, model.cfg.n)).expand(m, m)
            C = C + model.learned_damping_force(z0, torch.eye(m, dtype=z0.dtype))
        W, K, C = (x.double().numpy() for x in (W, K, C))
    try:
        stiff = np.linalg.eigvals(np.linalg.solve(W, K))
        damp = np.linalg.eigvals(np.linalg.solve(W, C))
    except np.linalg.LinAlgError:
        return 1
    rate = max(np.sqrt(np.abs(stiff)).max(), np.abs(damp).max())
    return int(min(limit, max(1, math.ceil(rate * dt / 0.5)))) if np.isfinite(rate) else 1


def _relative(true: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """||true - pred|| / ||true|| over time, (S, N, n) -> (S, n)."""
    norm = np.linalg.norm(true, axis=1)
    return np.linalg.norm(true - pred, axis=1) / np.where(norm > 0, norm, 1.0)
