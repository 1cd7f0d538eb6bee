"""A ROM next to its true system, by number: equilibria, modes, energies, responses.

``paper_case``        the paper's validation force and initial state (sections 4.1, 4.2)
``relative_errors``   Algorithm 2, step 20: per-DOF relative errors of a response
``Validation``        a case simulated on the ROM next to the truth's (or recorded) response
``compare``           equilibria matched in physical coordinates, modes at the stable ones
``energy_grids``      learned and true V(q) and T(0, qdot) on 2-D physical slices
``format_comparison`` the comparison as a plain-text table
``plot_energy_contours`` the paper's Figs. 6, 12, 13 as a PNG

Energies in physical coordinates come from the system itself: E, T, V of
``energy_function(lift(q, qdot))``, that is V(z(q)) and T(z(q), J_enc(q) qdot),
the identity map for the truth. A potential is defined up to a constant, so
the learned V is shifted to agree with the true V at the slice origin.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Callable

import casadi as ca
import numpy as np

from .equilibria import Equilibrium, default_region, equilibria
from .errors import UserError
from .limits import time_grid
from .integrate import Trajectory
from .linearize import Modes, linearize, modes
from .mechanics import MechanicalSystem

#: velocity half-range of the kinetic-energy contours
VELOCITY_HALF_RANGE = 2.0


# --------------------------------------------------------------------------- responses
@dataclasses.dataclass(frozen=True)
class Case:
    """A validation run: output grid, force u(t) -> (n,), physical initial state."""

    name: str
    t: np.ndarray
    force: Callable
    q0: np.ndarray
    qdot0: np.ndarray
    description: str = ""


@dataclasses.dataclass(frozen=True)
class Validation:
    """A validation case simulated on the ROM and on the truth (or recorded).

    Attributes
    ----------
    case : Case
    rom, truth : Trajectory
        On the case's grid, physical outputs ``y`` (N, 2n).
    e_q, e_qdot : (n,) ndarray
        Algorithm 2, step 20.
    """

    case: Case
    rom: Trajectory
    truth: Trajectory
    e_q: np.ndarray
    e_qdot: np.ndarray


def _two_dof_force(t):
    s = np.sin(2 * t) + np.sin(4 * t)
    return np.array([0.5 * s, s])


def _five_dof_force(t):
    return np.array([0 * t, 0 * t, 0 * t, 0 * t, sum(np.sin(2 * k * t) for k in range(1, 5))])


def paper_case(n: int, dt: float = 0.01, duration: float = 10.0) -> Case:
    """The paper's validation case for n physical DOFs (2: section 4.1, 5: section 4.2).

    two-dof: F1 = 0.5 (sin 2t + sin 4t), F2 = sin 2t + sin 4t, q0 = (0.3, 0.4);
    five-dof: F5 = sum_{k=1..4} sin(2kt) on DOF 5, q0 = (0.1, ..., 0.5); zero
    velocities, 10 s sampled every dt (a UserError unless 0 < dt <= duration and the
    grid fits :data:`llnn_sym.limits.MAX_SAMPLES`).
    """
    t = time_grid(duration, dt, "--case paper --dt")
    if n == 2:
        return Case("paper two-dof", t, _two_dof_force, np.array([0.3, 0.4]), np.zeros(2),
                    "paper section 4.1: F = (0.5, 1)(sin 2t + sin 4t), q0 = (0.3, 0.4)")
    if n == 5:
        return Case("paper five-dof", t, _five_dof_force, np.array([0.1, 0.2, 0.3, 0.4, 0.5]), np.zeros(5),
                    "paper section 4.2: F5 = sum_k=1..4 sin(2kt), q0 = (0.1, ..., 0.5)")
    raise UserError(f"--case paper: the paper has validation cases for n = 2 and n = 5, not n = {n}")


#: the built-in systems whose validation case is the paper's (section 4)
PAPER_CASES = {"two-dof": 2, "five-dof": 5, "duffing-5": 5}


def validation_case(system: str, n: int, dt: float = 0.01, duration: float = 10.0) -> Case:
    """The response a report validates on: the paper's case of ``two-dof`` and ``five-dof``
    (:func:`paper_case`); for any other system (n DOFs) F_i = sin 2t + sin 4t on every DOF,
    from rest."""
    if system in PAPER_CASES:
        return paper_case(PAPER_CASES[system], dt, duration)
    t = time_grid(duration, dt, "--dt")
    return Case(f"multi-sine {system}", t, lambda t_: np.full(n, np.sin(2 * t_) + np.sin(4 * t_)),
                np.zeros(n), np.zeros(n), "F_i = sin 2t + sin 4t on every DOF, from rest")


def relative_errors(traj: Trajectory, reference: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """Algorithm 2, step 20: ||q_i - q_i^ref|| / ||q_i^ref|| and the same for qdot_i, each (n,)."""
    if traj.y.shape != reference.y.shape:
        raise UserError(f"responses have shapes {traj.y.shape} and {reference.y.shape}")
    err = np.linalg.norm(traj.y - reference.y, axis=0) / np.linalg.norm(reference.y, axis=0)
    n = traj.u.shape[1]
    return err[:n], err[n:]


# --------------------------------------------------------------------------- equilibria and modes
@dataclasses.dataclass(frozen=True)
class Match:
    """A true equilibrium and the nearest ROM equilibrium (in physical q), if close enough.

    Attributes
    ----------
    truth : Equilibrium
    rom : Equilibrium or None
    distance : float
        Max-norm distance of their physical positions (inf if no ROM equilibrium).
    truth_modes, rom_modes : Modes or None
        At stable equilibria (both sides stable for the ROM's).
    """

    truth: Equilibrium
    rom: Equilibrium | None
    distance: float
    truth_modes: Modes | None
    rom_modes: Modes | None


@dataclasses.dataclass(frozen=True)
class Comparison:
    """Equilibria of a ROM matched to its truth's, and the ROM's unmatched ones."""

    rom_name: str
    truth_name: str
    u: np.ndarray
    matches: tuple[Match, ...]
    unmatched: tuple[Equilibrium, ...]

    def to_dict(self) -> dict:
        def modes_dict(md):
            return None if md is None else {"wn": md.wn.tolist(), "zeta": md.zeta.tolist()}

        return {
            "rom": self.rom_name,
            "truth": self.truth_name,
            "u": self.u.tolist(),
            "matches": [
                {"truth": m.truth.to_dict(), "rom": None if m.rom is None else m.rom.to_dict(),
                 "distance": m.distance, "truth_modes": modes_dict(m.truth_modes),
                 "rom_modes": modes_dict(m.rom_modes)}
                for m in self.matches
            ],
            "unmatched_rom": [e.to_dict() for e in self.unmatched],
        }


def _modes_at(system: MechanicalSystem, eq: Equilibrium) -> Modes:
    return modes(linearize(system, eq.x, eq.u)[0])


def compare(
    rom: MechanicalSystem,
    truth: MechanicalSystem,
    u=0.0,
    *,
    rom_region=None,
    truth_region=None,
    starts=64,
    match_tol: float | None = None,
) -> Comparison:
    """Equilibria of both systems under the same physical force, matched in physical q.

    Parameters
    ----------
    rom, truth : MechanicalSystem
        With the same number n of physical coordinates.
    u : float or (n,) array_like
        Constant physical force.
    rom_region, truth_region : search boxes (see :func:`llnn_sym.equilibria.equilibria`)
    starts : int
    match_tol : float, optional
        A ROM equilibrium matches a true one within this max-norm distance in q;
        default 5% of the widest side of the truth's search box.
    """
    if rom.n != truth.n:
        raise UserError(f"{rom.name} has n = {rom.n} physical coordinates, {truth.name} has {truth.n}")
    true_eqs = equilibria(truth, u, truth_region, starts)
    rom_eqs = equilibria(rom, u, rom_region, starts)
    lo, hi = truth_region if truth_region is not None else default_region(truth)
    tol = match_tol if match_tol is not None else 0.05 * float(np.max(np.asarray(hi) - np.asarray(lo)))
    free = list(rom_eqs)
    matches = []
    for te in true_eqs:
        dists = [float(np.max(np.abs(re.q - te.q))) for re in free]
        k = int(np.argmin(dists)) if dists else -1
        re = free.pop(k) if k >= 0 and dists[k] <= tol else None
        stable = te.stability == "stable"
        matches.append(Match(
            truth=te,
            rom=re,
            distance=dists[k] if re is not None else float("inf"),
            truth_modes=_modes_at(truth, te) if stable else None,
            rom_modes=_modes_at(rom, re) if stable and re is not None and re.stability == "stable" else None,
        ))
    return Comparison(rom.name, truth.name, np.broadcast_to(np.asarray(u, float), (truth.n,)).copy(),
                      tuple(matches), tuple(free))


def _vec(v) -> str:
    return "(" + ", ".join(f"{x:+.4f}" for x in v) + ")"


def format_comparison(c: Comparison) -> str:
    """Equilibria table, then natural frequencies and damping ratios at each stable one."""
    lines = [f"equilibria under u = {_vec(c.u)}: truth {c.truth_name} vs ROM {c.rom_name}", ""]
    lines.append(f"{'#':>2}  {'q truth':<28} {'class':<9} {'V':>9}   {'q ROM':<28} {'class':<9} "
                 f"{'V':>9} {'|dq|':>9}")
    for i, m in enumerate(c.matches):
        t = m.truth
        rom = (f"{_vec(m.rom.q):<28} {m.rom.stability:<9} {m.rom.V:9.4f} {m.distance:9.2e}"
               if m.rom else f"{'(none)':<28}")
        lines.append(f"{i:>2}  {_vec(t.q):<28} {t.stability:<9} {t.V:9.4f}   {rom}")
    for e in c.unmatched:
        lines.append(f"{'-':>2}  {'(none)':<28} {'':<9} {'':>9}   {_vec(e.q):<28} {e.stability:<9} {e.V:9.4f}")
    for i, m in enumerate(c.matches):
        if m.truth_modes is None:
            continue
        lines += ["", f"modes at equilibrium {i}, q = {_vec(m.truth.q)}",
                  f"  {'wn truth':>10} {'zeta truth':>10}   {'wn ROM':>10} {'zeta ROM':>10} {'dwn/wn':>9}"]
        tm, rm = m.truth_modes, m.rom_modes
        k_rom = 0 if rm is None else rm.wn.size
        for k in range(max(tm.wn.size, k_rom)):
            left = f"{tm.wn[k]:10.4f} {tm.zeta[k]:10.4f}" if k < tm.wn.size else " " * 21
            right = f"{rm.wn[k]:10.4f} {rm.zeta[k]:10.4f}" if k < k_rom else f"{'-':>10} {'-':>10}"
            rel = (f"{(rm.wn[k] - tm.wn[k]) / tm.wn[k]:+9.2%}" if k < k_rom and k < tm.wn.size else "")
            lines.append(f"  {left}   {right} {rel}")
    return "\n".join(lines)


# --------------------------------------------------------------------------- energies
@dataclasses.dataclass(frozen=True)
class EnergySlice:
    """Learned and true energies on one 2-D slice of physical coordinates (others zero).

    Attributes
    ----------
    dofs : (i, j) the two physical coordinates varied
    a, b : (k,) ndarray, grid values of positions i and j
    qdot_a, qdot_b : (k,) ndarray, grid values of velocities i and j
    V_true, V_rom : (k, k) ndarray, potential over positions (V_rom shifted, see module doc)
    T_true, T_rom : (k, k) ndarray, kinetic energy over velocities at q = 0
    """

    dofs: tuple[int, int]
    a: np.ndarray
    b: np.ndarray
    qdot_a: np.ndarray
    qdot_b: np.ndarray
    V_true: np.ndarray
    V_rom: np.ndarray
    T_true: np.ndarray
    T_rom: np.ndarray

    def relative_rms(self, which: str) -> float:
        """RMS of learned - true over RMS of true, for ``"V"`` or ``"T"``."""
        true, rom = getattr(self, f"{which}_true"), getattr(self, f"{which}_rom")
        return float(np.sqrt(np.mean((rom - true) ** 2)) / np.sqrt(np.mean((true - true.mean()) ** 2)))


def physical_energies(system: MechanicalSystem) -> ca.Function:
    """``energies(q, qdot) -> (T, V)`` in physical coordinates, via ``lift`` and ``energy``."""
    q, qd = system.S.sym("q", system.n), system.S.sym("qdot", system.n)
    _, T, V = system.energy_function(system.lift(q, qd))
    return ca.Function("physical_energies", [q, qd], [T, V], ["q", "qdot"], ["T", "V"])


def _on_grid(f: ca.Function, points_q, points_qd):
    T, V = f.map(points_q.shape[1])(points_q, points_qd)
    return np.array(T, float).ravel(), np.array(V, float).ravel()


#: most energy grid points per axis (MAX_RESOLUTION^2 evaluations per slice)
MAX_RESOLUTION = 2001


def energy_grids(
    rom: MechanicalSystem,
    truth: MechanicalSystem,
    box=None,
    *,
    slices=None,
    resolution: int = 61,
    velocity_half_range: float = VELOCITY_HALF_RANGE,
) -> list[EnergySlice]:
    """V(q) and T(0, qdot) of both systems on 2-D slices of the physical coordinates.

    Parameters
    ----------
    box : tuple (lower (n,), upper (n,)), optional
        Position range; default the ROM's training box q_shift +- 2 q_scale if
        known, else the truth's equilibrium search box.
    slices : list of (i, j), optional
        Default: (0, 1) for n = 2, consecutive pairs otherwise.
    resolution : int
        Grid points per axis, 2 to :data:`MAX_RESOLUTION`.
    """
    if not (isinstance(resolution, int) and 2 <= resolution <= MAX_RESOLUTION):
        raise UserError(f"resolution (energy grid points per axis) must be an integer in 2..{MAX_RESOLUTION}, "
                        f"got {resolution!r}")
    n = truth.n
    if box is None:
        if "q_shift" in rom.params and "q_scale" in rom.params:
            c, s = np.asarray(rom.params["q_shift"], float), np.abs(np.asarray(rom.params["q_scale"], float))
            box = (c - 2 * s, c + 2 * s)
        else:
            box = default_region(truth)
    lo, hi = (np.broadcast_to(np.asarray(v, float), (n,)) for v in box)
    slices = slices or [(i, i + 1) for i in range(n - 1)]
    f_true, f_rom = physical_energies(truth), physical_energies(rom)
    v = np.linspace(-velocity_half_range, velocity_half_range, resolution)
    out = []
    for i, j in slices:
        a, b = np.linspace(lo[i], hi[i], resolution), np.linspace(lo[j], hi[j], resolution)
        pts = np.zeros((n, resolution**2))
        pts[i], pts[j] = (g.ravel() for g in np.meshgrid(a, b, indexing="ij"))
        vel = np.zeros_like(pts)
        vel[i], vel[j] = (g.ravel() for g in np.meshgrid(v, v, indexing="ij"))
        zeros = np.zeros_like(pts)
        _, Vt = _on_grid(f_true, pts, zeros)
        _, Vr = _on_grid(f_rom, pts, zeros)
        Tt, _ = _on_grid(f_true, zeros, vel)
        Tr, _ = _on_grid(f_rom, zeros, vel)
        origin = np.zeros((n, 1))
        shift = float(f_rom(origin, origin)[1]) - float(f_true(origin, origin)[1])
        shape = (resolution, resolution)
        out.append(EnergySlice((i, j), a, b, v, v, Vt.reshape(shape), (Vr - shift).reshape(shape),
                               Tt.reshape(shape), Tr.reshape(shape)))
    return out


def plot_energy_contours(grids: list[EnergySlice], which: str, path, names=("truth", "ROM")) -> None:
    """Contours of true (top row) and learned (bottom row) ``which`` ("V" or "T") per slice."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(grids), figsize=(4 * len(grids), 7.5), squeeze=False)
    for col, g in enumerate(grids):
        x, y = (g.a, g.b) if which == "V" else (g.qdot_a, g.qdot_b)
        true, rom = getattr(g, f"{which}_true"), getattr(g, f"{which}_rom")
        levels = np.linspace(min(true.min(), rom.min()), max(true.max(), rom.max()), 25)
        for row, (data, label) in enumerate(zip((true, rom), names)):
            ax = axes[row, col]
            cs = ax.contour(x, y, data.T, levels=levels, cmap="viridis")
            ax.clabel(cs, cs.levels[::4], fontsize=7)
            sym = "q" if which == "V" else "qdot"
            ax.set_xlabel(f"{sym}{g.dofs[0] + 1}")
            ax.set_ylabel(f"{sym}{g.dofs[1] + 1}")
            ax.set_title(f"{which} {label}" + (f"  (rel. RMS {g.relative_rms(which):.3f})" if row else ""))
            ax.set_aspect("equal", adjustable="box")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)

