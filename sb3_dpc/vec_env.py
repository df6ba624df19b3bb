"""``ModelVecEnv``: a batched synthetic VecEnv that steps a world model (MBPO's branched rollouts)."""

from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvObs, VecEnvStepReturn

from sb3_dpc.envs.termination import TerminationFn, never
from sb3_dpc.world_models.base import WorldModel

StartSampler = Callable[[int, np.random.Generator], np.ndarray]


class ModelVecEnv(VecEnv):
    """
    ``num_envs`` synthetic episodes stepped together through ``world_model.sample`` (one elite and, for the bridge,
    one proxy draw per row). Episodes start from real observations drawn by ``start_sampler``, end when the task's
    vectorised ``termination_fn`` fires (``terminated``) or after ``max_episode_steps`` (truncated, with
    ``info["TimeLimit.truncated"] = True``), and reset automatically, with ``info["terminal_observation"]`` as in
    SB3's VecEnvs. The actions given to ``step`` are in env units and act as interventions do(A = a).
    Observations are in the world model's (raw env) space; for a policy trained under ``VecNormalize`` wrap this env
    in a ``VecNormalize`` with the training statistics (``training=False``), as for the real env.

    The VecEnv contract: the rows are one batch of a single world model, not separate envs, so
    ``get_attr`` / ``set_attr`` read and write the attribute of this ``ModelVecEnv`` (for every index, or all indices
    at once), ``env_is_wrapped`` is ``False``, ``seed`` reseeds the start draws and the model's sampling,
    ``set_options`` accepts no options (episodes start from ``start_sampler`` states), ``render`` / ``get_images``
    have nothing to draw (``render_mode`` is ``None``), and ``env_method`` raises ``NotImplementedError``: call the
    world model (``env.world_model``) directly.

    :param world_model: a fitted world model
    :param observation_space: the real env's observation space
    :param action_space: the real env's (Box) action space
    :param num_envs: rollout batch size
    :param start_sampler: ``(n, rng) -> (n, obs_dim)`` real start observations (e.g. from the replay buffer)
    :param termination_fn: ``(obs, action, next_obs) -> bool (n,)``
    :param max_episode_steps: horizon of one synthetic episode
    :param seed: seeds the start draws and the model's sampling
    """

    def __init__(
        self,
        world_model: WorldModel,
        observation_space: spaces.Box,
        action_space: spaces.Box,
        num_envs: int,
        start_sampler: StartSampler,
        termination_fn: TerminationFn = never,
        max_episode_steps: int = 1,
        seed: int | None = None,
    ):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
        self.world_model = world_model
        self.start_sampler = start_sampler
        self.termination_fn = termination_fn
        self.max_episode_steps = int(max_episode_steps)
        self.render_mode = None  # read by VecEnv.__init__ through get_attr
        self.rng = np.random.default_rng(seed)
        super().__init__(num_envs, observation_space, action_space)
        self._obs = np.zeros((num_envs, *observation_space.shape), dtype=np.float32)
        self._steps = np.zeros(num_envs, dtype=np.int64)
        self._actions: np.ndarray | None = None

    def seed(self, seed: int | None = None) -> Sequence[None | int]:
        self.rng = np.random.default_rng(seed)
        return [seed] * self.num_envs

    def _starts(self, n: int) -> np.ndarray:
        starts = np.asarray(self.start_sampler(n, self.rng), dtype=np.float32)
        if starts.shape != (n, *self.observation_space.shape):
            raise ValueError(f"start_sampler returned shape {starts.shape}, expected {(n, *self.observation_space.shape)}")
        return starts

    def reset(self) -> VecEnvObs:
        self._obs = self._starts(self.num_envs)
        self._steps[:] = 0
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return self._obs.copy()

    def step_async(self, actions: np.ndarray) -> None:
        actions = np.asarray(actions, dtype=np.float32).reshape(self.num_envs, *self.action_space.shape)
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        if self._actions is None:
            raise RuntimeError("step_wait() called without step_async()")
        actions, self._actions = self._actions, None
        next_obs, rewards = self.world_model.sample(self._obs, actions, self.rng)
        next_obs = next_obs.astype(np.float32)
        terminated = np.asarray(self.termination_fn(self._obs, actions, next_obs), dtype=bool)
        self._steps += 1
        truncated = (self._steps >= self.max_episode_steps) & ~terminated
        dones = terminated | truncated
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        if dones.any():
            done_rows = np.flatnonzero(dones)
            for i in done_rows:
                infos[i]["terminal_observation"] = next_obs[i].copy()
                infos[i]["TimeLimit.truncated"] = bool(truncated[i])
            next_obs[done_rows] = self._starts(len(done_rows))
            self._steps[done_rows] = 0
        self._obs = next_obs
        return next_obs.copy(), rewards.astype(np.float32), dones, infos

    def close(self) -> None:
        return None

    def set_options(self, options: list[dict] | dict | None = None) -> None:
        """
        Accepts no reset options: a synthetic episode starts from a ``start_sampler`` state.

        :param options: ``None`` or empty
        :raises ValueError: for any option
        """
        given = [options] if isinstance(options, dict) else list(options or [])
        if any(given):
            raise ValueError(
                f"ModelVecEnv takes no reset options (its episodes start from start_sampler states), got {options!r}"
            )

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [None] * self.num_envs

    def _indices(self, indices: VecEnvIndices) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        return [indices] if isinstance(indices, int) else list(indices)

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return [getattr(self, attr_name)] * len(self._indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        if sorted(set(self._indices(indices))) != list(range(self.num_envs)):
            raise ValueError(
                f"ModelVecEnv's rows share their attributes: set {attr_name!r} for all indices (indices=None), got {indices!r}"
            )
        setattr(self, attr_name, value)

    def env_method(
        self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any
    ) -> list[Any]:
        raise NotImplementedError(
            f"ModelVecEnv's rows are one batch of a world model, not separate envs, so there is no per-env method "
            f"{method_name!r}: call the world model (env.world_model) or this ModelVecEnv directly"
        )

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return [False] * len(self._indices(indices))
