"""
Where a sweep stands, as a folder of rows: a copy of its ``grid.json`` and one row per cell that has started, its
finished row (``complete.json``) or, for a training cell still running or stopped before it finished, its row so far
(``"status": "partial"``, with ``last_error`` when its last attempt failed, :func:`sb3_dpc.experiments.cells.row_so_far`);
a cell without a run folder keeps its failed row, if any. The snapshot is small (no run folders) and reads as a sweep:
``python -m sb3_dpc.report`` reports its finished rows and lists the partial ones, ``benchmarks/same_seed_table.py``
reads every row. Nothing in the sweep is written, so a snapshot can be taken while its cells train.
"""

import json
import os
from pathlib import Path
from typing import Any

from sb3_dpc.experiments.cells import Cell, row_so_far
from sb3_dpc.experiments.sweep import GRID_FILE, ROWS_FOLDER, read_grid
from sb3_dpc.utils import atomic_write_json


def snapshot(sweep: str | os.PathLike[str], dest: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """
    Write the snapshot of ``sweep`` to ``dest`` (``grid.json``, ``rows/<cell_id>.json``) and return its rows. An
    earlier snapshot of the same sweep in ``dest`` is brought up to date (its rows replaced, those of cells that have
    no row now removed).

    :raises ValueError: ``sweep`` is not a sweep folder, ``dest`` is the sweep itself or inside it, or ``dest`` holds
        another grid
    """
    sweep, dest = Path(sweep).resolve(), Path(dest).resolve()
    if not (sweep / GRID_FILE).exists():
        raise ValueError(f"{sweep} is not a sweep folder (it needs {GRID_FILE}; python -m sb3_dpc.sweep writes one)")
    if dest == sweep or sweep in dest.parents:
        raise ValueError(f"the snapshot must go outside the sweep, got {dest} for the sweep {sweep}")
    grid = read_grid(sweep)
    if (dest / GRID_FILE).exists() and read_grid(dest) != grid:
        raise ValueError(f"{dest} holds another grid (command: {read_grid(dest)['command']}); give another folder")
    rows = []
    for cell in [Cell(**spec) for spec in grid["cells"]]:
        written = sweep / ROWS_FOLDER / f"{cell.cell_id}.json"  # a done or failed row
        last = json.loads(written.read_text()) if written.exists() else None
        row = row_so_far(cell, sweep) if cell.kind == "train" else None
        if row is not None and row["status"] == "partial" and last is not None and last["status"] == "failed":
            row["last_error"] = last["error"]  # the attempt that stopped it; the next run continues the cell
        if row is not None or last is not None:
            rows.append(row if row is not None else last)
    (dest / ROWS_FOLDER).mkdir(parents=True, exist_ok=True)
    atomic_write_json(dest / GRID_FILE, grid)
    for row in rows:
        atomic_write_json(dest / ROWS_FOLDER / f"{row['cell']}.json", row)
    written = {f"{row['cell']}.json" for row in rows}
    for stale in (dest / ROWS_FOLDER).glob("*.json"):
        if stale.name not in written:
            stale.unlink()
    return rows
