"""
``dpc``: the bridge world model's reward bridge h_R(x, a, w) (:class:`BridgeWorldModel`, seed eq. 24),
V = mean_i sum_a pi(a | i) E_{w ~ p(w | x_i)}[h_R(x_i, a, w)] with w integrated over p(w | x) by the model's
k-nearest-neighbour proxy sampler (DESIGN.md §3; in RHC W depends on X). RHC is a one-step problem, so the model's
next observation is X itself (its state bridge h_D learns Δs = 0) and only h_R is used. The delta kernel of the
binary action comes through ``BridgeWorldModel(discrete_action=True)``.

The bridge model fits on the rows it is given as they are: it holds out ``holdout_ratio`` (20 %) of them for its
snapshot rule (the early-stopping split is taken inside the sample or resample it gets), and in a bootstrap resample
two copies of one patient can fall on both sides of that split or into one minibatch, where the U-statistic counts
their pair (about b / (2 n) of a V-statistic's diagonal at minibatch b: 4.5 % at b = 512, n = 5735).
"""

from collections.abc import Mapping
from typing import Any

import numpy as np

from sb3_dpc.ope.data import ProximalData
from sb3_dpc.ope.estimators.base import PolicyValueEstimator, plug_in
from sb3_dpc.ope.policies import Policy, treatment_probabilities
from sb3_dpc.world_models.base import Transitions
from sb3_dpc.world_models.bridge import BridgeWorldModel


class DPCEstimator(PolicyValueEstimator):
    """
    DPC: the reward bridge h_R of the bridge world model (seed eq. 24), V = mean_i sum_a pi(a | i)
    E_{w ~ p(w | x_i)} h_R(x_i, a, w) through the model's interventional ``predict`` (DESIGN.md §3).

    :param model_kwargs: further :class:`BridgeWorldModel` arguments (default: the k-nearest-neighbour proxy
        sampler, since W depends on X in RHC; a patience that never stops the fit before the gradient-step
        budget: the model's default of 5 epochs stops after a few dozen steps on a few thousand rows; and no warm
        start: with weak proxies the (x, a, w) regression it starts from is the confounded answer, and on the
        synthetic linear truth 500 warm-start steps left DPC 1.6 days off the effect against < 0.5 without)
    """

    name = "dpc"

    def __init__(self, model_kwargs: dict[str, Any] | None = None, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.model_kwargs = model_kwargs or {}

    def estimate(self, data: ProximalData, policies: Mapping[str, Policy]) -> dict[str, float]:
        probabilities = treatment_probabilities(policies, data)
        model = BridgeWorldModel(
            data.x.shape[1],
            1,
            data.proxy_w.shape[1],
            data.proxy_z.shape[1],
            **{
                "discrete_action": True,
                "ensemble_size": self.ensemble_size,
                "n_elites": self.ensemble_size,
                "hidden_sizes": self.hidden_sizes,
                "weight_decays": (1e-4,) * (len(self.hidden_sizes) + 1),
                "learning_rate": self.learning_rate,
                "batch_size": self.batch_size,
                "max_gradient_steps": self.max_gradient_steps,
                "patience": self.max_gradient_steps,
                "proxy_sampler": "knn",
                "warm_start_steps": 0,
                "device": self.device,
                "seed": self.seed,
                **self.model_kwargs,
            },
        )
        # a one-step problem: next_obs = X, the reward is the outcome
        model.fit(
            Transitions.from_arrays(
                obs=data.x,
                action=data.action[:, None],
                next_obs=data.x,
                reward=data.outcome,
                proxy_w=data.proxy_w,
                proxy_z=data.proxy_z,
            )
        )
        rng = np.random.default_rng(self.seed)
        arm_means = [model.predict(data.x, np.full((data.n_rows, 1), arm, np.float32), rng)[1] for arm in (0.0, 1.0)]
        return plug_in(probabilities, arm_means)
