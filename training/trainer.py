"""Training an L-LNN (paper Algorithm 1) into a run folder.

:func:`train` seeds torch and numpy, splits the dataset by series, fits the
model's normalization to the training series, and runs Adam on the loss of
eq. 17 (:func:`training.loss.loss_terms`) with ReduceLROnPlateau on the
validation loss or a fixed cosine decay (``train.scheduler``), early stopping
and a time budget. The saved weights are those of the best validation loss or,
with ``train.rollout_seconds``, of the best rollout error on the validation
series (:func:`training.rollout.rollout`: a rollout whose learned mass is singular or not
finite, or whose response blows up, scores inf, is never selected, and is reported as a
line on stderr and in metrics.json's ``rollout_failures``); with ``train.ema_decay`` the
model validated and saved is the moving average of the weights. Every
``train.checkpoint_every`` epochs it writes the resume file, the best weights so
far, history.csv and metrics.json, so an interrupted run resumes
(``resume=True``) losing at most one checkpoint interval; the continuation is the
same as without the interruption. Each checkpoint replaces the run folder as a whole
(config.toml with it): a run that fails or is killed before its first checkpoint leaves
an existing folder as it was. A non-finite loss stops the run with
:class:`TrainingDiverged` and leaves the last good checkpoint in place.
"""
from __future__ import annotations

import copy
import dataclasses
import hashlib
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from llnn_sym.errors import ConfigError, UserError
from llnn_sym.folders import check_writable_folder

from . import run_folder as rf
from .config import RunConfig, TrainConfig
from .datasets import Dataset, generate, smooth, system_mirror
from .loss import LossScales, LossTerms, loss_terms
from .model import LLNN, _inv_softplus, linear_layers, load_weight_arrays, weight_arrays
from .rollout import rollout

_DTYPES = {"float32": torch.float32, "float64": torch.float64}


class TrainingDiverged(UserError):
    """The loss became NaN or infinite."""


@dataclasses.dataclass(frozen=True)
class TrainResult:
    """What :func:`train` returns: the best-validation model and the run's summary."""

    model: LLNN
    metrics: dict
    history: list[dict]
    run_dir: Path


#: ``callback(epoch, model) -> stop?`` called after every epoch (e.g. to measure accuracy).
EpochCallback = Callable[[int, LLNN], bool]


def dataset_for(cfg: RunConfig, data: Dataset | None, progress: bool = True) -> Dataset:
    """The given dataset, checked against the config's system and model.n, or the config's
    default dataset (``training.datasets.generate`` with the ``[data]`` table); smoothed
    when ``data.smooth`` is set.

    Raises
    ------
    ConfigError
        No dataset and no ``data.system`` to generate one of; the dataset's ``meta.system``
        and ``data.system`` both given and different; n differs from ``model.n``.
    """
    d = cfg.data
    if data is None:
        if not d.system:
            raise ConfigError("no dataset (--data) and no data.system to generate one of: set "
                              "[data] system (two-dof, five-dof, duffing-N, beam-N, cantilever-N or "
                              "FILE.py[:FACTORY]) or pass --data FILE.npz")
        data = generate(d.system, series=d.series, recipe=d.recipe, noise=d.noise, seed=d.seed,
                        progress=progress)
    system = data.meta.get("system")
    if system and d.system and system != d.system:
        raise ConfigError(
            f"the dataset is of system {system!r} (its meta.system) but the config's data.system = "
            f"{d.system!r}; pass --set data.system={system}, or another dataset"
        )
    if data.n != cfg.model.n:
        raise ConfigError(
            f"the dataset has n = {data.n} DOFs (last axis of q) but the config's model.n = "
            f"{cfg.model.n}; use a dataset of that system or --set model.n={data.n}"
        )
    if d.smooth > data.t.shape[1]:
        raise ConfigError(f"data.smooth = {d.smooth} samples is longer than the dataset's series "
                          f"({data.t.shape[1]} samples)")
    return smooth(data, d.smooth) if d.smooth else data


def fingerprint(data: Dataset) -> str:
    """SHA-256 of the dataset's signal arrays (to refuse resuming on other data)."""
    h = hashlib.sha256()
    for name in ("t", "q", "qdot", "qddot", "f"):
        h.update(np.ascontiguousarray(getattr(data, name), dtype=np.float64).tobytes())
    return h.hexdigest()


def _flat(ds: Dataset, dtype) -> tuple[torch.Tensor, ...]:
    return tuple(torch.as_tensor(getattr(ds, k).reshape(-1, ds.n), dtype=dtype)
                 for k in ("q", "qdot", "qddot", "f"))


def fit_normalization(q: np.ndarray, f: np.ndarray, scale: str = "per-dof") -> dict:
    """q_shift = mean(q), q_scale = std(q), energy_scale = rms(f) * rms(q_scale).

    Parameters
    ----------
    q, f : (N, n) ndarray
        Training samples.
    scale : {"per-dof", "global"}
        ``per-dof``: each DOF's std, floored at 1 % of the largest; ``global``: the
        rms of the DOFs' stds, for every DOF.
    """
    std = q.std(axis=0)
    largest = max(std.max(), 1e-12)
    if scale == "global":
        q_scale = np.full_like(std, max(float(np.sqrt(np.mean(std**2))), 1e-12))
    else:
        q_scale = np.maximum(std, 0.01 * largest)
    f_rms = float(np.sqrt(np.mean(f**2)))
    f_rms = f_rms if f_rms > 0 else 1.0
    return dict(q_shift=q.mean(axis=0), q_scale=q_scale, f_scale=f_rms,
                energy_scale=f_rms * float(np.sqrt(np.mean(q_scale**2))))


def fix_pod_autoencoder(model: LLNN, q: np.ndarray, f: np.ndarray, mass=None) -> dict:
    """Set a linear autoencoder to the POD basis of the normalized training q, and freeze it.

    decode(z) = q_shift + q_scale * s Phi z, encode(q) = Phi^T W (q - q_shift) / (s q_scale),
    with s the rms of the m POD coordinates, so E(D(z)) = z exactly and z is of order one.
    W is the inner product of the POD: the identity, or with ``mass`` the mass matrix (in
    the normalized coordinates), so that Phi^T W Phi = I: then the latent acceleration
    Phi^T M qddot carries the whole inertial force of the projected equations, while with
    a Euclidean basis of a structure whose mass is not a multiple of I the part of qddot
    outside the subspace adds Phi^T M (I - Phi Phi^T) qddot, large in resonant data.
    One scale s for all coordinates keeps them isotropic: a per-coordinate scale would
    stretch the weakly excited ones, and eq. 14 would weight their latent force residuals
    by the inverse squares of their amplitudes. The energy scale becomes the rms of the
    latent generalized force J_dec^T f, the size of dV/dz for z of order one.

    Parameters
    ----------
    q, f : (N, n) ndarray
        Training samples.
    mass : (n, n) array_like, optional
        The constant mass matrix of the data's system (physical coordinates).

    Returns
    -------
    dict with ``captured`` (energy fraction of the m modes) and ``energy_scale``.
    """
    from llnn_sym.pod import weighted_pod

    shift, scale = model.q_shift.double().numpy(), model.q_scale.double().numpy()
    x = (q - shift) / scale
    weight = None if mass is None else scale[:, None] * np.asarray(mass) * scale
    basis, modes, encoder = weighted_pod(x, model.cfg.m, weight)  # Phi^T W Phi = I, E = Phi^T W
    rms = float(np.sqrt(np.mean(basis.singular_values[: basis.r] ** 2) / q.shape[0]))
    decoder = modes * rms  # (n, m): J_dec / q_scale
    encoder = encoder / rms  # (m, n): Phi^T W / s
    energy_scale = float(np.sqrt(np.mean(((f * scale) @ decoder) ** 2))) or 1.0
    (enc,), (dec,) = linear_layers(model.encoder), linear_layers(model.decoder)
    with torch.no_grad():
        enc.weight.copy_(torch.as_tensor(encoder))
        dec.weight.copy_(torch.as_tensor(decoder))
        enc.bias.zero_()
        dec.bias.zero_()
        model.energy_scale.fill_(energy_scale)
        model.kinetic_scale.fill_(energy_scale)
    model.encoder.requires_grad_(False)
    model.decoder.requires_grad_(False)
    if model.cfg.manifold == "quadratic":  # Theta on the residual off the subspace: E Theta = 0
        from llnn_sym.manifold import fit_quadratic_correction

        z = x @ encoder.T
        theta = fit_quadratic_correction(x - z @ decoder.T, z)
        model.manifold.copy_(torch.as_tensor(theta))
    return dict(captured=basis.captured(), energy_scale=energy_scale)


#: alpha and beta (softplus-parametrized, so never exactly 0) where the learned damping carries it
#: all: beta K damps mode k by beta omega_k / 2, and 1e-6 s (the value before) added 1e-4 to the
#: damping ratio of beam-335's third mode (omega 178 rad/s): modal-decay 3.0 % instead of 2.7 %
RAYLEIGH_OFF = 1e-12


def init_from_fit(model: LLNN, q: torch.Tensor, qdot: torch.Tensor, qddot: torch.Tensor,
                  f: torch.Tensor, ridge: float = 0.0, balance: bool = False,
                  mass=None, damping=None, samples: int = 5000, trim: float = 0.0) -> float:
    """Start the model at the least-squares Lagrangian of its latent data.

    :func:`llnn_sym.polynomial.fit_lagrangian` fits W zddot + D zdot + grad V_poly(z) =
    J_dec^T f on the encoded samples; then the structured mass W(z) starts constant at
    that M (the Cholesky network's last layer: zero weights, the factor in its bias),
    with its own scale (``kinetic_scale``, the mean of its eigenvalues, so that the
    Cholesky factor is of order one also where the mass is orders of magnitude below the
    force-based energy scale, as for fast structures in SI units), the polynomial part
    of V at the fitted tensors, the potential network P at zero
    (its last layer zeroed: it learns what the polynomial misses), and the damping at the
    fitted D (``model.damping = "constant"``; P for "quadratic"), or for the Rayleigh laws
    alpha, beta at the least-squares fit of D = alpha M + beta H_V(z0). Training then goes on from a
    model that already balances the forces; a network started at random must first
    find the latent mass and stiffness, which in resonant data (inertia and stiffness
    forces many times the applied force) it did not within hundreds of epochs.

    Parameters
    ----------
    q, qdot, qddot, f : (N, n) tensors
        Training samples.
    mass, damping : (n, n) array_like, optional
        The FE model's constant mass and damping matrices (``train.fit_known``): the fit then
        holds the latent mass at J0^T M J0 and the learned damping at P = B^T C B (quadratic)
        or J0^T C J0 (constant) (:func:`known_latent_matrices`) and fits the rest.
    samples, trim : int, float
        :func:`llnn_sym.polynomial.fit_lagrangian`'s sample cap and trimmed fraction.

    Returns
    -------
    float: the fit's relative residual.
    """
    from llnn_sym.polynomial import fit_lagrangian, polynomial_hessian

    from .loss import latent_input, latent_kinematics

    cfg = model.cfg
    with torch.no_grad():
        z, zd, zdd, _ = latent_kinematics(model, q, qdot, qddot)
        target = latent_input(model, z, f)
        as_np = lambda t: t.double().numpy()  # noqa: E731
        known_mass, known_damping = known_latent_matrices(model, mass, damping)
        fit = fit_lagrangian(as_np(z), as_np(zd), as_np(zdd), as_np(target), cfg.potential_degree,
                             ridge=ridge, damping="quadratic" if cfg.damping == "quadratic" else "constant",
                             balance=balance, known_mass=known_mass, known_damping=known_damping,
                             samples=samples, trim=trim)
        es = float(model.energy_scale)
        eigenvalues = np.linalg.eigvalsh(0.5 * (fit["M"] + fit["M"].T))
        if not eigenvalues.max() > 0:
            raise ConfigError("train.init = 'fit': the least-squares latent mass has no positive "
                              "eigenvalue; the data do not determine the inertia (forced too slowly?)")
        ks = float(eigenvalues[eigenvalues > 0].mean())  # the mass's own scale: L is O(1)
        model.kinetic_scale.fill_(ks)
        W = fit["M"] / ks - cfg.mass_epsilon * np.eye(cfg.m)
        w, v = np.linalg.eigh(0.5 * (W + W.T))
        L = np.linalg.cholesky((v * np.maximum(w, 1e-6 * max(w.max(), 1e-12))) @ v.T)
        rows, cols = model._tril_rows.numpy(), model._tril_cols.numpy()
        entries = L[rows, cols]
        diag = rows == cols
        entries[diag] = [_inv_softplus(value) for value in entries[diag]]
        last = linear_layers(model.kinetic)[-1]
        last.weight.zero_()
        last.bias.copy_(torch.as_tensor(entries))
        for T, fitted in zip(model.polynomial, fit["tensors"]):
            T.copy_(torch.as_tensor(fitted / es))
        last = linear_layers(model.potential)[-1]
        last.weight.zero_()
        last.bias.zero_()
        z0 = model.encode(q.new_zeros(1, cfg.n)).double().numpy()[0]
        K0 = polynomial_hessian(fit["tensors"], z0)
        if cfg.damping_size:  # all of the damping in P (its PSD part), Rayleigh ~ 0
            alpha = beta = RAYLEIGH_OFF
            w, v = np.linalg.eigh(fit["P"] if cfg.damping == "quadratic" else fit["D"])
            ds = float(np.abs(w).max()) or 1.0
            model.damping_scale.fill_(ds)
            model.damping_factor.copy_(torch.as_tensor(
                np.linalg.cholesky((v * (np.maximum(w, 0) / ds + 1e-8)) @ v.T)))
        else:
            A = np.stack([fit["M"].ravel(), K0.ravel()], 1)
            alpha, beta = np.maximum(np.linalg.lstsq(A, fit["D"].ravel(), rcond=None)[0], 1e-6)
        model.alpha_raw.fill_(_inv_softplus(float(alpha)))
        model.beta_raw.fill_(_inv_softplus(float(beta)))
    return fit["residual"]


def known_latent_matrices(model: LLNN, mass=None, damping=None) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The FE model's constant mass and damping seen by a POD model's latent coordinates.

    With decode(z) = q_shift + q_scale * (W z + Theta k(z)) (W the fixed linear decoder,
    Theta = 0 on a linear manifold), J0 = q_scale W and B = q_scale [W, Theta]:
    the latent mass J0^T M J0 (m, m) (the constant part of J^T M J; the rest, through
    Theta, is the inertia of the slaved motion, neglected) and P = B^T C B (m+p, m+p), with
    which G^T P G = J^T C J exactly (``model.damping = "constant"``: J0^T C J0 (m, m)). None where
    the matrix is not given.
    """
    if mass is None and damping is None:  # nothing known (any decoder, also a deep one)
        return None, None
    (dec,) = linear_layers(model.decoder)
    scale = model.q_scale.double().numpy()[:, None]
    J0 = scale * dec.weight.detach().double().numpy()
    known_mass = None if mass is None else J0.T @ np.asarray(mass) @ J0
    if damping is None:
        return known_mass, None
    if model.cfg.damping == "constant":
        return known_mass, J0.T @ np.asarray(damping) @ J0
    theta = (model.manifold.double().numpy() if model.cfg.manifold == "quadratic"
             else np.zeros((J0.shape[0], model.cfg.m * (model.cfg.m + 1) // 2)))
    B = np.hstack([J0, scale * theta])
    return known_mass, B.T @ np.asarray(damping) @ B


def system_matrices(name: str, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The constant mass and damping matrices (n, n) each of the built-in system ``name``
    (``train.pod_inner = "mass"``, ``train.fit_known``), checked to have the data's n."""
    from llnn_sym.structural import ConstantMassForm
    from llnn_sym.systems import get_system

    try:
        form = ConstantMassForm.from_system(get_system(name))
    except ValueError as exc:
        raise ConfigError(f"train.pod_inner = 'mass' and train.fit_known need the constant mass and damping "
                          f"matrices of data.system = {name!r}: {exc}") from None
    if form.M.shape != (n, n):
        raise ConfigError(f"train.pod_inner = 'mass' / train.fit_known: data.system = {name!r} has "
                          f"n = {form.M.shape[0]} DOFs, the data n = {n}; set data.system to the data's system")
    return form.M.toarray(), form.C.toarray()


def _evaluate(loss: Callable[..., LossTerms], tensors, chunk: int = 8192):
    """Mean loss terms over a whole split, without gradients (the fast path needs none);
    ``loss`` is :func:`_batch_loss`'s."""
    total = recon = force = 0.0
    N = tensors[0].shape[0]
    with torch.no_grad():
        for i in range(0, N, chunk):
            part = [x[i: i + chunk] for x in tensors]
            t = loss(*part)
            w = part[0].shape[0] / N
            total, recon, force = total + w * t.total.item(), recon + w * t.recon.item(), force + w * t.force.item()
    return total, recon, force


def train(
    cfg: RunConfig,
    run_dir,
    data: Dataset | None = None,
    *,
    resume: bool = False,
    progress: bool = True,
    callback: EpochCallback | None = None,
    initial_weights: dict | None = None,
) -> TrainResult:
    """Train a model per ``cfg`` into ``run_dir``.

    Parameters
    ----------
    cfg : RunConfig
    run_dir : path
        Created, or with ``resume=False`` replaced as a whole, at the first checkpoint
        (files the run does not own are kept); an existing file is an error.
    data : Dataset, optional
        Default: ``training.datasets.generate`` with the ``[data]`` table.
    resume : bool
        Continue from ``run_dir/resume.pt``; ``[model]`` and ``[data]`` and the
        dataset must be those of the checkpoint (``[train]`` may change, e.g.
        more epochs).
    callback : EpochCallback, optional
        Called after every epoch; returning True stops the run.
    initial_weights : dict of ndarray, optional
        Start from these arrays (:func:`training.model.weight_arrays` form, e.g. another
        run's model.safetensors) instead of a seeded initialization; their
        normalization is kept.

    Raises
    ------
    ConfigError
        Dataset and model dimensions differ.
    TrainingDiverged
        A non-finite loss.
    """
    run_dir = check_writable_folder(run_dir, "run folder")
    tc = cfg.train
    dtype = _DTYPES[tc.dtype]
    if tc.threads:  # capped at the cores this process may use: more threads only contend
        torch.set_num_threads(min(tc.threads, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                                  else os.cpu_count() or 1))
    data = dataset_for(cfg, data, progress)
    if not cfg.data.system and data.meta.get("system"):  # the run's config records the data's system
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, system=data.meta["system"]))
    train_ds, val_ds = data.split(cfg.data.validation_fraction, seed=cfg.data.seed)
    if tc.mirror:
        train_ds = train_ds.mirrored(system_mirror(cfg.data.system))
    train_t, val_t = _flat(train_ds, dtype), _flat(val_ds, dtype)

    torch.manual_seed(tc.seed)
    np.random.seed(tc.seed)
    model = LLNN(cfg.model).to(dtype)
    n = cfg.model.n
    if tc.normalize:
        norm = fit_normalization(train_ds.q.reshape(-1, n), train_ds.f.reshape(-1, n), tc.scale)
        model.set_normalization(norm["q_shift"] if tc.center else 0.0 * norm["q_shift"], norm["q_scale"],
                                norm["energy_scale"])
        scales = LossScales(torch.as_tensor(norm["q_scale"], dtype=dtype), norm["f_scale"])
    else:
        scales = LossScales.unit(n, dtype)
    M = C = None
    if tc.pod_inner == "mass" or tc.fit_known != "none":
        M, C = system_matrices(cfg.data.system, n)
    if tc.pod:
        fix_pod_autoencoder(model, train_ds.q.reshape(-1, n), train_ds.f.reshape(-1, n),
                            M if tc.pod_inner == "mass" else None)
    if tc.init == "fit":
        init_from_fit(model, *train_t, ridge=tc.fit_ridge, balance=tc.fit_balance,
                      samples=tc.fit_samples or train_t[0].shape[0], trim=tc.fit_trim,
                      mass=M if tc.fit_known != "none" else None,
                      damping=C if tc.fit_known == "mass-damping" else None)
    if initial_weights is not None:
        load_weight_arrays(model, initial_weights)
    ema = _Average(model, tc.ema_decay) if tc.ema_decay else None
    damping = [model.alpha_raw, model.beta_raw] + ([model.damping_factor] if cfg.model.damping_size else [])
    networks = [p for p in model.parameters() if p.requires_grad and all(p is not d for d in damping)]
    optimizer = torch.optim.Adam([dict(params=networks), dict(params=damping, lr=tc.damping_lr or tc.lr)],
                                 lr=tc.lr, fused=tc.fused_adam or None)
    scheduler = torch.optim.lr_scheduler.ReduceLROnPlateau(
        optimizer, factor=tc.scheduler_factor, patience=tc.scheduler_patience, min_lr=tc.min_lr
    )
    shuffle = torch.Generator().manual_seed(tc.seed)
    data_id = fingerprint(data)
    state = dict(epoch=0, history=[], best_val=math.inf, best_epoch=0, best_weights=None,
                 elapsed=0.0)
    if resume:
        ckpt = rf.read_resume(run_dir)
        saved = ckpt["config"]
        for table in ("model", "data"):
            if saved[table] != cfg.to_dict()[table]:
                raise ConfigError(
                    f"cannot resume {run_dir}: its [{table}] table differs from this config's; "
                    "only [train] keys may change on --resume"
                )
        defaults = dataclasses.asdict(TrainConfig())  # a run saved before a key existed had its default
        changed = [k for k in _SETUP_KEYS if saved["train"].get(k, defaults[k]) != cfg.to_dict()["train"][k]]
        if changed:
            raise ConfigError(f"cannot resume {run_dir}: train.{', train.'.join(changed)} set up the model "
                              "at the start (normalization, basis, initialization) and cannot change on --resume")
        if ckpt["data_fingerprint"] != data_id:
            raise ConfigError(f"cannot resume {run_dir}: it was trained on a different dataset")
        model.load_state_dict(ckpt["model"])
        if (ema is None) != (ckpt.get("ema") is None):  # the saved scores are of the other model
            raise ConfigError(f"cannot resume {run_dir}: train.ema_decay cannot be switched on or off "
                              "on --resume")
        if ema is not None:
            ema.model.load_state_dict(ckpt["ema"])
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        _apply_changed_rates(optimizer, scheduler, saved["train"], tc)
        shuffle.set_state(ckpt["shuffle_rng"])
        torch.set_rng_state(ckpt["torch_rng"])
        np.random.set_state(ckpt["numpy_rng"])
        state.update({k: ckpt[k] for k in state})
    saved = {"epoch": state["epoch"] if resume else None}  # of the checkpoint now in run_dir

    judged = model if ema is None else ema.model  # what is validated, selected and saved

    def checkpoint(stop_reason=None):
        best = state["best_weights"] or weight_arrays(judged)
        rf.write_checkpoint(
            run_dir, cfg, best, {"format": "llnn-sym weights", "epoch": str(state["best_epoch"])},
            state["history"], _metrics(cfg, state, len(train_t[0]), stop_reason, best), dict(
                model=model.state_dict(), ema=None if ema is None else ema.model.state_dict(),
                optimizer=optimizer.state_dict(),
                scheduler=scheduler.state_dict(), shuffle_rng=shuffle.get_state(),
                torch_rng=torch.get_rng_state(), numpy_rng=np.random.get_state(),
                config=cfg.to_dict(), data_fingerprint=data_id, **state,
            ))
        saved["epoch"] = state["epoch"]
        return best

    N = train_t[0].shape[0]
    batch_loss, val_loss = _batch_loss(model, tc, scales), _batch_loss(judged, tc, scales, dynamic=True)
    stop_reason = "epochs"
    bar = tqdm(total=tc.epochs, initial=state["epoch"], desc="train", unit="epoch",
               disable=not progress, dynamic_ncols=True)
    try:
        while state["epoch"] < tc.epochs:
            if tc.time_budget_s and state["elapsed"] >= tc.time_budget_s:
                stop_reason = "time budget"
                break
            if tc.early_stopping_patience and state["epoch"] - state["best_epoch"] >= tc.early_stopping_patience:
                stop_reason = "early stopping"
                break
            t0 = time.perf_counter()
            epoch = state["epoch"] + 1
            if tc.scheduler == "cosine":
                for group, base in zip(optimizer.param_groups, (tc.lr, tc.damping_lr or tc.lr)):
                    group["lr"] = cosine_rate(base, tc.min_lr, epoch, tc.epochs)
            perm = torch.randperm(N, generator=shuffle)
            sums = np.zeros(3)
            for i in range(0, N, tc.batch_size):
                idx = perm[i: i + tc.batch_size]
                terms = batch_loss(*(x[idx] for x in train_t))
                if not torch.isfinite(terms.total):
                    raise TrainingDiverged(
                        f"the training loss became {terms.total.item()} in epoch {epoch}; "
                        f"{_kept(saved['epoch'], run_dir)}; try a smaller train.lr or train.dtype = 'float64'"
                    )
                optimizer.zero_grad(set_to_none=True)
                terms.total.backward()
                optimizer.step()
                if ema is not None:
                    ema.update(model)
                w = idx.numel() / N
                sums += w * np.array([terms.total.item(), terms.recon.item(), terms.force.item()])
            val = _evaluate(val_loss, val_t)
            if not math.isfinite(val[0]):
                raise TrainingDiverged(
                    f"the validation loss became {val[0]} in epoch {epoch}; {_kept(saved['epoch'], run_dir)}"
                )
            if tc.scheduler == "plateau":
                scheduler.step(val[0])
            state["elapsed"] += time.perf_counter() - t0
            state["epoch"] = epoch
            row = dict(epoch=epoch, train_loss=sums[0], train_recon=sums[1], train_force=sums[2],
                       val_loss=val[0], val_recon=val[1], val_force=val[2],
                       lr=optimizer.param_groups[0]["lr"], alpha=judged.alpha.item(),
                       beta=judged.beta.item(), elapsed_s=state["elapsed"])
            score = val[0]
            if tc.rollout_seconds:  # every rollout_every epochs, and always at the last one
                rolled = (epoch % tc.rollout_every == 0 and epoch >= tc.rollout_start) or epoch == tc.epochs
                result = rollout(judged, val_ds, tc.rollout_seconds, tc.selection) if rolled else None
                score = result.value if rolled else math.inf
                row["val_rollout"] = score if rolled else None
                row["val_rollout_problem"] = (result.problem or "") if rolled else ""
                if row["val_rollout_problem"]:  # scored inf, never selected: say why
                    tqdm.write(f"epoch {epoch}: validation rollout scored inf: {row['val_rollout_problem']}",
                               file=sys.stderr)
            if score < state["best_val"]:
                state.update(best_val=score, best_epoch=epoch, best_weights=weight_arrays(judged))
            state["history"].append(row)
            bar.update(1)
            bar.set_postfix(train=f"{sums[0]:.3g}", val=f"{val[0]:.3g}", lr=f"{row['lr']:.2g}",
                            alpha=f"{row['alpha']:.3g}", beta=f"{row['beta']:.3g}")
            if epoch % tc.checkpoint_every == 0:
                checkpoint()
            if callback is not None and callback(epoch, model):
                stop_reason = "callback"
                break
    finally:
        bar.close()
    weights = checkpoint(stop_reason)
    metrics = _metrics(cfg, state, N, stop_reason, weights)
    best = LLNN(cfg.model).to(dtype)
    load_weight_arrays(best, weights)
    return TrainResult(best, metrics, state["history"], run_dir)


def _batch_loss(model: LLNN, tc, scales: LossScales, dynamic: bool = False) -> Callable[..., LossTerms]:
    """``(q, qdot, qddot, f) -> LossTerms`` of a batch (B, n) each: :func:`loss_terms`, through
    ``torch.compile`` when ``train.compile`` is set. ``dynamic=False`` (training): compiled for
    batches of ``train.batch_size`` only, a smaller last batch runs eagerly rather than compiling
    a second graph; ``dynamic=True`` (the validation split's chunks): one graph for any batch size."""
    def terms(q, qdot, qddot, f):
        return loss_terms(model, q, qdot, qddot, f, tc.lambda_, scales, projection=tc.projection)

    if not tc.compile:
        return terms

    def as_tuple(*batch):
        t = terms(*batch)
        return t.total, t.recon, t.force

    compiled = torch.compile(as_tuple, dynamic=dynamic)
    return lambda *batch: (LossTerms(*compiled(*batch)) if dynamic or batch[0].shape[0] == tc.batch_size
                           else terms(*batch))


class _Average:
    """An exponential moving average of a model's parameters (its buffers, the fixed
    normalization, copied once)."""

    def __init__(self, model: LLNN, decay: float):
        self.model, self.decay = copy.deepcopy(model), decay
        self.model.requires_grad_(False)

    @torch.no_grad()
    def update(self, model: LLNN) -> None:
        for avg, p in zip(self.model.parameters(), model.parameters()):
            avg.lerp_(p, 1.0 - self.decay)


def _apply_changed_rates(optimizer, scheduler, saved: dict, tc) -> None:
    """On --resume, the [train] rates and plateau settings of this config, not the checkpoint's.

    Loading the optimizer and scheduler state restores the old learning rates and the old
    ReduceLROnPlateau factor, patience and min_lr; a changed ``lr`` or ``damping_lr``
    restarts the groups at the new rates (an unchanged one keeps its decayed rate).
    """
    for group, key, rate in zip(optimizer.param_groups, ("lr", "damping_lr"), (tc.lr, tc.damping_lr or tc.lr)):
        old = saved.get(key) if key == "lr" else (saved.get("damping_lr") or saved.get("lr"))
        if old != rate:
            group["lr"] = rate
    scheduler.factor, scheduler.patience = tc.scheduler_factor, tc.scheduler_patience
    scheduler.min_lrs = [tc.min_lr] * len(optimizer.param_groups)


def cosine_rate(lr: float, min_lr: float, epoch: int, epochs: int) -> float:
    """The rate of 1-based ``epoch`` of ``epochs``: lr at the first, min_lr at the last epoch.

    Stateless, so a resumed run with more ``epochs`` stretches the rest of the decay.
    """
    x = (epoch - 1) / max(epochs - 1, 1)
    return min_lr + (lr - min_lr) * 0.5 * (1.0 + math.cos(math.pi * min(x, 1.0)))


def _kept(epoch: int | None, run_dir: Path) -> str:
    """What a failed run leaves: the last checkpoint it wrote or resumed from, or nothing."""
    if epoch is None:
        return f"no checkpoint was written, {run_dir} is as it was"
    return f"the last good checkpoint (epoch {epoch}) is kept in {run_dir}"


#: [train] keys that shape the model before the first epoch: fixed for a run's life
_SETUP_KEYS = ("normalize", "scale", "pod", "pod_inner", "mirror", "init")


def _metrics(cfg: RunConfig, state: dict, n_train: int, stop_reason, saved: dict) -> dict:
    """The run's summary; ``saved`` are the weight arrays written (the best, or the last
    epoch's while no epoch had a finite score: then ``best_epoch`` is 0)."""
    hist = state["history"]
    last = hist[-1] if hist else {}
    epochs = len(hist)
    rollout = cfg.train.rollout_seconds > 0
    best_row = hist[state["best_epoch"] - 1] if hist and state["best_epoch"] else {}
    return dict(  # alpha, beta: of the saved (best-validation) weights
        epochs=state["epoch"],
        best_epoch=state["best_epoch"],
        selected_on=(f"val_rollout ({cfg.train.rollout_seconds:g} s, {cfg.train.selection})"
                     if rollout else "val_loss"),
        best_val_loss=best_row.get("val_loss"),
        best_val_rollout=best_row.get("val_rollout") if rollout else None,
        final_train_loss=last.get("train_loss"),
        final_val_loss=last.get("val_loss"),
        alpha=float(saved["damping.alpha"]),
        beta=float(saved["damping.beta"]),
        lr=last.get("lr"),
        train_seconds=state["elapsed"],
        train_samples=n_train,
        samples_per_second=(n_train * epochs / state["elapsed"]) if state["elapsed"] else None,
        stop_reason=stop_reason,
        rollout_failures=[dict(epoch=r["epoch"], problem=r["val_rollout_problem"])
                          for r in hist if r.get("val_rollout_problem")],
        dtype=cfg.train.dtype,
        torch_version=torch.__version__,
    )
