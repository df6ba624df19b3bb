"""
One training run as the RL Zoo's ``train.py`` does it: resolve the configuration, build (or, with
``trained_agent``, load) the agent on the zoo's envs, train with evaluation in the deployment env, checkpoints and
progress output, and write the zoo's run folder (:mod:`sb3_dpc.zoo.layout`).

A run that fails before its first env step leaves no run folder (and no new tensorboard run); one that fails later
keeps its folder, with the error in ``<env_id>/error.txt``. Ctrl-C after the first step saves the agent, as the zoo.
"""

import difflib
import os
import shutil
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import yaml
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback

from sb3_dpc.algos import ALGOS, SACDPC
from sb3_dpc.envs.registration import resolve_env_id
from sb3_dpc.hyperparams import RUN_KEYS, check_keys, check_values, config_path, load_hyperparams, merge_params
from sb3_dpc.utils import atomic_write_json, atomic_write_text, continuation_seed, machine
from sb3_dpc.zoo.agents import build_agent, load_agent, load_replay_buffer
from sb3_dpc.zoo.callbacks import AtomicCheckpointCallback, AtomicEvalCallback, AtomicSaveVecNormalizeCallback, atomic_save
from sb3_dpc.zoo.deployment import open_run
from sb3_dpc.zoo.envs import check_confounded_env, check_env_kwargs, make_envs, train_env_kwargs, train_env_wrapper
from sb3_dpc.zoo.layout import CHECKPOINT_PREFIX, RunFolder, next_run_folder, tb_log_name
from sb3_dpc.zoo.progress import progress_callback

DEFAULT_ENV, DEFAULT_ALGO = "Hopper", "sac-dpc"


class RunInputError(ValueError):
    """Bad input found before the run's first env step (the CLI answers it with one line and status 2)."""


#: what ``-params`` may change when continuing a run (``trained_agent``); the rest is the saved run's
CONTINUE_KEYS: tuple[str, ...] = (
    "n_timesteps", "eval_freq", "eval_episodes", "n_envs", "learning_rate", "batch_size", "gradient_steps", "gamma",
    "tau", "train_freq", "learning_starts", "target_update_interval", "model_train_freq", "rollout_batch_size",
    "model_fit_kwargs", "kstep_horizon", "kstep_eval_freq", "epoch_length",
)  # fmt: skip


def resolve_algo(name: str) -> str:
    """Validate an ``--algo`` name, with a suggestion."""
    if name in ALGOS:
        return name
    close = difflib.get_close_matches(name, list(ALGOS), n=2)
    hint = f" Did you mean {' or '.join(close)}?" if close else ""
    raise ValueError(f"unknown algo {name!r}.{hint} Allowed: {', '.join(ALGOS)}")


def check_run_options(verbose: int, log_interval: int, n_eval_envs: int, save_freq: int) -> None:
    """Raise a ValueError naming what is allowed for ``--verbose``, ``--log-interval``, ``--n-eval-envs``, ``--save-freq``."""
    if verbose not in (0, 1, 2):
        raise ValueError(f"--verbose must be 0, 1 or 2, got {verbose}")
    if log_interval == 0:
        raise ValueError("--log-interval must be >= 1 (episodes between log tables), -1 (SAC's default 4) or < -1 (none)")
    if n_eval_envs < 1:
        raise ValueError(f"--n-eval-envs must be >= 1, got {n_eval_envs}")
    if save_freq == 0 or save_freq < -1:
        raise ValueError(f"--save-freq must be >= 1 (env steps between checkpoints) or -1 (no checkpoints), got {save_freq}")


def _continued_run(
    trained_agent: str | os.PathLike[str], env: str | None, algo: str | None
) -> tuple[RunFolder, Path, str, str]:
    trained, model_file = open_run(trained_agent)
    saved = trained.read_args()
    for flag, given, saved_value, resolve in (
        ("--env", env, saved["env"], resolve_env_id),
        ("--algo", algo, saved["algo"], resolve_algo),
    ):
        if given is not None and resolve(given) != saved_value:
            raise ValueError(f"{flag} {given} does not match the trained agent's {saved_value} ({trained.path}); leave it out")
    return trained, model_file, saved["env"], saved["algo"]


def resolve_config(
    env_id: str,
    algo: str,
    preset: str,
    conf: str | os.PathLike[str] | None,
    params: dict[str, Any],
    env_kwargs: dict[str, Any],
    trained: RunFolder | None,
) -> tuple[dict[str, Any], str]:
    """
    The run's hyperparameters: the config file's section (or a continued run's saved config) updated by ``params``
    and ``env_kwargs``; returns them and where the base came from.
    """
    check_keys(params, algo, "-params")
    check_values(params, algo, "-params")
    if trained is None:
        path = Path(conf or config_path(algo, preset))
        resolved, source = load_hyperparams(path, env_id, algo), str(path)
    else:
        if conf is not None or env_kwargs:
            raise ValueError(
                "-conf and --env-kwargs cannot change a continued run (-i); -params may change " + ", ".join(CONTINUE_KEYS)
            )
        fixed = sorted(set(params) - set(CONTINUE_KEYS))
        if fixed:
            raise ValueError(f"-params {fixed} cannot change a continued run (-i); allowed: {list(CONTINUE_KEYS)}")
        resolved, source = trained.read_config(), str(trained.config_file)
    resolved = merge_params(resolved, params)
    resolved["env_kwargs"] = {**(resolved.get("env_kwargs") or {}), **env_kwargs}
    return resolved, source


def resolve_run(
    env: str | None,
    algo: str | None,
    preset: str,
    conf: str | os.PathLike[str] | None,
    params: dict[str, Any] | None,
    env_kwargs: dict[str, Any] | None,
    n_timesteps: int | None,
    eval_freq: int | None,
    eval_episodes: int | None,
    trained: RunFolder | None = None,
) -> tuple[str, str, dict[str, Any]]:
    """
    The env id, the algo and the checked configuration of a run (see :func:`train` for the arguments).

    :raises ValueError: bad input, named with what is allowed
    """
    env_id, algo = resolve_env_id(env or DEFAULT_ENV), resolve_algo(algo or DEFAULT_ALGO)
    check_confounded_env(env_id)
    resolved, source = resolve_config(env_id, algo, preset, conf, params or {}, env_kwargs or {}, trained)
    command_line = {"n_timesteps": n_timesteps, "eval_freq": eval_freq, "eval_episodes": eval_episodes}
    command_line = {key: value for key, value in command_line.items() if value is not None}
    check_values(command_line, algo, "the command line")
    resolved.update(command_line)
    for key, default in (("n_timesteps", 100_000), ("eval_freq", 5000), ("eval_episodes", 5), ("n_envs", 1)):
        resolved.setdefault(key, default)
    check_values(resolved, algo, source)
    check_env_kwargs(env_id, train_env_kwargs(algo, resolved["env_kwargs"]))
    return env_id, algo, resolved


def _callbacks(
    run: RunFolder,
    eval_env: Any,
    resolved: dict[str, Any],
    n_eval_episodes: int,
    save_freq: int,
    save_replay_buffer: bool,
    progress: bool,
    verbose: int,
) -> list[BaseCallback]:
    n_envs = resolved["n_envs"]
    callbacks: list[BaseCallback] = [progress_callback()] if progress else []
    # the evaluation due at a checkpoint's step runs first: it is in that checkpoint's timing and on disk with it
    if resolved["eval_freq"] > 0:
        on_best = (
            AtomicSaveVecNormalizeCallback(save_freq=1, save_path=str(run.params_dir)) if resolved.get("normalize") else None
        )
        callbacks.append(
            AtomicEvalCallback(
                eval_env,
                callback_on_new_best=on_best,
                n_eval_episodes=n_eval_episodes,
                eval_freq=max(resolved["eval_freq"] // n_envs, 1),
                log_path=str(run.path),
                best_model_save_path=str(run.path),
                deterministic=True,
                verbose=verbose,
            )
        )
    if save_freq > 0:
        callbacks.append(
            AtomicCheckpointCallback(
                max(save_freq // n_envs, 1),
                str(run.path),
                name_prefix=CHECKPOINT_PREFIX,
                save_replay_buffer=save_replay_buffer,
                save_vecnormalize=True,
                timing_fn=run_timing,
                verbose=verbose,
            )
        )
    return callbacks


def _save(agent: SAC, run: RunFolder, resolved: dict[str, Any], save_replay_buffer: bool, timing: dict[str, Any]) -> None:
    atomic_save(agent.save, run.model_file)
    if save_replay_buffer:
        atomic_save(agent.save_replay_buffer, run.replay_buffer_file)
    if resolved.get("normalize"):
        atomic_save(agent.get_vec_normalize_env().save, run.vecnormalize_file)
    if isinstance(agent, SACDPC):
        agent.world_model.save(run.world_model_file)
    atomic_write_json(run.timing_file, {**timing, **run_timing(agent)})


def run_timing(agent: SAC) -> dict[str, Any]:
    """What ``timing.json`` records besides the wall clock: the machine (:func:`~sb3_dpc.utils.machine`) and, for a
    model-based agent, :func:`world_model_timing`."""
    return {"machine": machine(), **world_model_timing(agent)}


def world_model_timing(agent: SAC) -> dict[str, Any]:
    """A model-based agent's ``timing.json`` entries of its current ``learn`` call ({} for a model-free one)."""
    if not isinstance(agent, SACDPC):
        return {}
    callback = agent.dynamics_callback
    return {
        "model_fit_seconds": callback.total_fit_seconds,
        "rollout_seconds": callback.total_rollout_seconds,
        "rollout_transitions": callback.total_rollout_transitions,
        "model_fits": callback.n_fits,
        "skipped_fits": callback.n_skipped_fits,
        "kstep_errors": list(callback.kstep_errors),
    }


def _new_dirs(root: str | None, before: set[str]) -> list[str]:
    if root is None or not os.path.isdir(root):
        return []
    return [os.path.join(root, name) for name in os.listdir(root) if name not in before]


def train(
    env: str | None = None,
    algo: str | None = None,
    seed: int = 0,
    log_folder: str | os.PathLike[str] = "logs",
    preset: str = "full",
    conf: str | os.PathLike[str] | None = None,
    params: dict[str, Any] | None = None,
    env_kwargs: dict[str, Any] | None = None,
    n_timesteps: int | None = None,
    eval_freq: int | None = None,
    eval_episodes: int | None = None,
    device: str = "auto",
    tensorboard_log: str | None = None,
    progress: bool = False,
    command: str = "",
    verbose: int = 0,
    log_interval: int = -1,
    n_eval_envs: int = 1,
    save_freq: int = -1,
    save_replay_buffer: bool = False,
    trained_agent: str | os.PathLike[str] | None = None,
    vec_env: str = "dummy",
    args: dict[str, Any] | None = None,
) -> Path:
    """
    Train one run and write its folder; returns the folder.

    :param env: task name or env id (default Hopper; with ``trained_agent``, the trained run's)
    :param algo: ``--algo`` name (default sac-dpc; with ``trained_agent``, the trained run's)
    :param seed: seed of the agent and the envs
    :param log_folder: root of the run folders
    :param preset: "full" (``zoo_configs/<algo>.yml``) or "cpu" (``zoo_configs/cpu/<algo>.yml``)
    :param conf: a YAML file instead of the preset's
    :param params: hyperparameter overrides (typed values)
    :param env_kwargs: env kwargs overrides
    :param n_timesteps: env steps (overrides the config; with ``trained_agent``: further steps)
    :param eval_freq: env steps between deployment-env evaluations (-1: none)
    :param eval_episodes: episodes per evaluation
    :param device: torch device
    :param tensorboard_log: tensorboard root (runs go to ``<root>/<env_id>/<ALGO>_<K>``)
    :param progress: progress bar on a terminal, periodic lines otherwise
    :param command: the command line, written to ``command.txt``
    :param verbose: SB3's verbosity (0 quiet, 1 the log table and evaluations, 2 debug)
    :param log_interval: episodes between log tables (-1: SAC's default, < -1: none)
    :param n_eval_envs: deployment envs per evaluation
    :param save_freq: env steps between checkpoints ``rl_model_<k>_steps.zip`` (-1: none)
    :param save_replay_buffer: also save ``replay_buffer.pkl`` (what a continued run needs to refit at once)
    :param trained_agent: a run folder or an agent zip inside one, to continue training
    :param vec_env: "dummy" or "subproc"
    :param args: the command-line arguments for ``args.yml`` (default: these arguments)
    :raises RunInputError: bad input found before the first env step, named with what is allowed; no run folder is
        left then
    """
    called_with = {key: os.fspath(value) if isinstance(value, os.PathLike) else value for key, value in locals().items()}
    try:
        check_run_options(verbose, log_interval, n_eval_envs, save_freq)
        trained = trained_zip = None
        if trained_agent is not None:
            trained, trained_zip, env, algo = _continued_run(trained_agent, env, algo)
        env_id, algo, resolved = resolve_run(
            env, algo, preset, conf, params, env_kwargs, n_timesteps, eval_freq, eval_episodes, trained
        )
    except ValueError as error:
        raise RunInputError(str(error)) from error
    run = RunFolder(next_run_folder(log_folder, algo, env_id), env_id)
    created = run.path  # the outermost folder this run creates (removed if it fails before its first step)
    while not created.parent.exists():
        created = created.parent
    run.params_dir.mkdir(parents=True)
    tb_root = None if tensorboard_log is None else os.path.join(tensorboard_log, env_id)
    tb_before = set(os.listdir(tb_root)) if tb_root is not None and os.path.isdir(tb_root) else set()
    saved_args = {**(called_with if args is None else args), "algo": algo, "env": env_id, "seed": seed}
    saved_args.pop("args", None)
    saved_args["trained_agent"] = None if trained_zip is None else str(trained_zip)
    agent: SAC | None = None
    start_steps = 0
    try:
        atomic_write_text(run.args_file, yaml.safe_dump(saved_args, sort_keys=True))
        atomic_write_text(run.config_file, yaml.safe_dump(resolved, sort_keys=False))
        atomic_write_text(run.command_file, command + "\n")
        agent, eval_env = _make_agent(
            run, trained, trained_zip, algo, env_id, resolved, seed, device, tb_root, verbose, vec_env, n_eval_envs
        )
        start_steps = agent.num_timesteps
        callbacks = _callbacks(
            run, eval_env, resolved, resolved["eval_episodes"], save_freq, save_replay_buffer, progress, verbose
        )
        learn_kwargs = {} if log_interval == -1 else {"log_interval": log_interval if log_interval > 0 else None}
        start = time.perf_counter()
        try:
            agent.learn(resolved["n_timesteps"], callback=callbacks, tb_log_name=tb_log_name(algo),
                        reset_num_timesteps=trained is None, **learn_kwargs)  # fmt: skip
        except KeyboardInterrupt:
            if agent.num_timesteps == start_steps:
                raise
            print(f"interrupted at step {agent.num_timesteps}: saving the agent")
    except BaseException as error:
        if agent is None or agent.num_timesteps == start_steps:
            shutil.rmtree(created, ignore_errors=True)
            for folder in _new_dirs(tb_root, tb_before):
                shutil.rmtree(folder, ignore_errors=True)
            if isinstance(error, ValueError):
                raise RunInputError(str(error)) from error
        else:
            atomic_write_text(run.params_dir / "error.txt", f"{type(error).__name__}: {error}\n")
        raise
    timing = {"wall_seconds": time.perf_counter() - start, "n_timesteps": agent.num_timesteps - start_steps}
    _save(agent, run, resolved, save_replay_buffer, timing)
    if verbose >= 1:
        print(f"Saving to {run.path}")
    return run.path


def _make_agent(
    run: RunFolder,
    trained: RunFolder | None,
    trained_zip: Path | None,
    algo: str,
    env_id: str,
    resolved: dict[str, Any],
    seed: int,
    device: str,
    tb_root: str | None,
    verbose: int,
    vec_env: str,
    n_eval_envs: int,
) -> tuple[SAC, Any]:
    env_kwargs = train_env_kwargs(algo, resolved["env_kwargs"])
    vecnormalize = replay_buffer = None
    if trained is not None:
        replay_buffer, vecnormalize = trained.companion_files(trained_zip)
        if resolved.get("normalize") and not vecnormalize.exists():
            raise ValueError(f"{trained_zip} was trained with normalize; its VecNormalize file {vecnormalize} is missing")
        vecnormalize = vecnormalize if vecnormalize.exists() else None
    wrappers = {
        "normalize": resolved.get("normalize"),
        "vecnormalize_path": vecnormalize,
        "frame_stack": resolved.get("frame_stack"),
    }
    train_env = make_envs(
        env_id,
        resolved["n_envs"],
        seed,
        env_kwargs,
        monitor_dir=run.path,
        vec_env=vec_env,
        wrapper_class=train_env_wrapper(algo),
        **wrappers,
    )
    eval_env = make_envs(
        env_id, n_eval_envs, seed + 1000, resolved["env_kwargs"], deployment=True, vec_env=vec_env, **wrappers
    )
    if trained is None:
        return build_agent(algo, env_id, resolved, train_env, env_kwargs, seed, device, tb_root, verbose), eval_env
    overrides = {key: resolved[key] for key in CONTINUE_KEYS if key in resolved and key not in RUN_KEYS}
    if ALGOS[algo].agent_class is SACDPC:
        overrides["oracle_env"] = gym.make(env_id, **env_kwargs)
    agent = load_agent(
        trained_zip, algo, env=train_env, device=device, seed=seed, tensorboard_log=tb_root, verbose=verbose, **overrides
    )
    # the continued run's random streams (the envs', the actions', torch's) are new ones, not its first steps' again
    agent.set_random_seed(continuation_seed(seed, agent.num_timesteps))
    eval_env.seed(continuation_seed(seed, agent.num_timesteps) + 1000)
    if replay_buffer.exists():
        load_replay_buffer(agent, replay_buffer)
    elif verbose >= 1:
        why = "train with --save-replay-buffer; checkpoints keep the latest two replay buffers"
        print(f"no {replay_buffer.name} in {trained.path} ({why}): the replay buffer starts empty")
    return agent, eval_env
