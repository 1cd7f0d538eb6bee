"""Where a model comes from: the SPEC strings every command accepts.

``pretrained:NAME``  a trained run shipped inside the package (``llnn_sym/pretrained/NAME``)
``truth:NAME``       a true system: built-in (``two-dof``, ``five-dof``, ``duffing-N``, ...) or
                     a user file ``truth:FILE.py[:FACTORY]`` (runs that file)
``PATH``             a run folder (``model.safetensors`` + ``config.toml``) or an exported
                     ROM folder (``rom.json``)

:func:`truth_for` picks the true system a command compares a model with: the one the
user names, else the one the model's run or ROM folder records, never one chosen by n.
"""
from __future__ import annotations

import json
import tomllib
from pathlib import Path

from .errors import ModelFolderError, UserError
from .systems.user import is_user_spec, resolve_spec

PRETRAINED_DIR = Path(__file__).parent / "pretrained"


def pretrained_names() -> list[str]:
    """Names of the shipped pretrained runs."""
    if not PRETRAINED_DIR.is_dir():
        return []
    return sorted(p.name for p in PRETRAINED_DIR.iterdir() if (p / "model.safetensors").is_file())


def resolve_run_dir(spec: str | Path) -> Path:
    """The run folder a SPEC names (``pretrained:NAME`` or a path), checked to exist.

    Raises
    ------
    UserError
        For an unknown pretrained name, a missing folder, or a folder without
        ``model.safetensors`` and ``config.toml``.
    """
    spec = str(spec)
    if spec.startswith("pretrained:"):
        name = spec.split(":", 1)[1]
        path = PRETRAINED_DIR / name
        if not (path / "model.safetensors").is_file():
            have = ", ".join(pretrained_names()) or "none shipped in this installation"
            raise UserError(f"unknown pretrained model {name!r} (available: {have})")
        return path
    if spec.startswith("truth:"):
        raise UserError(f"{spec} is a true system, not a trained run folder")
    path = Path(spec)
    if not path.is_dir():
        raise UserError(f"run folder {path} does not exist")
    for required in ("model.safetensors", "config.toml"):
        if not (path / required).is_file():
            raise ModelFolderError(f"{path} is not a run folder: {required} is missing")
    return path


def load_model(spec: str | Path, sym: str = "MX"):
    """The :class:`~llnn_sym.mechanics.MechanicalSystem` a SPEC names.

    ``truth:NAME`` gives the true benchmark system (in SX, whatever ``sym``);
    a run folder, ``pretrained:NAME`` or an exported ROM folder gives the ROM
    (``llnn_sym.rom.load_rom``, in ``sym``), whose ``params`` hold the training
    normalization ``q_shift`` and ``q_scale``: it sets the default search box of
    :func:`llnn_sym.equilibria.equilibria`.

    Raises
    ------
    UserError
        For an unknown true system or a folder that is neither a run nor a ROM.
    """
    spec = str(spec)
    if spec.startswith("truth:"):
        from .systems import get_system

        try:
            return get_system(spec.split(":", 1)[1])
        except ValueError as exc:
            raise UserError(f"{spec}: {exc}") from None
    from . import rom  # the neural-network rebuild; imported only when a ROM is asked for

    return rom.load_rom(spec, sym)


def recorded_system(spec: str | Path) -> str:
    """The true system a run folder (its config's ``data.system``) or a ROM folder (rom.json's
    ``system``) records, ``""`` if none; reads data only, never imports a user file."""
    path = Path(str(spec))
    try:
        if not str(spec).startswith("pretrained:") and (path / "rom.json").is_file():
            return str(json.loads((path / "rom.json").read_text()).get("system") or "")
        doc = tomllib.loads((resolve_run_dir(spec) / "config.toml").read_text())
    except (OSError, UnicodeDecodeError, ValueError):  # the loader reports a damaged folder
        return ""
    data = doc.get("data")
    return str(data.get("system") or "") if isinstance(data, dict) else ""


def truth_for(explicit: str | None, recorded: str, source: str, flag: str = "--system") -> str:
    """The true system to compare a model from ``source`` with.

    Parameters
    ----------
    explicit : str or None
        What the user named (``flag``): a built-in name or ``FILE.py[:FACTORY]``, a relative
        file taken from the working directory.
    recorded : str
        What the model's folder records (:func:`recorded_system`, ``""``: nothing).
    source : str
        The model's SPEC, for messages.

    Raises
    ------
    UserError
        Both given and different (naming both); neither given; or only a recorded user
        file: a folder never runs code on its own, so that file must be named explicitly.
    """
    if explicit:
        name = resolve_spec(explicit)
        if recorded and recorded != name:
            shown = explicit if name == explicit else f"{explicit} ({name})"
            raise UserError(f"{flag} {shown} is not the system {source} was trained on, "
                            f"{recorded}; pass {flag} {recorded} or omit it")
        return name
    if not recorded:
        raise UserError(f"{source} records no true system (trained on a dataset without meta.system): "
                        f"name it with {flag} NAME or {flag} FILE.py[:FACTORY]")
    if is_user_spec(recorded):
        raise UserError(f"{source} was trained on the user system {recorded}; running that file is "
                        f"your decision: pass {flag} {recorded} to use it as the truth")
    return recorded
