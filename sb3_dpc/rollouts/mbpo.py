"""MBPO's rollouts (Janner et al. 2019): every transition of a scheduled horizon goes to the model buffer."""

from collections.abc import Sequence

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.policies import BasePolicy

from sb3_dpc.buffers import RetainedReplayBuffer
from sb3_dpc.envs.termination import TerminationFn
from sb3_dpc.rollouts.base import RolloutResult, RolloutStrategy
from sb3_dpc.utils import is_int
from sb3_dpc.vec_env import ModelVecEnv
from sb3_dpc.world_models.base import WorldModel


def rollout_horizon(epoch: int, schedule: Sequence[int]) -> int:
    """MBPO's linear horizon schedule ``[e0, e1, k0, k1]``: k0 before epoch e0, k1 after e1, linear between."""
    e0, e1, k0, k1 = schedule
    if epoch <= e0 or e1 <= e0:
        return int(k0 if epoch <= e0 else k1)
    fraction = min((epoch - e0) / (e1 - e0), 1.0)
    return int(k0 + fraction * (k1 - k0))


def check_schedule(schedule: Sequence[int]) -> tuple[int, int, int, int]:
    """Validate ``[e0, e1, k0, k1]`` (epochs e0 <= e1, horizons >= 1)."""
    well_formed = isinstance(schedule, Sequence) and not isinstance(schedule, str) and len(schedule) == 4
    if not (well_formed and all(is_int(value) for value in schedule)):
        raise ValueError(f"rollout_schedule must be [e0, e1, k0, k1] of integers, got {schedule!r}")
    e0, e1, k0, k1 = (int(v) for v in schedule)
    if e0 < 0 or e1 < e0 or k0 < 1 or k1 < 1:
        raise ValueError(f"rollout_schedule needs 0 <= e0 <= e1 and horizons k0, k1 >= 1, got {schedule!r}")
    return e0, e1, k0, k1


def branched_rollouts(
    world_model: WorldModel,
    policy: BasePolicy,
    start_obs: np.ndarray,
    model_buffer: ReplayBuffer,
    termination_fn: TerminationFn,
    batch_size: int,
    horizon: int,
    rng: np.random.Generator,
) -> int:
    """
    One MBPO round: ``horizon`` steps of ``batch_size`` rows through :class:`ModelVecEnv` (rows that terminate
    restart from a fresh real state) with the current (stochastic) policy; every synthetic transition is stored.

    :param world_model: the fitted world model (stepped with ``world_model.sample``)
    :param policy: the agent's policy
    :param start_obs: (n, ds) real observations the start states are drawn from
    :param model_buffer: a buffer taking ``batch_size`` rows per ``add``
    :param termination_fn: the task's vectorised termination
    :param batch_size: rollout rows (``ModelVecEnv.num_envs``)
    :param horizon: steps of the round
    :param rng: seeds the :class:`ModelVecEnv`
    :return: the number of stored transitions
    """

    def starts(n: int, start_rng: np.random.Generator) -> np.ndarray:
        return start_obs[start_rng.integers(len(start_obs), size=n)]

    env = ModelVecEnv(
        world_model,
        policy.observation_space,
        policy.action_space,
        batch_size,
        starts,
        termination_fn,
        max_episode_steps=horizon,
        seed=int(rng.integers(2**31)),
    )
    obs = env.reset()
    for _ in range(horizon):
        actions, _ = policy.predict(obs, deterministic=False)
        next_obs, rewards, dones, infos = env.step(actions)
        stored_next = next_obs.copy()
        for i in np.flatnonzero(dones):
            stored_next[i] = infos[i]["terminal_observation"]
        model_buffer.add(obs, stored_next, policy.scale_action(actions), rewards, dones, infos)
        obs = next_obs
    return horizon * batch_size


class MBPORollout(RolloutStrategy):
    """
    MBPO's branched rollouts: ``batch_size`` rows for the horizon of MBPO's schedule at the current epoch, every
    transition stored (MBPO appendix C; the callback's default strategy).

    :param rollout_schedule: ``[e0, e1, k0, k1]``: horizon k0 up to epoch e0, k1 from e1 on, linear between
    """

    def __init__(self, rollout_schedule: Sequence[int] = (20, 100, 1, 1)):
        self.rollout_schedule = check_schedule(rollout_schedule)

    def max_stored_per_round(self, batch_size: int) -> int:
        return max(self.rollout_schedule[2:]) * batch_size

    def stored_per_round(self, batch_size: int, epoch: int) -> int:
        return rollout_horizon(epoch, self.rollout_schedule) * batch_size  # MBPO's pool follows the epoch's horizon

    def make_model_buffer(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str,
        batch_size: int,
    ) -> ReplayBuffer:
        # one column per rollout row, as MBPO's rounds always store batch_size rows per step
        return RetainedReplayBuffer(
            buffer_size, observation_space, action_space, device=device, n_envs=batch_size, handle_timeout_termination=True
        )

    def rollout(
        self,
        world_model: WorldModel,
        policy: BasePolicy,
        start_obs: np.ndarray,
        model_buffer: ReplayBuffer,
        termination_fn: TerminationFn,
        batch_size: int,
        epoch: int,
        rng: np.random.Generator,
    ) -> RolloutResult:
        """One round of the scheduled horizon; logs ``rollout_horizon``, ``mean_horizon`` and ``kept_fraction`` (1)."""
        horizon = rollout_horizon(epoch, self.rollout_schedule)
        stored = branched_rollouts(world_model, policy, start_obs, model_buffer, termination_fn, batch_size, horizon, rng)
        metrics = {"rollout_horizon": float(horizon), "mean_horizon": stored / batch_size, "kept_fraction": 1.0}
        return RolloutResult(stored, metrics)
