"""
The k-step interventional model error (DESIGN.md §5; seed Tables 1, 3-6).

Start states are held-out real transitions (their ``sim_state``); the actions are a fixed open-loop sequence
(default: the behaviour policy's own actions a_t, without the reflex); the truth is the env oracle's
interventional mean over M simulator copies. The model is rolled out open-loop from the same start observation
under one of two protocols:

- ``"monte_carlo"`` (default): N rollouts of the model's own sampling (:meth:`WorldModel.sample`: the naive
  ensemble a Gaussian draw from a random elite, the bridge one w ~ p(w | s) into a random elite, per step), their
  mean against the oracle's mean. A perfect model's error is then only Monte-Carlo noise,
  ``Var[s_k] (1/N + 1/M)`` per coordinate, which is reported as the floor.
- ``"mean"``: the model's interventional mean prediction fed back as the next input. Even a perfect one-step
  model then pays the gap between the mean of the dynamics and the dynamics of the mean at k > 1 (not in the
  reported floor, which is the truth's Monte-Carlo part only).

The error at step k is the mean over start states and observation dimensions of the squared difference, in raw
units (the seed's tables) and standardised (each coordinate divided by its std in the data).
"""

from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from sb3_dpc.data import CollectedData
from sb3_dpc.world_models.base import WorldModel


class InterventionalTruth(NamedTuple):
    """The oracle's interventional means from a set of start states under fixed action sequences."""

    start_obs: np.ndarray  # (n, obs_dim)
    actions: np.ndarray  # (n, k, action_dim)
    obs: np.ndarray  # (n, k, obs_dim)
    reward: np.ndarray  # (n, k)
    obs_se: np.ndarray  # (n, k, obs_dim) Monte-Carlo standard errors
    reward_se: np.ndarray  # (n, k)
    n_samples: int  # M, simulator copies behind each mean


PROTOCOLS: tuple[str, ...] = ("monte_carlo", "mean")


class KStepError(NamedTuple):
    """Per-step curves, index j = horizon j + 1."""

    mse: np.ndarray  # (k,) observation MSE at each step
    reward_mse: np.ndarray  # (k,)
    truth_floor: np.ndarray  # (k,) expected MSE of a perfect model under the protocol (Monte-Carlo noise)
    mse_standardised: np.ndarray  # (k,) MSE with each coordinate divided by its std in the data
    floor_standardised: np.ndarray  # (k,) truth_floor in the same units
    reward_floor: np.ndarray  # (k,)


def oracle_truth(
    env: Any, sim_states: np.ndarray, start_obs: np.ndarray, actions: np.ndarray, n_samples: int = 100, seed: int = 0
) -> InterventionalTruth:
    """
    The oracle's interventional means from given start states under given open-loop action sequences.

    :param env: an env with the oracle ``unwrapped.interventional_mean`` (same kwargs as the data's env)
    :param sim_states: (n, state_size) simulator states of the start observations
    :param start_obs: (n, obs_dim) the start observations
    :param actions: (n, k, action_dim)
    :param n_samples: M, Monte-Carlo copies per start
    :param seed: seeds the oracle
    """
    if not (len(sim_states) == len(start_obs) == len(actions)) or actions.ndim != 3:
        raise ValueError(
            f"need n sim_states, n start_obs and (n, k, action_dim) actions; got {len(sim_states)}, {len(start_obs)}, "
            f"{actions.shape}"
        )
    oracle, rng = env.unwrapped, np.random.default_rng(seed)
    means = [
        oracle.interventional_mean(state, sequence, n_samples=n_samples, seed=int(rng.integers(2**31)))
        for state, sequence in zip(sim_states, actions, strict=True)
    ]
    return InterventionalTruth(
        start_obs=np.asarray(start_obs, dtype=np.float64),
        actions=np.asarray(actions, dtype=np.float64),
        obs=np.stack([m.obs for m in means]),
        reward=np.stack([m.reward for m in means]),
        obs_se=np.stack([m.obs_se for m in means]),
        reward_se=np.stack([m.reward_se for m in means]),
        n_samples=int(n_samples),
    )


def interventional_truth(
    env: Any,
    data: CollectedData,
    horizon: int,
    n_starts: int,
    n_samples: int = 100,
    seed: int = 0,
    actions: np.ndarray | None = None,
    action_policy: Callable[[np.ndarray], np.ndarray] | None = None,
) -> InterventionalTruth:
    """
    Draw ``n_starts`` start rows of ``data`` with ``horizon`` steps left in their episode and compute the oracle.

    :param env: the env the data came from, or one with the same kwargs (its ``unwrapped.interventional_mean``)
    :param data: held-out real data (with ``sim_state``)
    :param horizon: k, the longest horizon evaluated
    :param n_starts: number of start states (fewer if ``data`` has fewer eligible rows)
    :param n_samples: M, Monte-Carlo copies per start
    :param seed: seeds the choice of starts and the oracle
    :param actions: (n_starts, k, action_dim) action sequences to use instead of the data's agent actions
    :param action_policy: batched policy, (n, obs_dim) -> (n, action_dim): step j of each sequence is its action at the
        data's observation j steps after the start (e.g. a trained agent's deterministic actions where it went), instead
        of the data's agent actions; not together with ``actions``
    """
    if actions is not None and action_policy is not None:
        raise ValueError("pass actions or action_policy, not both")
    rng = np.random.default_rng(seed)
    eligible = data.start_indices(horizon)
    if len(eligible) == 0:
        raise ValueError(f"no start state in the data has {horizon} steps left in its episode; collect longer episodes")
    starts = np.sort(rng.choice(eligible, size=min(n_starts, len(eligible)), replace=False))
    if action_policy is not None:
        actions = np.stack([np.asarray(action_policy(data.transitions.obs[starts + j])) for j in range(horizon)], axis=1)
        if actions.shape != (len(starts), horizon, data.agent_action.shape[1]):
            raise ValueError(
                f"action_policy must map (n, obs_dim) observations to (n, {data.agent_action.shape[1]}) actions; the "
                f"stacked sequences have shape {actions.shape}"
            )
    elif actions is None:
        actions = data.action_sequences(starts, horizon)
    elif actions.shape[:2] != (len(starts), horizon):
        raise ValueError(f"actions must have shape ({len(starts)}, {horizon}, action_dim), got {actions.shape}")
    return oracle_truth(env, data.sim_state[starts], data.transitions.obs[starts], actions, n_samples, seed + 1)


def open_loop_rollout(model: WorldModel, start_obs: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """
    Roll ``model``'s interventional mean prediction forward open-loop (the ``"mean"`` protocol).

    :param start_obs: (n, obs_dim)
    :param actions: (n, k, action_dim)
    :return: predicted observations (n, k, obs_dim) and rewards (n, k)
    """
    obs, predicted_obs, predicted_reward = start_obs, [], []
    for t in range(actions.shape[1]):
        obs, reward = model.predict(obs.astype(np.float32), actions[:, t].astype(np.float32))
        predicted_obs.append(obs)
        predicted_reward.append(reward)
    return np.stack(predicted_obs, axis=1), np.stack(predicted_reward, axis=1)


def sampled_rollouts(
    model: WorldModel, start_obs: np.ndarray, actions: np.ndarray, n_rollouts: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """
    ``n_rollouts`` open-loop rollouts of the model's own sampling (:meth:`WorldModel.sample`) from every start.

    :param start_obs: (n, obs_dim)
    :param actions: (n, k, action_dim)
    :param n_rollouts: N >= 1
    :param rng: the rollouts' randomness
    :return: observations (N, n, k, obs_dim) and rewards (N, n, k)
    """
    if n_rollouts < 1:
        raise ValueError(f"n_rollouts must be >= 1, got {n_rollouts}")
    n, k = actions.shape[:2]
    obs = np.tile(np.asarray(start_obs, dtype=np.float32), (n_rollouts, 1))
    tiled_actions = np.tile(np.asarray(actions, dtype=np.float32), (n_rollouts, 1, 1))
    observations, rewards = [], []
    for t in range(k):
        obs, reward = model.sample(obs, tiled_actions[:, t], rng)
        observations.append(obs)
        rewards.append(reward)
    return (
        np.stack(observations, axis=1).reshape(n_rollouts, n, k, -1),
        np.stack(rewards, axis=1).reshape(n_rollouts, n, k),
    )


def kstep_error(
    model: WorldModel,
    truth: InterventionalTruth,
    protocol: str = "monte_carlo",
    n_rollouts: int = 32,
    seed: int = 0,
    obs_std: np.ndarray | None = None,
) -> KStepError:
    """
    The per-step interventional error of ``model`` against the oracle ``truth``.

    :param protocol: "monte_carlo" (the mean of ``n_rollouts`` sampled rollouts) or "mean" (see the module)
    :param n_rollouts: N, sampled rollouts per start (``"monte_carlo"``)
    :param seed: seeds the sampled rollouts
    :param obs_std: (obs_dim,) per-coordinate std for the standardised error (default: of the truth's start states)
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {PROTOCOLS}, got {protocol!r}")
    obs_var, reward_var = truth.obs_se**2, truth.reward_se**2  # Var / M of the truth's means
    if protocol == "monte_carlo":
        rng = np.random.default_rng(seed)
        samples_obs, samples_reward = sampled_rollouts(model, truth.start_obs, truth.actions, n_rollouts, rng)
        obs, reward = samples_obs.mean(axis=0), samples_reward.mean(axis=0)
        # a perfect model's N-sample mean misses the truth's M-sample mean by Var (1/N + 1/M)
        inflation = 1.0 + truth.n_samples / n_rollouts
        obs_var, reward_var = obs_var * inflation, reward_var * inflation
    else:
        obs, reward = open_loop_rollout(model, truth.start_obs, truth.actions)
    scale = truth.start_obs.std(axis=0) if obs_std is None else np.asarray(obs_std, dtype=np.float64)
    scale = np.where(scale > 1e-8, scale, 1.0) ** 2
    squared = (obs - truth.obs) ** 2
    return KStepError(
        mse=squared.mean(axis=(0, 2)),
        reward_mse=((reward - truth.reward) ** 2).mean(axis=0),
        truth_floor=obs_var.mean(axis=(0, 2)),
        mse_standardised=(squared / scale).mean(axis=(0, 2)),
        floor_standardised=(obs_var / scale).mean(axis=(0, 2)),
        reward_floor=reward_var.mean(axis=0),
    )
