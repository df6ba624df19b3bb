"""Reading rl-zoo-style YAML hyperparameters (keyed by env id, with a ``default:`` block) and validating them."""

import inspect
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import yaml
from stable_baselines3 import SAC
from stable_baselines3.common.vec_env import VecNormalize

from sb3_dpc.algos import ALGOS, SACDPC
from sb3_dpc.rollouts import rollout_kwargs_names
from sb3_dpc.utils import is_int, is_number
from sb3_dpc.world_models import BridgeWorldModel, NaiveWorldModel, WorldModel

CONFIG_DIR = Path(__file__).resolve().parent.parent / "zoo_configs"
PRESETS: tuple[str, ...] = ("full", "cpu")
# Keys of a config section that are not constructor arguments of the agent (n_envs, normalize, frame_stack: the RL
# Zoo's meanings: parallel training envs, VecNormalize (true or its kwargs), VecFrameStack's n_stack).
RUN_KEYS: tuple[str, ...] = (
    "n_timesteps", "policy", "env_kwargs", "eval_freq", "eval_episodes", "n_envs", "normalize", "frame_stack",
)  # fmt: skip
# Mapping-valued keys, and the callable whose arguments their keys must be.
_MAPPING_KEYS = ("policy_kwargs", "replay_buffer_kwargs", "env_kwargs", "world_model_kwargs", "model_fit_kwargs")


def config_path(algo: str, preset: str = "full") -> Path:
    """``zoo_configs/<algo>.yml`` (full scale) or ``zoo_configs/cpu/<algo>.yml`` (laptop scale)."""
    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {PRESETS}, got {preset!r}")
    folder = CONFIG_DIR if preset == "full" else CONFIG_DIR / preset
    return folder / f"{algo}.yml"


def allowed_keys(algo: str) -> set[str]:
    """Constructor arguments of the algorithm's agent class, plus the run keys."""
    agent_class = ALGOS[algo].agent_class
    classes = [agent_class, SAC] if agent_class is SACDPC else [SAC]
    names = {name for cls in classes for name in inspect.signature(cls.__init__).parameters}
    # Set by the runner, not by a config file:
    names -= {"self", "kwargs", "policy", "env", "_init_setup_model", "world_model", "rollout_strategy", "replay_buffer_class"}
    names -= {"oracle_env", "seed", "device", "tensorboard_log", "verbose"}
    return names | set(RUN_KEYS)


def load_hyperparams(path: str | os.PathLike[str], env_id: str, algo: str) -> dict[str, Any]:
    """
    The ``default`` section of a YAML file updated by the ``env_id`` section (either may be missing, not both).

    :raises ValueError: unreadable YAML, no section for the env, unknown keys (naming the allowed ones)
    """
    path = Path(path)
    try:
        content = yaml.safe_load(path.read_text())
    except OSError as error:
        raise ValueError(f"cannot read hyperparameter file {path}: {error}") from error
    except yaml.YAMLError as error:
        raise ValueError(f"hyperparameter file {path} is not valid YAML: {error}") from error
    if not isinstance(content, dict):
        raise ValueError(f"hyperparameter file {path} must map env ids (and 'default') to sections")
    if env_id not in content and "default" not in content:
        raise ValueError(f"{path} has no section for {env_id} and no 'default' section; sections: {sorted(content)}")
    params = {**(content.get("default") or {}), **(content.get(env_id) or {})}
    check_keys(params, algo, f"{path} [{env_id}]")
    check_values(params, algo, f"{path} [{env_id}]")
    return params


def merge_params(config: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """
    ``config`` updated by ``overrides``; where both give a mapping (``policy_kwargs``, ``world_model_kwargs``, ...),
    the override's keys go on top of the config's instead of replacing the whole mapping, so
    ``-params "world_model_kwargs:{ensemble_size: 5}"`` keeps the config's other world model settings.
    """
    merged = dict(config)
    for key, value in overrides.items():
        base = merged.get(key)
        merged[key] = {**base, **value} if isinstance(base, dict) and isinstance(value, dict) else value
    return merged


def check_keys(params: dict[str, Any], algo: str, where: str) -> None:
    """
    Raise a ValueError naming the allowed keys if ``params`` has any other, or ``rollout_kwargs`` (a mapping) names
    an argument the algorithm's rollout strategy does not take.
    """
    unknown = sorted(set(params) - allowed_keys(algo))
    if unknown:
        raise ValueError(f"unknown hyperparameter(s) {unknown} in {where} for {algo}; allowed: {sorted(allowed_keys(algo))}")
    rollout_kwargs = params.get("rollout_kwargs")
    if rollout_kwargs is None:
        return
    strategy = ALGOS[algo].rollout_strategy
    if not isinstance(rollout_kwargs, dict):
        raise ValueError(f"rollout_kwargs in {where} must be a mapping, got {rollout_kwargs!r}")
    allowed = rollout_kwargs_names(strategy)
    unknown = sorted(set(rollout_kwargs) - set(allowed))
    if unknown:
        raise ValueError(
            f"unknown rollout_kwargs {unknown} in {where} for {algo} (rollout strategy {strategy!r}); allowed: {allowed}"
        )


def _defaults(algo: str) -> dict[str, Any]:
    """Constructor defaults of the agent class (SACDPC's own over SAC's)."""
    classes = [SAC, ALGOS[algo].agent_class] if ALGOS[algo].agent_class is SACDPC else [SAC]
    return {
        name: parameter.default
        for cls in classes
        for name, parameter in inspect.signature(cls.__init__).parameters.items()
        if parameter.default is not inspect.Parameter.empty
    }


def _argument_names(function: Callable[..., Any], skip: int) -> list[str]:
    return list(inspect.signature(function).parameters)[skip:]


def world_model_kwargs_names(algo: str) -> list[str]:
    """Keys ``world_model_kwargs`` may have for a model-based algo (the world model's constructor arguments)."""
    model_class = NaiveWorldModel if ALGOS[algo].world_model == "naive" else BridgeWorldModel
    names = _argument_names(model_class.__init__, 1)
    return [name for name in names if name not in ("obs_dim", "action_dim", "proxy_w_dim", "proxy_z_dim", "device", "seed")]


def check_values(params: dict[str, Any], algo: str, where: str) -> None:
    """
    Raise a ValueError naming what is allowed if a value has the wrong type or range: counts are positive
    integers, rates are numbers, mappings are mappings with known keys, ``normalize`` is a bool or VecNormalize's
    kwargs, ``frame_stack`` a positive integer for the model-free ``sac`` only.

    :param params: a config section or ``-params`` overrides (keys already checked by :func:`check_keys`)
    :param algo: the ``--algo`` name
    :param where: named in the error (the file and section, or the flag)
    """

    def fail(key: str, allowed: str) -> None:
        raise ValueError(f"{key} in {where} must be {allowed}, got {params[key]!r}")

    positive = ("n_timesteps", "eval_episodes", "n_envs", "buffer_size", "batch_size", "model_train_freq")
    positive += ("rollout_batch_size", "epoch_length", "model_retain_epochs", "kstep_horizon", "kstep_eval_freq")
    for key in positive:
        if key in params and not (is_int(params[key]) and params[key] >= 1):
            fail(key, "an integer >= 1")
    if "eval_freq" in params and not (is_int(params["eval_freq"]) and (params["eval_freq"] >= 1 or params["eval_freq"] == -1)):
        fail("eval_freq", "an integer >= 1 (env steps between evaluations) or -1 (no evaluation)")
    if "learning_starts" in params and not (is_int(params["learning_starts"]) and params["learning_starts"] >= 0):
        fail("learning_starts", "an integer >= 0")
    if "gradient_steps" in params and not (
        is_int(params["gradient_steps"]) and (params["gradient_steps"] >= 1 or params["gradient_steps"] == -1)
    ):
        fail("gradient_steps", "an integer >= 1, or -1 (as many as env steps)")
    for key in ("gamma", "tau", "real_ratio"):
        if key in params and not (is_number(params[key]) and 0.0 <= params[key] <= 1.0):
            fail(key, "a number in [0, 1]")
    if "learning_rate" in params and not (is_number(params["learning_rate"]) and params["learning_rate"] > 0):
        fail("learning_rate", "a number > 0")
    train_freq = params.get("train_freq")
    if "train_freq" in params and not (
        (is_int(train_freq) and train_freq >= 1)
        or (
            isinstance(train_freq, (list, tuple))
            and len(train_freq) == 2
            and is_int(train_freq[0])
            and train_freq[0] >= 1
            and train_freq[1] in ("step", "episode")
        )
    ):
        fail("train_freq", "an integer >= 1 or [n, 'step' | 'episode'] with n >= 1")
    if "policy" in params and not isinstance(params["policy"], str):
        fail("policy", "a policy name such as MlpPolicy")
    for key in _MAPPING_KEYS + ("rollout_kwargs",):
        if params.get(key) is not None and not isinstance(params[key], dict):
            fail(key, "a mapping {key: value, ...}")
    _check_mapping_keys(params, algo, where)
    _check_run_wrappers(params, algo, where, fail)
    for key, default in _defaults(algo).items():
        if key in params and key not in RUN_KEYS and isinstance(default, bool) and not isinstance(params[key], bool):
            fail(key, "true or false")


def _check_mapping_keys(params: dict[str, Any], algo: str, where: str) -> None:
    allowed: dict[str, list[str]] = {}
    if ALGOS[algo].world_model is not None:
        allowed["world_model_kwargs"] = world_model_kwargs_names(algo)
        allowed["model_fit_kwargs"] = _argument_names(WorldModel.fit, 2)
    for key, names in allowed.items():
        unknown = sorted(set(params.get(key) or {}) - set(names))
        if unknown:
            raise ValueError(f"unknown {key} {unknown} in {where} for {algo}; allowed: {names}")
    for name, value in (params.get("model_fit_kwargs") or {}).items():
        if value is not None and not (is_int(value) and value >= 1):
            raise ValueError(f"model_fit_kwargs {name} in {where} for {algo} must be an integer >= 1 or null, got {value!r}")


def _check_run_wrappers(params: dict[str, Any], algo: str, where: str, fail: Callable[[str, str], None]) -> None:
    normalize = params.get("normalize")
    vec_normalize_names = _argument_names(VecNormalize.__init__, 2)
    if "normalize" in params and not isinstance(normalize, (bool, dict)):
        fail("normalize", f"true, false or a mapping of VecNormalize kwargs {vec_normalize_names}")
    if isinstance(normalize, dict):
        unknown = sorted(set(normalize) - set(vec_normalize_names))
        if unknown:
            raise ValueError(f"unknown normalize kwargs {unknown} in {where}; allowed: {vec_normalize_names}")
    frame_stack = params.get("frame_stack")
    if frame_stack is None:
        return
    if not (is_int(frame_stack) and frame_stack >= 1):
        fail("frame_stack", "an integer >= 1 (frames stacked by VecFrameStack)")
    if ALGOS[algo].world_model is not None:
        raise ValueError(
            f"frame_stack in {where} applies to the model-free algo only (sac): the world model of {algo} predicts the "
            "env's own next observation"
        )
