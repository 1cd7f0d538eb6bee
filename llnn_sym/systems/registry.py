"""Every built-in system by name."""
from __future__ import annotations

from ..limits import MAX_CHAIN_DOFS
from ..mechanics import MechanicalSystem
from .beam import SUPPORTS, Beam
from .benchmarks import SYSTEMS, duffing_chain
from .user import is_user_spec, load_user_system

#: Name prefix -> builder of a system with an integer size: ``duffing-N`` (N masses),
#: ``beam-N`` (clamped-clamped, N elements) and ``cantilever-N`` (N elements).
SIZED = {
    "duffing": lambda size, **params: duffing_chain(size, **params),
    **{name: (lambda size, _s=support, **params: Beam(elements=size, support=_s, **params).system)
       for name, support in SUPPORTS.items()},
}


def get_system(name: str, **params) -> MechanicalSystem:
    """A system by name: built-in, or a user file.

    ``FILE.py`` or ``FILE.py:FACTORY`` (any name containing ``.py``) imports that file and
    returns what its factory (default ``make``) returns (:mod:`llnn_sym.systems.user`: this
    runs the user's code). Built-in names are ``two-dof``, ``five-dof``, ``duffing-N`` (a
    Duffing chain of N masses), ``beam-N`` (a clamped-clamped von Karman beam of N elements,
    n = 3(N - 1) DOFs) or ``cantilever-N`` (clamped-free, n = 3N). ``params`` go to the builder.

    Raises
    ------
    ValueError
        For an unknown name (the message lists the valid ones).
    UserSystemError
        For a user file that is missing, fails to import or has no valid factory.
    """
    if is_user_spec(name):
        return load_user_system(name, **params)
    if name in SYSTEMS:
        return SYSTEMS[name](**params)
    prefix, _, size = name.rpartition("-")
    if prefix in SIZED and size.isdigit():
        if int(size) > MAX_CHAIN_DOFS or (prefix == "duffing" and int(size) < 1):
            raise ValueError(f"{name}: the size must be 1 to {MAX_CHAIN_DOFS}, got {size}")
        return SIZED[prefix](int(size), **params)
    raise ValueError(
        f"unknown system {name!r}; expected one of {', '.join(SYSTEMS)}, "
        + ", ".join(f"{p}-N" for p in SIZED) + ", or a user file FILE.py[:FACTORY]"
    )
