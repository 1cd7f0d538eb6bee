"""``llnn report SPEC --out DIR``: one HTML page that shows a ROM against its true system.

:func:`write_report` writes ``DIR/report.html`` and its PNG figures (matplotlib,
Agg) next to it, linked relatively, so the folder can be moved or zipped:

- responses on the paper's validation case (other systems: a multi-sine on every DOF,
  ``compare.validation_case``), true vs predicted, per DOF (the paper's Figs. 4-5 and
  10-11), and Algorithm 2's relative errors next to the paper's (:data:`PAPER_ERRORS`);
- equilibria matched in physical coordinates and the natural frequencies and
  damping ratios at the stable ones (:func:`llnn_sym.compare.compare`);
- energy contours learned vs true (:func:`llnn_sym.compare.plot_energy_contours`,
  the paper's Figs. 6, 12, 13);
- when given, an MPC closed loop on the true plant (``llnn_sym.closed_loop``, plotted
  by ``llnn_sym.mpc_cli``);
- when given, the steps that produced the model (``llnn demo`` passes them).

A finite-element beam as the truth gets :mod:`llnn_sym.structure_report`'s sections instead of
the first three: held-out cases with pictures of the deformed beam, ROM against truth, the
linear modes and static deflections.

Every number comes from the analysis modules; this module only lays them out.
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import html
import json
import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from . import __version__
from .compare import Validation, compare, energy_grids, plot_energy_contours, relative_errors, validation_case
from .errors import UserError
from .integrate import simulate
from .mechanics import MechanicalSystem
from .metrics import active_dofs
from .recorded import INTERPOLATIONS, validate_recorded
from .specs import load_model, recorded_system, resolve_run_dir, truth_for
from .structure_plots import beam_geometry
from .structure_report import structure_sections

#: Algorithm 2 errors the paper reports on clean data (two-dof: Figs. 4-5, five-dof: Figs. 10-11)
PAPER_ERRORS = {
    "two-dof": {"e_q": (0.012, 0.016), "e_qdot": (0.019, 0.020)},
    "five-dof": {"e_q": (0.12, 0.10, 0.079, 0.043, 0.023), "e_qdot": (0.21, 0.16, 0.094, 0.033, 0.018)},
}
REPORT_FILE = "report.html"
_TRUE_COLOR, _ROM_COLOR = "#222222", "#e4572e"


# --------------------------------------------------------------------------- inputs
def validate_paper_case(model: MechanicalSystem, truth: MechanicalSystem, dt: float = 0.01,
                        truth_name: str | None = None) -> Validation:
    """Simulate the validation case of the truth (``compare.validation_case``: the paper's case of
    two-dof and five-dof, a multi-sine on every DOF otherwise) on both and compute the errors.
    ``truth_name`` (default ``truth.name``) is the truth's system name or spec.

    Raises
    ------
    UserError
        If the model's integration fails (its learned dynamics blow up).
    """
    case = validation_case(truth_name or truth.name, truth.n, dt)
    run = lambda s: simulate(s, None, case.t, case.force, y0=(case.q0, case.qdot0))  # noqa: E731
    try:
        rom_traj = run(model)
    except RuntimeError as exc:  # cvodes gives up when the learned dynamics blow up
        raise UserError(f"{model.name}: integrating it on the {case.name} case failed "
                        f"({str(exc).strip().splitlines()[-1]}); the model is unstable there "
                        "(trained too briefly?)") from None
    true_traj = run(truth)
    e_q, e_qdot = relative_errors(rom_traj, true_traj)
    return Validation(case, rom_traj, true_traj, e_q, e_qdot)


def read_mpc_summary(path: str | Path) -> dict:
    """The summary ``llnn mpc --json`` prints as its last line, saved to a file (whole output or that line).

    Raises
    ------
    UserError
        Naming the file if it is missing or its last line is not a JSON object.
    """
    path = Path(path)
    if not path.is_file():
        raise UserError(f"--mpc {path}: file does not exist")
    lines = [line for line in path.read_text().splitlines() if line.strip()]
    try:
        doc = json.loads(lines[-1]) if lines else None
    except json.JSONDecodeError as exc:
        raise UserError(f"--mpc {path}: the last line is not JSON ({exc}); save `llnn mpc ... --json`") from None
    if not isinstance(doc, dict) or "scenario" not in doc:
        raise UserError(f"--mpc {path}: expected the JSON object of `llnn mpc ... --json` (with a scenario)")
    return doc


@dataclasses.dataclass(frozen=True)
class Step:
    """One step of the pipeline that produced the report (shown in its last section)."""

    name: str
    seconds: float
    result: str
    ok: bool = True


# --------------------------------------------------------------------------- figures
def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update({
        "axes.spines.top": False, "axes.spines.right": False, "axes.grid": True,
        "grid.alpha": 0.25, "axes.titlesize": 10, "axes.labelsize": 9, "xtick.labelsize": 8,
        "ytick.labelsize": 8, "legend.fontsize": 8, "legend.frameon": False,
    })
    return plt


#: most DOFs one response figure shows (rows); beyond, the active DOFs with the largest e_q
MAX_PLOTTED_DOFS = 8


def plot_responses(v: Validation, path: Path, paper: dict | None = None, rom_label: str = "ROM",
                   truth_label: str = "truth") -> None:
    """q_i(t) and qdot_i(t), truth solid and ROM dashed, one row per DOF.

    ``paper``: the paper's errors (an entry of :data:`PAPER_ERRORS`), quoted in the titles.
    More than :data:`MAX_PLOTTED_DOFS` DOFs: those of the active ones (:func:`llnn_sym.metrics.active_dofs`)
    with the largest e_q, said in the title.
    """
    plt = _pyplot()
    n = v.truth.q.shape[1]
    dofs = np.arange(n)
    if n > MAX_PLOTTED_DOFS:
        score = np.where(active_dofs(v.truth.q), np.nan_to_num(v.e_q, nan=0.0), -1.0)
        dofs = np.sort(np.argsort(-score, kind="stable")[:MAX_PLOTTED_DOFS])
    fig, axes = plt.subplots(dofs.size, 2, figsize=(11, 1.9 * dofs.size + 0.9), sharex=True, squeeze=False)
    for row, i in enumerate(dofs):
        for col, (sym, err, key) in enumerate((("q", v.e_q, "e_q"), ("q̇", v.e_qdot, "e_qdot"))):
            ax = axes[row, col]
            true = v.truth.q if col == 0 else v.truth.qdot
            pred = v.rom.q if col == 0 else v.rom.qdot
            ax.plot(v.truth.t, true[:, i], color=_TRUE_COLOR, lw=1.6, label=truth_label)
            ax.plot(v.rom.t, pred[:, i], color=_ROM_COLOR, lw=1.4, ls="--", label=rom_label)
            ax.set_ylabel(f"{sym}{i + 1}")
            quote = f"   (paper {paper[key][i]:.3f})" if paper else ""
            ax.set_title(f"{sym}{i + 1}   e = {err[i]:.4f}{quote}", loc="left")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper right", ncol=2)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    shown = "" if dofs.size == n else f" ({dofs.size} of {n} DOFs: the active ones with the largest e_q)"
    fig.suptitle(f"{v.case.name}: {truth_label} vs predicted response{shown}", fontsize=11, x=0.01, ha="left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def equilibria_box(comparison, margin: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """(lower (n,), upper (n,)): the physical box around every equilibrium found, plus a margin."""
    qs = [m.truth.q for m in comparison.matches] + [m.rom.q for m in comparison.matches if m.rom is not None]
    qs = np.array(qs + [e.q for e in comparison.unmatched])
    return qs.min(axis=0) - margin, qs.max(axis=0) + margin


def plot_equilibria(comparison, grid, path: Path) -> None:
    """Two-DOF only: true V(q) filled, learned V as lines, the equilibria of both on top.

    ``grid`` is an ``EnergySlice`` of q1-q2 (e.g. over :func:`equilibria_box`).
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7.4, 5.4))
    levels = np.unique(np.quantile(grid.V_true, np.linspace(0, 1, 22)))
    cs = ax.contourf(grid.a, grid.b, grid.V_true.T, levels=levels, cmap="Blues_r", alpha=0.9)
    fig.colorbar(cs, ax=ax, label="true V", format="%.2f")
    ax.contour(grid.a, grid.b, grid.V_rom.T, levels=levels[1::2], colors=_ROM_COLOR, linewidths=0.8, alpha=0.9)
    markers = {"stable": "o", "saddle": "X", "unstable": "^"}
    true_eqs = [m.truth for m in comparison.matches]
    rom_eqs = [m.rom for m in comparison.matches if m.rom is not None] + list(comparison.unmatched)
    for eqs, color, face, label in ((true_eqs, _TRUE_COLOR, _TRUE_COLOR, "truth"),
                                    (rom_eqs, _ROM_COLOR, "none", "ROM")):
        for kind, marker in markers.items():
            pts = np.array([e.q for e in eqs if e.stability == kind]).reshape(-1, 2)
            if pts.size:
                ax.scatter(pts[:, 0], pts[:, 1], s=110 if face == "none" else 50, marker=marker,
                           facecolors=face, edgecolors=color, linewidths=1.8, label=f"{label}: {kind}", zorder=3)
    ax.plot([], [], color=_ROM_COLOR, lw=0.8, label="learned V (every other level)")
    ax.set_xlabel("q1")
    ax.set_ylabel("q2")
    ax.set_aspect("equal", adjustable="box")
    ax.grid(False)
    ax.legend(loc="upper left", bbox_to_anchor=(1.28, 1.0))
    ax.set_title("equilibria and V in physical coordinates", loc="left")
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def _scenario(summary: dict):
    """The closed_loop scenario the summary names, or None."""
    try:
        from .closed_loop import get_scenario

        return get_scenario(summary["scenario"])
    except (ImportError, KeyError, UserError):
        return None


def _mpc_figure(mpc, out: Path, base: Path | None) -> tuple[dict | None, str | None]:
    """The MPC summary and the closed-loop PNG written (or copied) into ``out``."""
    if mpc is None:
        return None, None
    target = out / "closed_loop.png"
    if isinstance(mpc, tuple):
        from .mpc_cli import plot_closed_loop

        result, summary = mpc
        if "scenario" not in summary:
            raise UserError("mpc: the summary names no scenario; pass the (result, summary) pair that "
                            "llnn_sym.closed_loop.run_scenario returns")
        plot_closed_loop(result, summary["scenario"], str(target))
        return summary, target.name
    summary = read_mpc_summary(mpc)
    plot = Path(summary["plot"]) if summary.get("plot") else None
    if plot is not None and not plot.is_file() and base is not None:
        plot = base / plot
    if plot is None or not plot.is_file():
        return summary, None
    shutil.copyfile(plot, target)
    return summary, target.name


# --------------------------------------------------------------------------- HTML
_CSS = """
body{font-family:-apple-system,'Segoe UI',Roboto,Helvetica,Arial,sans-serif;color:#1d2330;
background:#f4f6f9;margin:0;line-height:1.45}
main{max-width:1120px;margin:0 auto;padding:24px 28px 48px}
header{background:linear-gradient(120deg,#1f3b57,#2e86ab);color:#fff;padding:28px 0 22px}
header div{max-width:1120px;margin:0 auto;padding:0 28px}
header h1{margin:0 0 6px;font-size:26px;font-weight:600}
header p{margin:0;opacity:.85;font-size:14px}
section{background:#fff;border-radius:10px;box-shadow:0 1px 3px rgba(20,30,50,.08);
padding:18px 24px 20px;margin:20px 0}
h2{font-size:19px;margin:2px 0 10px;color:#1f3b57}
h3{font-size:15px;margin:16px 0 6px;color:#33415c}
p.note{color:#5a6478;font-size:13.5px;margin:6px 0 10px}
.cards{display:flex;flex-wrap:wrap;gap:14px;margin-top:-36px}
.card{flex:1 1 190px;background:#fff;border-radius:10px;padding:14px 16px;
box-shadow:0 2px 6px rgba(20,30,50,.12)}
.card .k{font-size:12px;text-transform:uppercase;letter-spacing:.04em;color:#6b7487}
.card .v{font-size:22px;font-weight:600;margin-top:2px}
.card .s{font-size:12.5px;color:#5a6478}
table{border-collapse:collapse;font-size:13.5px;margin:8px 0 4px}
th,td{padding:5px 12px;text-align:right;border-bottom:1px solid #e6e9ef;white-space:nowrap}
th{background:#eef2f7;color:#33415c;font-weight:600}
td.l,th.l{text-align:left}
tr:nth-child(even) td{background:#fafbfd}
table.kv th{background:none;font-weight:500;color:#5a6478}
.kvgrid{display:grid;grid-template-columns:repeat(auto-fill,minmax(250px,1fr));gap:8px 28px;font-size:14px}
.kvgrid div{display:flex;justify-content:space-between;border-bottom:1px solid #e6e9ef;padding:3px 0}
.kvgrid span{color:#5a6478}
.figs{display:flex;flex-wrap:wrap;gap:18px}.figs div{flex:1 1 420px}.figs.wide div{flex-basis:100%}
.good{color:#1a7f37;font-weight:600}.fair{color:#9a6700;font-weight:600}.bad{color:#c62828;font-weight:600}
.skip{color:#9a6700}
img{max-width:100%;border:1px solid #e6e9ef;border-radius:6px;margin:6px 0}
.row{display:flex;flex-wrap:wrap;gap:16px;align-items:flex-start}
#steps td:last-child,#steps th:last-child{white-space:normal;text-align:left}
footer{color:#7a8396;font-size:12px;text-align:center;margin-top:28px}
code{background:#eef2f7;padding:1px 5px;border-radius:4px;font-size:12.5px}
"""


def _e(text) -> str:
    return html.escape(str(text))


def _table(head: Sequence[str], rows: Sequence[Sequence[str]], left: int = 1) -> str:
    """Cells are HTML already; the first ``left`` columns are left-aligned."""
    cls = lambda k: ' class="l"' if k < left else ""  # noqa: E731
    out = ["<table><tr>" + "".join(f"<th{cls(k)}>{h}</th>" for k, h in enumerate(head)) + "</tr>"]
    out += ["<tr>" + "".join(f"<td{cls(k)}>{c}</td>" for k, c in enumerate(r)) + "</tr>" for r in rows]
    return "\n".join(out) + "</table>"


def _kv_table(rows: Sequence[Sequence[str]]) -> str:
    """A two-column key/value table without a header (cells are HTML already)."""
    return '<table class="kv">' + "".join(f'<tr><th class="l">{k}</th><td>{v}</td></tr>' for k, v in rows) + "</table>"


def _ratio_cell(ours: float, paper: float) -> str:
    r = ours / paper
    cls = "good" if r <= 1.0 else "fair" if r <= 2.0 else "bad"
    return f'<span class="{cls}">{r:.2f}×</span>'


def _vec(v, digits: int = 3) -> str:
    return "(" + ", ".join(f"{x:+.{digits}f}" for x in np.ravel(v)) + ")"


def _card(key: str, value: str, sub: str = "") -> str:
    return f'<div class="card"><div class="k">{_e(key)}</div><div class="v">{value}</div><div class="s">{sub}</div></div>'


def _errors_section(v: Validation, truth_name: str, figure: str) -> tuple[str, str]:
    paper = PAPER_ERRORS.get(truth_name)
    n = v.e_q.size
    head = ["DOF", "e<sub>q</sub>"] + (["paper", "ours / paper"] if paper else []) + ["e<sub>q̇</sub>"] + \
        (["paper", "ours / paper"] if paper else [])
    rows = []
    for i in range(n):
        row = [f"{i + 1}", f"{v.e_q[i]:.4f}"]
        if paper:
            row += [f"{paper['e_q'][i]:.3f}", _ratio_cell(v.e_q[i], paper["e_q"][i])]
        row.append(f"{v.e_qdot[i]:.4f}")
        if paper:
            row += [f"{paper['e_qdot'][i]:.3f}", _ratio_cell(v.e_qdot[i], paper["e_qdot"][i])]
        rows.append(row)
    c = v.case
    note = (f"{_e(c.name)}: {c.t.size} samples to t = {c.t[-1]:g} s, q0 = {_vec(c.q0, 2)}, zero velocities. "
            "Both models are integrated by cvodes (rtol 1e-8) from the same physical state, the ROM "
            "lifted through its encoder. e<sub>i</sub> = ‖x<sub>i</sub> − x<sub>i</sub><sup>true</sup>‖ / "
            "‖x<sub>i</sub><sup>true</sup>‖ over the whole record (Algorithm 2).")
    if paper:
        note += " Ratios below 1 beat the paper."
    else:
        note += f" The paper reports no errors for {_e(truth_name)}."
    title = "the paper's case" if paper else "a multi-sine case"
    body = (f'<section id="validation"><h2>Validation on {title}</h2><p class="note">{note}</p>'
            f'{_table(head, rows)}<img src="{figure}" alt="responses"></section>')
    worst = max(float(np.max(v.e_q)), float(np.max(v.e_qdot)))
    sub = "max over DOFs of e_q, e_q̇"
    if paper:
        ratio = max(max(v.e_q / paper["e_q"]), max(v.e_qdot / paper["e_qdot"]))
        sub += f"; worst {ratio:.2f}× the paper"
    return body, _card("validation error", f"{worst:.4f}", _e(sub))


def _equilibria_section(cmp, figure: str | None) -> tuple[str, str]:
    rows = []
    for i, m in enumerate(cmp.matches):
        t = m.truth
        rom = [_vec(m.rom.q), _e(m.rom.stability), f"{m.distance:.2e}"] if m.rom else ['<span class="bad">not found</span>', "", ""]
        agree = m.rom is not None and m.rom.stability == t.stability
        mark = '<span class="good">✓</span>' if agree else '<span class="bad">✗</span>'
        rows.append([f"{i}", _vec(t.q), _e(t.stability), f"{t.V:.4f}", *rom, mark])
    for e in cmp.unmatched:
        rows.append(["–", "", "", "", _vec(e.q), _e(e.stability), "", '<span class="fair">extra</span>'])
    table = _table(["#", "q truth", "class", "V truth", "q ROM", "class", "|Δq|∞", "agree"], rows, left=1)
    modes_html = []
    errs = []
    for i, m in enumerate(cmp.matches):
        if m.truth_modes is None:
            continue
        tm, rm = m.truth_modes, m.rom_modes
        mrows = []
        for k in range(tm.wn.size):
            if rm is not None and k < rm.wn.size:
                rel = (rm.wn[k] - tm.wn[k]) / tm.wn[k]
                errs.append(abs(rel))
                mrows.append([f"{k + 1}", f"{tm.wn[k]:.4f}", f"{tm.zeta[k]:.4f}", f"{rm.wn[k]:.4f}",
                              f"{rm.zeta[k]:.4f}", f"{rel:+.2%}"])
            else:
                mrows.append([f"{k + 1}", f"{tm.wn[k]:.4f}", f"{tm.zeta[k]:.4f}", "–", "–", ""])
        modes_html.append(f"<div><h3>Modes at equilibrium {i}, q = {_vec(m.truth.q, 2)}</h3>"
                          + _table(["mode", "ω<sub>n</sub> truth", "ζ truth", "ω<sub>n</sub> ROM", "ζ ROM",
                                    "Δω<sub>n</sub>/ω<sub>n</sub>"], mrows) + "</div>")
    fig = f'<img src="{figure}" alt="equilibria" style="max-width:620px">' if figure else ""
    note = (f"Equilibria under u = {_vec(cmp.u, 2)} by multi-start Newton on the static balance, for the ROM "
            "in its latent box, decoded to q and matched to the nearest true equilibrium. Natural "
            "frequencies and damping ratios from the linearization (exact Jacobians) at each stable one.")
    body = (f'<section id="equilibria"><h2>Equilibria and modes</h2><p class="note">{note}</p>{table}'
            f'<div class="row">{fig}<div>{"".join(modes_html)}</div></div></section>')
    found = sum(m.rom is not None and m.rom.stability == m.truth.stability for m in cmp.matches)
    sub = f"{len(cmp.unmatched)} extra in the ROM" + (f"; modes within {max(errs):.1%}" if errs else "")
    return body, _card("equilibria found", f"{found} / {len(cmp.matches)}", _e(sub))


def _energy_section(grids, figures: dict) -> str:
    rows = [[f"q{g.dofs[0] + 1}–q{g.dofs[1] + 1}", f"{g.relative_rms('V'):.4f}", f"{g.relative_rms('T'):.4f}"]
            for g in grids]
    note = ("Learned energies in physical coordinates, V(z(q)) and T(z(0), J<sub>enc</sub>(0) q̇), against the "
            "true ones (top rows: truth, bottom rows: ROM; other coordinates zero). The learned V is shifted to "
            "agree with the true V at q = 0. The table gives RMS(learned − true) / RMS(true − mean).")
    layout = "figs" if len(grids) == 1 else "figs wide"  # several slices: one figure per row
    imgs = f'<div class="{layout}">' + "".join(f'<div><h3>{label}</h3><img src="{src}" alt="{label}"></div>'
                                          for label, src in figures.items()) + "</div>"
    return (f'<section id="energies"><h2>Energies, learned vs true</h2><p class="note">{note}</p>'
            f'{_table(["slice", "V rel. RMS", "T rel. RMS"], rows)}{imgs}</section>')


def _mpc_section(s: dict | None, skipped: str | None, figure: str | None) -> tuple[str, str]:
    if s is None:
        if skipped is None:
            return "", ""
        body = (f'<section id="mpc"><h2>MPC on the true plant</h2><p class="note skip">Skipped: {_e(skipped)}</p>'
                "</section>")
        return body, _card("MPC", '<span class="skip">skipped</span>', "")
    rows = []
    labels = [("scenario", "scenario", str), ("final_q", "final q (true plant)", _vec),
              ("max_abs_u", "max |u|", lambda x: f"{x:.3f}"), ("steps", "control periods", str),
              ("control_period_s", "control period (s)", lambda x: f"{x:g}"),
              ("solve_time_median_s", "median solve (ms)", lambda x: f"{1e3 * x:.1f}"),
              ("solve_time_max_s", "max solve (ms)", lambda x: f"{1e3 * x:.1f}"),
              ("real_time_factor", "real-time factor (median / period)", lambda x: f"{x:.3f}"),
              ("failed_solves", "failed solves", str),
              ("rms_controlled", "RMS controlled", lambda x: f"{x:.4f}"),
              ("rms_uncontrolled", "RMS uncontrolled", lambda x: f"{x:.4f}")]
    for key, label, fmt in labels:
        if key in s:
            rows.append([_e(label), _e(fmt(s[key]))])
    sc = _scenario(s)
    predictor = f"the model {_e(s['model'])}" if "model" in s else "the model"
    note = (f"The MPC predicts with {predictor}; the plant it controls is the true system"
            f"{' ' + _e(s['plant']) if 'plant' in s else ''}, integrated by cvodes. Each period the measured "
            "true (q, q̇) is lifted to the prediction model's state (a ROM's encoder and its Jacobian).")
    if sc is not None:
        note = f"{_e(sc.description)}. " + note
    body = (f'<section id="mpc"><h2>MPC on the true plant</h2><p class="note">{note}</p>'
            f'<div class="row">{_kv_table(rows)}'
            + (f'<img src="{figure}" alt="closed loop" style="max-width:640px">' if figure else "")
            + "</div></section>")
    card = ""
    if "final_q" in s:
        sub = f"failed solves: {s.get('failed_solves', '?')}"
        if sc is not None:
            miss = float(np.max(np.abs(np.asarray(s["final_q"]) - np.asarray(sc.target_q))))
            sub = f"target {_vec(sc.target_q, 1)}, miss {miss:.3f}; " + sub
        card = _card("MPC final q", _vec(s["final_q"], 2), _e(sub))
    return body, card


def _steps_section(steps: Sequence[Step]) -> str:
    rows = [[_e(s.name), f"{s.seconds:.1f}", ("" if s.ok else '<span class="skip">') + _e(s.result)
             + ("" if s.ok else "</span>")] for s in steps]
    total = sum(s.seconds for s in steps)
    return (f'<section id="steps"><h2>How this report was made</h2>'
            f'{_table(["step", "seconds", "result"], rows, left=1)}'
            f'<p class="note">Total {total:.1f} s.</p></section>')


def _model_rows(model: MechanicalSystem, info: dict) -> list[list[str]]:
    rows = [["physical DOFs n", str(model.n)], ["latent dimension m", str(model.m)]]
    if "damping" in model.params:
        rows.append(["damping law", {"hessian": "Rayleigh on the Hessians (paper eq. 13)",
                                     "reference": "Rayleigh, frozen at q = 0",
                                     "quadratic": "Rayleigh at q = 0 + quadratic-manifold damping G^T P G"}
                     [model.params["damping"]]])
    for key in ("alpha", "beta"):
        if key in model.params:
            rows.append([f"Rayleigh {key}", f"{float(model.params[key]):.5g}"])
    rows += [[_e(k), _e(v)] for k, v in info.items()]
    return rows


def _source_info(spec) -> dict:
    """What the run folder or ROM folder says about the model (config and training metrics)."""
    if not isinstance(spec, (str, Path)) or str(spec).startswith("truth:"):
        return {}
    info = {}
    path = Path(spec)
    if (path / "rom.json").is_file():
        meta = json.loads((path / "rom.json").read_text())
        info.update({k: meta[k] for k in ("kinetic", "activation") if k in meta})
        return info
    try:
        run = resolve_run_dir(spec)
    except UserError:
        return info
    import tomllib

    model = tomllib.loads((run / "config.toml").read_text()).get("model", {})
    info.update({k: model[k] for k in ("kinetic", "activation") if k in model})
    if (run / "metrics.json").is_file():
        m = json.loads((run / "metrics.json").read_text())
        for key, label, fmt in (("epochs", "training epochs", str), ("stop_reason", "stopped by", str),
                                ("train_seconds", "training time (s)", lambda x: f"{x:.0f}"),
                                ("best_val_loss", "best validation loss", lambda x: f"{x:.4g}")):
            if m.get(key) is not None:
                info[label] = fmt(m[key])
    return info


def _truth_sections(model, true_system, truth_name: str, out: Path, validation, comparison, grids, starts: int,
                    resolution: int) -> tuple[str, str]:
    """The sections (HTML) and cards that compare the model with its true system: the paper's case,
    equilibria and modes, energies."""
    v = validation or validate_paper_case(model, true_system, truth_name=truth_name)
    cmp = comparison or compare(model, true_system, starts=starts)
    grids = grids or energy_grids(model, true_system, resolution=resolution)
    plot_responses(v, out / "responses.png", PAPER_ERRORS.get(truth_name))
    val_html, val_card = _errors_section(v, truth_name, "responses.png")
    eq_fig = None
    if model.n == 2:
        zoom = energy_grids(model, true_system, equilibria_box(cmp), resolution=resolution)[0]
        plot_equilibria(cmp, zoom, out / "equilibria.png")
        eq_fig = "equilibria.png"
    eq_html, eq_card = _equilibria_section(cmp, eq_fig)
    energy_figs = {}
    for which, label in (("V", "Potential energy V"), ("T", "Kinetic energy T at q = 0")):
        plot_energy_contours(grids, which, out / f"energy_{which}.png")
        energy_figs[label] = f"energy_{which}.png"
    return "\n".join([val_html, eq_html, _energy_section(grids, energy_figs)]), val_card + eq_card


#: integrator tolerances of the replay on recorded data: 5e-8 of the response of the pretrained
#: two-dof ROM under a cubic-spline force (vs the exact force at rtol 1e-12; 2e-6 at rtol 1e-8).
#: Linear and held forces restart cvodes at every sample (1e-5 at rtol 1e-8, so the tighter
#: tolerance matters there; ~30 s per 1000 samples for a ROM)
RECORDED_TOLERANCES = dict(rtol=1e-10, atol=1e-12)
#: most series the report plots (the table lists them all)
MAX_PLOTTED_SERIES = 12


def validate_data(model: MechanicalSystem, data, interpolation: str = "cubic"):
    """The model replayed on every series of a dataset file (:func:`llnn_sym.recorded.validate_recorded`).

    ``data`` is the path of an .npz dataset (the format of ``training/datasets.py``, read by its
    ``load_dataset``: errors name the file and the array).
    """
    try:
        from training.datasets import load_dataset
    except ImportError:
        raise UserError("--data: reading a dataset file needs the training package of llnn-sym "
                        "(install llnn-sym with its training part)") from None
    dataset = load_dataset(data, n=model.n)

    def replay(t, force, q0, qdot0):
        traj = simulate(model, None, t, force, y0=(q0, qdot0), **RECORDED_TOLERANCES)
        return traj.q, traj.qdot

    return validate_recorded(replay, dataset, str(data), interpolation)


def _recorded_section(rec, out: Path) -> tuple[str, str]:
    """The recorded-data section (per-series and per-DOF errors, one figure per series) and its card."""
    rows = [[str(e["series"]), str(v.truth.t.size), f"{v.truth.t[-1] - v.truth.t[0]:g}", f"{e['global_e_q']:.4f}",
             f"{e['global_e_qdot']:.4f}"] for v, e in zip(rec.series, rec.per_series())]
    series_table = _table(["series", "samples", "duration (s)", "global e<sub>q</sub>", "global e<sub>q̇</sub>"], rows)
    n = rec.e_q.size
    dofs = range(n) if n <= 20 else np.argsort(-np.where(rec.active, rec.e_q, -1))[:5]
    dof_table = _table(["DOF", "e<sub>q</sub>", "e<sub>q̇</sub>"],
                       [[str(i + 1), f"{rec.e_q[i]:.4f}", f"{rec.e_qdot[i]:.4f}"] for i in dofs])
    figures = []
    for k, v in list(zip(rec.numbers, rec.series))[:MAX_PLOTTED_SERIES]:
        name = f"recorded_{k}.png"
        plot_responses(v, out / name, truth_label="recorded")
        figures.append(f'<img src="{name}" alt="series {k}">')
    more = len(rec.series) - len(figures)
    note = (f"Each of the {len(rec.series)} series of {_e(rec.source)} replayed on the model from its first "
            f"recorded state under its recorded force ({_e(rec.interpolation)} interpolation between samples), "
            "integrated by cvodes (rtol 1e-10). Global e = ‖X − X<sup>rec</sup>‖<sub>F</sub> / "
            "‖X<sup>rec</sup>‖<sub>F</sub> per series; per DOF over all series (Algorithm 2)"
            + (", the 5 active DOFs with the largest e<sub>q</sub>" if n > 20 else "") + "."
            + (f" The first {len(figures)} series are plotted, {more} more are in the table." if more else ""))
    body = (f'<section id="recorded"><h2>Validation on recorded data</h2><p class="note">{note}</p>'
            f'<div class="row">{series_table}{dof_table}</div>{"".join(figures)}</section>')
    sub = f"over {len(rec.series)} recorded series; worst active DOF e_q {rec.worst_active_e_q:.4f}"
    return body, _card("recorded-data error", f"{rec.global_e_q:.4f}", _e(sub))


def write_report(
    spec_or_system,
    out_dir,
    *,
    truth: str | None = None,
    mpc=None,
    mpc_skipped: str | None = None,
    validation: Validation | None = None,
    comparison=None,
    grids=None,
    steps: Sequence[Step] = (),
    source: str | Path | None = None,
    title: str | None = None,
    data: str | Path | None = None,
    interpolation: str = "cubic",
    starts: int = 64,
    resolution: int = 61,
) -> Path:
    """Write ``out_dir/report.html`` and its PNG figures; return the HTML path.

    Parameters
    ----------
    spec_or_system : str, Path or MechanicalSystem
        A SPEC (run folder, ``pretrained:NAME``, ROM folder, ``truth:NAME``) or a loaded model.
    out_dir : str or Path
        Created if needed.
    truth : str, optional
        The true system: a built-in name or ``FILE.py[:FACTORY]`` (runs that file); default
        the system the run or ROM folder records (:func:`llnn_sym.specs.truth_for`; a recorded
        user file must be named here), or NAME of a ``truth:NAME`` SPEC; none with ``data``.
    mpc : (ClosedLoopResult, dict), str or Path, optional
        A closed loop to show: the pair ``llnn_sym.closed_loop.run_scenario``
        returns (plotted by ``llnn_sym.mpc_cli.plot_closed_loop``), or a file with the
        output of ``llnn mpc ... --json`` (:func:`read_mpc_summary`; its ``--plot``
        PNG, if the summary names one that exists, is copied next to the report).
    mpc_skipped : str, optional
        Why there is no MPC result (shown instead of the section).
    validation, comparison, grids : optional
        Results already computed (:func:`validate_paper_case`, ``compare.compare``,
        ``compare.energy_grids``); computed here when omitted.
    steps : sequence of Step
        The pipeline that produced the model, shown as a table.
    source : str or Path, optional
        The SPEC a loaded system came from (for the title and the model table).
    data : str or Path, optional
        A dataset file of recorded series to replay the model on (:func:`validate_data`): a
        section of per-series and per-DOF errors with one figure per series. Without ``truth``
        the report then has no truth sections (a system the project does not know).
    interpolation : str
        How the recorded force is rebuilt between samples (:data:`llnn_sym.recorded.INTERPOLATIONS`).
    starts, resolution : int
        Newton starts for the equilibria and grid points per axis of the energy contours.
    """
    model = load_model(spec_or_system) if isinstance(spec_or_system, (str, Path)) else spec_or_system
    spec = str(spec_or_system) if isinstance(spec_or_system, (str, Path)) else None
    if spec is not None and spec.startswith("truth:"):
        truth = truth or spec.split(":", 1)[1]
    truth_name = None
    if truth or data is None:  # recorded data need no truth
        truth_name = truth_for(truth, recorded_system(spec) if spec and not spec.startswith("truth:") else "",
                               spec or model.name, "--truth")
    out = Path(out_dir)
    truth_html, cards = "", ""
    if truth_name is not None:
        true_system = load_model(f"truth:{truth_name}")
        if true_system.n != model.n:
            raise UserError(f"--truth {truth_name} has n = {true_system.n}, the model has n = {model.n}")
        out.mkdir(parents=True, exist_ok=True)
        beam = beam_geometry(true_system)
        if beam is not None:  # a finite-element beam: its own sections (llnn_sym.structure_report)
            truth_html, cards = structure_sections(model, true_system, beam, out, _table, _card, _e)
        else:
            truth_html, cards = _truth_sections(model, true_system, truth_name, out, validation, comparison, grids,
                                                starts, resolution)
    data_html = ""
    if data is not None:
        recorded = validate_data(model, data, interpolation)
        out.mkdir(parents=True, exist_ok=True)
        data_html, card = _recorded_section(recorded, out)
        cards = card + cards
    mpc_summary, mpc_fig = _mpc_figure(mpc, out, Path(mpc).parent if isinstance(mpc, (str, Path)) else None)
    mpc_html, mpc_card = _mpc_section(mpc_summary, mpc_skipped, mpc_fig)

    if isinstance(spec_or_system, (str, Path)):
        source = spec_or_system
    label = str(source) if source is not None else model.name
    heading = title or f"L-LNN reduced-order model: {label}"
    against = " · ".join(([f"compared with the true system <b>{_e(truth_name)}</b>"] if truth_name else [])
                         + ([f"validated on recorded data <b>{_e(data)}</b>"] if data is not None else []))
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    model_table = '<div class="kvgrid">' + "".join(
        f"<div><span>{k}</span><b>{v}</b></div>" for k, v in _model_rows(model, _source_info(source))) + "</div>"
    doc = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><meta name="viewport" content="width=device-width, initial-scale=1">
<title>{_e(heading)}</title><style>{_CSS}</style></head><body>
<header><div><h1>{_e(heading)}</h1>
<p>{against} · llnn-sym {_e(__version__)} · {stamp}</p></div></header>
<main>
<div class="cards">{cards}{mpc_card}</div>
<section id="model"><h2>Model</h2>{model_table}</section>
{data_html}
{truth_html}
{mpc_html}
{_steps_section(steps) if steps else ""}
<footer>Written by <code>llnn report</code>. Figures are PNG files next to this page.</footer>
</main></body></html>
"""
    path = out / REPORT_FILE
    path.write_text(doc)
    return path


# --------------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("spec", metavar="SPEC",
                        help="a run folder, pretrained:NAME, an exported ROM folder or truth:NAME")
    parser.add_argument("--out", required=True, type=Path, metavar="DIR", help="folder for report.html and PNGs")
    parser.add_argument("--truth", metavar="NAME",
                        help="true system, a built-in name or FILE.py[:FACTORY] (runs that file); default: "
                             "the system the run or ROM folder records (a user file must be named here)")
    parser.add_argument("--mpc", metavar="FILE.json",
                        help="output of `llnn mpc SPEC --scenario NAME --json [--plot P.png]` saved to a file")
    parser.add_argument("--data", metavar="FILE.npz",
                        help="recorded series (the .npz format of `llnn data`): a section replaying the model "
                             "on each from its first sample under its recorded force; without --truth, no "
                             "truth sections")
    parser.add_argument("--interpolation", choices=INTERPOLATIONS, default="cubic",
                        help="with --data: the force between samples (default cubic spline)")
    parser.add_argument("--starts", type=int, default=64, help="Newton starts for the equilibria (default 64)")
    parser.add_argument("--resolution", type=int, default=61, help="energy grid points per axis (default 61)")


def main(args: argparse.Namespace) -> int:
    path = write_report(args.spec, args.out, truth=args.truth, mpc=args.mpc, starts=args.starts,
                        resolution=args.resolution, data=args.data, interpolation=args.interpolation)
    print(f"wrote {path}")
    return 0
