"""
The cells of a sweep and how one cell runs: a training cell is exactly one ``python -m sb3_dpc.run`` run (its
command line, its RL Zoo run folder), a model-error cell one (task, confounding, seed) of the
``python -m sb3_dpc.model_error`` grid (its row set).

A cell's folder ``<sweep>/cells/<cell_id>/`` holds ``cell.log`` (everything the cell printed), the run folders
(``logs/<algo>/<env_id>_1/`` for a training cell) and, once the cell has finished, ``complete.json`` (its row). A
folder without ``complete.json`` is an interrupted or failed cell: it is cleared and the cell runs again.
"""

import contextlib
import json
import os
import shlex
import shutil
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
import yaml

from sb3_dpc.utils import atomic_write_json

CELL_KINDS: tuple[str, ...] = ("train", "model_error")
COMPLETE_FILE = "complete.json"
LOG_FILE = "cell.log"
RUN_LOG_FOLDER = "logs"


@dataclass(frozen=True)
class Cell:
    """
    One independent unit of a sweep.

    :param cell_id: the cell's name, unique in its sweep (names its folder and its row)
    :param kind: "train" (a ``python -m sb3_dpc.run`` run) or "model_error" (a cell of the model-error grid)
    :param spec: what the cell runs: for "train" ``{"argv": [...]}`` (the run's arguments without ``-f``), for
        "model_error" the keyword arguments of :func:`sb3_dpc.model_error.run_benchmark` for one task, confounding
        and seed
    :param labels: what the rows are grouped by (``env``, ``algo``, ``seed``, ``variant``; or ``task``,
        ``confounding``, ``seed``)
    :param threads: torch threads of the cell
    """

    cell_id: str
    kind: str
    spec: dict[str, Any]
    labels: dict[str, Any] = field(default_factory=dict)
    threads: int = 1

    def __post_init__(self) -> None:
        if self.kind not in CELL_KINDS:
            raise ValueError(f"cell kind must be one of {CELL_KINDS}, got {self.kind!r}")
        if not self.cell_id or "/" in self.cell_id or self.cell_id.startswith("."):
            raise ValueError(f"a cell id must be a non-empty file name, got {self.cell_id!r}")

    def to_dict(self) -> dict[str, Any]:
        """The cell as JSON-able data (what the grid spec stores)."""
        return asdict(self)


def cell_folder(sweep_folder: str | os.PathLike[str], cell_id: str) -> Path:
    """``<sweep>/cells/<cell_id>``."""
    return Path(sweep_folder) / "cells" / cell_id


def completed_row(sweep_folder: str | os.PathLike[str], cell_id: str) -> dict[str, Any] | None:
    """The row of a finished cell (its ``complete.json``), or ``None`` when the cell has not finished."""
    marker = cell_folder(sweep_folder, cell_id) / COMPLETE_FILE
    return json.loads(marker.read_text()) if marker.exists() else None


def train_command(cell: Cell, folder: Path) -> list[str]:
    """The ``python -m sb3_dpc.run`` arguments of a training cell: its argv with ``-f`` set to the cell's folder."""
    return [*cell.spec["argv"], "-f", str(folder / RUN_LOG_FOLDER), "--threads", str(cell.threads)]


def _run_training(cell: Cell, folder: Path) -> dict[str, Any]:
    from sb3_dpc import run  # the run machinery, imported where the cell runs

    argv = train_command(cell, folder)
    try:
        status = run.main(argv)
    except SystemExit as exit_:  # bad input: the parser printed its one-line error to the log
        status = exit_.code if isinstance(exit_.code, int) else 1
    if status != 0:
        raise RuntimeError(f"python -m sb3_dpc.run exited with status {status}: {_last_line(folder / LOG_FILE)}")
    (run_path,) = (path.parent.parent for path in (folder / RUN_LOG_FOLDER).glob("*/*/*/args.yml"))
    timing = json.loads((run_path / "timing.json").read_text())
    planned = yaml.safe_load(next(run_path.glob("*/config.yml")).read_text())["n_timesteps"]
    if timing["n_timesteps"] < planned:  # Ctrl-C inside the run: the run saved its agent, the cell is not finished
        raise KeyboardInterrupt(f"{run_path} stopped at {timing['n_timesteps']} of {planned} steps")
    result: dict[str, Any] = {
        "run": str(run_path.relative_to(folder.parent.parent)),
        "command": "python -m sb3_dpc.run " + shlex.join(argv),
    }
    evaluations_file = run_path / "evaluations.npz"
    if evaluations_file.exists():
        evaluations = np.load(evaluations_file)
        returns = evaluations["results"].mean(axis=1)
        result["timesteps"] = [int(step) for step in evaluations["timesteps"]]
        result["deployed_return"] = [float(value) for value in returns]
        result["final_deployed_return"] = float(returns[-1])
    result["timing"] = timing
    return result


def _run_model_error(cell: Cell) -> dict[str, Any]:
    from sb3_dpc.model_error import run_benchmark

    return {"rows": run_benchmark(**cell.spec, progress=False)}


def _last_line(path: Path) -> str:
    lines = [line.strip() for line in path.read_text().splitlines() if line.strip()] if path.exists() else []
    return lines[-1] if lines else "(no output)"


def execute_cell(cell: Cell, sweep_folder: str | os.PathLike[str], attempt: int = 1) -> dict[str, Any]:
    """
    Run one cell in this process and return its row; a finished cell writes ``complete.json`` (the row) last.

    A cell folder left by an interrupted or failed attempt is cleared first. An error inside the cell does not
    propagate: the row has ``status: "failed"`` and ``error`` (the traceback is in ``cell.log``).

    :param cell: the cell
    :param sweep_folder: the sweep's results folder (every worker must see it: a shared filesystem on a cluster)
    :param attempt: which attempt at the cell this is (1 for the first), written into the row
    """
    folder = cell_folder(sweep_folder, cell.cell_id)
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    th.set_num_threads(cell.threads)
    row: dict[str, Any] = {
        "cell": cell.cell_id,
        "kind": cell.kind,
        **cell.labels,
        "host": os.uname().nodename,
        "pid": os.getpid(),
        "attempt": attempt,
    }
    start = time.perf_counter()
    with open(folder / LOG_FILE, "w", buffering=1) as log, contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
        try:
            result = _run_training(cell, folder) if cell.kind == "train" else _run_model_error(cell)
        except Exception as error:  # reported in the row; the sweep carries on with the other cells
            traceback.print_exc(file=log)
            row.update(status="failed", error=f"{type(error).__name__}: {error}")
        else:
            row.update(status="done", **result)
    row["cell_seconds"] = time.perf_counter() - start
    if row["status"] == "done":
        atomic_write_json(folder / COMPLETE_FILE, row)
    return row
