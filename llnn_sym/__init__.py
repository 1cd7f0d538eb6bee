"""llnn-sym: Latent-Lagrangian NN reduced-order models as native CasADi expressions.

Importable without torch. The public API:

- :class:`MechanicalSystem`, :class:`ConstantDamping`, :class:`RayleighDamping`
- benchmark systems: :func:`two_dof`, :func:`five_dof`, :func:`duffing_chain`, :func:`get_system`
"""
from .errors import ConfigError, DatasetError, ModelFolderError, UserError
from .mechanics import ConstantDamping, MechanicalSystem, RayleighDamping
from .systems import duffing_chain, five_dof, get_system, two_dof

__version__ = "0.1.0"

__all__ = [
    "ConfigError",
    "ConstantDamping",
    "DatasetError",
    "MechanicalSystem",
    "ModelFolderError",
    "RayleighDamping",
    "UserError",
    "__version__",
    "duffing_chain",
    "five_dof",
    "get_system",
    "two_dof",
]
