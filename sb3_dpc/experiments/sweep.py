"""
Run a grid of cells (:mod:`sb3_dpc.experiments.cells`) as Ray tasks, one CPU each, and keep one results folder::

    <sweep>/
        grid.json               the grid spec: the command and every cell
        rows/<cell_id>.json     one row per cell ("status": "done" or "failed" with its "error")
        cells/<cell_id>/        the cell's folder: cell.log, its run folders, complete.json once finished
        sweep.log               one line per started / finished / failed / skipped cell

Embedded local Ray by default (``ray.init(num_cpus=workers)``); ``address`` joins a running Ray cluster (the
folder must then be on a filesystem every node sees); ``workers=1`` runs the cells one after the other in this
process, without Ray. Re-running a sweep skips its finished cells and restarts the others (a training cell with
checkpoints continues from its latest, see :mod:`sb3_dpc.experiments.cells`); ``retries`` re-runs a failed cell that
many more times.
"""

import json
import os
import shutil
import sys
import time
from collections.abc import Callable, Generator, Sequence
from pathlib import Path
from typing import Any, TextIO

from tqdm import tqdm

from sb3_dpc.experiments.cells import Cell, completed_row, execute_cell
from sb3_dpc.utils import atomic_write_json

GRID_FILE = "grid.json"
LOG_FILE = "sweep.log"
ROWS_FOLDER = "rows"


#: a cell runner: yields (cell, attempt, row) for each finished cell; ``True`` sent back re-queues that cell
Runner = Generator[tuple[Cell, int, dict[str, Any]], bool | None, None]


class SweepSpecError(ValueError):
    """The folder holds another grid, or the cells are not a valid grid."""


def write_grid(folder: Path, cells: Sequence[Cell], command: str) -> None:
    """
    Write ``grid.json``, or check that the folder's grid is this one, the same cells in any order (a sweep is resumed
    with its own grid, and in the order of its ``grid.json``).

    :raises SweepSpecError: duplicate cell ids, or a folder that holds a different grid
    """
    ids = [cell.cell_id for cell in cells]
    duplicates = sorted({cell_id for cell_id in ids if ids.count(cell_id) > 1})
    if duplicates:
        raise SweepSpecError(f"cell ids must be unique in a sweep; repeated: {duplicates}")
    grid_file = folder / GRID_FILE
    grid = {"command": command, "cells": [cell.to_dict() for cell in cells]}
    if grid_file.exists():
        saved = json.loads(grid_file.read_text())
        by_id = {cell["cell_id"]: cell for cell in grid["cells"]}
        if len(saved["cells"]) != len(by_id) or any(by_id.get(cell["cell_id"]) != cell for cell in saved["cells"]):
            raise SweepSpecError(
                f"{folder} holds another grid ({len(saved['cells'])} cells, command: {saved['command']}); "
                "resume it with the same arguments or give another --out"
            )
        return
    atomic_write_json(grid_file, grid)


def read_rows(folder: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """The rows of a sweep folder (``rows/*.json``), in the grid's cell order (rows of cells not in it last, by name)."""
    folder = Path(folder)
    order = {cell["cell_id"]: index for index, cell in enumerate(json.loads((folder / GRID_FILE).read_text())["cells"])}
    rows = [json.loads(path.read_text()) for path in sorted((folder / ROWS_FOLDER).glob("*.json"))]
    return sorted(rows, key=lambda row: order.get(row["cell"], len(order)))


def read_grid(folder: str | os.PathLike[str]) -> dict[str, Any]:
    """The sweep's ``grid.json`` (its command and cells)."""
    return json.loads((Path(folder) / GRID_FILE).read_text())


class SweepProgress:
    """
    Cells done / running / failed: a bar on a terminal, a line per finished cell otherwise; every line also goes to
    ``sweep.log``.

    :param total: cells in the sweep
    :param log_path: the sweep's log file
    :param stream: where the progress goes (default: standard error)
    :param enabled: ``False``: the log file only
    """

    def __init__(self, total: int, log_path: Path, stream: TextIO | None = None, enabled: bool = True):
        self.stream = stream or sys.stderr
        self.total, self.done, self.failed, self.running = total, 0, 0, 0
        self._log = open(log_path, "a", buffering=1)
        self._bar = None
        if enabled and self.stream.isatty():
            size = shutil.get_terminal_size()  # 80 x 24 where the terminal reports no size (tqdm would hide its bar)
            self._bar = tqdm(total=total, desc="sweep", unit="cell", file=self.stream, ncols=size.columns, nrows=size.lines)
        self._lines = enabled and self._bar is None

    def _write(self, line: str, show: bool) -> None:
        self._log.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {line}\n")
        if self._bar is not None:
            self._bar.set_postfix_str(f"done {self.done}, running {self.running}, failed {self.failed}")
            if show:
                self._bar.write(line, file=self.stream)
        elif self._lines and show:
            print(line, file=self.stream, flush=True)

    def skipped(self, cell_id: str) -> None:
        self.done += 1
        if self._bar is not None:
            self._bar.update()
        self._write(f"[{self.done + self.failed}/{self.total}] skip {cell_id}: complete.json in its folder", show=True)

    def deferred(self, cell_ids: list[str]) -> None:
        self._write(f"left for a later run (max_cells): {len(cell_ids)} cells, {', '.join(cell_ids)}", show=True)

    def started(self, cell: Cell, attempt: int) -> None:
        self.running += 1
        self._write(f"start {cell.cell_id}" + (f" (attempt {attempt})" if attempt > 1 else ""), show=False)

    def finished(self, row: dict[str, Any], final: bool) -> None:
        self.running -= 1
        if row["status"] == "done":
            self.done += 1
            result = f"final deployed return {row['final_deployed_return']:.2f}, " if "final_deployed_return" in row else ""
            continued = f", continued from step {row['continued_from']}" if "continued_from" in row else ""
            text = f"done {row['cell']} ({result}{row.get('cell_seconds', 0.0):.1f} s{continued})"
        elif final:
            self.failed += 1
            text = f"FAILED {row['cell']}: {row['error']}"
        else:
            text = f"failed {row['cell']} (attempt {row['attempt']}, retrying): {row['error']}"
        if final and self._bar is not None:
            self._bar.update()
        self._write(f"[{self.done + self.failed}/{self.total}] {text}", show=final or self._bar is None)

    def close(self) -> None:
        summary = f"sweep: {self.done} done, {self.failed} failed of {self.total} cells"
        self._write(summary, show=False)
        if self._bar is not None:
            self._bar.close()
        if self._bar is not None or self._lines:
            print(summary, file=self.stream, flush=True)
        self._log.close()


def _in_process(queue: list[tuple[Cell, int]], folder: Path, on_start: Callable[[Cell, int], None]) -> Runner:
    """Run the queued cells one after the other in this process; a ``True`` sent back re-queues the last cell."""
    while queue:
        cell, attempt = queue.pop(0)
        on_start(cell, attempt)
        if (yield cell, attempt, execute_cell(cell, folder, attempt)):
            queue.append((cell, attempt + 1))


def _on_ray(queue: list[tuple[Cell, int]], folder: Path, workers: int, on_start: Callable[[Cell, int], None]) -> Runner:
    """Run the queued cells as Ray tasks (one CPU each), at most ``workers`` at a time; as :func:`_in_process`."""
    import ray

    remote = ray.remote(num_cpus=1, max_retries=0)(execute_cell)
    pending: dict[Any, tuple[Cell, int]] = {}
    while queue or pending:
        while queue and len(pending) < workers:  # submit only what can run: "running" means running
            cell, attempt = queue.pop(0)
            pending[remote.remote(cell, str(folder), attempt)] = (cell, attempt)
            on_start(cell, attempt)
        (ready,), _ = ray.wait(list(pending), num_returns=1)
        cell, attempt = pending.pop(ready)
        try:
            row = ray.get(ready)
        except Exception as error:  # the worker died (killed, out of memory): the cell failed, the sweep goes on
            row = {"cell": cell.cell_id, "kind": cell.kind, **cell.labels, "attempt": attempt, "status": "failed"}
            row["error"] = f"{type(error).__name__}: {str(error).strip().splitlines()[-1]}"
        retry = yield cell, attempt, row
        if retry:
            queue.append((cell, attempt + 1))


def _start_ray(address: str | None, workers: int) -> tuple[int, bool]:
    """Connect to (or start) Ray; returns the number of concurrent cells and whether this call started Ray."""
    import ray

    started = not ray.is_initialized()
    if started:
        if address is None:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=address, log_to_driver=False)
    return max(int(ray.cluster_resources().get("CPU", 1)), 1), started


def run_sweep(
    cells: Sequence[Cell],
    folder: str | os.PathLike[str],
    workers: int | None = None,
    address: str | None = None,
    retries: int = 0,
    command: str = "",
    progress: bool = True,
    stream: TextIO | None = None,
    max_cells: int | None = None,
) -> list[dict[str, Any]]:
    """
    Run the cells that have not finished and write their rows; returns the rows of every cell that has one (grid
    order), except the cells ``max_cells`` leaves for later.

    :param cells: the grid
    :param folder: the sweep's results folder (created; an existing one is resumed)
    :param workers: cells at a time (default: the machine's cores, or the cluster's CPUs with ``address``); 1
        without ``address``: in this process, without Ray
    :param address: a running Ray cluster's address (``ray start --head`` prints it; "auto" finds a local one)
    :param retries: further attempts of a failed cell
    :param command: the command line, written to ``grid.json``
    :param progress: a bar on a terminal, a line per finished cell otherwise
    :param stream: where progress goes (default: standard error)
    :param max_cells: run at most this many of the unfinished cells (the first in grid order) and leave the others
        for a later call: a share of a long sweep sized to the time at hand (None: all)
    :raises SweepSpecError: see :func:`write_grid`
    """
    if workers is not None and workers < 1:
        raise SweepSpecError(f"workers must be >= 1, got {workers}")
    if max_cells is not None and max_cells < 1:
        raise SweepSpecError(f"max_cells must be >= 1 or None, got {max_cells}")
    if retries < 0:
        raise SweepSpecError(f"retries must be >= 0, got {retries}")
    folder = Path(folder).absolute()
    folder.mkdir(parents=True, exist_ok=True)
    write_grid(folder, cells, command)
    (folder / ROWS_FOLDER).mkdir(exist_ok=True)
    monitor = SweepProgress(len(cells), folder / LOG_FILE, stream, progress)
    todo = []
    for cell in cells:
        row = completed_row(folder, cell.cell_id)
        if row is None:
            todo.append((cell, 1))
        else:
            atomic_write_json(folder / ROWS_FOLDER / f"{cell.cell_id}.json", row)
            monitor.skipped(cell.cell_id)
    later = [cell.cell_id for cell, _ in todo[max_cells:]] if max_cells is not None else []
    if later:
        monitor.deferred(later)
        todo = todo[:max_cells]
    started = False
    try:
        if todo and (workers != 1 or address is not None):
            slots, started = _start_ray(address, workers or os.cpu_count() or 1)
            runner = _on_ray(todo, folder, min(workers or slots, slots), monitor.started)
        else:
            runner = _in_process(todo, folder, monitor.started)
        retry: bool | None = None
        while True:
            try:
                cell, attempt, row = runner.send(retry)
            except StopIteration:
                break
            retry = row["status"] == "failed" and attempt <= retries
            if not retry:
                atomic_write_json(folder / ROWS_FOLDER / f"{cell.cell_id}.json", row)
            monitor.finished(row, final=not retry)
    finally:
        monitor.close()
        if started:
            import ray

            ray.shutdown()
    deferred = set(later)
    return [row for row in read_rows(folder) if row["cell"] not in deferred]  # not a deferred cell's earlier failure
