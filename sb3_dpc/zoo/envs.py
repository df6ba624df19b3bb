"""
Training and deployment VecEnvs with the RL Zoo's wrappers: ``n_envs`` copies (``--vec-env dummy|subproc``),
Monitor files in the run folder, ``VecNormalize`` (``normalize``) and ``VecFrameStack`` (``frame_stack``), and the
training envs' wrapper of an algo that needs one (``sac-mbpo-do``: :class:`InterventionalOutcome`).

The deployment env is the same task with kappa = 0; under ``normalize`` it is a ``VecNormalize`` that neither
updates its statistics nor normalises rewards (EvalCallback copies the training statistics into it before each
evaluation, as in the zoo).
"""

import inspect
import os
import warnings
from functools import partial
from typing import Any

import gymnasium as gym
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv, VecFrameStack, VecNormalize

from sb3_dpc.algos import ALGOS
from sb3_dpc.envs.wrappers import InterventionalOutcome

VEC_ENV_CLASSES: dict[str, type[VecEnv]] = {"dummy": DummyVecEnv, "subproc": SubprocVecEnv}


def confounded_env_ids() -> list[str]:
    """The env ids sb3_dpc registers (the runner trains on these only: they carry proxies and the oracle)."""
    return sorted(env_id for env_id, spec in gym.registry.items() if str(spec.entry_point).startswith("sb3_dpc."))


def check_confounded_env(env_id: str) -> None:
    """Raise a ValueError naming the allowed ids if ``env_id`` is not one of sb3_dpc's confounded envs."""
    allowed = confounded_env_ids()
    if env_id not in allowed:
        raise ValueError(
            f"env {env_id!r} is not a sb3_dpc confounded env (the runner needs the proxies, the applied action and the "
            f"kappa = 0 deployment env); allowed: a task name or one of {allowed}"
        )


def check_env_kwargs(env_id: str, env_kwargs: dict[str, Any]) -> None:
    """
    Build the env once with ``env_kwargs`` and close it; raise a ValueError naming the allowed kwargs if the env
    rejects them (an unknown name, or a value of the wrong type or range), so a run or a sweep stops before it starts.
    """
    fixed = {key: value for key, value in gym.spec(env_id).kwargs.items() if env_kwargs.get(key, value) != value}
    if fixed:
        raise ValueError(
            f"env kwargs {sorted(fixed)} are fixed by the env id {env_id} ({fixed}); choose the env by its id "
            "(--env <task>) or use ConfoundedMujoco-v0 with task in its env kwargs"
        )
    try:
        gym.make(env_id, **env_kwargs).close()
    except TypeError as error:
        entry_point = gym.spec(env_id).entry_point
        env_class = gym.envs.registration.load_env_creator(entry_point) if isinstance(entry_point, str) else entry_point
        fixed_by_id = gym.spec(env_id).kwargs
        names = [name for name in inspect.signature(env_class).parameters if name not in ("self", "kwargs", *fixed_by_id)]
        unknown = sorted(set(env_kwargs) - set(names))
        what = f"unknown env kwargs {unknown}" if unknown else f"env kwargs {env_kwargs} rejected ({error})"
        raise ValueError(f"{what} for {env_id}; allowed: {names}") from error


def normalize_kwargs(normalize: bool | dict[str, Any] | None) -> dict[str, Any] | None:
    """VecNormalize's kwargs of a ``normalize`` config value (``None``: no normalisation)."""
    if not normalize:
        return None
    return {} if normalize is True else dict(normalize)


def train_env_kwargs(algo: str, env_kwargs: dict[str, Any]) -> dict[str, Any]:
    """
    The training env's kwargs: the config's, with the algo's own kappa (``sac-mbpo-oracle``: 0).

    Where ``env_kwargs`` sets another ``action_confounding`` (e.g. one shared by every algo of a sweep, whose oracle is
    the unconfounded reference of the others) a warning says which value the algo's training env uses.
    """
    kwargs = dict(env_kwargs)
    own = ALGOS[algo].train_action_confounding
    if own is not None:
        if kwargs.get("action_confounding", own) != own:
            warnings.warn(
                f"{algo} trains at action_confounding {own} (its unconfounded reference), not at the env kwargs' "
                f"{kwargs['action_confounding']!r}, which applies to the other algos",
                stacklevel=2,
            )
        kwargs["action_confounding"] = own
    return kwargs


def train_env_wrapper(algo: str) -> type[gym.Wrapper] | None:
    """The wrapper of each training env of ``algo`` (``sac-mbpo-do``: :class:`InterventionalOutcome`), or None."""
    return InterventionalOutcome if ALGOS[algo].fit_on == "interventional" else None


def make_envs(
    env_id: str,
    n_envs: int,
    seed: int,
    env_kwargs: dict[str, Any],
    deployment: bool = False,
    monitor_dir: str | os.PathLike[str] | None = None,
    vec_env: str = "dummy",
    normalize: bool | dict[str, Any] | None = None,
    vecnormalize_path: str | os.PathLike[str] | None = None,
    frame_stack: int | None = None,
    render_mode: str | None = None,
    wrapper_class: type[gym.Wrapper] | None = None,
) -> VecEnv:
    """
    ``n_envs`` copies of the env, wrapped as the zoo does.

    :param env_id: a sb3_dpc env id
    :param n_envs: parallel copies
    :param seed: seed of the first copy (the others ``seed + i``)
    :param env_kwargs: the env's kwargs (for ``deployment``, ``action_confounding`` is set to 0)
    :param deployment: the kappa = 0 deployment env (evaluation): VecNormalize frozen, rewards not normalised
    :param monitor_dir: where the Monitor files go (``None``: not written)
    :param vec_env: "dummy" or "subproc"
    :param normalize: ``normalize`` of the config (true or VecNormalize kwargs)
    :param vecnormalize_path: saved VecNormalize statistics to load (a continued run, enjoy)
    :param frame_stack: frames stacked by VecFrameStack
    :param render_mode: the envs' render mode (enjoy's ``--video``: "rgb_array")
    :param wrapper_class: wraps each env after its Monitor (:func:`train_env_wrapper`)
    """
    if vec_env not in VEC_ENV_CLASSES:
        raise ValueError(f"vec_env must be one of {list(VEC_ENV_CLASSES)}, got {vec_env!r}")
    kwargs = {**env_kwargs, "action_confounding": 0.0} if deployment else dict(env_kwargs)
    if render_mode is not None:
        kwargs["render_mode"] = render_mode
    # gym.make of the spec (not of the id string): subprocess envs import the entry point, which registers the ids
    env = make_vec_env(
        partial(gym.make, gym.spec(env_id)),
        n_envs=n_envs,
        seed=seed,
        env_kwargs=kwargs,
        monitor_dir=None if monitor_dir is None else str(monitor_dir),
        wrapper_class=wrapper_class,
        vec_env_cls=VEC_ENV_CLASSES[vec_env],
    )
    if vecnormalize_path is not None:
        env = VecNormalize.load(str(vecnormalize_path), env)
        if deployment:
            env.training, env.norm_reward = False, False
    elif (norm_kwargs := normalize_kwargs(normalize)) is not None:
        if deployment:
            norm_kwargs.update(training=False, norm_reward=False)
        env = VecNormalize(env, **norm_kwargs)
    if frame_stack is not None:
        env = VecFrameStack(env, frame_stack)
    return env
