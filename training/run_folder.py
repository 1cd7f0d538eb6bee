"""A training run folder and its files, every write atomic (temporary file + ``os.replace``).

RUN_DIR/
  config.toml        the fully resolved :class:`training.config.RunConfig`
  model.safetensors  the weights of :func:`training.model.weight_arrays` (float64, numpy-readable)
  metrics.json       summary of the run (best epoch, losses, alpha, beta, stop reason, timing)
  history.csv        one row per epoch
  resume.pt          torch.save of model, optimizer, scheduler, RNG state, epoch and history

A reader never sees a half-written file: an interrupted run keeps its previous
complete versions.
"""
from __future__ import annotations

import csv
import io
import json
import os
import tomllib
import uuid
from pathlib import Path

import numpy as np

from llnn_sym.errors import ModelFolderError
from llnn_sym.specs import resolve_run_dir

from .config import RunConfig, config_from_dict

CONFIG, WEIGHTS, METRICS, HISTORY, RESUME = (
    "config.toml", "model.safetensors", "metrics.json", "history.csv", "resume.pt"
)


def atomic_write(path: Path, write) -> None:
    """Call ``write(file_object)`` on a temporary binary file next to ``path``, then rename it."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with open(tmp, "xb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_config(run_dir: Path, cfg: RunConfig) -> None:
    atomic_write(run_dir / CONFIG, lambda fh: fh.write(cfg.to_toml().encode()))


def write_weights(run_dir: Path, arrays: dict[str, np.ndarray], metadata: dict[str, str]) -> None:
    """model.safetensors from plain float64 arrays (no torch needed to read it)."""
    from safetensors.numpy import save

    blob = save({k: np.array(v, dtype=np.float64, order="C") for k, v in arrays.items()}, metadata)
    atomic_write(run_dir / WEIGHTS, lambda fh: fh.write(blob))


def write_metrics(run_dir: Path, metrics: dict) -> None:
    text = json.dumps(metrics, indent=2, sort_keys=True) + "\n"
    atomic_write(run_dir / METRICS, lambda fh: fh.write(text.encode()))


def write_history(run_dir: Path, rows: list[dict]) -> None:
    buf = io.StringIO()
    if rows:
        writer = csv.DictWriter(buf, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    atomic_write(run_dir / HISTORY, lambda fh: fh.write(buf.getvalue().encode()))


def write_resume(run_dir: Path, state: dict) -> None:
    import torch

    atomic_write(run_dir / RESUME, lambda fh: torch.save(state, fh))


def read_resume(run_dir: Path) -> dict:
    import torch

    path = Path(run_dir) / RESUME
    if not path.is_file():
        raise ModelFolderError(f"cannot resume: {path} does not exist (no checkpoint written yet)")
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # a corrupt or foreign file: torch raises many kinds
        raise ModelFolderError(f"cannot resume: {path} is not a readable checkpoint ({exc})") from None


def read_config(run_dir) -> RunConfig:
    """The resolved config of a run folder (or ``pretrained:NAME``)."""
    path = resolve_run_dir(run_dir) / CONFIG
    try:
        doc = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ModelFolderError(f"{path} is not a readable TOML file ({exc})") from None
    return config_from_dict(doc, source=str(path))


def read_weights(run_dir) -> dict[str, np.ndarray]:
    """The float64 arrays of a run folder's model.safetensors (torch-free)."""
    from safetensors.numpy import load_file

    path = resolve_run_dir(run_dir) / WEIGHTS
    try:
        return load_file(str(path))
    except Exception as exc:  # safetensors raises its own error types
        raise ModelFolderError(f"{path} is not a readable safetensors file ({exc})") from None


def load_model(run_dir, dtype=None):
    """The trained :class:`training.model.LLNN` of a run folder, in float64 by default.

    Returns
    -------
    model : LLNN
    cfg : RunConfig
    """
    import torch

    from .model import LLNN, load_weight_arrays

    cfg = read_config(run_dir)
    model = LLNN(cfg.model).to(dtype or torch.float64)
    load_weight_arrays(model, read_weights(run_dir))
    return model.eval(), cfg
