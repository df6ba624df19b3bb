"""
The cells of a sweep and how one cell runs: a training cell is exactly one ``python -m sb3_dpc.run`` run (its
command line, its RL Zoo run folder), a model-error cell one (task, confounding, seed) of the
``python -m sb3_dpc.model_error`` grid (its row set).

A cell's folder ``<sweep>/cells/<cell_id>/`` holds ``cell.log`` (everything the cell printed), the run folders
(``logs/<algo>/<env_id>_1/`` for a training cell) and, once the cell has finished, ``complete.json`` (its row). A
folder without ``complete.json`` is an interrupted or failed cell: it is cleared and the cell runs again, except a
training cell whose run saved checkpoints with their replay buffers (``--save-freq K --save-replay-buffer``): it
continues from its latest complete checkpoint (``-i rl_model_<k>_steps.zip -n <the steps left>``, the RL Zoo's
continued run, in ``logs/<algo>/<env_id>_2/``), and its row joins the runs' evaluations and timing at the
checkpoints they continued from (:func:`resume_point`); and a training cell whose run finished but was stopped before
its row was written: the row is built from the run, nothing trains again.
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

from sb3_dpc.utils import atomic_write_json
from sb3_dpc.zoo.callbacks import PARTIAL
from sb3_dpc.zoo.layout import CHECKPOINT_PREFIX, RunFolder, checkpoint_steps, companion_steps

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


def run_chain(folder: Path) -> list[RunFolder]:
    """A training cell's run folders in the order they ran (``<env_id>_1``, then the runs that continued it)."""
    runs = [RunFolder(path.parent.parent, path.parent.name) for path in (folder / RUN_LOG_FOLDER).glob("*/*/*/args.yml")]
    return sorted(runs, key=lambda run: int(run.path.name.rsplit("_", 1)[1]))


def _start_step(run: RunFolder) -> int:
    """The env step a run started at: 0, or the checkpoint it continued (``-i rl_model_<k>_steps.zip``)."""
    trained = run.read_args().get("trained_agent")
    return 0 if trained is None else checkpoint_steps(trained) or 0


def _planned_end(run: RunFolder) -> int:
    """The env step a run was to end at (its start and its ``n_timesteps``)."""
    return _start_step(run) + run.read_config()["n_timesteps"]


def _finished(run: RunFolder) -> bool:
    """Whether the run trained all its steps and saved (``timing.json`` is written last, also by a Ctrl-C'd run)."""
    if not run.timing_file.exists():
        return False
    return json.loads(run.timing_file.read_text())["n_timesteps"] >= run.read_config()["n_timesteps"]


def _usable_checkpoint(run: RunFolder) -> int | None:
    """
    The run's latest checkpoint a continuation can start from: before the run's last step, the agent with its replay
    buffer, its timing and (with ``normalize``) its VecNormalize statistics, and every evaluation up to its step in
    ``evaluations.npz`` (evaluations and checkpoints fall on multiples of their frequencies, continued runs too).
    """
    if not run.config_file.exists() or not run.checkpoints():  # killed before its first checkpoint
        return None
    config, start, end = run.read_config(), _start_step(run), _planned_end(run)
    every = max(config["eval_freq"] // config["n_envs"], 1) * config["n_envs"] if config["eval_freq"] > 0 else 0
    evaluations = run.path / "evaluations.npz"
    evaluated = int(np.load(evaluations)["timesteps"].max()) if evaluations.exists() else -1
    for steps in reversed(run.checkpoints()):
        replay_buffer, vecnormalize = run.companion_files(run.checkpoint_file(steps))
        files = [run.checkpoint_file(steps), replay_buffer, run.checkpoint_file(steps, "timing_", "json")]
        files += [vecnormalize] if config.get("normalize") else []
        last_evaluation = (steps // every) * every if every else 0  # the last evaluation due at or before the checkpoint
        evaluations_kept = last_evaluation <= start or evaluated >= last_evaluation
        if start < steps < end and evaluations_kept and all(path.exists() for path in files):
            return steps
    return None


def _remove_stale_files(run: RunFolder) -> None:
    """
    Remove what a run killed while writing left (no process writes there now): staged files (``.<name>.partial<suffix>``,
    the best model's ``.partial/`` folder, ``*.tmp``) and a checkpoint's companions (replay buffer, timing,
    VecNormalize) whose agent zip, moved into place last, never landed.
    """
    staged = [run.path / PARTIAL]
    for where in (run.path, run.params_dir):
        staged += [*where.glob(f".*{PARTIAL}*"), *where.glob("*.tmp")]
    for companion in run.path.glob(f"{CHECKPOINT_PREFIX}_*_steps.*"):
        steps = companion_steps(companion)
        if steps is not None and not run.checkpoint_file(steps).exists():
            staged.append(companion)
    for stale in staged:
        if stale.is_dir():
            shutil.rmtree(stale)
        elif stale.exists():
            stale.unlink()


def resume_point(folder: Path) -> tuple[RunFolder, int] | None:
    """
    Where an interrupted training cell continues: the latest run of its chain with a usable checkpoint and that
    checkpoint's step; the runs after it (interrupted before any checkpoint of their own) are removed. A chain whose
    last run finished (the cell was stopped before writing its row) gives that run and its last step: nothing is left
    to train. ``None`` when no run has a checkpoint to continue from (the cell starts again). What a run killed while
    writing left is removed (:func:`_remove_stale_files`).
    """
    runs = run_chain(folder)
    for run in runs:
        _remove_stale_files(run)
    if runs and runs[-1].config_file.exists() and _finished(runs[-1]):
        return runs[-1], _planned_end(runs[-1])
    for index in reversed(range(len(runs))):
        steps = _usable_checkpoint(runs[index])
        if steps is not None:
            for later in runs[index + 1 :]:
                shutil.rmtree(later.path)
            return runs[index], steps
    return None


#: the ``python -m sb3_dpc.run`` flags a continued run takes over from the cell's argv (the rest is the saved run's)
CONTINUED_FLAGS: dict[str, str] = {
    "seed": "--seed", "save_freq": "--save-freq", "verbose": "--verbose", "log_interval": "--log-interval",
    "n_eval_envs": "--n-eval-envs", "vec_env": "--vec-env", "device": "--device", "tensorboard_log": "-tb",
}  # fmt: skip


def continue_command(cell: Cell, folder: Path, run: RunFolder, steps: int) -> list[str]:
    """The ``python -m sb3_dpc.run`` arguments that continue ``run`` from its checkpoint at ``steps`` to the cell's
    planned env steps."""
    from sb3_dpc.run import make_parser

    parser = make_parser()
    given = parser.parse_args(cell.spec["argv"])
    argv = ["-i", str(run.checkpoint_file(steps)), "-n", str(_planned_end(run) - steps), "--save-replay-buffer"]
    for dest, flag in CONTINUED_FLAGS.items():
        if getattr(given, dest) != parser.get_default(dest) or dest == "seed":
            argv += [flag, str(getattr(given, dest))]
    if not given.progress:
        argv.append("--no-progress")
    return [*argv, "-f", str(folder / RUN_LOG_FOLDER), "--threads", str(cell.threads)]


def _run_training(cell: Cell, folder: Path, resume: tuple[RunFolder, int] | None = None) -> dict[str, Any]:
    from sb3_dpc import run  # the run machinery, imported where the cell runs

    if resume is None or resume[1] < _planned_end(resume[0]):  # else: trained, stopped before its row was written
        argv = train_command(cell, folder) if resume is None else continue_command(cell, folder, *resume)
        try:
            status = run.main(argv)
        except SystemExit as exit_:  # bad input: the parser printed its one-line error to the log
            status = exit_.code if isinstance(exit_.code, int) else 1
        if status != 0:
            message = _last_line(folder / LOG_FILE)
            broken = None if resume is None else resume[0].checkpoint_file(resume[1])
            if broken is not None and any(str(path) in message for path in (broken, *resume[0].companion_files(broken))):
                # the checkpoint did not load (a crash mid-write): set aside, the next attempt passes it over
                broken.rename(broken.with_name(broken.name + ".unloadable"))
                message += f" ({broken.name} renamed to {broken.name}.unloadable: the next attempt goes back further)"
            raise RuntimeError(f"python -m sb3_dpc.run exited with status {status}: {message}")
    runs = run_chain(folder)
    timing = json.loads(runs[-1].timing_file.read_text())
    if not _finished(runs[-1]):  # Ctrl-C inside the run: the run saved its agent, the cell is not finished
        stopped = _start_step(runs[-1]) + timing["n_timesteps"]  # a continued run's timing counts its own steps
        raise KeyboardInterrupt(f"{runs[-1].path} stopped at step {stopped} of {_planned_end(runs[-1])}")
    return {**_run_names(cell, folder, runs), **_chain_results(runs, timing)}


def _run_names(cell: Cell, folder: Path, runs: list[RunFolder]) -> dict[str, Any]:
    """A training row's ``run`` (the chain's last run folder), ``command`` and, for a chain, ``continued_with``."""
    names: dict[str, Any] = {
        "run": str(runs[-1].path.relative_to(folder.parent.parent)),
        "command": "python -m sb3_dpc.run " + shlex.join(train_command(cell, folder)),
    }
    if len(runs) > 1:
        names["continued_with"] = [run.command_file.read_text().strip() for run in runs[1:]]
    return names


#: timing entries that add up over the runs of a chain
_ADDED_TIMING = ("wall_seconds", "n_timesteps", "model_fit_seconds", "rollout_seconds", "rollout_transitions",
                 "model_fits", "skipped_fits")  # fmt: skip


def _chain_evaluations(runs: list[RunFolder]) -> dict[str, Any]:
    """The deployed returns of a chain of runs: each run's up to the step the next one continued from, the last run's
    all (``timesteps``, ``deployed_return``, ``final_deployed_return``; empty without evaluations)."""
    starts = [_start_step(run) for run in runs]
    steps: list[int] = []
    returns: list[float] = []
    for run, start, end in zip(runs, starts, [*starts[1:], None], strict=True):
        evaluations_file = run.path / "evaluations.npz"
        if evaluations_file.exists():
            evaluations = np.load(evaluations_file)
            for step, value in zip(evaluations["timesteps"], evaluations["results"].mean(axis=1), strict=True):
                if start < step and (end is None or step <= end):
                    steps.append(int(step))
                    returns.append(float(value))
    return dict(timesteps=steps, deployed_return=returns, final_deployed_return=returns[-1]) if steps else {}


def _chain_timing(runs: list[RunFolder], last_timing: dict[str, Any]) -> dict[str, Any]:
    """
    The timing of a chain of runs: each run's up to the checkpoint the next one continued from (its
    ``rl_model_timing_<k>_steps.json`` there) and ``last_timing`` for the last run; one run: ``last_timing``.
    """
    if len(runs) == 1:
        return last_timing
    starts = [_start_step(run) for run in runs]
    timings = [
        json.loads(run.checkpoint_file(end, "timing_", "json").read_text()) for run, end in zip(runs, starts[1:], strict=False)
    ]
    timings.append(last_timing)
    timing: dict[str, Any] = {key: sum(t[key] for t in timings) for key in _ADDED_TIMING if key in last_timing}
    if "kstep_errors" in last_timing:
        timing["kstep_errors"] = [entry for t in timings for entry in t["kstep_errors"]]
    timing["segments"] = [  # each with the machine it ran on (None: a run from before timings recorded it)
        {"run": run.path.name, "from": start, "to": start + t["n_timesteps"], "wall_seconds": t["wall_seconds"],
         "machine": t.get("machine")}
        for run, start, t in zip(runs, starts, timings, strict=True)
    ]  # fmt: skip
    return timing


def _chain_results(runs: list[RunFolder], last_timing: dict[str, Any]) -> dict[str, Any]:
    """The evaluations and the timing of a chain of runs whose last run's timing is ``last_timing``."""
    return {**_chain_evaluations(runs), "timing": _chain_timing(runs, last_timing)}


def _latest_timing(run: RunFolder) -> dict[str, Any] | None:
    """A run's latest timing: its ``timing.json`` (finished or stopped), else its latest checkpoint's; ``None``: none."""
    if run.timing_file.exists():
        return json.loads(run.timing_file.read_text())
    timed = [steps for steps in run.checkpoints() if run.checkpoint_file(steps, "timing_", "json").exists()]
    return json.loads(run.checkpoint_file(timed[-1], "timing_", "json").read_text()) if timed else None


def row_so_far(cell: Cell, sweep_folder: str | os.PathLike[str]) -> dict[str, Any] | None:
    """
    The row of a training cell where it stands, finished or not: its finished row (``complete.json``), else a row
    with ``status: "partial"`` read from its run folders while they train or after they stopped: their evaluations
    (each run's up to the step the next one continued from, :func:`_chain_evaluations`), the timing to the latest one
    saved (``timing.json`` of a stopped or finished run, else the latest checkpoint's; a run killed before its first
    checkpoint adds nothing), and ``trained_to``, the latest env step either shows; ``None`` when the cell has no run
    folder yet.

    :raises ValueError: not a training cell
    """
    if cell.kind != "train":
        raise ValueError(f"only a training cell has a row so far, {cell.cell_id} is a {cell.kind} cell")
    row = completed_row(sweep_folder, cell.cell_id)
    if row is not None:
        return row
    folder = cell_folder(sweep_folder, cell.cell_id)
    runs = [run for run in run_chain(folder) if run.command_file.exists()] if folder.exists() else []  # written last
    if not runs:
        return None
    row = {"cell": cell.cell_id, "kind": cell.kind, **cell.labels, "status": "partial", **_run_names(cell, folder, runs)}
    row.update(_chain_evaluations(runs))
    trained_to = row["timesteps"][-1] if "timesteps" in row else 0
    last_timing = _latest_timing(runs[-1])
    timed = runs
    if last_timing is None and len(runs) > 1:  # the last run has saved nothing yet: the chain to where it continued
        timed, start = runs[:-1], _start_step(runs[-1])
        last_timing = json.loads(timed[-1].checkpoint_file(start, "timing_", "json").read_text())
    if last_timing is not None:
        row["timing"] = _chain_timing(timed, last_timing)
        trained_to = max(trained_to, _start_step(timed[-1]) + last_timing["n_timesteps"])
    row["trained_to"] = trained_to
    return row


def _run_model_error(cell: Cell) -> dict[str, Any]:
    from sb3_dpc.model_error import run_benchmark

    return {"rows": run_benchmark(**cell.spec, progress=False)}


def _last_line(path: Path) -> str:
    lines = [line.strip() for line in path.read_text().splitlines() if line.strip()] if path.exists() else []
    return lines[-1] if lines else "(no output)"


def execute_cell(cell: Cell, sweep_folder: str | os.PathLike[str], attempt: int = 1) -> dict[str, Any]:
    """
    Run one cell in this process and return its row; a finished cell writes ``complete.json`` (the row) last.

    A cell folder left by an interrupted or failed attempt is cleared first, unless it is a training cell with a
    checkpoint to continue from (:func:`resume_point`). An error inside the cell does not propagate: the row has
    ``status: "failed"`` and ``error`` (the traceback is in ``cell.log``).

    :param cell: the cell
    :param sweep_folder: the sweep's results folder (every worker must see it: a shared filesystem on a cluster)
    :param attempt: which attempt at the cell this is (1 for the first), written into the row
    """
    folder = cell_folder(sweep_folder, cell.cell_id)
    resume = resume_point(folder) if cell.kind == "train" and folder.exists() else None
    if resume is None:
        shutil.rmtree(folder, ignore_errors=True)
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
    if resume is not None:
        row["continued_from"] = resume[1]
    mode = "w" if resume is None else "a"  # a continued cell keeps the log of its earlier attempts
    with open(folder / LOG_FILE, mode, buffering=1) as log, contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
        if resume is not None:
            print(f"continuing {resume[0].path.name} from step {resume[1]} (attempt {attempt})")
        try:
            result = _run_training(cell, folder, resume) if cell.kind == "train" else _run_model_error(cell)
        except Exception as error:  # reported in the row; the sweep carries on with the other cells
            traceback.print_exc(file=log)
            row.update(status="failed", error=f"{type(error).__name__}: {error}")
        else:
            row.update(status="done", **result)
    row["cell_seconds"] = time.perf_counter() - start
    if row["status"] == "done":
        atomic_write_json(folder / COMPLETE_FILE, row)
    return row
