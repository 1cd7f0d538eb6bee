"""Figures of the reach benchmark (``benchmarks/reach.py --plot DIR``), PNG.

Per system, on its plot case: ``<system>-shapes.png``, the deformed structure (a beam's
transverse displacement w along x, a chain's displacements along its DOFs) at four
instants (the largest truth deflection near mid-structure in each quarter of the case),
truth vs every model; ``<system>-midspan.png``, the displacement near mid-structure over
time and its error. Displacements in units of the displacement scale (a beam: the
thickness h). A model whose simulation failed (non-finite) is left out and named so.
"""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from held_out import Structure  # noqa: E402

COLORS = {"llnn": "tab:red", "pod-galerkin": "tab:blue", "qm-galerkin": "tab:purple", "opinf": "tab:green", "linear": "tab:orange"}
#: line styles of the 1st, 2nd, ... entry of the same model (e.g. POD-Galerkin at m = 8 and 4)
DASHES = ("--", ":", "-.")


def _label(entry: dict) -> str:
    size = f"r = {entry['state_dim']}" if entry["model"] == "opinf" else f"m = {entry['m']}"
    return f"{entry['model']} ({size})"


def deflection(structure: Structure, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions x / L (k,) and displacements / scale (N, k) along the structure, supports included."""
    if structure.beam is not None:
        beam = structure.beam
        return beam.nodes / beam.length, beam.field(q, "w") / structure.scale
    n = structure.system.n
    x = np.arange(n + 1) / n  # the chain's fixed end at 0
    return x, np.concatenate([np.zeros(q.shape[:-1] + (1,)), q], axis=-1) / structure.scale


def plot_system(result: dict, truth, case, q_true: np.ndarray, folder: Path) -> list[Path]:
    """Write the two figures of one system's ``result`` (reach.py run_system, models with "_q")."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    structure = Structure.of(truth)
    x, w_true = deflection(structure, q_true)
    mid = int(np.argmin(np.abs(x - 0.5)))
    t = case.t
    unit = "h" if structure.beam is not None else "1"
    models = [(e, deflection(structure, e["_q"])[1]) for e in result["models"] if "_q" in e]
    failed = [_label(e) for e, w in models if not np.all(np.isfinite(w))]
    models = [(e, w) for e, w in models if np.all(np.isfinite(w))]
    styles = [dict(color=COLORS.get(e["model"]), ls=DASHES[[f["model"] for f, _ in models[:i]].count(e["model"]) % 3])
              for i, (e, _) in enumerate(models)]
    title = f"{result['system']} (n = {result['n']}): {case.description}"
    note = f"; failed: {', '.join(failed)}" if failed else ""

    quarters = np.array_split(np.arange(1, t.size), 4)
    instants = [int(idx[np.argmax(np.abs(w_true[idx, mid]))]) for idx in quarters]
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    for ax, k in zip(axes.ravel(), instants):
        ax.plot(x, w_true[k], "k-", lw=2.5, label="truth")
        for (entry, w), style in zip(models, styles):
            ax.plot(x, w[k], lw=1.5, label=_label(entry), **style)
        ax.set_title(f"t = {t[k]:.4g} s")
        ax.set_ylabel(f"w / {unit}" if structure.beam is not None else f"q / {unit} (chain, x = DOF / n)")
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("x / L")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(_wrap(title + note), fontsize=9)
    fig.tight_layout()
    shapes = folder / f"{result['system']}-shapes.png"
    fig.savefig(shapes, dpi=110)
    plt.close(fig)

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(11, 6.5), sharex=True, height_ratios=(2, 1))
    top.plot(t, w_true[:, mid], "k-", lw=2.2, label="truth")
    for (entry, w), style in zip(models, styles):
        top.plot(t, w[:, mid], lw=1.3, label=_label(entry), **style)
        bottom.plot(t, w[:, mid] - w_true[:, mid], lw=1.0, label=_label(entry), **style)
    name = "w" if structure.beam is not None else "q"
    top.set_ylabel(f"{name}(x = {x[mid]:.3g} L) / {unit}")
    bottom.set_ylabel(f"model - truth / {unit}")
    bottom.set_xlabel("t (s)")
    top.legend(fontsize=8, ncol=2)
    for ax in (top, bottom):
        ax.grid(alpha=0.3)
    fig.suptitle(_wrap(title + note), fontsize=9)
    fig.tight_layout()
    midspan = folder / f"{result['system']}-midspan.png"
    fig.savefig(midspan, dpi=110)
    plt.close(fig)
    return [shapes, midspan]


def _wrap(text: str, width: int = 130) -> str:
    words, lines, line = text.split(), [], ""
    for word in words:
        if len(line) + len(word) + 1 > width:
            lines.append(line)
            line = word
        else:
            line = f"{line} {word}".strip()
    return "\n".join([*lines, line])
