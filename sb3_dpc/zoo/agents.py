"""Building an agent for an ``--algo`` name, and loading a saved one with errors that name what went wrong."""

import os
import pickle
import zipfile
from pathlib import Path
from typing import Any

import gymnasium as gym
from stable_baselines3 import SAC
from stable_baselines3.common.save_util import load_from_zip_file
from stable_baselines3.common.vec_env import VecEnv

from sb3_dpc.algos import ALGOS, SACDPC
from sb3_dpc.buffers import ProxyReplayBuffer
from sb3_dpc.hyperparams import RUN_KEYS

#: what a broken or foreign file raises while SB3 / torch read it
LOAD_ERRORS = (ValueError, KeyError, RuntimeError, EOFError, OSError, TypeError, AttributeError, zipfile.BadZipFile,
               pickle.UnpicklingError)  # fmt: skip


def _one_line(error: BaseException) -> str:
    return " ".join(str(error).split()) or type(error).__name__


def build_agent(
    algo: str,
    env_id: str,
    params: dict[str, Any],
    env: VecEnv,
    env_kwargs: dict[str, Any],
    seed: int,
    device: str = "auto",
    tensorboard_log: str | None = None,
    verbose: int = 0,
) -> SAC:
    """
    A new agent of ``algo`` on ``env`` from a resolved config section.

    :param algo: the ``--algo`` name
    :param env_id: the env id (the oracle env of model-based algos is built from it)
    :param params: the resolved hyperparameters (run keys are left out of the constructor)
    :param env: the training VecEnv
    :param env_kwargs: the training env's kwargs (model-based algos: the oracle env for ``model/kstep_error_*``)
    :param seed: the agent's seed
    :param device: torch device
    :param tensorboard_log: tensorboard folder (``None``: none)
    :param verbose: SB3's verbosity (1: the log table)
    :raises ValueError: when SB3 or the world model rejects a value
    """
    spec = ALGOS[algo]
    agent_kwargs = {k: v for k, v in params.items() if k not in RUN_KEYS}
    if isinstance(agent_kwargs.get("train_freq"), list):  # YAML's [n, unit]; SB3 takes a tuple (as the RL Zoo converts)
        agent_kwargs["train_freq"] = tuple(agent_kwargs["train_freq"])
    common = {"seed": seed, "device": device, "tensorboard_log": tensorboard_log, "verbose": verbose}
    policy = params.get("policy", "MlpPolicy")
    try:
        if spec.agent_class is SACDPC:
            return SACDPC(
                policy,
                env,
                world_model=spec.world_model,
                rollout_strategy=spec.rollout_strategy,
                fit_on=spec.fit_on,
                oracle_env=gym.make(env_id, **env_kwargs),
                **agent_kwargs,
                **common,
            )
        return SAC(policy, env, **agent_kwargs, **common)
    except (TypeError, ValueError, AssertionError, KeyError) as error:
        raise ValueError(f"cannot build {algo} from these hyperparameters: {_one_line(error)}") from error


def saved_algo_class(path: str | os.PathLike[str]) -> type[SAC]:
    """
    The class an agent zip was saved from: SACDPC (its data hold a world model name) or SAC.

    :raises ValueError: a missing, truncated or foreign file
    """
    try:
        data, _, _ = load_from_zip_file(path, load_data=True, device="cpu")
    except LOAD_ERRORS as error:
        raise ValueError(f"cannot read the agent {path}: {_one_line(error)}") from error
    if data is None or "policy_class" not in data:
        raise ValueError(f"{path} is not an SB3 agent zip (no policy data)")
    return SACDPC if "world_model_name" in data else SAC


def check_saved_algo(path: str | os.PathLike[str], algo: str) -> None:
    """Raise a ValueError if the agent zip ``path`` was not saved by ``algo`` (class, world model, rollout host)."""
    saved_class = saved_algo_class(path)
    spec = ALGOS[algo]
    if saved_class is not spec.agent_class:
        kind = "a model-based (SACDPC)" if saved_class is SACDPC else "a model-free (SAC)"
        raise ValueError(f"{path} holds {kind} agent, not one of --algo {algo}")


def load_agent(path: str | os.PathLike[str], algo: str, env: VecEnv | None = None, device: str = "auto", **kwargs: Any) -> SAC:
    """
    Load an agent zip saved by ``algo``.

    :param path: the agent zip
    :param algo: the ``--algo`` name it was trained with
    :param env: the env to attach (a continued run); its spaces must match the saved ones
    :param device: torch device
    :param kwargs: attributes set before the agent is set up (SB3's ``load(**kwargs)``)
    :raises ValueError: a missing, truncated or foreign file, or one saved by another algo
    """
    check_saved_algo(path, algo)
    spec = ALGOS[algo]
    try:
        agent = spec.agent_class.load(path, env=env, device=device, **kwargs)
    except LOAD_ERRORS as error:
        raise ValueError(f"cannot load the agent {path}: {_one_line(error)}") from error
    saved = (agent.world_model_name, agent.rollout_strategy_name, agent.fit_on) if isinstance(agent, SACDPC) else None
    if saved is not None and saved != (spec.world_model, spec.rollout_strategy, spec.fit_on):
        raise ValueError(
            f"{path} holds a {saved[0]} world model with the {saved[1]} host fitted on {saved[2]} data, not --algo "
            f"{algo} ({spec.world_model}, {spec.rollout_strategy}, {spec.fit_on})"
        )
    return agent


def load_replay_buffer(agent: SAC, path: str | os.PathLike[str]) -> None:
    """
    Load a saved replay buffer into ``agent``, checking it fits (a ProxyReplayBuffer for model-based agents, the
    same number of envs).

    :raises ValueError: a broken file or a buffer that does not fit
    """
    try:
        agent.load_replay_buffer(Path(path))
    except LOAD_ERRORS + (AssertionError,) as error:
        raise ValueError(f"cannot load the replay buffer {path}: {_one_line(error)}") from error
    buffer = agent.replay_buffer
    if isinstance(agent, SACDPC) and not isinstance(buffer, ProxyReplayBuffer):
        raise ValueError(f"{path} holds a {type(buffer).__name__}; a model-based agent needs a ProxyReplayBuffer")
    if buffer.n_envs != agent.n_envs:
        raise ValueError(f"{path} was saved with n_envs = {buffer.n_envs}; this run has n_envs = {agent.n_envs}")
