"""
Where a sweep stands, as a folder of rows: a copy of its ``grid.json`` and one row per cell that has a row to show:
a finished cell's (``complete.json``), a failed one's, or, for a training cell with a run folder that has not
finished, its row so far (``"status": "partial"``, :func:`sb3_dpc.experiments.cells.row_so_far`; also a run that
finished but whose row the sweep was stopped before writing: its next run writes it), with ``last_error`` when its
last attempt failed and none has started since. A model-error cell shows only once it has finished or failed. The
snapshot is small (no run folders) and reads as a sweep: ``python -m sb3_dpc.report`` reports its finished rows and
lists the partial ones, ``benchmarks/same_seed_table.py`` reads every row. Nothing in the sweep is written, so a
snapshot can be taken while its cells train.
"""

import json
import os
from pathlib import Path
from typing import Any

from sb3_dpc.experiments.cells import Cell, cell_folder, completed_row, row_so_far, run_chain
from sb3_dpc.experiments.sweep import GRID_FILE, LOG_FILE, ROWS_FOLDER, read_grid
from sb3_dpc.utils import atomic_write_json


def _train_row(cell: Cell, sweep: Path, written: dict[str, Any] | None, written_at: float) -> dict[str, Any] | None:
    """A training cell's row so far, with ``last_error`` when its last attempt failed and none has started since."""
    for attempt in range(2):  # a run folder the sweep removes or creates while it is read: read the chain again
        try:
            row = row_so_far(cell, sweep)
            break
        except FileNotFoundError:
            if attempt == 1:
                raise
    if row is not None and row["status"] == "partial" and written is not None and written["status"] == "failed":
        runs = run_chain(cell_folder(sweep, cell.cell_id))
        if not runs or written_at >= max(run.args_file.stat().st_mtime for run in runs):
            row["last_error"] = written["error"]
    return row


def snapshot(sweep: str | os.PathLike[str], dest: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """
    Write the snapshot of ``sweep`` to ``dest`` (``grid.json``, ``rows/<cell_id>.json``) and return its rows. An
    earlier snapshot of the same sweep in ``dest`` is brought up to date (its rows replaced, those of cells that have
    no row now removed).

    :raises ValueError: ``sweep`` is not a sweep folder; ``dest`` is not a folder, is the sweep or inside it, is a
        sweep folder itself, or holds another grid
    """
    sweep, dest = Path(sweep).resolve(), Path(dest).resolve()
    if not (sweep / GRID_FILE).exists():
        raise ValueError(f"{sweep} is not a sweep folder (it needs {GRID_FILE}; python -m sb3_dpc.sweep writes one)")
    if dest == sweep or sweep in dest.parents:
        raise ValueError(f"the snapshot folder must be outside the sweep, got {dest} for the sweep {sweep}")
    if dest.exists() and not dest.is_dir():
        raise ValueError(f"the snapshot folder must be a folder, {dest} is a file")
    if (dest / "cells").exists() or (dest / LOG_FILE).exists():
        raise ValueError(f"{dest} is a sweep folder (it has cells/ or {LOG_FILE}): give an empty or snapshot folder")
    grid = read_grid(sweep)
    if (dest / GRID_FILE).exists() and read_grid(dest) != grid:
        raise ValueError(f"{dest} holds another grid (command: {read_grid(dest)['command']}); give another folder")
    rows = []
    for cell in [Cell(**spec) for spec in grid["cells"]]:
        path = sweep / ROWS_FOLDER / f"{cell.cell_id}.json"  # a done or failed row
        written = json.loads(path.read_text()) if path.exists() else None
        if cell.kind == "train":
            row = _train_row(cell, sweep, written, path.stat().st_mtime if written is not None else 0.0)
        else:  # a finished model-error cell whose row the sweep was stopped before writing has its complete.json
            row = completed_row(sweep, cell.cell_id)
        if row is not None or written is not None:
            rows.append(row if row is not None else written)
    (dest / ROWS_FOLDER).mkdir(parents=True, exist_ok=True)
    atomic_write_json(dest / GRID_FILE, grid)
    for row in rows:
        atomic_write_json(dest / ROWS_FOLDER / f"{row['cell']}.json", row)
    names = {f"{row['cell']}.json" for row in rows}
    for stale in (dest / ROWS_FOLDER).glob("*.json"):
        if stale.name not in names:
            stale.unlink()
    return rows
