"""
MACURA's uncertainty-aware rollout adaptation (Frauenknecht et al. 2024, "Trust the Model Where It Trusts Itself").

Each row is propagated and stored until the ensemble's disagreement on it, the geometric Jensen–Shannon
divergence averaged over member pairs, first reaches a threshold set from the first step's uncertainties.
"""

from collections import deque
from itertools import combinations
from typing import Any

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

#: MACURA's (ζ, ξ) per task (its paper's MuJoCo settings)
MACURA_TASK_DEFAULTS: dict[str, tuple[float, float]] = {
    "Hopper": (90.0, 30.0),
    "HalfCheetah": (95.0, 2.0),
    "Walker2d": (95.0, 0.3),
    "Ant": (95.0, 5.0),
}
#: skew α of the geometric Jensen–Shannon divergence (MACURA: 0.5, the symmetric one)
GEOMETRIC_JSD_ALPHA = 0.5


def geometric_jsd(
    mean1: np.ndarray, var1: np.ndarray, mean2: np.ndarray, var2: np.ndarray, alpha: float = GEOMETRIC_JSD_ALPHA
) -> np.ndarray:
    """
    Geometric Jensen–Shannon divergence JS^{G_α}(p1 : p2) = (1 − α) KL(p1 ‖ G_α) + α KL(p2 ‖ G_α) of diagonal
    Gaussians, G_α ∝ p1^{1−α} p2^α their normalised weighted geometric mean (Nielsen 2019, closed form for
    Gaussians; MACURA's uncertainty). Summed over the last (output) axis.

    :param mean1: (..., d)
    :param var1: (..., d)
    :param mean2: (..., d)
    :param var2: (..., d)
    :param alpha: skew α in (0, 1)
    :return: (...,) float64
    """
    mean1, mean2 = np.asarray(mean1, np.float64), np.asarray(mean2, np.float64)
    var1 = np.maximum(np.asarray(var1, np.float64), VARIANCE_FLOOR)
    var2 = np.maximum(np.asarray(var2, np.float64), VARIANCE_FLOOR)
    var_g = 1.0 / ((1 - alpha) / var1 + alpha / var2)
    mean_g = var_g * ((1 - alpha) * mean1 / var1 + alpha * mean2 / var2)
    terms = (
        ((1 - alpha) * var1 + alpha * var2) / var_g
        + np.log(var_g)
        - (1 - alpha) * np.log(var1)
        - alpha * np.log(var2)
        + ((1 - alpha) * (mean_g - mean1) ** 2 + alpha * (mean_g - mean2) ** 2) / var_g
        - 1.0
    )
    return 0.5 * terms.sum(axis=-1)


def pairwise_geometric_jsd(mean: np.ndarray, var: np.ndarray) -> np.ndarray:
    """
    MACURA's uncertainty per row: JS^{G_0.5} between members' diagonal Gaussians, averaged over all member pairs.

    :param mean: (E, n, d) the members' predictive means, E >= 2
    :param var: (E, n, d) their predictive variances
    :return: (n,) float64
    """
    pairs = list(combinations(range(mean.shape[0]), 2))
    return sum(geometric_jsd(mean[i], var[i], mean[j], var[j]) for i, j in pairs) / len(pairs)


class MACURARollout(RowwiseRolloutStrategy):
    """
    MACURA's adaptive rollouts: ``batch_size`` rows for at most ``max_horizon`` steps. At the first step the
    round's border ξ · percentile(u_0, ζ) joins the borders of the last ``border_history`` rounds; the threshold is
    their mean (this round's included). A row's step-h transition is stored while u_j < threshold at every step j
    <= h and the row has not terminated before; the row stops at its first uncertain step (that transition is not
    stored) and after a termination (that one is), and never resumes. Rows are stepped with a random elite's
    Gaussian (see :mod:`sb3_dpc.rollouts.base`, bridge included).

    The border history is running state of the strategy, kept across ``learn`` calls but not saved with the agent.

    :param zeta: percentile ζ of the first step's uncertainties, in (0, 100] (default: MACURA's value for ``task``)
    :param xi: scale ξ > 0 of the border (default: MACURA's value for ``task``)
    :param max_horizon: longest rollout (MACURA: 10)
    :param border_history: rounds in the running mean of the border (MACURA: 2000)
    :param task: the task whose MACURA (ζ, ξ) fill in missing values (one of ``MACURA_TASK_DEFAULTS``)
    """

    def __init__(
        self,
        zeta: float | None = None,
        xi: float | None = None,
        max_horizon: int = 10,
        border_history: int = 2000,
        task: str | None = None,
    ):
        if zeta is None or xi is None:
            if task not in MACURA_TASK_DEFAULTS:
                raise ValueError(
                    f"MACURA has no default (zeta, xi) for task {task!r}: pass both zeta and xi "
                    f"(rollout_kwargs), or use a task among {sorted(MACURA_TASK_DEFAULTS)}"
                )
            default_zeta, default_xi = MACURA_TASK_DEFAULTS[task]
            zeta = default_zeta if zeta is None else zeta
            xi = default_xi if xi is None else xi
        check_number("zeta", zeta, 0.0, 100.0, open_low=True)
        check_number("xi", xi, 0.0, open_low=True)
        check_number("max_horizon", max_horizon, 1, integer=True)
        check_number("border_history", border_history, 1, integer=True)
        self.zeta = float(zeta)
        self.xi = float(xi)
        self.max_horizon = int(max_horizon)
        self.border_history = int(border_history)
        self.task = task
        self.borders: deque[float] = deque(maxlen=self.border_history)

    def max_stored_per_round(self, batch_size: int) -> int:
        return self.max_horizon * batch_size

    def get_state(self) -> dict[str, Any]:
        return {"borders": list(self.borders)}

    def set_state(self, state: dict[str, Any]) -> None:
        self.borders = deque(state["borders"], maxlen=self.border_history)

    def update_threshold(self, first_uncertainty: np.ndarray) -> tuple[float, float]:
        """
        Add this round's border ξ · percentile(u_0, ζ) (numpy's linear percentile) to the history.

        :param first_uncertainty: (n,) the uncertainties at the round's first step
        :return: (border, threshold = mean of the last ``border_history`` borders)
        """
        border = self.xi * float(np.percentile(first_uncertainty, self.zeta))
        self.borders.append(border)
        return border, float(np.mean(self.borders))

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
        One adaptive round, a row per start state; logs the shared uncertainty statistics
        (:func:`~sb3_dpc.rollouts.base.uncertainty_metrics`), ``uncertainty_border`` and ``uncertainty_threshold``.

        :param starts: (B, ds) the start state of every row (the other arguments as in :meth:`rollout`)
        """
        batch_size = len(starts)
        obs = np.asarray(starts, dtype=np.float32)
        kept_per_step: list[int] = []
        uncertainties: list[np.ndarray] = []
        border = threshold = float("nan")
        for step in range(self.max_horizon):
            if len(obs) == 0:
                break
            transition = model_step(world_model, policy, obs, termination_fn, rng)
            uncertainty = pairwise_geometric_jsd(transition.mean, transition.var)
            if step == 0:
                border, threshold = self.update_threshold(uncertainty)
            certain = uncertainty < threshold
            kept_per_step.append(store_rows(model_buffer, policy, transition, np.flatnonzero(certain), transition.reward))
            uncertainties.append(uncertainty)
            obs = transition.next_obs[certain & ~transition.terminated]
        metrics = uncertainty_metrics(kept_per_step, uncertainties, batch_size, self.max_horizon)
        metrics.update(uncertainty_border=border, uncertainty_threshold=threshold)
        return RolloutResult(sum(kept_per_step), metrics)
