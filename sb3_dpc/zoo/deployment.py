"""Reloading a run folder: its agent, and its deployment env (kappa = 0, with the run's wrappers and statistics)."""

import os
from pathlib import Path
from typing import Any

from stable_baselines3 import SAC
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecEnv

from sb3_dpc.zoo.agents import load_agent
from sb3_dpc.zoo.envs import make_envs
from sb3_dpc.zoo.layout import RunFolder, find_run_folder


def open_run(path: str | os.PathLike[str]) -> tuple[RunFolder, Path]:
    """
    The run folder of ``path`` (a run folder, or a zip inside one) and the agent zip to load (the final agent for a
    folder, ``path`` itself for a zip).

    :raises ValueError: ``path`` is neither
    """
    run = find_run_folder(path)
    if run is None:
        raise ValueError(f"{path} is not inside a run folder (<log_folder>/<algo>/<env_id>_<N>/ with <env_id>/args.yml)")
    model_file = run.model_file if Path(path).is_dir() else Path(path)
    if not model_file.exists():
        raise ValueError(f"{run.path} has no agent {model_file.name} (the run did not finish)")
    return run, model_file


def load_run(path: str | os.PathLike[str], device: str = "auto") -> tuple[SAC, dict[str, Any]]:
    """
    Reload a run's agent (the world model inside for model-based algos) and its resolved config.

    :param path: a run folder, or an agent zip inside one (``best_model.zip``, a checkpoint)
    :param device: torch device
    """
    run, model_file = open_run(path)
    return load_agent(model_file, run.read_args()["algo"], device=device), run.read_config()


def deployment_env(run: RunFolder, n_envs: int, seed: int, render_mode: str | None = None) -> VecEnv:
    """
    The run's deployment env (kappa = 0) with its ``normalize`` statistics (frozen) and ``frame_stack``.

    :param run: the run folder
    :param n_envs: parallel copies
    :param seed: seed of the first copy
    :param render_mode: the envs' render mode ("rgb_array" for videos)
    """
    config = run.read_config()
    vecnormalize = run.vecnormalize_file if run.vecnormalize_file.exists() else None
    if config.get("normalize") and vecnormalize is None:
        raise ValueError(f"{run.path} was trained with normalize but has no {run.vecnormalize_file.name}")
    return make_envs(
        run.env_id,
        n_envs,
        seed,
        config.get("env_kwargs") or {},
        deployment=True,
        vecnormalize_path=vecnormalize,
        frame_stack=config.get("frame_stack"),
        render_mode=render_mode,
    )


def evaluate_run(path: str | os.PathLike[str], n_episodes: int, seed: int, device: str = "auto") -> tuple[float, float]:
    """
    Mean and std of the deployed return (kappa = 0, deterministic actions) of a saved run.

    :param path: a run folder or an agent zip inside one
    :param n_episodes: episodes (>= 1)
    :param seed: seed of the deployment env
    :param device: torch device
    """
    if n_episodes < 1:
        raise ValueError(f"the number of episodes must be >= 1, got {n_episodes}")
    run, _ = open_run(path)
    agent, _ = load_run(path, device)
    mean, std = evaluate_policy(agent, deployment_env(run, 1, seed), n_eval_episodes=n_episodes, deterministic=True)
    return float(mean), float(std)
