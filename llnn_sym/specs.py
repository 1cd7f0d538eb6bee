"""Where a model comes from: the SPEC strings every command accepts.

``pretrained:NAME``  a trained run shipped inside the package (``llnn_sym/pretrained/NAME``)
``truth:NAME``       a true benchmark system (``two-dof``, ``five-dof``, ``duffing-N``)
``PATH``             a run folder (``model.safetensors`` + ``config.toml``) or an exported
                     ROM folder (``rom.json``)
"""
from __future__ import annotations

from pathlib import Path


from .errors import ModelFolderError, UserError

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
