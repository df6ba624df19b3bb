"""
Train SAC with a (deconfounded) world model on a confounded MuJoCo task, as the RL Zoo's ``train.py``:

    python -m sb3_dpc.run --env Hopper --algo sac-dpc

Algorithms: ``sac`` (model-free, on the confounded env), ``sac-mbpo`` (confounded MBPO: the naive model),
``sac-dpc`` (the bridge world model), ``sac-mbpo-oracle`` (the naive model on kappa = 0 data), ``sac-mbpo-do`` (the
naive model on the confounded agent's states and actions with their do() outcomes), and the other hosts
with the naive or the bridge model: ``sac-m2ac`` / ``sac-dpc-m2ac`` (M2AC's masked rollouts) and ``sac-macura`` /
``sac-dpc-macura`` (MACURA's uncertainty-aware rollout lengths). Evaluation is always in the deployment env: the
same task with kappa = 0. Hyperparameters come from ``zoo_configs/<algo>.yml``
(``--preset cpu``: ``zoo_configs/cpu/<algo>.yml``) keyed by env id with a ``default`` section.
Writes the RL Zoo's run folder ``<log-folder>/<algo>/<env_id>_<N>/`` (see :mod:`sb3_dpc.zoo.layout`);
``-i RUN_OR_ZIP`` continues a run, ``-optimize`` searches hyperparameters with optuna, ``--eval-only RUN`` reloads a
run and reports the deployed return (``python -m sb3_dpc.enjoy`` shows it).
"""

import argparse
import shlex
import sys
from typing import Any

import numpy as np
import torch as th

import sb3_dpc  # noqa: F401  (registers the envs)
from sb3_dpc.algos import ALGOS
from sb3_dpc.cli import OneLineArgumentParser, available_cores, int_at_least, positive_int, torch_device
from sb3_dpc.hyperparams import PRESETS
from sb3_dpc.utils import parse_key_values
from sb3_dpc.zoo.deployment import evaluate_run, load_run
from sb3_dpc.zoo.experiment import RunInputError, resolve_algo, train
from sb3_dpc.zoo.layout import WORLD_MODEL_FILE, next_run_folder
from sb3_dpc.zoo.optimize import PRUNERS, SAMPLERS, optimize

__all__ = ["WORLD_MODEL_FILE", "evaluate_run", "load_run", "main", "make_parser", "next_run_folder", "resolve_algo", "train"]


def make_parser() -> argparse.ArgumentParser:
    """The ``python -m sb3_dpc.run`` parser (flags as the RL Zoo's ``train.py``)."""
    parser = OneLineArgumentParser(
        prog="sb3_dpc.run", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--env", default=None, help="task name (Hopper, ..., Linear) or env id (default Hopper)")
    parser.add_argument("--algo", default=None, help=f"one of {', '.join(ALGOS)} (default sac-dpc)")
    parser.add_argument("-n", "--n-timesteps", type=int, default=None, help="overrides the config's n_timesteps")
    parser.add_argument("--seed", type=int_at_least(0), default=0)
    parser.add_argument("-f", "--log-folder", default="logs")
    parser.add_argument("-tb", "--tensorboard-log", default=None, help="tensorboard root: runs in <root>/<env_id>/<ALGO>_<K>")
    parser.add_argument("-i", "--trained-agent", default=None, metavar="RUN_OR_ZIP", help="continue training this run")
    parser.add_argument("--eval-freq", type=int, default=None, help="env steps between evaluations (default 5000, -1: none)")
    parser.add_argument(
        "--eval-episodes", type=int, default=None, help="episodes per evaluation (default: the config's; --eval-only: 10)"
    )
    parser.add_argument("--n-eval-envs", type=int, default=1, help="deployment envs per evaluation")
    parser.add_argument("--save-freq", type=int, default=-1, help="env steps between checkpoints (-1: none)")
    parser.add_argument("--save-replay-buffer", action="store_true", help="save replay_buffer.pkl (for -i)")
    parser.add_argument("--vec-env", default="dummy", choices=["dummy", "subproc"], help="VecEnv class of the training envs")
    parser.add_argument("--env-kwargs", nargs="*", default=[], help="env kwargs as key:value")
    parser.add_argument("-params", "--hyperparams", dest="params", nargs="*", default=[], help="overrides as key:value")
    parser.add_argument("-conf", "--conf-file", dest="conf", default=None, help="a YAML file instead of zoo_configs/")
    parser.add_argument("--preset", default="full", choices=PRESETS, help="full scale (MBPO) or cpu (laptop)")
    parser.add_argument("--device", type=torch_device, default="auto")
    threads_help = f"torch threads (default: this process's cores, {available_cores()} here)"
    parser.add_argument("--threads", type=positive_int, default=None, help=threads_help)
    parser.add_argument("--verbose", type=int, default=1, choices=[0, 1, 2], help="0 quiet, 1 SB3's log table, 2 debug")
    parser.add_argument("--log-interval", type=int, default=-1, help="episodes between log tables (-1: SAC's 4, < -1: none)")
    parser.add_argument("-P", "--progress", dest="progress", action="store_true", default=True, help="progress (default on)")
    parser.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar or lines")
    parser.add_argument(
        "--eval-only", default=None, metavar="RUN", help="reload a run (folder or zip), report its deployed return"
    )
    optim = parser.add_argument_group("hyperparameter search (-optimize, as the RL Zoo)")
    optim.add_argument("-optimize", "--optimize-hyperparameters", dest="optimize", action="store_true")
    optim.add_argument("--n-trials", type=positive_int, default=10, help="trials of this worker")
    optim.add_argument("--n-jobs", type=positive_int, default=1, help="parallel trials (threads)")
    optim.add_argument("--sampler", default="tpe", choices=SAMPLERS)
    optim.add_argument("--pruner", default="median", choices=PRUNERS)
    optim.add_argument("--n-startup-trials", type=int, default=10, help="random trials before the sampler, and the pruner's")
    optim.add_argument(
        "--n-evaluations", type=positive_int, default=None, help="evaluations per trial (default 1 per 100k steps)"
    )
    optim.add_argument("--storage", default=None, help="optuna storage URL (e.g. sqlite:///study.db) or a .log journal file")
    optim.add_argument("--study-name", default=None, help="study name (to share one study across machines)")
    return parser


def _print_result(folder: Any) -> None:
    evaluations_file = folder / "evaluations.npz"
    if evaluations_file.exists():
        evaluations = np.load(evaluations_file)
        print(f"deployed return at {evaluations['timesteps'][-1]} steps: {evaluations['results'][-1].mean():.2f}")
    print(f"run written to {folder}")


# the flags each mode reads (``--threads`` and ``--help`` are read by every mode)
EVAL_ONLY_FLAGS = {"eval_only", "eval_episodes", "seed", "device"}
OPTIMIZE_FLAGS = {
    "optimize", "env", "algo", "seed", "log_folder", "preset", "conf", "params", "env_kwargs", "n_timesteps",
    "eval_episodes", "device", "verbose", "n_eval_envs", "vec_env", "n_trials", "n_jobs", "sampler", "pruner",
    "n_startup_trials", "n_evaluations", "storage", "study_name",
}  # fmt: skip


def _check_mode_flags(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuse flags the chosen mode (--eval-only, -optimize or training) would ignore, naming them."""
    if args.eval_only is not None:
        mode, used = "--eval-only", EVAL_ONLY_FLAGS
    elif args.optimize:
        mode, used = "-optimize", OPTIMIZE_FLAGS
    else:
        optim = {action.dest for group in parser._action_groups if group.title.startswith("hyperparameter search")
                 for action in group._group_actions}  # fmt: skip
        mode, used = "training (without -optimize)", {action.dest for action in parser._actions} - optim
    ignored = [
        "/".join(action.option_strings)
        for action in parser._actions
        if action.dest not in used | {"help", "threads"} and getattr(args, action.dest) != action.default
    ]
    if ignored:
        one = len(ignored) == 1
        parser.error(f"{', '.join(ignored)} {'has' if one else 'have'} no effect in {mode}; drop {'it' if one else 'them'}")


def main(argv: list[str] | None = None) -> int:
    parser = make_parser()
    args = parser.parse_args(argv)
    _check_mode_flags(parser, args)
    args.threads = available_cores() if args.threads is None else args.threads
    th.set_num_threads(args.threads)
    command = "python -m sb3_dpc.run " + shlex.join(sys.argv[1:] if argv is None else argv)
    try:
        if args.eval_only is not None:
            episodes = 10 if args.eval_episodes is None else args.eval_episodes
            mean, std = evaluate_run(args.eval_only, episodes, args.seed, args.device)
            print(f"{args.eval_only}: deployed return (kappa = 0) {mean:.2f} ± {std:.2f}")
            return 0
        params = parse_key_values(args.params, "-params")
        env_kwargs = parse_key_values(args.env_kwargs, "--env-kwargs")
        common = {
            "env": args.env, "algo": args.algo, "seed": args.seed, "log_folder": args.log_folder, "preset": args.preset,
            "conf": args.conf, "params": params, "env_kwargs": env_kwargs, "n_timesteps": args.n_timesteps,
            "eval_episodes": args.eval_episodes, "device": args.device, "verbose": args.verbose,
            "n_eval_envs": args.n_eval_envs, "vec_env": args.vec_env,
        }  # fmt: skip
        if args.optimize:
            report = optimize(
                **common, n_trials=args.n_trials, n_jobs=args.n_jobs, sampler=args.sampler, pruner=args.pruner,
                n_startup_trials=args.n_startup_trials, n_evaluations=args.n_evaluations, storage=args.storage,
                study_name=args.study_name,
            )  # fmt: skip
            print(f"best hyperparameters written to {report}")
            return 0
    except ValueError as error:
        parser.error(str(error))
    try:
        folder = train(
            **common, eval_freq=args.eval_freq, tensorboard_log=args.tensorboard_log, progress=args.progress,
            command=command, log_interval=args.log_interval, save_freq=args.save_freq,
            save_replay_buffer=args.save_replay_buffer, trained_agent=args.trained_agent, args=vars(args),
        )  # fmt: skip
    except RunInputError as error:  # a ValueError after the first step is a fault, not input: its traceback stays
        parser.error(str(error))
    _print_result(folder)
    return 0


if __name__ == "__main__":
    sys.exit(main())
