"""
``pfqe``: one step of the pFQE recursion (Miao, Qi, Zhang 2022; REFERENCE.md): with b_2 = 0 the target is
pi(A | i) Y, the bridge b(a, w, x) solves E[pi(A | i) Y - b(A, W, X) | Z, A, X] = 0 (MMR, kernel on (Z, X) and the
action), and V = mean_i sum_a b(a, W_i, X_i). The sum runs over the actions the policy can take at row i (b vanishes
on the others in the population), which makes it defined for the clinicians' recorded decisions too. One bridge per
policy, fitted as the outputs of one network.
"""

from collections.abc import Mapping

import numpy as np
import torch as th

from sb3_dpc.ope.data import ProximalData
from sb3_dpc.ope.estimators.base import PolicyValueEstimator
from sb3_dpc.ope.policies import Policy, treatment_probabilities


class PFQEEstimator(PolicyValueEstimator):
    """
    One step of proximal fitted-Q evaluation (Miao, Qi, Zhang 2022): per policy the bridge b(a, w, x) of the
    target pi(A | i) Y with kernel on (Z, X, A), V = mean_i sum_{a: pi(a | i) > 0} b(a, W_i, X_i). The bridges of
    all policies are the outputs of one network (their MMR losses add up column by column).
    """

    name = "pfqe"

    def estimate(self, data: ProximalData, policies: Mapping[str, Policy]) -> dict[str, float]:
        probabilities = treatment_probabilities(policies, data)
        action = self._tensor(data.action)
        # REFERENCE.md recursion at T = 1: Y_1 = pi(A_1 | O_1) (R_1 + 0)
        weights = np.stack([np.where(data.action == 1, p, 1 - p) for p in probabilities.values()], axis=1)
        targets = self._tensor(weights * data.outcome[:, None])
        mean, std = targets.mean(0), targets.std(0).clamp_min(1e-6)
        standardised = (targets - mean) / std
        w, x = self._tensor(data.proxy_w), self._tensor(data.x)
        bridge = self._moment_model(w.shape[1] + 1 + x.shape[1], len(probabilities))
        bridge.fit(
            th.cat([w, action[:, None], x], dim=1),
            lambda out, rows: standardised[rows] - out,
            instruments=[self._tensor(data.proxy_z), x],
            discrete=action,
            patients=self._patients(data),
        )
        arm_bridges = [
            (bridge(th.cat([w, th.full_like(action[:, None], arm), x], dim=1)) * std + mean).cpu().numpy()
            for arm in (0.0, 1.0)
        ]
        values = {}
        for k, (name, p) in enumerate(probabilities.items()):
            total = np.where(p < 1, arm_bridges[0][:, k], 0.0) + np.where(p > 0, arm_bridges[1][:, k], 0.0)
            values[name] = float(total.mean())
        return values
