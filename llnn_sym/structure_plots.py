"""Pictures of a finite-element beam's motion: the deformed shape over time, ROM against truth.

``beam_geometry``      the beam behind a system or a system name (None if it is not a beam)
``plot_deformation``   w(x) at a few instants and w at one point over time, for trajectories of
                       n = the beam's DOFs (a ROM's decoded motion and the FE model's alike)

A plot of every DOF (``llnn simulate --plot`` on a small system) is unreadable at n = 1002;
this is what a structural engineer looks at instead.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .mechanics import MechanicalSystem
from .systems.beam import Beam, beam_of

#: instants of the deformed-shape panel (fractions of the run)
SNAPSHOTS = (0.1, 0.25, 0.4, 0.55, 0.7, 0.85, 1.0)
_TRUE_COLOR, _ROM_COLOR = "#222222", "#e4572e"


def beam_geometry(system: MechanicalSystem | None) -> Beam | None:
    """The :class:`Beam` of a beam system (a truth built by ``beam-N``/``cantilever-N``), else None."""
    if system is None:
        return None
    try:
        return beam_of(system)
    except (ValueError, TypeError):
        return None


def plot_deformation(beam: Beam, path: str | Path, t: np.ndarray, q_rom: np.ndarray | None = None,
                     q_true: np.ndarray | None = None, *, label: str = "ROM", point: float = 0.5,
                     title: str | None = None) -> None:
    """Write a PNG of the transverse deflection w: shapes w(x) at :data:`SNAPSHOTS` and w(point, t).

    Parameters
    ----------
    beam : Beam
    path : str or Path
    t : (N,) ndarray
    q_rom, q_true : (N, n) ndarray, optional
        Physical displacements (n = beam.n); at least one.
    label : str
        Legend name of ``q_rom``.
    point : float
        x / L of the time-history panel (the nearest node).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = beam.nodes
    series = [(q, c, ls, name) for q, c, ls, name in ((q_true, _TRUE_COLOR, "-", "truth (FE)"),
                                                      (q_rom, _ROM_COLOR, "--", label)) if q is not None]
    node = int(np.argmin(np.abs(x / beam.length - point)))
    fig, (ax_shape, ax_time) = plt.subplots(1, 2, figsize=(12, 4.2), gridspec_kw={"width_ratios": [1.2, 1]})
    picks = sorted({min(t.size - 1, int(round(f * (t.size - 1)))) for f in SNAPSHOTS})
    shades = plt.cm.viridis(np.linspace(0.05, 0.85, len(picks)))
    for q, color, style, name in series:
        w = beam.field(q, "w").T / beam.thickness  # (nodes, N), in thicknesses h
        for shade, k in zip(shades, picks):
            ax_shape.plot(x, w[:, k], style, color=shade, lw=1.3 if style == "-" else 1.6,
                          label=f"t = {t[k]:.3g}" if q is series[0][0] else None)
        ax_time.plot(t, w[node], style, color=color, lw=1.2, label=name)
    ax_shape.set_xlabel("x (m)")
    ax_shape.set_ylabel("w / h")
    ax_shape.set_title("deformed shape" + (f" (solid: truth, dashed: {label})" if len(series) == 2 else ""))
    ax_shape.legend(fontsize=7, ncol=2, loc="best")
    ax_time.set_xlabel("t (s)")
    ax_time.set_ylabel(f"w / h at x / L = {x[node] / beam.length:.2f}")
    ax_time.legend(fontsize=8, loc="best")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
