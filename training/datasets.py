"""Training datasets of forced benchmark systems (paper section 3.2), and their .npz files.

A dataset is S time series of N samples of an n-DOF system: time ``t`` (S, N),
displacement ``q``, velocity ``qdot``, acceleration ``qddot`` and applied external
force ``f`` (S, N, n), the harmonic forcing of each series (``forcing_amplitude``
and ``forcing_omega``, (S, n), zero for unforced DOFs) and a ``meta`` dict.

Generation (:func:`generate`) follows section 3.2: every series starts from rest
and is driven by f_i(t) = F_i sin(omega_i t) on the recipe's forced DOFs, with
F_i and omega_i drawn uniformly per series; classical RK4 with the forcing
evaluated at the stage times, dt = 0.01 s for 10 s (1001 samples including
t = 0); all series are integrated at once. The acceleration of each sample is
the system's equation of motion ``system.ode`` at that sample's state and force.

Noise (:func:`add_noise`, section 4): zero-mean Gaussian noise with standard
deviation ``level`` times the standard deviation of each signal channel (per
array and DOF, over all series and samples of the clean data) is added to q,
qdot, qddot and f; t and the forcing parameters stay exact.
"""
from __future__ import annotations

import dataclasses
import json
import os
import uuid
import zipfile
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from llnn_sym import __version__
from llnn_sym.buffered import BufferedFunction
from llnn_sym.errors import ConfigError, DatasetError, UserError
from llnn_sym.systems import get_system, is_user_spec
from llnn_sym.systems.user import resolve_spec, spec_sha256

from .modal_data import MixedRecipe, ModalRecipe, generate_modal

#: Arrays every dataset file must hold, with their axes.
REQUIRED_ARRAYS = {"t": "(S, N)", "q": "(S, N, n)", "qdot": "(S, N, n)", "qddot": "(S, N, n)",
                   "f": "(S, N, n)"}
#: Arrays that may be missing in user data (zeros if so).
OPTIONAL_ARRAYS = {"forcing_amplitude": "(S, n)", "forcing_omega": "(S, n)"}
#: The measured signals (S, N, n); :func:`add_noise` adds noise to exactly these.
SIGNALS = ("q", "qdot", "qddot", "f")


# --------------------------------------------------------------------------- recipes
@dataclasses.dataclass(frozen=True)
class Recipe:
    """How the series of a dataset are forced.

    Parameters
    ----------
    series : int
        Default number of series S.
    forced : tuple of int or None
        Forced DOFs, 0-based; negative counts from the last DOF (-1 = last); None: every DOF.
    amplitude, omega : (float, float)
        Uniform ranges of F_i and omega_i (rad/s), drawn independently per series and forced DOF.
    source : str
        Where the recipe comes from.
    """

    series: int
    forced: tuple[int, ...] | None
    amplitude: tuple[float, float]
    omega: tuple[float, float]
    source: str

    def forced_dofs(self, n: int) -> list[int]:
        """The forced DOFs (0-based) of an n-DOF system."""
        if self.forced is None:
            return list(range(n))
        dofs = sorted({d % n for d in self.forced if -n <= d < n})
        if len(dofs) != len(self.forced):
            raise UserError(
                f"the recipe's forced DOFs {self.forced} (0-based, negative from the end) "
                f"are not distinct DOFs of a system with n = {n}"
            )
        return dofs


_BEAM_MODAL = ModalRecipe(16, 4, "modal", (0.02, 0.2), (0.0, 2.0), (0.5, 1.5), 8, 8.0, 50, 4,
                          "ours: loads on the first 4 bending modes and initial "
                          "displacements in their span, up to 2 thicknesses")
#: family -> recipe name -> Recipe (harmonic forcing from rest, RK4) or ModalRecipe (global
#: modes, implicit; training/modal_data.py). ``five-dof`` is ``duffing-5``: the chain recipes
#: apply to every ``duffing-N``; the beam recipes to ``beam-N`` and ``cantilever-N``; the
#: ``user`` recipes to user systems (``FILE.py[:FACTORY]``, any n).
RECIPES: dict[str, dict[str, Recipe | ModalRecipe | MixedRecipe]] = {
    "two-dof": {
        "paper": Recipe(50, (0, 1), (-5.0, 5.0), (0.0, 5.0), "section 3.2"),
        "noisy": Recipe(50, (0, 1), (-5.0, 5.0), (0.0, 5.0),
                        "section 4.1: the section 3.2 dataset, to which noise is added"),
    },
    "duffing-N": {
        "paper": Recipe(70, (-1,), (-1.0, 1.0), (0.0, 5.0), "section 3.2: force on the last DOF"),
        "noisy": Recipe(100, (1, -1), (-1.0, 1.0), (0.0, 12.0),
                        "section 4.2: forces on DOF 2 and the last DOF"),
        "global": ModalRecipe(40, 4, "modal", (0.01, 0.1), (0.0, 0.2), (0.5, 1.5), 8, 4.0, 50,
                              2, "ours: loads on the first 4 chain modes and initial "
                                 "displacements in their span, moderately nonlinear (the "
                                 "8-mode POD-Galerkin ROM is 3 % off on its validation series)"),
    },
    "beam-N": {
        "modal": _BEAM_MODAL,
        "points": ModalRecipe(16, 4, "points", (0.2, 1.5), (0.0, 0.0), (0.2, 1.2), 8, 8.0, 50,
                              4, "ours: point loads at x/L = 0.2, 0.5, 0.7 from rest",
                              points=(0.2, 0.5, 0.7)),
        "free": ModalRecipe(16, 4, "none", (0.0, 0.0), (0.5, 3.0), (0.0, 0.0), 1, 8.0, 50, 4,
                            "ours: free motion from displacements in the span of the first "
                            "4 bending modes, 0.5 to 3 thicknesses"),
        "modal-8": MixedRecipe(
            (_BEAM_MODAL, dataclasses.replace(_BEAM_MODAL, series=24, modes=8,
                                              source="the modal recipe on the first 8 bending modes")),
            "ours: the modal recipe's 16 series, then 24 of the same on the first 8 bending modes "
            "(for m = 8: the 4-mode data leave modes 5-8 undetermined, the 8-mode data alone "
            "under-weight the low modes; benchmarks/RESULTS.md, \"Beam-17 at m = 8\")"),
    },
    "user": {
        "paper": Recipe(50, None, (-5.0, 5.0), (0.0, 5.0),
                        "section 3.2's two-dof recipe, on every DOF"),
        "noisy": Recipe(50, None, (-5.0, 5.0), (0.0, 5.0),
                        "section 4.1: the user paper set, to which noise is added"),
    },
}
#: The recipe ``generate`` uses when none is given, by family.
DEFAULT_RECIPE = {"two-dof": "paper", "duffing-N": "paper", "beam-N": "modal", "user": "paper"}


def _family(system_name: str) -> str:
    if is_user_spec(system_name):
        return "user"
    if system_name == "two-dof":
        return "two-dof"
    if system_name.startswith(("beam-", "cantilever-")):
        return "beam-N"
    return "duffing-N"


def _recipe(system_name: str, recipe: str | None):
    family = _family(system_name)
    recipe = DEFAULT_RECIPE[family] if recipe is None else recipe
    if recipe not in RECIPES[family]:
        raise UserError(
            f"unknown recipe {recipe!r} for {system_name}; expected one of "
            f"{', '.join(RECIPES[family])}"
        )
    return recipe, RECIPES[family][recipe]


# --------------------------------------------------------------------------- the dataset
@dataclasses.dataclass(frozen=True, eq=False)  # arrays: compare them with numpy, not ==
class Dataset:
    """S time series of an n-DOF forced system.

    Attributes
    ----------
    t : (S, N) ndarray
    q, qdot, qddot : (S, N, n) ndarray
    f : (S, N, n) ndarray
        Applied external force.
    forcing_amplitude, forcing_omega : (S, n) ndarray
        F_i and omega_i of f_i = F_i sin(omega_i t); zeros for unforced DOFs.
    meta : dict
        System name and parameters, recipe, seed, noise, dt, duration, package version.
    """

    t: np.ndarray
    q: np.ndarray
    qdot: np.ndarray
    qddot: np.ndarray
    f: np.ndarray
    forcing_amplitude: np.ndarray
    forcing_omega: np.ndarray
    meta: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        for name, value in _checked(self.arrays(), "dataset").items():
            object.__setattr__(self, name, value)

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays by name: t, q, qdot, qddot, f, forcing_amplitude, forcing_omega."""
        return {k: getattr(self, k) for k in (*REQUIRED_ARRAYS, *OPTIONAL_ARRAYS)}

    @property
    def n(self) -> int:
        """Number of DOFs."""
        return self.q.shape[2]

    @property
    def series(self) -> int:
        """Number of time series S."""
        return self.q.shape[0]

    @property
    def samples(self) -> int:
        """Samples per series N."""
        return self.q.shape[1]

    def subset(self, index) -> "Dataset":
        """The series ``index`` (int array or slice) as a new dataset."""
        return Dataset(**{k: a[index] for k, a in self.arrays().items()}, meta=dict(self.meta))

    def mirrored(self, mirror) -> "Dataset":
        """The series followed by their mirror images under ``mirror`` (a
        ``llnn_sym.mechanics.Mirror`` of the data's system): q, qdot, qddot, f and the
        amplitudes mapped by R, the frequencies permuted. ``meta["mirrored"]`` is True."""
        if self.meta.get("mirrored"):
            raise DatasetError("this dataset already holds mirror images (meta 'mirrored'): mirror the original")
        if mirror.perm.size != self.n:
            raise DatasetError(f"cannot mirror a dataset of n = {self.n} DOFs with a mirror of "
                               f"{mirror.perm.size} (another system's?)")
        image = dict(t=self.t, forcing_omega=self.forcing_omega[..., mirror.perm],
                     **{k: mirror(getattr(self, k)) for k in ("q", "qdot", "qddot", "f", "forcing_amplitude")})
        return Dataset(**{k: np.concatenate([a, image[k]]) for k, a in self.arrays().items()},
                       meta={**self.meta, "mirrored": True})

    def split(self, validation_fraction: float = 0.2, seed: int = 0) -> tuple["Dataset", "Dataset"]:
        """Split by series into (train, validation), seeded.

        ``round(validation_fraction * S)`` series, chosen by a permutation from
        ``numpy.random.default_rng(seed)``, go to validation; both parts keep
        their series in the original order. ``meta["split"]`` records the indices.
        """
        if not 0.0 < validation_fraction < 1.0:
            raise UserError(f"validation_fraction must be in (0, 1), got {validation_fraction}")
        n_val = int(round(validation_fraction * self.series))
        if not 0 < n_val < self.series:
            raise UserError(
                f"cannot split {self.series} series with validation_fraction "
                f"{validation_fraction}: each part needs at least one series"
            )
        perm = np.random.default_rng(seed).permutation(self.series)
        parts = []
        for name, idx in (("train", np.sort(perm[n_val:])), ("validation", np.sort(perm[:n_val]))):
            split = dict(part=name, series=idx.tolist(), of=self.series,
                         validation_fraction=validation_fraction, seed=seed)
            part = self.subset(idx)
            parts.append(dataclasses.replace(part, meta={**part.meta, "split": split}))
        return parts[0], parts[1]

    def save(self, path) -> None:
        """Write the dataset as one .npz file (atomically: a temporary file, then a rename).

        ``meta`` is stored as a 0-d string array holding its JSON text.

        Raises
        ------
        DatasetError
            If the file cannot be written (the message names it and the reason).
        """
        path = Path(path)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with open(tmp, "xb") as fh:
                np.savez(fh, **self.arrays(), meta=np.array(json.dumps(self.meta)))
            os.replace(tmp, path)
        except OSError as exc:
            tmp.unlink(missing_ok=True)
            raise DatasetError(f"cannot write dataset file {path}: {exc.strerror or exc}") from None
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise


def system_mirror(name: str):
    """The mirror symmetry (``llnn_sym.mechanics.Mirror``) of the system ``name``
    (``train.mirror``)."""
    if not name:
        raise ConfigError("train.mirror = true needs the data's system: set data.system")
    mirror = get_system(name).mirror
    if mirror is None:
        raise ConfigError(f"train.mirror = true needs a system with a mirror symmetry (a clamped-clamped "
                          f"beam); data.system = {name!r} has none")
    return mirror


# --------------------------------------------------------------------------- generation
def generate(
    system: str,
    *,
    series: int | None = None,
    recipe: str | None = None,
    noise: float = 0.0,
    seed: int = 0,
    duration: float | None = None,
    dt: float | None = None,
    progress: bool = True,
) -> Dataset:
    """Simulate a benchmark system under the random forcing of a recipe.

    The paper's recipes (section 3.2) force DOFs harmonically from rest (RK4); the
    global-mode recipes (:class:`~training.modal_data.ModalRecipe`: ``beam-N`` and
    ``cantilever-N``'s ``modal``, ``points``, ``free``, ``duffing-N``'s ``global``) load the
    lowest modes by random multi-sines from random modal initial displacements and
    integrate implicitly (see training/modal_data.py).

    Parameters
    ----------
    system : str
        ``two-dof``, ``five-dof``, ``duffing-N``, ``beam-N``, ``cantilever-N`` or a user
        file ``FILE.py[:FACTORY]`` (see :func:`llnn_sym.get_system`; relative to the working
        directory; the ``user`` recipes).
    series : int, optional
        Number of series S (default: the recipe's).
    recipe : str, optional
        A key of ``RECIPES[family]`` (default ``DEFAULT_RECIPE[family]``: ``paper``, for
        beams ``modal``).
    noise : float
        Relative noise level (0.05 for the paper's 5 %), see :func:`add_noise`.
    seed : int
        Seeds the forcing draw (``numpy.random.default_rng([seed, 0])``: amplitudes
        (S, k) first, then frequencies (S, k), k = number of forced DOFs) and,
        separately, the noise (see :func:`add_noise`).
    duration, dt : float, optional
        Simulated time and sample interval; N = duration / dt + 1 samples including
        t = 0. Default: 10 s and 0.01 s (the RK4 step) for the paper's recipes, the
        recipe's multiples of the first linear period T1 for the global-mode ones.
    progress : bool
        Show a progress bar over the time steps.

    Returns
    -------
    Dataset
    """
    system = resolve_spec(system)
    sysm = _system(system)
    recipe, rec = _recipe(system if is_user_spec(system) else sysm.name, recipe)
    S = rec.series if series is None else int(series)
    if S < 1:
        raise UserError(f"--series must be at least 1, got {series}")
    if not 0 <= noise < np.inf:
        raise UserError(f"--noise must be a finite number >= 0, got {noise}")
    if int(seed) != seed or seed < 0:
        raise UserError(f"--seed must be a non-negative integer, got {seed}")
    for name, value in (("duration", duration), ("dt", dt)):
        if value is not None and not value > 0:
            raise UserError(f"{name} must be positive, got {value}")
    if isinstance(rec, MixedRecipe):
        if S != rec.series:
            raise UserError(f"recipe {recipe!r} mixes {' + '.join(str(p.series) for p in rec.parts)} series of "
                            f"its parts: --series must be {rec.series} (or not given), got {S}")
        parts = [_generate_global(sysm, recipe, part, part.series, seed, duration, dt, progress)
                 for part in rec.parts]
        if any(p.t.shape[1] != parts[0].t.shape[1] or not np.allclose(p.t[0], parts[0].t[0]) for p in parts):
            raise ValueError(f"recipe {recipe!r}: its parts must share one time grid (periods, samples_per_period)")
        ds = Dataset(**{k: np.concatenate([p.arrays()[k] for p in parts]) for k in parts[0].arrays()},
                     meta=dict(parts[0].meta, series=S, recipe_details=dict(
                         source=rec.source, parts=[p.meta["recipe_details"] for p in parts])))
        return add_noise(ds, noise, seed) if noise > 0 else ds
    if isinstance(rec, ModalRecipe):
        ds = _generate_global(sysm, recipe, rec, S, seed, duration, dt, progress)
        return add_noise(ds, noise, seed) if noise > 0 else ds
    duration = 10.0 if duration is None else duration
    dt = 0.01 if dt is None else dt
    steps = int(round(duration / dt))
    if abs(steps * dt - duration) > 1e-9 * duration:
        raise UserError(f"duration {duration} is not a whole number of steps dt = {dt}")

    n = sysm.n
    dofs = rec.forced_dofs(n)
    rng = np.random.default_rng([seed, 0])
    amplitude = np.zeros((S, n))
    omega = np.zeros((S, n))
    amplitude[:, dofs] = rng.uniform(*rec.amplitude, size=(S, len(dofs)))
    omega[:, dofs] = rng.uniform(*rec.omega, size=(S, len(dofs)))

    t = np.arange(steps + 1) * dt
    f = _forcing(amplitude, omega, t)  # (S, N, n)
    x, xdot = _rk4(_BatchODE(sysm.ode, S), amplitude, omega, t, progress, f"{sysm.name} RK4")
    q, qdot, qddot = x[..., :n], x[..., n:], xdot[..., n:]

    meta = dict(
        format="llnn-sym dataset",
        **system_meta(system, sysm),
        recipe=recipe,
        recipe_details=dict(
            forced_dofs=[d + 1 for d in dofs],
            amplitude_range=list(rec.amplitude),
            omega_range=list(rec.omega),
            source=rec.source,
            forcing="f_i(t) = F_i sin(omega_i t), F_i and omega_i uniform per series",
        ),
        seed=int(seed),
        series=S,
        samples=t.size,
        dt=float(dt),
        duration=float(duration),
        initial_state="rest",
        integrator="classical RK4, forcing evaluated at the stage times",
        noise=0.0,
        package_version=__version__,
    )
    ds = Dataset(t=np.tile(t, (S, 1)), q=q, qdot=qdot, qddot=qddot, f=f,
                 forcing_amplitude=amplitude, forcing_omega=omega, meta=meta)
    return add_noise(ds, noise, seed) if noise > 0 else ds


def _generate_global(sysm, recipe: str, rec: ModalRecipe, S: int, seed: int, duration, dt,
                     progress: bool) -> Dataset:
    """A global-mode dataset (training/modal_data.py) as a :class:`Dataset`."""
    out = generate_modal(sysm, rec, S, seed, duration, dt, progress)
    t = out["t"]
    meta = dict(
        format="llnn-sym dataset",
        **system_meta(sysm.name, sysm),
        recipe=recipe,
        recipe_details=out["details"],
        seed=int(seed),
        series=S,
        samples=t.size,
        dt=out["dt"],
        duration=out["duration"],
        initial_state=out["initial_state"],
        integrator=out["integrator"],
        noise=0.0,
        package_version=__version__,
    )
    zeros = np.zeros((S, sysm.n))
    return Dataset(t=np.tile(t, (S, 1)), q=out["q"], qdot=out["qdot"], qddot=out["qddot"],
                   f=out["f"], forcing_amplitude=zeros, forcing_omega=zeros, meta=meta)


def system_meta(spec: str, sysm) -> dict:
    """The meta fields naming a dataset's system: ``system`` (the name, or a user file's
    absolute ``FILE.py:FACTORY``) and ``params``; for a user file also ``system_name``
    (what its factory named it) and ``system_sha256`` (of the file)."""
    if not is_user_spec(spec):
        return dict(system=sysm.name, params=dict(sysm.params))
    return dict(system=spec, system_name=sysm.name, system_sha256=spec_sha256(spec),
                params=dict(sysm.params))


def _system(name: str):
    try:
        return get_system(name)
    except ValueError as exc:
        raise UserError(str(exc)) from None


def _forcing(amplitude: np.ndarray, omega: np.ndarray, t) -> np.ndarray:
    """f = F sin(omega t): (S, n) parameters, scalar t -> (S, n); (N,) t -> (S, N, n)."""
    t = np.asarray(t, float)
    if t.ndim == 0:
        return amplitude * np.sin(omega * t)
    return amplitude[:, None, :] * np.sin(omega[:, None, :] * t[None, :, None])


class _BatchODE:
    """``ode`` of S states at once, (S, 2n) and (S, n) -> (S, 2n), a
    :class:`~llnn_sym.buffered.BufferedFunction` of ``ode.map(S)``.

    Row-major (S, k) numpy arrays are column-major (k, S) CasADi matrices, so
    ``ode.map(S)`` reads and writes them in place without conversions.
    """

    def __init__(self, ode, S: int):
        self._mapped = BufferedFunction(ode.map(S))
        (self._x, self._u), (self._out,) = self._mapped.inputs, self._mapped.outputs

    def __call__(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        self._x[...] = x
        self._u[...] = u
        self._mapped.evaluate()
        return self._out.copy()


def _rk4(ode: _BatchODE, amplitude, omega, t, progress: bool, desc: str):
    """Classical RK4 of all series at once from rest, forced at the stage times.

    Returns the states x = [q, qdot] and their derivatives xdot = ode(x, f(t))
    at the samples, both (S, N, 2n).
    """
    S, n = amplitude.shape
    rhs = lambda x, tk: ode(x, _forcing(amplitude, omega, tk))  # noqa: E731
    x = np.zeros((S, 2 * n))
    xs, xdots = np.empty((t.size, S, 2 * n)), np.empty((t.size, S, 2 * n))
    xs[0] = x
    for k in tqdm(range(t.size - 1), desc=desc, unit="step", disable=not progress):
        tk, h = t[k], t[k + 1] - t[k]
        k1 = rhs(x, tk)
        k2 = rhs(x + 0.5 * h * k1, tk + 0.5 * h)
        k3 = rhs(x + 0.5 * h * k2, tk + 0.5 * h)
        k4 = rhs(x + h * k3, tk + h)
        xdots[k] = k1
        x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        xs[k + 1] = x
    xdots[-1] = rhs(x, t[-1])
    return xs.transpose(1, 0, 2), xdots.transpose(1, 0, 2)


# --------------------------------------------------------------------------- noise
def add_noise(ds: Dataset, level: float, seed: int) -> Dataset:
    """The dataset with zero-mean Gaussian measurement noise (paper section 4).

    For each array a in q, qdot, qddot, f and each DOF i, noise of standard
    deviation ``level * std(a[:, :, i])`` (the std over all series and samples
    of the given data) is added; channels with zero std (unforced DOFs of f)
    stay exact, as do t and the forcing parameters. The noise comes from
    ``numpy.random.default_rng([seed, 1])``, drawn array by array in the order
    q, qdot, qddot, f, each as one (S, N, n) standard normal block; the stream
    is separate from the forcing draw of :func:`generate` (``[seed, 0]``).
    ``meta["noise"]`` is the level, ``meta["noise_details"]`` the recipe and stds.
    """
    if not 0 <= level < np.inf:
        raise UserError(f"noise level must be a finite number >= 0, got {level}")
    if ds.meta.get("noise", 0.0):
        raise UserError(f"the dataset already has noise (level {ds.meta['noise']})")
    rng = np.random.default_rng([seed, 1])
    noisy, stds = {}, {}
    for name in SIGNALS:
        clean = getattr(ds, name)
        std = clean.std(axis=(0, 1))
        noisy[name] = clean + level * std * rng.standard_normal(clean.shape)
        stds[name] = std.tolist()
    meta = dict(ds.meta, noise=float(level), noise_details=dict(
        kind="zero-mean Gaussian, std = level * std of each clean channel (per array and DOF, "
             "over all series and samples)",
        arrays=list(SIGNALS),
        seed=seed,
        rng="numpy.random.default_rng([seed, 1]), arrays in the order listed",
        channel_std=stds,
    ))
    return dataclasses.replace(ds, **noisy, meta=meta)


def smooth(ds: Dataset, window: int, polyorder: int = 3) -> Dataset:
    """The dataset with every measured signal smoothed along time (noise reduction).

    A Savitzky-Golay filter (``scipy.signal.savgol_filter``, ``mode="interp"``) of
    ``window`` samples and degree ``polyorder`` is run over the time axis of q, qdot,
    qddot and f of every series and DOF, each array on its own. It passes polynomials
    of degree ``polyorder`` exactly, so a response sampled well above its frequencies
    is nearly untouched while white noise shrinks (std x 0.33 for 21 samples, x 0.17 for 81).
    A wider window also damps the response itself (81 samples at dt = 0.01: gain 0.74
    at 8 rad/s, 0.19 at 12 rad/s), but the filter is linear and time-invariant and the
    same on every array, so it commutes with the linear part of the equations of motion:
    the smoothed series are, up to the nonlinear terms and the series' ends, a response
    of the same system to the smoothed force (five-dof noisy recipe, 81 samples: EOM
    residual < 1e-4 of the force's rms). ``meta["smoothing"]`` records the filter.

    Raises
    ------
    UserError
        If ``window`` is not an odd integer > ``polyorder`` + 1 and <= the samples per series.
    """
    from scipy.signal import savgol_filter

    samples = ds.t.shape[1]
    if not (isinstance(window, int) and window % 2 == 1 and polyorder + 1 < window <= samples):
        raise UserError(f"smoothing window must be an odd integer in ({polyorder + 1}, {samples}] "
                        f"(samples per series), got {window!r}")
    smoothed = {name: savgol_filter(getattr(ds, name), window, polyorder, axis=1, mode="interp")
                for name in SIGNALS}
    meta = dict(ds.meta, smoothing=dict(kind="Savitzky-Golay", window=window, polyorder=polyorder,
                                        arrays=list(SIGNALS)))
    return dataclasses.replace(ds, **smoothed, meta=meta)


# --------------------------------------------------------------------------- loading
def load_dataset(path, n: int | None = None) -> Dataset:
    """Read and validate a dataset .npz file.

    Required arrays: ``t`` (S, N), ``q``, ``qdot``, ``qddot``, ``f`` (S, N, n).
    Optional: ``forcing_amplitude`` and ``forcing_omega`` (S, n), filled with
    zeros when missing, and ``meta`` (a JSON object as a string), ``{}`` when
    missing. Other arrays are ignored.

    Parameters
    ----------
    path : str or Path
    n : int, optional
        The number of DOFs the model expects; checked against the data.

    Raises
    ------
    DatasetError
        Missing or unreadable file, missing array, inconsistent shape,
        non-finite value, non-increasing t or n mismatch; the message names
        the file, the array and the series.
    """
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"dataset file {path} does not exist")
    if path.is_dir():
        raise DatasetError(f"dataset file {path} is a directory, not an .npz file")
    try:
        with open(path, "rb") as fh:  # np.load calls anything unknown "pickled data"
            magic = fh.read(6)
        if not magic.startswith((b"PK\x03\x04", b"PK\x05\x06", b"\x93NUMPY")):
            raise DatasetError(f"{path} is not an .npz file: it is not a zip archive of arrays "
                               f"(it starts with {magic!r}); write datasets with `llnn data` or numpy.savez")
        npz = np.load(path, allow_pickle=False)
        if not isinstance(npz, np.lib.npyio.NpzFile):
            raise DatasetError(f"{path} is a .npy array, not an .npz archive of named arrays")
        with npz:
            names = set(npz.files)
            missing = [k for k in REQUIRED_ARRAYS if k not in names]
            if missing:
                raise DatasetError(
                    f"{path}: missing array(s) {', '.join(missing)}; a dataset needs "
                    + ", ".join(f"{k} {s}" for k, s in REQUIRED_ARRAYS.items())
                    + f" (found: {', '.join(sorted(names)) or 'none'})"
                )
            arrays = {k: npz[k] for k in (*REQUIRED_ARRAYS, *OPTIONAL_ARRAYS) if k in names}
            meta_raw = npz["meta"] if "meta" in names else None
    except DatasetError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise DatasetError(f"{path} is not a readable .npz file ({exc})") from None

    meta = _parse_meta(meta_raw, path)
    if arrays["t"].ndim == 2 and arrays["q"].ndim == 3:
        for k in OPTIONAL_ARRAYS:
            arrays.setdefault(k, np.zeros((arrays["t"].shape[0], arrays["q"].shape[2])))
    checked = _checked(arrays, str(path))
    if n is not None and checked["q"].shape[2] != n:
        raise DatasetError(
            f"{path}: the data have n = {checked['q'].shape[2]} DOFs (last axis of q), "
            f"but the model expects n = {n}"
        )
    return Dataset(**checked, meta=meta)


def _parse_meta(raw, path: Path) -> dict:
    if raw is None:
        return {}
    try:
        meta = json.loads(str(raw[()]) if raw.ndim == 0 else str(raw.ravel()[0]))
    except (json.JSONDecodeError, IndexError, TypeError) as exc:
        raise DatasetError(f"{path}: array meta is not a JSON string ({exc})") from None
    if not isinstance(meta, dict):
        raise DatasetError(f"{path}: array meta must hold a JSON object, got {type(meta).__name__}")
    return meta


def _checked(arrays: dict, source: str) -> dict:
    """Validate shapes, finiteness and time; return float64 copies of the arrays."""
    out = {}
    for name, value in arrays.items():
        if np.iscomplexobj(value):
            raise DatasetError(f"{source}: array {name} is complex (dtype {np.asarray(value).dtype}); "
                               "a dataset holds real numbers")
        try:
            out[name] = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise DatasetError(
                f"{source}: array {name} is not numeric (dtype {np.asarray(value).dtype})"
            ) from None
    t, q = out["t"], out["q"]
    if t.ndim != 2 or t.shape[1] < 2 or t.shape[0] < 1:
        raise DatasetError(f"{source}: array t has shape {t.shape}, expected (S, N) with S >= 1 series "
                           "of N >= 2 samples")
    S, N = t.shape
    if q.ndim != 3 or q.shape[2] < 1:
        raise DatasetError(f"{source}: array q has shape {q.shape}, expected (S, N, n) = "
                           f"({S}, {N}, n) from t {t.shape}")
    n = q.shape[2]
    expected = {"t": (S, N), **{k: (S, N, n) for k in SIGNALS},
                **{k: (S, n) for k in OPTIONAL_ARRAYS}}
    for name, shape in expected.items():
        if out[name].shape != shape:
            raise DatasetError(
                f"{source}: array {name} has shape {out[name].shape}, expected {shape} "
                f"(S = {S}, N = {N} from t; n = {n} from q)"
            )
    for name, value in out.items():
        bad = ~np.isfinite(value)
        if bad.any():
            index = tuple(int(i) for i in np.argwhere(bad)[0])
            affected = int(bad.reshape(bad.shape[0], -1).any(axis=1).sum())
            raise DatasetError(
                f"{source}: array {name} has a non-finite value ({value[index]}) at index "
                f"{list(index)}, in series {index[0]} ({affected} series affected)"
            )
    dt = np.diff(t, axis=1)
    if (dt <= 0).any():
        s, k = np.argwhere(dt <= 0)[0]
        raise DatasetError(
            f"{source}: array t is not strictly increasing in series {s}: "
            f"t[{s}, {k + 1}] = {t[s, k + 1]} after t[{s}, {k}] = {t[s, k]}"
        )
    return out
