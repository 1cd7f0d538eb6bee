"""A training run folder and its files, every checkpoint written as a whole folder at once.

RUN_DIR/
  config.toml        the fully resolved :class:`training.config.RunConfig`
  model.safetensors  the weights of :func:`training.model.weight_arrays` (float64, numpy-readable)
  metrics.json       summary of the run (best epoch, losses, alpha, beta, stop reason, timing)
  history.csv        one row per epoch
  resume.pt          model, optimizer, scheduler, RNG states, epoch and history: tensors,
                     numbers, strings, lists and dicts only, read with ``weights_only=True``

:func:`write_checkpoint` writes all five files into a temporary sibling folder that then
replaces RUN_DIR (``llnn_sym.folders.replacing_folder``): a reader, a kill or a failure at
any point leaves the previous complete checkpoint, and config.toml is only ever the
config of the checkpoint beside it. Loading a run folder runs no code it carries.
"""
from __future__ import annotations

import csv
import io
import json
import tomllib
from pathlib import Path

import numpy as np

from llnn_sym.errors import ModelFolderError
from llnn_sym.folders import replacing_folder
from llnn_sym.specs import resolve_run_dir

from .config import RunConfig, config_from_dict

CONFIG, WEIGHTS, METRICS, HISTORY, RESUME = (
    "config.toml", "model.safetensors", "metrics.json", "history.csv", "resume.pt"
)
#: marks a resume.pt as written by :func:`write_checkpoint`
RESUME_FORMAT = {"format": "llnn-sym resume", "format_version": 1}
_RESUME_KEYS = ("config", "data_fingerprint", "model", "optimizer", "scheduler", "shuffle_rng",
                "torch_rng", "numpy_rng", "epoch", "history", "best_weights")


def safetensors_bytes(arrays: dict[str, np.ndarray], metadata: dict[str, str]) -> bytes:
    """model.safetensors bytes of float64 arrays, the same bytes for the same arrays and metadata.

    The safetensors writer orders the metadata as its hash map does (differently from
    run to run); here the JSON header is rewritten with sorted keys, padded with spaces
    to a multiple of 8 bytes as the format allows. The data section is unchanged.
    """
    from safetensors.numpy import save

    blob = save({k: np.array(v, dtype=np.float64, order="C") for k, v in arrays.items()}, metadata)
    size = int.from_bytes(blob[:8], "little")
    header = json.dumps(json.loads(blob[8:8 + size]), sort_keys=True, separators=(",", ":")).encode()
    header += b" " * (-len(header) % 8)
    return len(header).to_bytes(8, "little") + header + blob[8 + size:]


def _history_csv(rows: list[dict]) -> bytes:
    buf = io.StringIO()
    if rows:
        columns = list(dict.fromkeys(k for row in rows for k in row))  # rows of a resumed older run may lack some
        writer = csv.DictWriter(buf, fieldnames=columns, restval="")
        writer.writeheader()
        writer.writerows(rows)
    return buf.getvalue().encode()


def _safe_resume(state: dict) -> dict:
    """``state`` with its numpy parts as tensors and plain numbers (``weights_only``-loadable)."""
    import torch

    kind, key, pos, has_gauss, gauss = state["numpy_rng"]
    return {
        **state,
        **RESUME_FORMAT,
        "numpy_rng": dict(kind=kind, key=torch.from_numpy(key.astype(np.int64)), pos=int(pos),
                          has_gauss=int(has_gauss), cached_gaussian=float(gauss)),
        "best_weights": None if state["best_weights"] is None
        else {k: torch.from_numpy(np.array(v, dtype=np.float64)) for k, v in state["best_weights"].items()},
        "history": [{k: v.item() if isinstance(v, np.generic) else v for k, v in row.items()}
                    for row in state["history"]],
    }


def write_checkpoint(run_dir: Path, cfg: RunConfig, weights: dict[str, np.ndarray], weights_metadata: dict,
                     history: list[dict], metrics: dict, resume: dict) -> None:
    """Replace ``run_dir`` by a complete checkpoint: config, weights, history, metrics, resume state.

    ``resume["numpy_rng"]`` is ``numpy.random.get_state()``; ``resume["best_weights"]``
    a dict of arrays or None.
    """
    import torch

    files = {
        CONFIG: cfg.to_toml().encode(),
        WEIGHTS: safetensors_bytes(weights, weights_metadata),
        HISTORY: _history_csv(history),
        METRICS: (json.dumps(metrics, indent=2, sort_keys=True) + "\n").encode(),
    }
    with replacing_folder(run_dir, owned=lambda name: name in (CONFIG, WEIGHTS, METRICS, HISTORY, RESUME),
                          what="run folder") as tmp:
        for name, data in files.items():
            (tmp / name).write_bytes(data)
        buffer = io.BytesIO()  # serialized in memory, so a full disk is an OSError of the write
        torch.save(_safe_resume(resume), buffer)
        (tmp / RESUME).write_bytes(buffer.getvalue())


def read_resume(run_dir: Path) -> dict:
    """The resume state of :func:`write_checkpoint`, loaded with ``weights_only=True``.

    Returns the state as it was given, ``numpy_rng`` as a ``numpy.random.set_state``
    tuple and ``best_weights`` as float64 arrays.

    Raises
    ------
    ModelFolderError
        If the file is missing, unreadable, holds anything but tensors and plain data
        (e.g. pickled objects of another program), or is not an llnn-sym checkpoint.
    """
    import torch

    path = Path(run_dir) / RESUME
    if not path.is_file():
        raise ModelFolderError(f"cannot resume: {path} does not exist (no checkpoint written yet)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # a corrupt or foreign file: torch raises many kinds
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ModelFolderError(
            f"cannot resume: {path} is not a checkpoint llnn-sym can read safely (it holds more than "
            f"tensors and plain data, or is damaged: {first}); train again without --resume") from None
    missing = [k for k in _RESUME_KEYS if k not in state] if isinstance(state, dict) else list(_RESUME_KEYS)
    if not isinstance(state, dict) or state.get("format") != RESUME_FORMAT["format"] or missing:
        raise ModelFolderError(f"cannot resume: {path} is not an llnn-sym checkpoint (format "
                               f"{state.get('format') if isinstance(state, dict) else type(state).__name__!r}"
                               f"{', lacks ' + ', '.join(missing) if missing else ''})")
    if state["format_version"] > RESUME_FORMAT["format_version"]:
        raise ModelFolderError(f"cannot resume: {path} has checkpoint format version "
                               f"{state['format_version']}, newer than this llnn-sym reads "
                               f"({RESUME_FORMAT['format_version']}); upgrade llnn-sym")
    rng = state["numpy_rng"]
    state["numpy_rng"] = (rng["kind"], rng["key"].numpy().astype(np.uint32), rng["pos"], rng["has_gauss"],
                          rng["cached_gaussian"])
    if state["best_weights"] is not None:
        state["best_weights"] = {k: v.numpy() for k, v in state["best_weights"].items()}
    return state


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
