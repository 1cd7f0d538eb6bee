"""Displacement recovery of a ROM of a finite-element model: the mode-acceleration static correction.

A ROM's n-sized displacements decode(z) hold only what its m coordinates span. Under a load f the
modes it leaves out respond too, and below their frequencies they respond quasi-statically: the
mode-acceleration method adds that response, the residual flexibility

    R f = K0^-1 f - J0 (J0^T K0 J0)^-1 J0^T f,

K0 the FE model's linear stiffness at q = 0 and J0 the ROM decoder's Jacobian at its equilibrium
z0 = encode(0), to the decoded displacements: q ~ decode(z) + R f. R f is the linear static response
to f less the part the ROM's own static solution holds (K0-orthogonal to the span of J0), so a ROM
with it recovers the static deflection of a linear structure exactly, whatever the load's shape.

It helps where a load is felt beyond the ROM's coordinates below the frequencies of the modes they
leave out (a point load the training data did not have, a slow load); above them those modes
respond out of phase and the correction is wrong (benchmarks/RESULTS.md, "Floors": on beam-335 at
m = 8 out-of-band 18.8 -> 16.8 %, at m = 4, where that load is above the fifth mode, 106 -> 137 %).
"""
from __future__ import annotations

import casadi as ca
import numpy as np
import scipy.linalg
import scipy.sparse.linalg

from .mechanics import MechanicalSystem
from .structural import ConstantMassForm


class StaticCorrection:
    """``R f`` of a ROM ``rom`` of the finite-element model ``truth`` (see the module docstring).

    Parameters
    ----------
    truth : MechanicalSystem
        The full-order model (constant mass and damping; K0 from its potential at q = 0).
    rom : MechanicalSystem
        A ROM of it: an encoder and a decoder between its m coordinates and truth's n DOFs.

    Attributes
    ----------
    J0 : (n, m) ndarray
        The decoder's Jacobian at z0 = encode(0).
    """

    def __init__(self, truth: MechanicalSystem, rom: MechanicalSystem):
        if rom.encoder is None or rom.decoder is None:
            raise ValueError(f"StaticCorrection: {rom.name} has no encoder and decoder (not a ROM)")
        if rom.n != truth.m:
            raise ValueError(f"StaticCorrection: {rom.name} has n = {rom.n} physical DOFs, "
                             f"{truth.name} {truth.m}")
        K0 = ConstantMassForm.from_system(truth).linear_stiffness.tocsc()
        y, z = ca.SX.sym("q", rom.n), ca.SX.sym("z", rom.m)
        z0 = np.array(ca.Function("encode", [y], [rom.encoder(y)])(np.zeros(rom.n))).ravel()
        self.J0 = np.array(ca.Function("J0", [z], [ca.jacobian(rom.decoder(z), z)])(z0))
        self._K0 = scipy.sparse.linalg.splu(K0)
        self._Kr = scipy.linalg.cho_factor(self.J0.T @ (K0 @ self.J0))

    def __call__(self, f: np.ndarray) -> np.ndarray:
        """R f of loads f (..., n) -> (..., n)."""
        f = np.asarray(f, float)
        F = f.reshape(-1, f.shape[-1]).T  # (n, k)
        kept = self.J0 @ scipy.linalg.cho_solve(self._Kr, self.J0.T @ F)
        return (self._K0.solve(F) - kept).T.reshape(f.shape)
