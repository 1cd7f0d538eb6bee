"""Training sweeps: one config over a grid of overrides, each run a job of one CPU.

:func:`plan` turns ``CONFIG`` and ``--grid TABLE.KEY=V1,V2,...`` options into
:class:`SweepRun` s, one per point of the grid's Cartesian product (the first ``--grid``
varies slowest), each with its resolved config and its run folder ``OUT/NAME``, NAME
the point (``seed=0,lambda=0.05``; a key's table is named where two keys share a name,
``data.seed=0,train.seed=1``). Every config is checked (:func:`plan`), and every existing run
folder (:func:`run_sweep`), before any run starts. :func:`run_sweep` runs them with :func:`training.executor.map_jobs`
(Ray tasks or local processes): a finished run folder (its metrics.json has a stop
reason) is reused, a partial one (a checkpoint, no stop reason) resumed, so an
interrupted sweep reruns with the same command. The results are one row per run;
:func:`best_run` names the run of the lowest score the trainer selects on (the
validation rollout error with ``train.rollout_seconds`` > 0, else the validation loss).

Torch-free on import: the trainer is imported inside the jobs.
"""
from __future__ import annotations

import csv
import dataclasses
import io
import itertools
import json
import os
import re
import tomllib
from collections.abc import Callable, Sequence
from pathlib import Path

from llnn_sym.errors import ConfigError, UserError
from llnn_sym.folders import check_writable_folder

from . import run_folder as rf
from .config import RunConfig, load_config, parse_value, split_assignment
from .executor import map_jobs

#: the metrics.json fields of a row
ROW_METRICS = ("epochs", "best_epoch", "selected_on", "best_val_loss", "best_val_rollout", "train_seconds",
               "stop_reason")
#: the [train] keys that define the validation loss (val_loss scores compare only where they agree)
LOSS_KEYS = ("lambda", "normalize", "scale", "projection", "pod", "pod_inner")


@dataclasses.dataclass(frozen=True)
class SweepRun:
    """One run of a sweep: what to train and where.

    Attributes
    ----------
    name : str
        The run folder's name.
    run_dir : str
        Absolute path of the run folder.
    config : RunConfig
        The resolved config of the run.
    data : str or None
        A dataset file (every node must see it), or None to generate the config's [data] set.
    point : dict
        The grid values of the run, ``{"train.seed": 0, ...}`` (the table's columns).
    """

    name: str
    run_dir: str
    config: RunConfig
    data: str | None = None
    point: dict = dataclasses.field(default_factory=dict)


def parse_grid(items: Sequence[str]) -> dict[str, list]:
    """``["train.seed=0,1,2"]`` -> ``{"train.seed": [0, 1, 2]}``.

    The values are typed as ``--set`` values are (:func:`training.config.parse_value`):
    the whole list is read as a TOML array when it is one (``"a,b"`` strings, nested
    arrays), else each comma-separated value on its own (``two-dof,five-dof``).

    Raises
    ------
    ConfigError
        A malformed option, an empty or repeated value, a key given twice.
    """
    grid: dict[str, list] = {}
    for item in items:
        table, key, raw = split_assignment(item, "--grid", "V1,V2,..., e.g. train.seed=0,1,2")
        name = f"{table}.{key}"
        try:
            values = tomllib.loads(f"v = [{raw}]")["v"]
        except tomllib.TOMLDecodeError:
            values = [parse_value(v.strip()) for v in raw.split(",")]
        if not values or any(v == "" for v in values):
            raise ConfigError(f"--grid {item!r}: expected comma-separated values, e.g. train.seed=0,1,2")
        if len({json.dumps(v) for v in values}) < len(values):
            raise ConfigError(f"--grid {item!r}: a value is repeated")
        if name in grid:
            raise ConfigError(f"--grid {name} is given twice; give all its values in one option")
        grid[name] = values
    return grid


def grid_points(grid: dict[str, list]) -> list[dict]:
    """The Cartesian product of the grid, the first key varying slowest."""
    keys = list(grid)
    return [dict(zip(keys, values)) for values in itertools.product(*grid.values())]


def run_name(point: dict) -> str:
    """The run folder name of a grid point, e.g. ``seed=0,lambda=0.05``, safe for file systems.

    A key is its name without the table unless two keys of the point share that name.
    Characters other than letters, digits and ``._+-=,`` become ``_``.
    """
    if not point:
        return "base"
    short = [key.split(".", 1)[1] for key in point]
    parts = []
    for key, name in zip(point, short):
        label = name if short.count(name) == 1 else key
        parts.append(f"{label}={_text(point[key])}")
    return re.sub(r"[^A-Za-z0-9._+=,-]", "_", ",".join(parts))


def _text(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return value
    return json.dumps(value, separators=(",", ":")) if isinstance(value, (list, dict)) else repr(value)


def plan(config: str | Path, grid: Sequence[str], out: str | Path, overrides: Sequence[str] = (),
         data: str | Path | None = None) -> list[SweepRun]:
    """The runs of ``config`` over ``grid``, every config and existing run folder checked.

    Parameters
    ----------
    config : path
        Training config TOML.
    grid : sequence of str
        ``TABLE.KEY=V1,V2,...`` options (:func:`parse_grid`).
    out : path
        The sweep folder: run folders ``OUT/NAME``, the results ``OUT/sweep.csv``, ``.json``.
    overrides : sequence of str
        ``--set TABLE.KEY=VALUE`` for every run; a key may not also be a grid key.
    data : path, optional
        A dataset file for every run (default: each run generates its config's [data] set).

    Raises
    ------
    UserError
        A bad grid, override or config (naming the option or key), or two points with one
        folder name. (:func:`run_sweep` checks the existing run folders.)
    """
    points = grid_points(parse_grid(grid))
    fixed = {"{}.{}".format(*split_assignment(item, "--set", "VALUE, e.g. train.lr=1e-3")[:2]) for item in overrides}
    both = sorted(fixed & set(points[0]))
    if both:
        raise ConfigError(f"{', '.join(both)} is given both in --set and in --grid; give it in one")
    out = check_writable_folder(out, "sweep folder").absolute()
    if data is not None and not Path(data).is_file():
        raise UserError(f"--data {data}: no such dataset file")
    runs, seen = [], {}
    for point in points:
        name = run_name(point)
        if name in seen:
            raise UserError(f"grid points {seen[name]} and {point} both give the run folder name {name!r}")
        seen[name] = point
        cfg = load_config(config, overrides, point)
        runs.append(SweepRun(name, str(out / name), cfg, None if data is None else str(Path(data).absolute()),
                             point))
    return runs


def finished(run_dir: str | Path) -> bool:
    """Whether ``run_dir`` holds a finished run (metrics.json with a stop reason)."""
    path = Path(run_dir) / rf.METRICS
    try:
        return bool(json.loads(path.read_text()).get("stop_reason"))
    except (OSError, ValueError, AttributeError):
        return False


def check_reusable(run: SweepRun) -> None:
    """Refuse a finished run folder of another config than ``run``'s.

    Raises
    ------
    UserError
        Naming the folder: it would neither be retrained nor match the sweep.
    """
    if finished(run.run_dir) and rf.read_config(run.run_dir).to_dict() != run.config.to_dict():
        raise UserError(f"{run.run_dir} holds a finished run of another config than run {run.name} "
                        "(the config changed?); move it away or use another output folder")


def train_or_reuse(run: SweepRun) -> str:
    """Train ``run`` unless finished: ``"reused"``, ``"resumed"`` (from its checkpoint) or ``"trained"``."""
    from .datasets import load_dataset
    from .trainer import train

    check_reusable(run)
    if finished(run.run_dir):
        return "reused"
    resume = (Path(run.run_dir) / rf.RESUME).is_file()
    data = load_dataset(run.data, n=run.config.model.n) if run.data else None
    train(run.config, run.run_dir, data, resume=resume, progress=False)
    return "resumed" if resume else "trained"


def train_job(run: SweepRun) -> dict:
    """The job of one run (one torch thread): train or reuse it, and its table row.

    A :class:`UserError` of the run (a diverged training, a checkpoint that cannot be
    resumed) is its row's ``error``, status ``failed``; the other runs go on.
    """
    import torch

    torch.set_num_threads(1)
    try:
        status = train_or_reuse(run)
    except UserError as exc:
        return dict(run=run.name, **run.point, status="failed", error=str(exc), run_dir=run.run_dir)
    metrics = json.loads((Path(run.run_dir) / rf.METRICS).read_text())
    row = dict(run=run.name, **run.point, status=status, score=score(metrics),
               **{k: metrics.get(k) for k in ROW_METRICS}, run_dir=run.run_dir)
    return row


def score(metrics: dict) -> float | None:
    """The score a run's weights were selected on: best_val_rollout, else best_val_loss."""
    rollout = metrics.get("best_val_rollout")
    return rollout if rollout is not None else metrics.get("best_val_loss")


def run_sweep(runs: Sequence[SweepRun], *, workers: int | None = None, ray: str | None = None,
              log: Callable[[str], None] = print) -> list[dict]:
    """Run every :class:`SweepRun` as one job (:func:`train_job`); the rows in the runs' order.

    ``workers`` and ``ray`` as in :func:`training.executor.map_jobs`; ``log`` gets one line
    per finished run.
    """
    for run in runs:
        check_reusable(run)

    counter = itertools.count(1)

    def done(index, row):
        what = (f"score {_number(row['score'])} ({row['selected_on']}), {row['epochs']} epochs, "
                f"{row['train_seconds']:.0f} s" if row["status"] != "failed" else row["error"])
        log(f"[{next(counter)}/{len(runs)}] {row['run']}: {row['status']}, {what}")

    return map_jobs(train_job, runs, workers=workers, ray=ray, on_done=done)


def best_run(runs: Sequence[SweepRun], rows: Sequence[dict]) -> tuple[str | None, str]:
    """The name of the run of the lowest score, and what the score is (or why no run is best).

    Scores are compared only between runs that select on the same score, and validation
    losses only between runs of one loss (the same [data] and :data:`LOSS_KEYS`): a
    validation loss weighted by another ``train.lambda`` is another number.
    """
    ok = [(run, row) for run, row in zip(runs, rows) if row["status"] != "failed" and row["score"] is not None]
    if not ok:
        return None, "no run has a finite validation score"
    selected = {row["selected_on"] for _, row in ok}
    if len(selected) > 1:
        return None, f"the runs select on different scores ({', '.join(sorted(selected))})"
    (on,) = selected
    if on == "val_loss":
        losses = {json.dumps([run.config.to_dict()["data"], {k: run.config.to_dict()["train"][k] for k in LOSS_KEYS}],
                             sort_keys=True) for run, _ in ok}
        if len(losses) > 1:
            return None, ("validation losses of different [data] or train." + ", train.".join(LOSS_KEYS)
                          + " are not comparable; set train.rollout_seconds > 0 to select on the rollout error")
    name = min(ok, key=lambda pair: pair[1]["score"])[1]["run"]
    return name, on


def format_table(rows: Sequence[dict], keys: Sequence[str], best: str | None) -> str:
    """A text table of the rows (``keys``: the grid columns); the best run marked ``*``."""
    header = ["run", *keys, "status", "score", "best epoch", "epochs", "train s"]
    lines = []
    for row in rows:
        failed = row["status"] == "failed"
        lines.append([("* " if row["run"] == best else "  ") + row["run"], *(_text(row[k]) for k in keys),
                      row["status"], "—" if failed else _number(row["score"]),
                      *(("—", "—", "—") if failed else
                        (str(row["best_epoch"]), str(row["epochs"]), f"{row['train_seconds']:.0f}"))])
    widths = [max(len(h), *(len(line[i]) for line in lines)) for i, h in enumerate(header)]
    widths[0] = max(widths[0], len(header[0]) + 2)
    fmt = lambda cells: "  ".join(c.ljust(w) for c, w in zip(cells, widths)).rstrip()  # noqa: E731
    return "\n".join([fmt(["  " + header[0], *header[1:]]), *(fmt(line) for line in lines)]) + "\n"


def write_results(out: str | Path, rows: Sequence[dict], keys: Sequence[str], best: str | None,
                  best_on: str) -> tuple[Path, Path]:
    """``OUT/sweep.csv`` (one row per run) and ``OUT/sweep.json`` (the rows, the best run)."""
    out = Path(out)
    columns = ["run", *keys, "status", "score", *ROW_METRICS, "run_dir", "error"]
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=columns, extrasaction="ignore")
    writer.writeheader()
    writer.writerows({"error": "", **row} for row in rows)
    doc = dict(best=best, best_selected_on=best_on if best else None, no_best_reason=None if best else best_on,
               grid=list(keys), runs=list(rows))
    paths = out / "sweep.csv", out / "sweep.json"
    for path, text in zip(paths, (buffer.getvalue(), json.dumps(doc, indent=2) + "\n")):
        _write_atomic(path, text)
    return paths


def _number(x) -> str:
    return "—" if x is None else f"{x:.4g}"


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(text)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise UserError(f"cannot write {path}: {exc.strerror or exc}") from None
