"""Budgets and checks at the boundary, shared by every command: finite numbers, time
grids of bounded size, output files whose folder exists.

Each check raises a :class:`~llnn_sym.errors.UserError` that names the argument, so a
bad value is one line before any work starts, never a traceback, a hang or a silent NaN.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .errors import UserError

#: most samples of one time grid (8 bytes x 2n states each: 10^7 samples of n = 5 is 0.8 GB)
MAX_SAMPLES = 10_000_000
#: most masses of a ``duffing-N`` chain (its dense (N, N) stiffness and damping matrices)
MAX_CHAIN_DOFS = 2000


def finite(values, what: str) -> np.ndarray:
    """``values`` as a float array, or a UserError naming ``what`` if any entry is NaN or infinite."""
    try:
        arr = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise UserError(f"{what} must be real numbers, got {values!r}") from None
    if not np.all(np.isfinite(arr)):
        raise UserError(f"{what} must be finite, got {arr.tolist() if arr.size <= 10 else 'non-finite entries'}")
    return arr


def time_grid(duration: float, dt: float, what: str) -> np.ndarray:
    """The samples 0, dt, ..., duration (N,), for 0 < dt <= duration and N <= :data:`MAX_SAMPLES`.

    Raises
    ------
    UserError
        For a non-finite or non-positive ``dt`` or ``duration``, ``dt > duration``,
        or more than :data:`MAX_SAMPLES` samples; ``what`` names the arguments.
    """
    if not (math.isfinite(duration) and math.isfinite(dt) and 0 < dt <= duration):
        raise UserError(f"{what}: need finite 0 < dt <= duration, got dt = {dt!r}, duration = {duration!r}")
    count = round(duration / dt) + 1
    if count > MAX_SAMPLES:
        raise UserError(f"{what}: duration {duration:g} / dt {dt:g} is {count:.3g} samples; "
                        f"at most {MAX_SAMPLES:.0e} (use a larger dt or a shorter duration)")
    return np.linspace(0.0, duration, int(count))


def output_file(path, what: str) -> Path:
    """``path`` as a Path whose folder exists and which is not a folder itself, checked before any work."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{what} {path}: is a folder; give a file name")
    if not path.parent.is_dir():
        raise UserError(f"{what} {path}: folder {path.parent} does not exist")
    return path
