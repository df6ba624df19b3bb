"""
``pci``: the proximal doubly robust estimator (Cui et al. 2023; Bennett & Kallus 2024 for policies) with an outcome
bridge h (E[Y - h(W, A, X) | Z, A, X] = 0) and a treatment bridge q (E[1{A = a} q(Z, a, X) - 1 | W, X] = 0, i.e.
E[q(Z, a, X) | W, A = a, X] = 1 / P(A = a | W, X)):
V = mean_i [sum_a pi(a | i) h(W_i, a, X_i) + pi(A_i | i) q(Z_i, A_i, X_i) (Y_i - h(W_i, A_i, X_i))].
"""

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch as th

from sb3_dpc.ope.data import ProximalData
from sb3_dpc.ope.estimators.base import PolicyValueEstimator
from sb3_dpc.ope.policies import Policy, treatment_probabilities


class PCIEstimator(PolicyValueEstimator):
    """
    Proximal doubly robust estimator (Cui et al. 2023): outcome bridge h(w, a, x) with kernel on (Z, X, A) and
    treatment bridge q(z, a, x) with kernel on (W, X). q is an inverse probability, parametrised as
    q = 1 + (q_max - 1) sigmoid(f - log(q_max - 2)) in [1, q_max], which is 2 for the initial f = 0; the bound
    is the usual trimming of inverse-probability weights and keeps the (unbounded-below) U-statistic from
    running q away.

    :param max_inverse_probability: q_max (20: propensities down to 0.05)
    """

    name = "pci"

    def __init__(self, max_inverse_probability: float = 20.0, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        if max_inverse_probability <= 2:
            raise ValueError(f"max_inverse_probability must be > 2, got {max_inverse_probability}")
        self.max_inverse_probability = max_inverse_probability

    def _inverse_probability(self, out: th.Tensor) -> th.Tensor:
        # shifted so that an output of 0 (the initial network) means q = 2, a propensity of 1 / 2
        return 1 + (self.max_inverse_probability - 1) * th.sigmoid(out - math.log(self.max_inverse_probability - 2))

    def estimate(self, data: ProximalData, policies: Mapping[str, Policy]) -> dict[str, float]:
        probabilities = treatment_probabilities(policies, data)
        action = self._tensor(data.action)
        w, z, x = self._tensor(data.proxy_w), self._tensor(data.proxy_z), self._tensor(data.x)
        y = self._tensor(data.outcome)
        y_mean, y_std = y.mean(), y.std().clamp_min(1e-6)
        y_standardised = (y - y_mean) / y_std

        # outcome bridge: E[Y - h(W, A, X) | Z, A, X] = 0
        h = self._moment_model(w.shape[1] + 1 + x.shape[1], 1)
        h.fit(
            th.cat([w, action[:, None], x], dim=1),
            lambda out, rows: y_standardised[rows, None] - out,
            instruments=[z, x],
            discrete=action,
            patients=self._patients(data),
        )
        # treatment bridge: E[1{A = a} q(Z, a, X) - 1 | W, X] = 0 for a = 0, 1 (one output per arm)
        arms = th.stack([1 - action, action], dim=1)
        q = self._moment_model(z.shape[1] + x.shape[1], 2, offset=1)
        q.fit(
            th.cat([z, x], dim=1),
            lambda out, rows: arms[rows] * self._inverse_probability(out) - 1,
            instruments=[w, x],
            patients=self._patients(data),
        )

        def outcome_bridge(arm: th.Tensor) -> np.ndarray:
            return (h(th.cat([w, arm[:, None], x], dim=1))[:, 0] * y_std + y_mean).cpu().numpy()

        h_arms = [outcome_bridge(th.full_like(action, arm)) for arm in (0.0, 1.0)]
        q_observed = self._inverse_probability(q(th.cat([z, x], dim=1))).gather(1, action.long()[:, None])[:, 0].cpu().numpy()
        correction = q_observed * (data.outcome - outcome_bridge(action))
        values = {}
        for name, p in probabilities.items():
            observed_probability = np.where(data.action == 1, p, 1 - p)
            values[name] = float(np.mean((1 - p) * h_arms[0] + p * h_arms[1] + observed_probability * correction))
        return values
