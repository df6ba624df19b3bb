"""
``vanilla``: the confounded outcome regression E[Y | X, Z, W, A] (an MLP fitted by least squares on all observed
covariates, seed §4.2's "vanilla ... using all observed states as inputs"), plugged in:
V = mean_i sum_a pi(a | i) E[Y | x_i, z_i, w_i, a]. It ignores the hidden confounder.

Not used for it: :class:`NaiveWorldModel`. With next_obs = X its all-zero Δs outputs dominate the averaged NLL and
held-out MSE; on the synthetic stand-in it stopped after ~80 gradient steps having learnt little beyond the raw
A-Y association.
"""

from collections.abc import Mapping

import numpy as np
import torch as th

from sb3_dpc.ope.data import ProximalData
from sb3_dpc.ope.estimators.base import PolicyValueEstimator, plug_in
from sb3_dpc.ope.policies import Policy, treatment_probabilities


class VanillaEstimator(PolicyValueEstimator):
    """Confounded outcome regression E[Y | X, Z, W, A] by least squares, plugged in (seed §4.2's vanilla)."""

    name = "vanilla"

    def estimate(self, data: ProximalData, policies: Mapping[str, Policy]) -> dict[str, float]:
        probabilities = treatment_probabilities(policies, data)
        covariates = self._tensor(np.concatenate([data.x, data.proxy_z, data.proxy_w], axis=1))
        action, y = self._tensor(data.action), self._tensor(data.outcome)
        y_mean, y_std = y.mean(), y.std().clamp_min(1e-6)
        y_standardised = (y - y_mean) / y_std
        regression = self._moment_model(covariates.shape[1] + 1, 1)
        regression.fit(
            th.cat([covariates, action[:, None]], dim=1),
            lambda out, rows: y_standardised[rows, None] - out,
            patients=self._patients(data),
        )
        arm_means = [
            (regression(th.cat([covariates, th.full_like(action[:, None], arm)], dim=1))[:, 0] * y_std + y_mean).cpu().numpy()
            for arm in (0.0, 1.0)
        ]
        return plug_in(probabilities, arm_means)
