"""Mechanical systems to reduce: the paper's benchmarks and finite-element structures.

``benchmarks``  two-dof, five-dof and duffing-N (the paper's Appendix A)
``beam``        a von Karman finite-element beam, ``beam-N`` (clamped-clamped) and
                ``cantilever-N`` with N elements
``user``        user-defined systems: ``FILE.py[:FACTORY]`` (runs the user's file)
``registry``    :func:`get_system`: any of them by name
"""
from .beam import Beam
from .benchmarks import SYSTEMS, chain_matrix, duffing_chain, five_dof, two_dof
from .registry import get_system
from .user import UserSystemError, is_user_spec

__all__ = ["Beam", "SYSTEMS", "chain_matrix", "duffing_chain", "five_dof", "get_system", "is_user_spec", "two_dof",
           "UserSystemError"]
