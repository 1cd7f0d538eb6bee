"""User-defined systems: a Python file whose factory returns a :class:`MechanicalSystem`.

A user system is named by a SPEC that contains ``.py``:

    path/to/file.py          the factory ``make()`` of that file (:data:`DEFAULT_FACTORY`)
    path/to/file.py:NAME     the factory ``NAME()`` of that file

Loading it runs the file: the user's own code, by design, and only for a name that is
explicitly such a file (:func:`is_user_spec`); a built-in name never imports anything.
Nothing read from a run folder, a ROM folder or a dataset leads here on its own: a command
loads a user file only when its ``--system`` (or the config it is given) names it.
"""
from __future__ import annotations

import hashlib
import importlib.util
import sys
import traceback
from pathlib import Path

from ..errors import UserError
from ..mechanics import MechanicalSystem

#: The factory a SPEC without ``:NAME`` calls.
DEFAULT_FACTORY = "make"


class UserSystemError(UserError):
    """A user system file that is missing, fails to import, or has no valid factory."""


def is_user_spec(spec: str) -> bool:
    """Whether ``spec`` names a user file (``FILE.py`` or ``FILE.py:NAME``) rather than a built-in system."""
    return str(spec).endswith(".py") or ".py:" in str(spec)


def split_spec(spec: str) -> tuple[Path, str]:
    """``"dir/f.py:build"`` -> ``(Path("dir/f.py"), "build")``; ``"dir/f.py"`` -> factory ``make``."""
    spec = str(spec)
    if spec.endswith(".py"):
        return Path(spec), DEFAULT_FACTORY
    path, _, factory = spec.rpartition(":")
    if not path.endswith(".py") or not factory.isidentifier():
        raise UserSystemError(f"system {spec!r}: expected FILE.py or FILE.py:FACTORY (a Python name)")
    return Path(path), factory


def resolve_spec(spec: str, base: Path | str | None = None) -> str:
    """``spec`` with its file made absolute, relative paths taken from ``base`` (default: the
    working directory); a built-in name is returned as it is."""
    if not is_user_spec(spec):
        return spec
    path, factory = split_spec(spec)
    if not path.is_absolute():
        path = Path(base or Path.cwd()) / path
    return f"{path.resolve()}:{factory}"


def spec_sha256(spec: str) -> str:
    """sha256 of the user file a SPEC names (recorded in a dataset's meta)."""
    path, _ = split_spec(spec)
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError as exc:
        raise UserSystemError(f"system file {path}: {exc.strerror or exc}") from None


def load_user_system(spec: str, **params) -> MechanicalSystem:
    """Import the file a SPEC names and call its factory with ``params``.

    Raises
    ------
    UserSystemError
        The file does not exist; importing it raises (the message gives the file and line);
        it has no callable factory of that name; the factory raises or returns something
        other than a :class:`MechanicalSystem`.
    """
    path, factory = split_spec(spec)
    if not path.is_file():
        raise UserSystemError(f"system file {path} does not exist (from --system / data.system {spec!r})")
    module = _import(path.resolve())
    make = getattr(module, factory, None)
    if not callable(make):
        have = sorted(k for k, v in vars(module).items() if callable(v) and not k.startswith("_")
                      and getattr(v, "__module__", None) == module.__name__)
        raise UserSystemError(f"system file {path} has no factory function {factory!r} "
                              f"(its functions: {', '.join(have) or 'none'}); name one as {path}:NAME")
    try:
        system = make(**params)
    except Exception as exc:  # the user's code: report it with its place, whatever it raised
        raise UserSystemError(f"{path}:{factory}() raised {_where(exc, path)}") from None
    if not isinstance(system, MechanicalSystem):
        raise UserSystemError(f"{path}:{factory}() returned {type(system).__name__}, expected a "
                              "llnn_sym.MechanicalSystem")
    return system


def _import(path: Path):
    """Execute the file as a fresh module (one per file, not kept in ``sys.modules``)."""
    name = "llnn_user_system_" + hashlib.sha256(str(path).encode()).hexdigest()[:12]
    module_spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(module_spec)
    sys.modules[name] = module  # dataclasses and pickling look the module up while it executes
    try:
        module_spec.loader.exec_module(module)
    except SyntaxError as exc:
        raise UserSystemError(f"system file {path}, line {exc.lineno}: syntax error: {exc.msg}") from None
    except Exception as exc:  # the user's code, whatever it raised
        raise UserSystemError(f"importing system file {path} raised {_where(exc, path)}") from None
    finally:
        sys.modules.pop(name, None)
    return module


def _where(exc: BaseException, path: Path) -> str:
    """``"ValueError: msg (at FILE, line L)"`` with the last frame of the traceback in ``path``."""
    frames = [f for f in traceback.extract_tb(exc.__traceback__) if Path(f.filename) == path.resolve()]
    place = f" (at {path}, line {frames[-1].lineno})" if frames else ""
    return f"{type(exc).__name__}: {exc}{place}"
