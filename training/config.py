"""Training configuration: a TOML file with ``[model]``, ``[data]`` and ``[train]`` tables.

``[model]`` holds exactly the fields of :class:`llnn_sym.architecture.ModelConfig`.
Every other key has a default (:class:`DataConfig`, :class:`TrainConfig`), the
paper's Table 2 values where it gives them. ``--set table.key=value`` overrides a
key, the value read as a TOML value (``--set train.lr=1e-3``,
``--set data.system='"five-dof"'`` or simply ``--set data.system=five-dof``).

Torch-free: the symbolic side reads run folders' config.toml with it.
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path

from llnn_sym.architecture import ModelConfig
from llnn_sym.errors import ConfigError, UserError
from llnn_sym.systems.user import is_user_spec, resolve_spec

DTYPES = ("float32", "float64")
SCHEDULERS = ("plateau", "cosine")
SCALES = ("per-dof", "global")
PROJECTIONS = ("paper", "consistent")
POD_INNERS = ("euclidean", "mass")
SELECTIONS = ("active", "global")
INITS = ("default", "fit")
FIT_KNOWN = ("none", "mass", "mass-damping")


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """The ``[data]`` table: the dataset generated when no file is given, and the split.

    ``system``, ``series``, ``recipe``, ``noise`` and ``seed`` are the arguments of
    :func:`training.datasets.generate`; a user system file (``FILE.py[:FACTORY]``) given
    relative is taken relative to the config file's folder (``--set``: the working
    directory) and stored absolute; empty (the default) means none given: training then needs
    a dataset file, whose ``meta.system`` becomes the run's ``data.system`` (none: a run
    without a known truth, which ``validate``, ``report`` and ``compare`` ask a ``--system``
    for); ``validation_fraction`` of the series
    (chosen with ``seed``) is held out for validation, early stopping and the
    learning-rate schedule. ``smooth`` > 0 runs :func:`training.datasets.smooth`
    (a Savitzky-Golay filter of that many samples, odd) over every series of the
    dataset, generated or given, before training: noise reduction for noisy
    measurements; 0 (the default) leaves the data as it is.
    """

    system: str = ""
    series: int = 50
    recipe: str = "paper"
    noise: float = 0.0
    seed: int = 0
    validation_fraction: float = 0.2
    smooth: int = 0

    def __post_init__(self):
        _check_positive_int(self, "data", "series")
        _check_int(self, "data", "seed", 0)
        _check_int(self, "data", "smooth", 0)
        if self.smooth and (self.smooth % 2 == 0 or self.smooth < 5):
            raise ConfigError(f"data.smooth must be 0 (off) or an odd number of samples >= 5, got {self.smooth}")
        _check_range(self, "data", "noise", 0.0, math.inf)
        _check_range(self, "data", "validation_fraction", 0.0, 1.0, open_=True)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """The ``[train]`` table.

    Attributes
    ----------
    lambda_ : float
        Weight of the force term in eq. 17 (TOML key ``lambda``).
    lr, batch_size, epochs : learning rate of Adam, samples per step, maximum epochs.
    damping_lr : float
        Learning rate of the raw alpha, beta parameters (0: ``lr``). Adam moves every
        parameter by about lr per step, so at lr = 1e-4 the damping scalars need
        thousands of steps to move by O(1); their own rate lets them converge with
        the networks.
    dtype : {"float32", "float64"}
    seed : int
        Seeds torch (initialization, shuffling) and numpy.
    scheduler : {"plateau", "cosine"}
        ``plateau``: ReduceLROnPlateau on the validation loss (``scheduler_factor``,
        ``scheduler_patience``, down to ``min_lr``). ``cosine``: a fixed cosine decay of
        both rates from ``lr`` (``damping_lr``) at epoch 1 to ``min_lr`` at ``epochs``,
        independent of the (noisy) validation loss; ``scheduler_factor`` and
        ``scheduler_patience`` are then unused.
    scheduler_factor, scheduler_patience, min_lr :
        ReduceLROnPlateau on the validation loss; ``min_lr`` is also cosine's final rate.
    early_stopping_patience : int
        Stop after this many epochs without a better validation score (0: never).
    rollout_seconds, rollout_every :
        Model selection. 0 (default): the saved weights are those of the lowest
        validation loss. > 0: every ``rollout_every`` epochs the model is simulated
        (Algorithm 2's latent ODE, RK4 on the data's grid) from the start of every
        validation series for this many seconds, and the weights of the lowest mean
        relative q/qdot error are saved (:func:`training.rollout.rollout_error`).
    rollout_start : int
        The first epoch that may be rolled out (0, default: every ``rollout_every``-th from the
        start; the last epoch always is). With a decaying rate the early epochs are never the
        best, and each rollout costs about an epoch of two-dof training.
    ema_decay : float
        0 (default): off. In [0, 1): an exponential moving average of the weights,
        ``ema = decay * ema + (1 - decay) * weights`` after every optimizer step, is
        what is validated, selected and saved (the training loss is the raw
        model's); it smooths the epoch-to-epoch swings of the saved model.
    time_budget_s : float
        Stop after this much training wall time, summed over resumed segments (0: none).
    checkpoint_every : int
        Write the resume file (and weights, history, metrics) every this many epochs.
    normalize : bool
        Fit q_shift, q_scale, energy_scale to the training data (part of the saved
        model) and divide the residuals of eq. 17 by q_scale and the force RMS
        (see :class:`training.loss.LossScales`). ``false``: eq. 17 in physical units.
    scale : {"per-dof", "global"}
        How ``normalize`` fits q_scale: ``per-dof`` is each DOF's std, floored at 1 %
        of the largest (so a DOF that barely moves does not blow up its residual);
        ``global`` is one scale for all DOFs, the rms std (for large models whose DOFs
        differ by orders of magnitude, e.g. axial and transverse displacements).
    center : bool
        ``normalize`` shifts q by its training mean (q_shift). ``false``: q_shift = 0, so
        that a POD model's (quadratic) manifold passes through q = 0, the structure's
        equilibrium: a von Karman beam's axial DOFs have a nonzero mean (u ~ w'^2), and a
        manifold through the mean misplaces the axial stretch of every shape (beam-17,
        m = 8: the true-physics Galerkin ROM on the centered manifold 12-86 % off,
        uncentered 1-10 %).
    pod : bool
        Fix the linear autoencoder (``model.encoder_depth = decoder_depth = 0``) to the
        POD basis of the normalized training displacements: decode z = s Phi z,
        encode = Phi^T W / s, with s one scale for all coordinates, their rms (so z is
        O(1)), and W the POD's inner product (``pod_inner``).
        Encoder and decoder are then one coordinate map by construction
        (E(D(z)) = z, J_enc J_dec = I) and are not trained.
    pod_inner : {"euclidean", "mass"}
        The inner product of the POD: ``mass`` weights it with the constant mass matrix of
        ``data.system`` (the standard for FE structures, whose consistent mass is not a
        multiple of I: the basis is mass-orthonormal and the latent mass of the projected
        data is exactly Phi^T M Phi = I; see :func:`training.trainer.fix_pod_autoencoder`).
    mirror : bool
        Train on the training series and their mirror images R q(t) under R f(t), where
        ``data.system`` has a mirror symmetry R (``MechanicalSystem.mirror``: clamped-clamped
        beams): exact motions of the same structure that double the data without simulating.
        The POD basis, the manifold and the fit then respect the symmetry (each mode symmetric
        or antisymmetric), and a symmetric start cannot leak into the antisymmetric modes. On
        beam-335 at m = 8 it took static-decay's worst DOF (a rotation next to midspan) from
        11.5 % to 1.3 % and modal-decay's from 47 % to 3.8 % (benchmarks/RESULTS.md, "A mirror
        symmetry"). The validation series are not mirrored. The fit is exactly symmetric on all
        samples (``fit_samples = 0``); a random subset of the doubled data is so only on average.
    projection : {"paper", "consistent"}
        What the force term fits. ``paper``: f_q = J_enc^T f_z against the measured f
        (eq. 14), while Algorithm 2 drives the latent ODE with J_dec^T f: two models
        unless J_enc J_dec = I. ``consistent``: J_enc^T f_z against J_enc^T J_dec^T f,
        i.e. the latent force against the generalized force J_dec^T f that simulation
        uses (the target is not differentiated). With ``pod``, ``scale = "global"`` and the
        Euclidean inner product both give the same gradients (J_enc^T J_dec^T = Phi Phi^T, and
        f - Phi Phi^T f is constant); not with per-DOF scales or a mass-weighted basis.
    init : {"default", "fit"}
        ``fit`` starts training at the least-squares Lagrangian of the latent training
        data (constant mass, damping, the polynomial part of V;
        :func:`training.trainer.init_from_fit`); needs ``model.kinetic = "structured"``
        and ``model.potential_degree`` >= 2.
    fit_ridge : float
        Tikhonov weight of that fit on the potential's coefficients (0: plain least squares).
    fit_balance : bool
        Weight each latent coordinate's equation of that fit by the inverse rms of its force,
        so that the high modes' large stiffness forces do not dominate the residual (on the
        beam it halves the held-out errors of the fitted start but for one case; see
        benchmarks/RESULTS.md, "Quadratic manifolds").
    fit_known : {"none", "mass", "mass-damping"}
        What that fit takes from the FE model ``data.system`` (constant mass M and damping C,
        as an FE code gives them) instead of fitting it: ``mass`` holds the latent mass at
        J0^T M J0 (J0 the POD decoder's Jacobian), ``mass-damping`` also the damping at the
        manifold's exact projection P = B^T C B, B = [J0, Theta] (``model.damping =
        "quadratic"``: then G^T P G = J^T C J; ``"constant"``: P = J0^T C J0). Only the
        potential is fitted from the data.
        Needs ``train.pod``. On beam-17 at m = 8 the start fitted from data alone was 25-105 %
        off on held-out cases, with the FE mass and damping 1.7-5.7 %: the data do not
        determine the damping of the slaved axial motion (benchmarks/RESULTS.md, "Beam-17 at m = 8").
    fit_samples : int
        At most this many training samples (a seeded random subset) enter that fit; 0: all.
    fit_trim : float
        Trimmed least squares for that fit, in [0, 0.5): drop this fraction of the samples with
        the largest misfit and fit again (:func:`llnn_sym.polynomial.fit_lagrangian`, ``trim``).
        On the beam at n = 1002, m = 8 the misfit is heavy-tailed (5 % of the samples hold 69 %
        of the squared residual) and which 5000-sample subset the fit sees moved modal-decay
        from 4 % to 13 %; all samples with ``fit_trim = 0.1``: 2.5 % (benchmarks/RESULTS.md,
        "The beam at m = 8: trajectory fits and a trimmed fit").
    selection : {"active", "global"}
        The rollout score (``rollout_seconds`` > 0): ``active``, the mean of the
        per-DOF relative q and qdot errors over the active DOFs (rms >= 1 % of the
        largest; all DOFs of the paper's systems); ``global``, the mean of the global
        relative errors ||Q - Q_hat||_F / ||Q||_F of q and qdot
        (:mod:`llnn_sym.metrics`).
    threads : int
        torch intra-op threads (0: torch's default). 1 is the default: these nets are
        small, and on a shared 2-core CPU one thread ran a training step 5-15x faster
        than two.
    compile : bool
        Run the training loss and its backward through ``torch.compile`` (inductor; needs a C++
        compiler), and the validation loss through a second, shape-dynamic graph. Training
        compiles for full batches only: the last, smaller batch of an epoch runs eagerly rather
        than compiling another graph. The compiled kernels fuse the elementwise work of the
        Taylor-mode loss (2.4-2.9x the samples/s of eager at batch 256-2048 on two-dof sizes;
        a two-dof epoch ~4x faster); compiling costs ~2 min cold (first run on a machine),
        ~5-10 s from inductor's on-disk cache. Reproducible for a given seed and thread count,
        but not bitwise the eager run.
    fused_adam : bool
        Adam's fused kernel (``torch.optim.Adam(fused=True)``): one call for all parameters,
        3-4x cheaper than the per-tensor loop; rounding differs from it in the last bits.
    """

    lambda_: float = 1.0
    lr: float = 1e-4
    damping_lr: float = 0.0
    batch_size: int = 256
    epochs: int = 1000
    dtype: str = "float32"
    seed: int = 0
    scheduler: str = "plateau"
    scheduler_factor: float = 0.5
    scheduler_patience: int = 10
    min_lr: float = 1e-6
    early_stopping_patience: int = 50
    rollout_seconds: float = 0.0
    rollout_every: int = 5
    ema_decay: float = 0.0
    time_budget_s: float = 0.0
    checkpoint_every: int = 10
    normalize: bool = True
    scale: str = "per-dof"
    center: bool = True
    pod: bool = False
    pod_inner: str = "euclidean"
    mirror: bool = False
    projection: str = "paper"
    selection: str = "active"
    init: str = "default"
    fit_ridge: float = 0.0
    fit_balance: bool = False
    fit_known: str = "none"
    fit_samples: int = 5000
    fit_trim: float = 0.0
    threads: int = 1
    compile: bool = False
    fused_adam: bool = False
    rollout_start: int = 0

    def __post_init__(self):
        _check_range(self, "train", "lambda_", 0.0, math.inf)
        _check_range(self, "train", "lr", 0.0, math.inf, open_=True)
        _check_range(self, "train", "min_lr", 0.0, math.inf)
        _check_range(self, "train", "damping_lr", 0.0, math.inf)
        _check_range(self, "train", "scheduler_factor", 0.0, 1.0, open_=True)
        _check_range(self, "train", "time_budget_s", 0.0, math.inf)
        _check_range(self, "train", "rollout_seconds", 0.0, math.inf)
        _check_range(self, "train", "fit_ridge", 0.0, math.inf)
        if not (isinstance(self.fit_trim, (int, float)) and 0.0 <= self.fit_trim < 0.5):
            raise ConfigError(f"train.fit_trim must be in [0, 0.5) (the fraction of samples the fit drops), "
                              f"got {self.fit_trim!r}")
        if not (isinstance(self.ema_decay, (int, float)) and 0.0 <= self.ema_decay < 1.0):
            raise ConfigError(f"train.ema_decay must be in [0, 1) (0: off), got {self.ema_decay!r}")
        for key in ("batch_size", "epochs", "checkpoint_every", "rollout_every"):
            _check_positive_int(self, "train", key)
        for key in ("seed", "scheduler_patience", "early_stopping_patience", "threads", "rollout_start",
                    "fit_samples"):
            _check_int(self, "train", key, 0)
        if self.dtype not in DTYPES:
            raise ConfigError(f"train.dtype = {self.dtype!r}; expected one of {', '.join(DTYPES)}")
        for key, allowed in (("scheduler", SCHEDULERS), ("scale", SCALES),
                             ("projection", PROJECTIONS), ("pod_inner", POD_INNERS), ("selection", SELECTIONS),
                             ("init", INITS), ("fit_known", FIT_KNOWN)):
            if getattr(self, key) not in allowed:
                raise ConfigError(
                    f"train.{key} = {getattr(self, key)!r}; expected one of {', '.join(allowed)}"
                )


_TOML_NAMES = {"lambda_": "lambda"}  # field -> TOML key, where Python reserves the key


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """A whole training configuration (the resolved config.toml of a run folder)."""

    model: ModelConfig
    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)

    def __post_init__(self):
        if self.train.pod and (self.model.encoder_depth or self.model.decoder_depth):
            raise ConfigError(
                "train.pod = true fixes a linear autoencoder to the POD basis: it needs "
                f"model.encoder_depth = 0 and model.decoder_depth = 0 (got {self.model.encoder_depth} "
                f"and {self.model.decoder_depth})"
            )
        if self.train.init == "fit" and (self.model.kinetic != "structured" or self.model.potential_degree < 2):
            raise ConfigError("train.init = 'fit' starts a constant structured mass and the polynomial "
                              "part of V: it needs model.kinetic = 'structured' and model.potential_degree "
                              f">= 2 (got {self.model.kinetic!r} and {self.model.potential_degree})")
        if self.model.manifold == "quadratic" and not self.train.pod:
            raise ConfigError("model.manifold = 'quadratic' is fitted to the residual off the POD "
                              "subspace: it needs train.pod = true")
        if self.train.fit_known != "none" and (self.train.init != "fit" or not self.train.pod):
            raise ConfigError(f"train.fit_known = {self.train.fit_known!r} holds parts of the fitted start on "
                              "the POD projection of the FE model: it needs train.init = 'fit' and train.pod = true")
        if self.train.fit_trim and self.train.init != "fit":
            raise ConfigError(f"train.fit_trim = {self.train.fit_trim} trims the least-squares start: it needs "
                              f"train.init = 'fit' (got {self.train.init!r})")
        if self.train.fit_known == "mass-damping" and not self.model.damping_size:
            raise ConfigError("train.fit_known = 'mass-damping' holds the learned damping matrix at the FE "
                              "damping's projection: it needs model.damping = 'constant' or 'quadratic' "
                              f"(got {self.model.damping!r})")
        if self.train.pod_inner != "euclidean" and not self.train.pod:
            raise ConfigError("train.pod_inner weights the POD basis: it needs train.pod = true")
        if self.train.selection != "active" and not self.train.rollout_seconds:
            raise ConfigError("train.selection chooses the rollout score: it needs train.rollout_seconds > 0")

    def to_dict(self) -> dict[str, dict]:
        """``{"model": {...}, "data": {...}, "train": {...}}`` with TOML key names."""
        return {name: {_TOML_NAMES.get(k, k): v for k, v in dataclasses.asdict(getattr(self, name)).items()}
                for name in ("model", "data", "train")}

    def to_toml(self) -> str:
        """The config as TOML text (every key, resolved)."""
        out = []
        for table, values in self.to_dict().items():
            out.append(f"[{table}]")
            out.extend(f"{key} = {_toml_value(v)}" for key, v in values.items())
            out.append("")
        return "\n".join(out)


_TABLES = {"data": DataConfig, "train": TrainConfig}


def config_from_dict(doc: dict, source: str = "config") -> RunConfig:
    """Build a :class:`RunConfig` from parsed TOML, naming unknown tables and keys."""
    unknown = sorted(set(doc) - {"model", *_TABLES})
    if unknown:
        raise ConfigError(f"{source}: unknown table(s) {', '.join(unknown)}; expected model, data, train")
    if "model" not in doc:
        raise ConfigError(f"{source}: missing the [model] table (n, m and the network sizes)")
    for table in doc:
        if not isinstance(doc[table], dict):
            raise ConfigError(f"{source}: {table} = {doc[table]!r} must be a table ([{table}] with "
                              "key = value lines), not a value")
    model = ModelConfig.from_dict(dict(doc["model"]), source=f"{source} [model]")
    parts = {}
    for table, cls in _TABLES.items():
        parts[table] = _from_table(cls, table, dict(doc.get(table, {})), source)
    return RunConfig(model=model, **parts)


def load_config(path, overrides: list[str] | tuple[str, ...] = (), values: dict | None = None) -> RunConfig:
    """Read a config TOML file and apply ``table.key=value`` overrides, then ``values``.

    ``values`` are parsed values by ``"table.key"`` (a sweep's grid point, ``--grid``).

    Raises
    ------
    ConfigError
        Unreadable file, invalid TOML, unknown table or key, a value of the wrong
        type or out of range; the message names the file and the key.
    """
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"config file {path} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read config file {path}: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path} is not valid TOML: {exc}") from None
    _resolve_system_file(doc, path.parent)
    settings = [(*parse_override(item), f"--set {item!r}") for item in overrides]
    settings += [(*name.split(".", 1), value, f"--grid {name}") for name, value in (values or {}).items()]
    for table, key, value, origin in settings:
        target = doc.setdefault(table, {})
        if not isinstance(target, dict):
            raise ConfigError(f"{origin}: {path} has {table} = {target!r}, not a [{table}] table")
        target[key] = value
        if (table, key) == ("data", "system"):
            _resolve_system_file(doc, Path.cwd())
    return config_from_dict(doc, source=str(path))


def _resolve_system_file(doc: dict, base: Path) -> None:
    """Make a user system file in ``[data] system`` absolute, a relative path taken from ``base``
    (the config's folder; the working directory for ``--set``), so the run folder's copy of the
    config names the same file."""
    data = doc.get("data")
    if isinstance(data, dict) and isinstance(data.get("system"), str) and is_user_spec(data["system"]):
        try:
            data["system"] = resolve_spec(data["system"], base)
        except UserError as exc:
            raise ConfigError(f"data.system: {exc}") from None


def parse_override(item: str) -> tuple[str, str, object]:
    """``"train.lr=1e-3"`` -> ``("train", "lr", 0.001)``; a non-TOML value is a string."""
    table, key, raw = split_assignment(item, "--set", "VALUE, e.g. train.lr=1e-3")
    return table, key, parse_value(raw)


def split_assignment(item: str, flag: str, expected: str) -> tuple[str, str, str]:
    """``"train.lr=1e-3"`` -> ``("train", "lr", "1e-3")``.

    Raises
    ------
    ConfigError
        No ``=`` or no table before the key: ``"{flag} {item!r}: expected TABLE.KEY={expected}"``.
    """
    if "=" not in item or "." not in item.split("=", 1)[0]:
        raise ConfigError(f"{flag} {item!r}: expected TABLE.KEY={expected}")
    lhs, raw = item.split("=", 1)
    table, key = (part.strip() for part in lhs.strip().split(".", 1))
    return table, key, raw.strip()


def parse_value(raw: str):
    """The TOML value of ``raw`` (``1e-3``, ``true``, ``"x"``), or ``raw`` itself as a string."""
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw


# --------------------------------------------------------------------------- helpers
def _from_table(cls, table: str, values: dict, source: str):
    fields = {_TOML_NAMES.get(f.name, f.name): f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise ConfigError(
            f"{source} [{table}]: unknown key(s) {', '.join(unknown)}; expected some of "
            f"{', '.join(fields)}"
        )
    kwargs = {}
    for key, value in values.items():
        f = fields[key]
        default = f.default
        if isinstance(default, bool):
            ok = isinstance(value, bool)
        elif isinstance(default, int):
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif isinstance(default, float):
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
            value = float(value) if ok else value
        else:
            ok = isinstance(value, str)
        if not ok:
            raise ConfigError(
                f"{source}: {table}.{key} = {value!r} must be of type {type(default).__name__}"
            )
        kwargs[f.name] = value
    return cls(**kwargs)


def _check_int(obj, table, key, low):
    v = getattr(obj, key)
    if not isinstance(v, int) or isinstance(v, bool) or v < low:
        raise ConfigError(f"{table}.{_TOML_NAMES.get(key, key)} must be an integer >= {low}, got {v!r}")


def _check_positive_int(obj, table, key):
    _check_int(obj, table, key, 1)


def _check_range(obj, table, key, low, high, open_=False):
    v = getattr(obj, key)
    name = f"{table}.{_TOML_NAMES.get(key, key)}"
    ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) or v == math.inf
    if ok:
        ok = (low < v < high) if open_ else (low <= v <= high)
    if not ok:
        brackets = ("(", ")") if open_ else ("[", "]")
        raise ConfigError(f"{name} must be in {brackets[0]}{low}, {high}{brackets[1]}, got {v!r}")


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    return '"' + str(v).replace("\\", "\\\\").replace('"', '\\"') + '"'
