"""
Run a grid of training runs or model-error cells as Ray tasks (one CPU each):

    python -m sb3_dpc.sweep train --env Linear --algo sac-dpc sac-mbpo --seeds 0 1 2 --preset cpu -n 2000 \\
        --out results/sweeps/linear
    python -m sb3_dpc.sweep model-error --task Linear --confounding paper --seeds 2 --n-steps 1000 --horizons 1 \\
        --out results/sweeps/linear_model_error

Each training cell is exactly ``python -m sb3_dpc.run`` with the cell's arguments (its run folder inside the
cell's folder); each model-error cell is the ``python -m sb3_dpc.model_error`` grid at one task, structure and
seed. Embedded local Ray on the machine's cores by default; ``--address`` joins a running cluster
(``ray start --head`` prints the address); ``--workers 1`` runs in this process without Ray. Re-running the same
command skips the finished cells. Exit status 0 when every cell is done, 1 when some failed, 2 on bad input.

    python -m sb3_dpc.sweep snapshot --out results/sweeps/linear --to results/sweeps/linear_so_far

writes where a sweep stands, while it runs or after it stopped: its grid and a row per started cell, an unfinished
training cell's row so far (``"status": "partial"``) among them (:mod:`sb3_dpc.experiments.snapshot`).
"""

import argparse
import shlex
import sys

from sb3_dpc.algos import ALGOS
from sb3_dpc.cli import OneLineArgumentParser, int_at_least, positive_int
from sb3_dpc.envs.confounding import CONFOUNDING_STRUCTURES
from sb3_dpc.experiments.cells import Cell
from sb3_dpc.experiments.grid import checkpoint_flags, model_error_cells, train_cells
from sb3_dpc.experiments.snapshot import snapshot
from sb3_dpc.experiments.sweep import run_sweep
from sb3_dpc.hyperparams import PRESETS
from sb3_dpc.model_error import add_benchmark_arguments, benchmark_kwargs
from sb3_dpc.utils import parse_key_values


def _sweep_options() -> argparse.ArgumentParser:
    options = argparse.ArgumentParser(add_help=False)
    group = options.add_argument_group("sweep")
    group.add_argument("--out", required=True, help="the sweep's results folder (an existing one is resumed)")
    group.add_argument("--workers", type=positive_int, default=None, help="cells at a time (default: all cores; 1: no Ray)")
    group.add_argument("--address", default=None, help="join this Ray cluster (e.g. 'auto' or <head-ip>:6379)")
    group.add_argument("--retries", type=int, default=0, help="further attempts of a failed cell")
    group.add_argument("--no-progress", action="store_true", help="no bar and no per-cell lines (sweep.log only)")
    group.add_argument(
        "--max-cells", type=positive_int, default=None, help="run at most N unfinished cells now (grid order), the rest later"
    )
    return options


def make_parser() -> argparse.ArgumentParser:
    """The ``python -m sb3_dpc.sweep`` parser (subcommands ``train``, ``model-error`` and ``snapshot``)."""
    parser = OneLineArgumentParser(
        prog="sb3_dpc.sweep", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    commands = parser.add_subparsers(dest="kind", required=True, parser_class=OneLineArgumentParser)
    options = _sweep_options()
    train = commands.add_parser("train", parents=[options], help="env × algo × seed × variants of python -m sb3_dpc.run")
    train.add_argument("--env", nargs="+", default=["Hopper"], help="task names or env ids")
    train.add_argument("--algo", nargs="+", default=["sac-dpc"], help=f"any of {', '.join(ALGOS)}")
    train.add_argument("--seeds", nargs="+", type=int_at_least(0), default=[0], help="the seeds (e.g. 0 1 2 3 4)")
    train.add_argument("-n", "--n-timesteps", type=int, default=None, help="-n of every run")
    train.add_argument("--eval-freq", type=int, default=None, help="--eval-freq of every run")
    train.add_argument("--eval-episodes", type=int, default=None, help="--eval-episodes of every run")
    train.add_argument("--preset", default="full", choices=PRESETS)
    train.add_argument("-conf", "--conf-file", dest="conf", default=None, help="-conf of every run")
    train.add_argument("-params", "--hyperparams", dest="params", nargs="*", default=[], help="-params of every run")
    train.add_argument("--env-kwargs", nargs="*", default=[], help="--env-kwargs of every run")
    train.add_argument("--vary", nargs="*", default=[], help="key:[v1, v2, ...]: a grid dimension of -params")
    train.add_argument("--vary-env-kwargs", nargs="*", default=[], help="key:[v1, v2, ...]: a grid dimension of env kwargs")
    train.add_argument("--verbose", type=int, default=None, choices=[0, 1, 2], help="--verbose of every run")
    train.add_argument("--threads", type=positive_int, default=1, help="torch threads per cell")
    train.add_argument(
        "--save-freq", type=positive_int, default=None, metavar="K",
        help="checkpoint every run each K env steps with its replay buffer: an interrupted run continues from its latest "
        "checkpoint (default: none, an interrupted run starts again)",
    )  # fmt: skip
    model_error = commands.add_parser(
        "model-error", parents=[options], help="task × confounding × seed cells of python -m sb3_dpc.model_error"
    )
    add_benchmark_arguments(model_error)
    snapshot = commands.add_parser(
        "snapshot", help="where a sweep stands: its grid and a row per started cell (unfinished ones so far)"
    )
    snapshot.add_argument("--out", required=True, help="the sweep's results folder")
    snapshot.add_argument("--to", required=True, help="the snapshot's folder (outside the sweep; an earlier one is updated)")
    return parser


def _snapshot(args: argparse.Namespace) -> int:
    rows = snapshot(args.out, args.to)
    partial = [row for row in rows if row["status"] == "partial"]
    print(f"{len(rows)} rows in {args.to}/rows/, {len(partial)} of them of unfinished cells")
    for row in partial:
        print(f"unfinished: {row['cell']}: trained to {row['trained_to']} env steps")
    return 0


def grid_cells(args: argparse.Namespace) -> list[Cell]:
    """
    The cells of the parsed command.

    :raises ValueError: bad input, named with what is allowed
    """
    if args.kind == "train":
        return train_cells(
            args.env, args.algo, args.seeds, params=parse_key_values(args.params, "-params"),
            env_kwargs=parse_key_values(args.env_kwargs, "--env-kwargs"),
            vary_params=parse_key_values(args.vary, "--vary"),
            vary_env_kwargs=parse_key_values(args.vary_env_kwargs, "--vary-env-kwargs"), preset=args.preset,
            conf=args.conf, n_timesteps=args.n_timesteps, eval_freq=args.eval_freq, eval_episodes=args.eval_episodes,
            run_flags=([] if args.verbose is None else ["--verbose", str(args.verbose)]) + checkpoint_flags(args.save_freq),
            threads=args.threads,
        )  # fmt: skip
    for structure in args.confounding:
        if structure not in CONFOUNDING_STRUCTURES:
            raise ValueError(f"confounding must be one of {CONFOUNDING_STRUCTURES}, got {structure!r}")
    return model_error_cells(args.task, args.confounding, list(range(args.seeds)), benchmark_kwargs(args), args.threads)


def main(argv: list[str] | None = None) -> int:
    parser = make_parser()
    args = parser.parse_args(argv)
    if args.kind == "snapshot":
        try:
            return _snapshot(args)
        except ValueError as error:
            parser.error(str(error))
    command = "python -m sb3_dpc.sweep " + shlex.join(sys.argv[1:] if argv is None else argv)
    try:
        cells = grid_cells(args)
        if args.retries < 0:
            raise ValueError(f"--retries must be >= 0, got {args.retries}")
        rows = run_sweep(
            cells, args.out, workers=args.workers, address=args.address, retries=args.retries, command=command,
            progress=not args.no_progress, max_cells=args.max_cells,
        )  # fmt: skip
    except ValueError as error:
        parser.error(str(error))
    failed = [row for row in rows if row["status"] != "done"]
    print(f"{len(rows) - len(failed)} of {len(cells)} cells done; rows in {args.out}/rows/")
    if len(rows) < len(cells):
        print(f"{len(cells) - len(rows)} cells left for a later run of the same command")
    for row in failed:
        print(f"failed: {row['cell']}: {row['error']} (log: {args.out}/cells/{row['cell']}/cell.log)")
    return 1 if failed else 0
