"""llnn-sym: Latent-Lagrangian NN reduced-order models as native CasADi expressions.

Importable without torch. The public API:

- :class:`MechanicalSystem`, :class:`ConstantDamping`, :class:`RayleighDamping`, :class:`Mirror`
  (a structure's mirror symmetry, ``train.mirror``)
- benchmark systems: :func:`two_dof`, :func:`five_dof`, :func:`duffing_chain`, :func:`get_system`
- learned ROMs: :func:`rom_from_arrays`, :func:`rom_from_run`, :func:`load_rom`, :func:`rom_functions`,
  :func:`load_compiled` (a ROM folder's C library, compiled by us into a per-user cache, checked), :func:`compiled_system`
  (the ROM whose functions are that library's, differentiable)
- integration: :func:`simulate`, :class:`Trajectory`, :func:`discretize` (equilibria,
  linearization and comparison live in ``llnn_sym.equilibria``, ``llnn_sym.linearize``
  and ``llnn_sym.compare``, which import python-control and scipy)
- control: :class:`llnn_sym.mpc.MPC`, :func:`llnn_sym.closed_loop.run_closed_loop` and the
  scenarios, :mod:`llnn_sym.adapters` (do-mpc, acados); not imported here (python-control)
"""
from .errors import ConfigError, DatasetError, ModelFolderError, UserError
from .mechanics import ConstantDamping, MechanicalSystem, Mirror, RayleighDamping
from .rom import load_rom, rom_from_arrays, rom_from_run, rom_functions
from .rom_folder import compiled_system, load_compiled
from .integrate import Trajectory, discretize, simulate
from .systems import duffing_chain, five_dof, get_system, two_dof

__version__ = "0.1.0"

__all__ = [
    "ConfigError",
    "ConstantDamping",
    "DatasetError",
    "MechanicalSystem",
    "Mirror",
    "ModelFolderError",
    "RayleighDamping",
    "Trajectory",
    "UserError",
    "__version__",
    "compiled_system",
    "discretize",
    "duffing_chain",
    "five_dof",
    "get_system",
    "load_compiled",
    "load_rom",
    "rom_from_arrays",
    "rom_from_run",
    "rom_functions",
    "simulate",
    "two_dof",
]
