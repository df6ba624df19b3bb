"""
M2AC's masked rollouts (Pan et al. 2020, "Trust the Model When It Is Confident: Masked Model-based Actor-Critic").

Every step keeps the least uncertain share w_h of the rows by the one-vs-rest uncertainty and stores them with an
uncertainty-penalised reward; masked rows are not stored but keep propagating.
"""

import numpy as np
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.policies import BasePolicy

from sb3_dpc.envs.termination import TerminationFn
from sb3_dpc.rollouts.base import (
    VARIANCE_FLOOR,
    RolloutResult,
    RowwiseRolloutStrategy,
    model_step,
    store_rows,
    uncertainty_metrics,
)
from sb3_dpc.utils import check_number
from sb3_dpc.world_models.base import WorldModel


def one_vs_rest_kl(mean: np.ndarray, var: np.ndarray, members: np.ndarray) -> np.ndarray:
    """
    M2AC's one-vs-rest uncertainty u = KL(N(μ_k, Σ_k) ‖ N(μ_−k, Σ_−k)) per row, where k is the row's member and
    N(μ_−k, Σ_−k) the moment-matched Gaussian of the other members' mixture (M2AC; diagonal covariances).

    :param mean: (E, n, d) the members' predictive means, E >= 2
    :param var: (E, n, d) their predictive variances
    :param members: (n,) the member k of each row
    :return: (n,) float64
    """
    n_members, n, _ = mean.shape
    rows = np.arange(n)
    mean = mean.astype(np.float64)
    var = np.maximum(var.astype(np.float64), VARIANCE_FLOOR)
    mean_k, var_k = mean[members, rows], var[members, rows]
    # the mixture of the other E - 1 members, moment-matched: the mean of their means, and the mean of their
    # variances plus the spread of their means (its second moment minus the squared mean, without cancellation)
    rest = (np.arange(n_members)[:, None] != members[None, :])[..., None] / (n_members - 1)
    mean_rest = (rest * mean).sum(axis=0)
    var_rest = np.maximum((rest * (var + (mean - mean_rest) ** 2)).sum(axis=0), VARIANCE_FLOOR)
    return 0.5 * (np.log(var_rest / var_k) + (var_k + (mean_k - mean_rest) ** 2) / var_rest - 1.0).sum(axis=-1)


def keep_ratio(step: int, horizon: int) -> float:
    """
    M2AC's keep rate at model step ``step`` (h = 0 .. H - 1): w = 1/2 if H = 1, else w_h = (H − h) / (2(H + 1)).

    The first step is h = 0 (u_0 as in MACURA), so every step keeps rows: w_0 = H / (2(H + 1)), w_{H−1} =
    1 / (2(H + 1)), and a round stores about H/4 x B transitions.
    """
    if not 0 <= step < horizon:
        raise ValueError(f"step must be in [0, {horizon}), got {step}")
    return 0.5 if horizon == 1 else (horizon - step) / (2 * (horizon + 1))


def keep_count(n_rows: int, step: int, horizon: int) -> int:
    """int(B · w_h): rows stored at step ``step`` out of ``n_rows`` propagated ones."""
    return int(n_rows * keep_ratio(step, horizon))


class M2ACRollout(RowwiseRolloutStrategy):
    """
    M2AC's masked rollouts: ``batch_size`` rows for ``horizon`` steps; at step h the int(B_h · w_h) rows of
    lowest one-vs-rest uncertainty u (B_h: rows still propagated) are stored with reward r − α·u; the others are
    masked (not stored) but keep propagating; terminated rows stop. Each row is stepped with the member its
    uncertainty singles out (see :mod:`sb3_dpc.rollouts.base` for the members' Gaussians, bridge included).

    :param horizon: rollout length H (M2AC: 10)
    :param penalty_coef: reward penalty α (M2AC: 1e-3)
    """

    def __init__(self, horizon: int = 10, penalty_coef: float = 1e-3):
        check_number("horizon", horizon, 1, integer=True)
        check_number("penalty_coef", penalty_coef, 0.0)
        self.horizon = int(horizon)
        self.penalty_coef = float(penalty_coef)

    def max_stored_per_round(self, batch_size: int) -> int:
        return sum(keep_count(batch_size, step, self.horizon) for step in range(self.horizon))

    def rollout_from(
        self,
        world_model: WorldModel,
        policy: BasePolicy,
        starts: np.ndarray,
        model_buffer: ReplayBuffer,
        termination_fn: TerminationFn,
        rng: np.random.Generator,
    ) -> RolloutResult:
        """
        One masked round, a row per start state; logs the shared uncertainty statistics
        (:func:`~sb3_dpc.rollouts.base.uncertainty_metrics`) and ``reward_penalty`` (mean α·u of the stored rows).

        :param starts: (B, ds) the start state of every row (the other arguments as in :meth:`rollout`)
        """
        batch_size = len(starts)
        obs = np.asarray(starts, dtype=np.float32)
        kept_per_step: list[int] = []
        uncertainties: list[np.ndarray] = []
        penalties: list[np.ndarray] = []
        for step in range(self.horizon):
            if len(obs) == 0:
                break
            transition = model_step(world_model, policy, obs, termination_fn, rng)
            uncertainty = one_vs_rest_kl(transition.mean, transition.var, transition.members)
            kept = np.argsort(uncertainty, kind="stable")[: keep_count(len(obs), step, self.horizon)]
            penalty = self.penalty_coef * uncertainty
            reward = (transition.reward - penalty).astype(np.float32)  # M2AC's penalised reward r − α·u
            kept_per_step.append(store_rows(model_buffer, policy, transition, kept, reward))
            uncertainties.append(uncertainty)
            penalties.append(penalty[kept])
            obs = transition.next_obs[~transition.terminated]
        metrics = uncertainty_metrics(kept_per_step, uncertainties, batch_size, self.horizon)
        stored_penalties = np.concatenate(penalties)
        metrics["reward_penalty"] = float(stored_penalties.mean()) if len(stored_penalties) else 0.0
        return RolloutResult(sum(kept_per_step), metrics)
