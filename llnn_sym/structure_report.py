"""The report's sections for a finite-element beam: what a structural engineer checks on a ROM.

:func:`structure_sections` (used by ``llnn report`` when the truth is a beam) compares the model
with the FE model on

- two cases no training recipe contains (:func:`beam_cases`): the release from the static
  deflection under a midspan point load, and a two-tone point load at x / L = 0.35 near the
  first two frequencies, from rest; global and worst active-DOF e_q (:mod:`llnn_sym.metrics`)
  and a picture of the deformed beam over time, ROM against truth
  (:func:`llnn_sym.structure_plots.plot_deformation`);
- the linear modes at q = 0: the ROM linearized (:mod:`llnn_sym.linearize`) next to the FE
  eigenproblem and its Rayleigh damping ratios;
- static deflections under midspan point loads (:func:`llnn_sym.equilibria.equilibria`), from the
  linear range into the hardening one.

Where the model is a ROM (an encoder and a decoder), the errors are also given with the
mode-acceleration static correction R f added to its decoded q (:mod:`llnn_sym.recovery`).

The truth is integrated by generalized-alpha (``simulate(method="auto")``), the ROM by cvodes.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import scipy.sparse.linalg

from .equilibria import equilibria
from .integrate import simulate
from .linearize import linearize, modes
from .mechanics import MechanicalSystem
from .metrics import global_error, worst_active_error
from .recovery import StaticCorrection
from .structural import ConstantMassForm
from .structure_plots import plot_deformation
from .systems.beam import Beam

#: first linear periods each case lasts, and output samples per period
PERIODS, SAMPLES_PER_PERIOD = 5, 50
#: midspan point loads of the static table, in units of the load whose linear deflection is h
#: (2.0 is also the release case's)
STATIC_LEVELS = (0.5, 1.0, 2.0, 4.0)
#: largest load increment of the continuation (:func:`static_path`), in units of that load
CONTINUATION_STEP = 0.125


@dataclasses.dataclass(frozen=True)
class BeamCase:
    """A case of the beam sections: a name, the grid t (N,), a force (N, n) and q0 (n,)."""

    name: str
    description: str
    t: np.ndarray
    force: np.ndarray
    q0: np.ndarray


def static_path(system: MechanicalSystem, load: np.ndarray, levels) -> list[np.ndarray | None]:
    """Static deflections q (n,) under ``level * load`` for increasing ``levels``, by load continuation
    from q = 0 in steps of at most :data:`CONTINUATION_STEP` x ``load``, each Newton solve started
    from the previous solution (from rest, Newton on beam-10 stalls at half the unit load). None
    where it fails."""
    z, path, previous = np.zeros(system.m), [], 0.0
    for level in levels:
        count = max(1, int(np.ceil(abs(level - previous) / CONTINUATION_STEP)))
        for step in np.linspace(previous, level, count + 1)[1:]:
            found = equilibria(system, step * load, starts=z[None]) if z is not None else []
            z = found[0].z if found else None
        path.append(None if z is None else np.array(system.decode_function(z), float).ravel())
        previous = level
    return path


def unit_load(beam: Beam, form: ConstantMassForm) -> float:
    """The midspan point load whose linear static deflection peaks at the thickness h."""
    w = scipy.sparse.linalg.spsolve(form.linear_stiffness.tocsc(), beam.point_load(0.5))
    return beam.thickness / float(np.max(np.abs(w[beam.dofs("w")])))


def beam_cases(beam: Beam, form: ConstantMassForm, P: float, release: np.ndarray) -> list[BeamCase]:
    """The two held-out cases (module docstring), PERIODS first periods long: ``release`` (n,) is the
    static deflection under the midspan load 2 ``P`` (:func:`static_path`), P = :func:`unit_load`."""
    omega = form.modes(2)[0]
    T1 = 2 * np.pi / omega[0]
    t = np.linspace(0.0, PERIODS * T1, PERIODS * SAMPLES_PER_PERIOD + 1)
    tone = np.sin(omega[0] * t) + 0.5 * np.sin(omega[1] * t + 1.0)
    return [
        BeamCase("release", f"free decay from the static deflection under a midspan point load of {2 * P:.3g} N "
                 "(2 x the load that deflects it by h linearly)", t, np.zeros((t.size, beam.n)), release),
        BeamCase("two-tone", f"from rest, a point load at x / L = 0.35 of {P:.3g} (sin(w1 t) + 0.5 sin(w2 t + 1)) N",
                 t, np.outer(P * tone, beam.point_load(0.35)), np.zeros(beam.n)),
    ]


def structure_sections(model: MechanicalSystem, truth: MechanicalSystem, beam: Beam, out: Path, table,
                       card, escape) -> tuple[str, str]:
    """The HTML sections and summary cards comparing ``model`` with the FE ``truth``.

    ``table(head, rows)``, ``card(key, value, sub)`` and ``escape`` are the report's own helpers.
    """
    form = ConstantMassForm.from_system(truth)
    P = unit_load(beam, form)
    load = P * beam.point_load(0.5)
    true_static = static_path(truth, load, STATIC_LEVELS)  # its 2 P entry is the release case's start
    correct = StaticCorrection(truth, model) if model.encoder is not None and model.decoder is not None else None
    errors = lambda true_q, q: [f"{global_error(true_q, q):.4f}", f"{worst_active_error(true_q, q):.4f}"]  # noqa: E731
    case_rows, figures, worst_global = [], [], 0.0
    for case in beam_cases(beam, form, P, true_static[STATIC_LEVELS.index(2.0)]):
        args = dict(t=case.t, u=case.force, y0=(case.q0, np.zeros(beam.n)))
        true, rom = simulate(truth, **args), simulate(model, **args)
        worst_global = max(worst_global, global_error(true.q, rom.q))
        case_rows.append([case.name, escape(case.description), *errors(true.q, rom.q)]
                         + (errors(true.q, rom.q + correct(case.force)) if correct else []))
        name = f"beam_{case.name}.png"
        plot_deformation(beam, out / name, case.t, rom.q, true.q, label="ROM", title=case.description)
        figures.append(f'<img src="{name}" alt="{case.name}">')
    m = model.m
    rom_modes = modes(linearize(model, np.zeros(2 * m), input_matrix=np.zeros((model.n, 1)))[0])
    omega = form.modes(m)[0]
    a, b = truth.params.get("rayleigh_a", 0.0), truth.params.get("rayleigh_b", 0.0)
    zeta = a / (2 * omega) + b * omega / 2
    mode_rows = [[str(k + 1), f"{omega[k]:.4f}", f"{rom_modes.wn[k]:.4f}", f"{rom_modes.wn[k] / omega[k] - 1:+.3%}",
                  f"{zeta[k]:.4f}", f"{rom_modes.zeta[k]:.4f}"] for k in range(min(m, rom_modes.wn.size))]
    w_dofs, static_rows = beam.dofs("w"), []
    for level, true_q, rom_q in zip(STATIC_LEVELS, true_static, static_path(model, load, STATIC_LEVELS)):
        peak = float(np.max(np.abs(true_q[w_dofs])))
        row = [f"{level * P:.3g}", f"{level:g} × linear h", f"{peak / beam.thickness:.4f}"]
        if rom_q is None:
            row += ["not found", ""] + ([""] if correct else [])
        else:
            fields = [rom_q] + ([rom_q + correct(level * load)] if correct else [])
            row += [f"{np.max(np.abs(rom_q[w_dofs])) / beam.thickness:.4f}"]
            row += [f"{global_error(true_q[None], q[None]):.4f}" for q in fields]
        static_rows.append(row)
    note = (f"{beam.name}: {beam.n} FE DOFs, the ROM m = {m}. Cases {PERIODS} first periods long "
            f"({SAMPLES_PER_PERIOD} samples per period); the FE model is integrated by generalized-alpha "
            "(T1 / 1600 steps), the ROM by cvodes, from the same physical state. Global e = "
            "‖Q − Q<sup>FE</sup>‖<sub>F</sub> / ‖Q<sup>FE</sup>‖<sub>F</sub>; worst active DOF: the largest "
            "per-DOF e over the DOFs whose rms is at least 1 % of the largest. w is in thicknesses h."
            + (" + R f: the same with the mode-acceleration static correction of the modes the ROM leaves out "
               "(R f = K0<sup>−1</sup>f − J0 (J0<sup>T</sup>K0 J0)<sup>−1</sup>J0<sup>T</sup>f, llnn_sym.recovery) "
               "added to its q." if correct else ""))
    plus = ["global e<sub>q</sub> + R f", "worst active e<sub>q</sub> + R f"] if correct else []
    body = (f'<section id="beam"><h2>The beam against its finite-element model</h2><p class="note">{note}</p>'
            + table(["case", "what", "global e<sub>q</sub>", "worst active e<sub>q</sub>", *plus], case_rows)
            + "".join(figures)
            + "<h3>Linear modes at q = 0</h3>"
            + table(["mode", "ω FE (rad/s)", "ω ROM", "ROM / FE − 1", "ζ FE (Rayleigh)", "ζ ROM"], mode_rows)
            + "<h3>Static deflection under a midspan point load</h3>"
            + table(["load (N)", "level", "peak w / h FE", "peak w / h ROM", "field e<sub>q</sub>",
                     *(["field e<sub>q</sub> + R f"] if correct else [])], static_rows)
            + "</section>")
    worst_mode = max(abs(rom_modes.wn[k] / omega[k] - 1) for k in range(len(mode_rows)))
    cards = (card("held-out error", f"{worst_global:.4f}", escape("global e_q, worst of the beam cases"))
             + card("frequencies", f"{worst_mode:.2%}", escape(f"largest error of the first {len(mode_rows)}")))
    return body, cards
