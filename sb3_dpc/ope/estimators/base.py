"""The interface every policy-value estimator implements, and the plug-in value of per-arm means."""

from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from typing import ClassVar

import numpy as np
import torch as th

from sb3_dpc.ope.data import ProximalData
from sb3_dpc.ope.estimators.moments import MomentModel
from sb3_dpc.ope.policies import Policy


class PolicyValueEstimator(ABC):
    """
    Fits its models on one sample and returns the plug-in value of every policy on that sample. Every neural
    estimator gets the same network size, ensemble size, gradient-step budget, step size and minibatch (the closed
    forms take and ignore them).

    :param hidden_sizes: hidden widths of every network
    :param ensemble_size: networks per fitted function
    :param max_gradient_steps: gradient steps per fitted function
    :param learning_rate: Adam step size
    :param batch_size: minibatch rows
    :param seed: seed of all randomness of a fit
    :param device: torch device
    """

    name: ClassVar[str]

    def __init__(
        self,
        hidden_sizes: Sequence[int] = (64, 64),
        ensemble_size: int = 1,
        max_gradient_steps: int = 400,
        learning_rate: float = 3e-3,
        batch_size: int = 512,
        seed: int | None = None,
        device: th.device | str = "cpu",
    ) -> None:
        self.hidden_sizes = tuple(hidden_sizes)
        self.ensemble_size = ensemble_size
        self.max_gradient_steps = max_gradient_steps
        self.learning_rate = learning_rate
        self.batch_size = batch_size
        self.seed = seed
        self.device = th.device(device)

    @abstractmethod
    def estimate(self, data: ProximalData, policies: Mapping[str, Policy]) -> dict[str, float]:
        """
        Fit on ``data`` and estimate the value of each policy on it.

        :param data: the sample (rows may repeat: ``data.patient`` says whose copies they are)
        :param policies: name -> policy
        :return: name -> estimated V(pi) in the outcome's units
        """

    def unsupported(self, data: ProximalData) -> str | None:
        """Why the estimator cannot be applied to data of this shape (None: it can)."""
        return None

    def _tensor(self, array: np.ndarray) -> th.Tensor:
        return th.as_tensor(np.asarray(array, dtype=np.float32), device=self.device)

    def _patients(self, data: ProximalData) -> th.Tensor | None:
        """The patient of every row as a tensor, or None when no row repeats."""
        return None if data.patient is None else th.as_tensor(data.patient, device=self.device)

    def _moment_model(self, in_features: int, out_features: int, offset: int = 0) -> MomentModel:
        return MomentModel(
            in_features,
            out_features,
            hidden_sizes=self.hidden_sizes,
            learning_rate=self.learning_rate,
            batch_size=self.batch_size,
            ensemble_size=self.ensemble_size,
            max_gradient_steps=self.max_gradient_steps,
            seed=None if self.seed is None else self.seed + offset,
            device=self.device,
        )


def plug_in(probabilities: Mapping[str, np.ndarray], arm_means: Sequence[np.ndarray]) -> dict[str, float]:
    """V = mean_i sum_a pi(a | i) m(i, a) from the per-arm means m(., 0), m(., 1)."""
    return {name: float(np.mean((1 - p) * arm_means[0] + p * arm_means[1])) for name, p in probabilities.items()}
