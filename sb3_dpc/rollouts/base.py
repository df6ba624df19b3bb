"""
The rollout-strategy interface of :class:`~sb3_dpc.callbacks.DPCDynamicsCallback` and what the uncertainty-aware
strategies share: one model step from the members' predictive Gaussians, storing rows, the logged statistics.

A strategy decides, for one rollout round from real start states, how far each synthetic row is propagated and
which of its transitions go to the model buffer (MBPO: all, for a scheduled horizon; M2AC: the least uncertain
share of each step; MACURA: every row until its uncertainty first crosses a threshold).

Predictive distribution of a member (M2AC, MACURA): member k's Gaussian N(μ_k, diag σ²_k) over [s', r], read
from :meth:`~sb3_dpc.world_models.base.WorldModel.member_predictions`. For the naive model these are its
Gaussian heads. The bridge model has no likelihood: μ_k is member k's bridge h_k(s, a, w) at one draw w ~ p(w | s)
per row, the same draw for every member (``ROLLOUT_PROXY_SAMPLES``), and σ²_k its held-out residual variance per
output (the spread of y around h_k(s, a, w), computed at the end of each fit). The rows' uncertainty is therefore
the disagreement of the members' bridges at a common w, with no Monte-Carlo noise of separate draws in it, and a
step costs one forward per member, as the naive model's (integrating w over K draws per row would cost K). The
adjusted model likewise evaluates its Gaussian heads at one shared draw. Both hosts step each row with a draw from
the Gaussian of one uniformly random elite (the one M2AC's uncertainty singles out): for the naive model exactly
:meth:`~sb3_dpc.world_models.base.WorldModel.sample`; for the bridge h_k(s, a, w) plus its residual noise, so over
the w draw the row follows the interventional distribution when W pins down U (MBPO's host plugs one w draw into
the bridge too, without the residual noise unless the bridge's ``sample_residual_noise``).
"""

from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.policies import BasePolicy

from sb3_dpc.buffers import ModelReplayBuffer
from sb3_dpc.envs.termination import TerminationFn
from sb3_dpc.world_models.base import WorldModel

#: floor on predictive variances in the divergences (a deterministic output would otherwise divide by zero)
VARIANCE_FLOOR = 1e-12
#: draws of w ~ p(w | s) per row (shared by the elites) in the members' moments of an uncertainty-aware step
ROLLOUT_PROXY_SAMPLES = 1
#: uncertainty quantiles logged per round, as ``model/uncertainty_q<percent>``
UNCERTAINTY_QUANTILES: tuple[int, ...] = (10, 50, 90)


class RolloutResult(NamedTuple):
    """
    What one rollout round did.

    :param n_stored: synthetic transitions added to the model buffer
    :param metrics: scalars the callback logs as ``model/<name>``
    """

    n_stored: int
    metrics: dict[str, float]


class RolloutStrategy(ABC):
    """
    How a rollout round from real start states fills the model buffer (one strategy per host algorithm).

    A strategy holds its host's hyperparameters and running statistics only; the world model, policy, buffer and
    start states are passed to every :meth:`rollout`.
    """

    #: the fewest elites of the world model the strategy works with (its host checks this when the agent is built)
    min_elites: int = 1

    @abstractmethod
    def max_stored_per_round(self, batch_size: int) -> int:
        """Upper bound on the transitions one round of ``batch_size`` rows stores (sizes the model buffer)."""

    def stored_per_round(self, batch_size: int, epoch: int) -> int:
        """
        Upper bound on the transitions one round at ``epoch`` stores: the model pool serves the newest
        ``model_retain_epochs`` x rounds per epoch x this many (MBPO's pool size; default :meth:`max_stored_per_round`).
        """
        return self.max_stored_per_round(batch_size)

    def make_model_buffer(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str,
        batch_size: int,
    ) -> ReplayBuffer:
        """
        The model buffer this strategy writes to (default: rows of any count per step).

        :param buffer_size: transitions kept
        :param observation_space: the real env's observation space
        :param action_space: the real env's action space
        :param device: the agent's device
        :param batch_size: rollout rows per round
        """
        return ModelReplayBuffer(buffer_size, observation_space, action_space, device=device)

    def get_state(self) -> dict[str, Any]:
        """The running statistics a continued run keeps (plain JSON values; default: none)."""
        return {}

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`get_state` returned."""
        if state:
            raise ValueError(f"{type(self).__name__} keeps no running statistics, got {sorted(state)}")

    @abstractmethod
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
        """
        One rollout round with the current (stochastic) policy.

        :param world_model: the fitted world model
        :param policy: the agent's policy (actions from ``predict(obs, deterministic=False)``, in env units)
        :param start_obs: (n, ds) real observations to draw ``batch_size`` start states from
        :param model_buffer: the buffer from :meth:`make_model_buffer`
        :param termination_fn: the task's vectorised termination
        :param batch_size: rollout rows
        :param epoch: the current epoch (env steps since ``learning_starts`` // ``epoch_length``), for scheduled strategies
        :param rng: source of all randomness of the round
        """


class ModelStep(NamedTuple):
    """
    One synthetic step of a batch of rows.

    :param obs: (n, ds) observations
    :param action: (n, da) the policy's actions (env units)
    :param next_obs: (n, ds) sampled next observations (float32)
    :param reward: (n,) sampled rewards
    :param terminated: (n,) the task's termination on (obs, action, next_obs)
    :param mean: (E, n, ds + 1) the elites' predictive means of [s', r]
    :param var: (E, n, ds + 1) their predictive variances
    :param members: (n,) the elite (index into the E) each row was stepped with
    """

    obs: np.ndarray
    action: np.ndarray
    next_obs: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    mean: np.ndarray
    var: np.ndarray
    members: np.ndarray


def model_step(
    world_model: WorldModel, policy: BasePolicy, obs: np.ndarray, termination_fn: TerminationFn, rng: np.random.Generator
) -> ModelStep:
    """
    Step ``obs`` with the policy's actions and a draw from a uniformly random elite's Gaussian per row (see the
    module docstring for the bridge).

    :raises ValueError: fewer than 2 elites (no ensemble disagreement to measure)
    """
    action, _ = policy.predict(obs, deterministic=False)
    mean, var = world_model.member_predictions(obs, action, rng, proxy_samples=ROLLOUT_PROXY_SAMPLES)
    n_members, n, _ = mean.shape
    if n_members < 2:
        raise ValueError(f"uncertainty-aware rollouts need >= 2 elites (world model n_elites), got {n_members}")
    members = rng.integers(n_members, size=n)
    rows = np.arange(n)
    noise = rng.standard_normal(mean.shape[1:]).astype(np.float32)
    draw = mean[members, rows] + np.sqrt(var[members, rows]) * noise
    next_obs = draw[:, :-1].astype(np.float32)
    terminated = np.asarray(termination_fn(obs, action, next_obs), dtype=bool)
    return ModelStep(obs, action, next_obs, draw[:, -1].astype(np.float32), terminated, mean, var, members)


def store_rows(model_buffer: ReplayBuffer, policy: BasePolicy, step: ModelStep, rows: np.ndarray, reward: np.ndarray) -> int:
    """
    Add the ``rows`` of ``step`` (with the given rewards, terminations as dones) to the model buffer.

    :return: the number of rows stored
    """
    n = len(rows)
    if n > 0:
        action = policy.scale_action(step.action[rows])
        model_buffer.add(step.obs[rows], step.next_obs[rows], action, reward[rows], step.terminated[rows], [{}] * n)
    return n


def uncertainty_metrics(
    kept_per_step: Sequence[int], uncertainties: Sequence[np.ndarray], batch_size: int, horizon: int
) -> dict[str, float]:
    """
    The statistics every uncertainty-aware round logs.

    :param kept_per_step: rows stored at each step that ran (at most ``horizon``)
    :param uncertainties: the uncertainty of every row simulated at each step
    :param batch_size: rollout rows of the round
    :param horizon: the round's longest horizon
    :return: ``rollout_horizon``, ``mean_horizon`` (stored transitions per rollout row), ``kept_fraction`` (stored
        / (batch_size x horizon)), ``kept_fraction_<j>`` (rows stored at model step j = 1..horizon / batch_size)
        and ``uncertainty_q<p>`` over all simulated rows
    """
    stored = int(sum(kept_per_step))
    kept = list(kept_per_step) + [0] * (horizon - len(kept_per_step))
    metrics = {
        "rollout_horizon": float(horizon),
        "mean_horizon": stored / batch_size,
        "kept_fraction": stored / (batch_size * horizon),
    }
    metrics.update({f"kept_fraction_{j + 1}": kept[j] / batch_size for j in range(horizon)})
    values = np.concatenate(uncertainties)
    for q, value in zip(UNCERTAINTY_QUANTILES, np.percentile(values, UNCERTAINTY_QUANTILES), strict=True):
        metrics[f"uncertainty_q{q}"] = float(value)
    return metrics


class RowwiseRolloutStrategy(RolloutStrategy):
    """A strategy that decides per row (M2AC, MACURA): a round draws its start states, then :meth:`rollout_from`."""

    min_elites = 2  # the rows' uncertainty is the elites' disagreement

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
        """From ``batch_size`` start states drawn (with replacement) from ``start_obs``: see :meth:`rollout_from`."""
        starts = start_obs[rng.integers(len(start_obs), size=batch_size)]
        return self.rollout_from(world_model, policy, starts, model_buffer, termination_fn, rng)

    @abstractmethod
    def rollout_from(
        self,
        world_model: WorldModel,
        policy: BasePolicy,
        starts: np.ndarray,
        model_buffer: ReplayBuffer,
        termination_fn: TerminationFn,
        rng: np.random.Generator,
    ) -> RolloutResult:
        """One round with a row per start state in ``starts`` (the other arguments as in :meth:`rollout`)."""
