"""
The backdoor-adjusted world model: the naive MBPO ensemble on (s, a, w), with w integrated over p(w | s).

It treats the outcome proxy W as if it were the confounder U: E[s' | s, do(a)] ≈ ∫ E[s' | s, a, w] p(w | s) dw. When
W is (nearly) a function of U this removes the confounding bias; when W is a noisy proxy of U it does not, while the
bridge of :class:`~sb3_dpc.world_models.bridge.BridgeWorldModel` still does (the reason the bridge exists). It is the
honest adjustment baseline of the model-error benchmark.
"""

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch as th

from sb3_dpc.utils import check_number
from sb3_dpc.world_models.base import TensorDict, Transitions
from sb3_dpc.world_models.layers import Normalizer
from sb3_dpc.world_models.naive import MBPO_HIDDEN_SIZES, MBPO_WEIGHT_DECAYS, GaussianEnsemble, NaiveWorldModel
from sb3_dpc.world_models.proxy_samplers import make_proxy_sampler, proxy_rows


class AdjustedWorldModel(NaiveWorldModel):
    """
    MBPO's probabilistic ensemble on standardised (s, a, w) -> [Δs, r] (the naive learner, W as an extra input), and
    the adjusted prediction E[s', r | s, do(a)] ≈ ∫ f(s, a, w) p(w | s) dw over ``n_proxy_samples`` draws of w from the
    proxy sampler given s only (never given a or z), as the bridge integrates.

    :meth:`member_predictions` gives each elite's mean over its w draws and, as variance, the law of total variance
    over them (mean of the Gaussian variances plus the variance of the means); :meth:`sample` plugs one w draw into a
    random elite's Gaussian.

    :param obs_dim: observation size
    :param action_dim: action size
    :param proxy_w_dim: outcome-inducing proxy size dw (>= 1)
    :param n_proxy_samples: w draws per state in :meth:`predict` (the same draws for every elite)
    :param proxy_sampler: "marginal" (exact when W ⊥ S) or "knn"
    :param proxy_sampler_kwargs: constructor arguments of the proxy sampler
    :param kwargs: the :class:`NaiveWorldModel` arguments (ensemble size, widths, fit budget, ...)
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        proxy_w_dim: int,
        n_proxy_samples: int = 32,
        proxy_sampler: str = "marginal",
        proxy_sampler_kwargs: dict[str, Any] | None = None,
        ensemble_size: int = 7,
        n_elites: int = 5,
        hidden_sizes: Sequence[int] = MBPO_HIDDEN_SIZES,
        weight_decays: Sequence[float] = MBPO_WEIGHT_DECAYS,
        learning_rate: float = 1e-3,
        batch_size: int = 256,
        holdout_ratio: float = 0.2,
        max_holdout: int = 5000,
        patience: int = 5,
        improvement_threshold: float = 0.01,
        max_epochs: int | None = None,
        max_gradient_steps: int | None = None,
        bootstrap: bool = True,
        device: th.device | str = "auto",
        seed: int | None = None,
    ) -> None:
        check_number("proxy_w_dim", proxy_w_dim, 1, integer=True, what=" (the adjusted model conditions on W)")
        check_number("n_proxy_samples", n_proxy_samples, 1, integer=True)
        self.proxy_w_dim = proxy_w_dim
        self.n_proxy_samples = n_proxy_samples
        self.proxy_sampler = proxy_sampler
        self.proxy_sampler_kwargs = proxy_sampler_kwargs
        self.proxy_w_sampler = make_proxy_sampler(proxy_sampler, **(proxy_sampler_kwargs or {}))
        super().__init__(
            obs_dim=obs_dim,
            action_dim=action_dim,
            ensemble_size=ensemble_size,
            n_elites=n_elites,
            hidden_sizes=hidden_sizes,
            weight_decays=weight_decays,
            learning_rate=learning_rate,
            batch_size=batch_size,
            holdout_ratio=holdout_ratio,
            max_holdout=max_holdout,
            patience=patience,
            improvement_threshold=improvement_threshold,
            max_epochs=max_epochs,
            max_gradient_steps=max_gradient_steps,
            bootstrap=bootstrap,
            device=device,
            seed=seed,
        )

    def _build_network(self) -> GaussianEnsemble:
        return GaussianEnsemble(
            self.ensemble_size,
            self.obs_dim + self.action_dim + self.proxy_w_dim,
            self.output_dim,
            self.hidden_sizes,
            self.weight_decays,
            self._generator,
        )

    def _build_normalizers(self) -> dict[str, Normalizer]:
        return {
            "inputs": Normalizer(self.obs_dim + self.action_dim + self.proxy_w_dim),
            "targets": Normalizer(self.output_dim),
        }

    def _check_transitions(self, data: Transitions) -> None:
        super()._check_transitions(data)
        if data.proxy_w.shape[1] != self.proxy_w_dim:
            raise ValueError(f"the model expects proxy_w (n, {self.proxy_w_dim}), got {data.proxy_w.shape}")

    def _prepare_fit(
        self, data: Transitions, train_rows: np.ndarray, holdout_rows: np.ndarray
    ) -> tuple[TensorDict, TensorDict]:
        # the naive learner with W as a regressor: fit on [s, [a, w]]
        augmented = data._replace(action=np.concatenate([data.action, data.proxy_w], axis=1))
        # the empirical p(w | s) of all rows, for the adjustment integral (as the bridge)
        self.proxy_w_sampler.fit(
            th.as_tensor(data.obs, device=self.device), th.as_tensor(data.proxy_w, device=self.device), self._generator
        )
        return super()._prepare_fit(augmented, train_rows, holdout_rows)

    def _prediction_chunk_rows(self, proxy_samples: int | None = None) -> int:
        draws = self.n_proxy_samples if proxy_samples is None else proxy_samples
        return max(1, self._prediction_rows_budget // (self.n_elites * draws))

    def _member_moments(
        self, obs: th.Tensor, action: th.Tensor, rng: np.random.Generator, proxy_samples: int | None = None
    ) -> tuple[th.Tensor, th.Tensor]:
        n, k = obs.shape[0], self.n_proxy_samples if proxy_samples is None else proxy_samples
        # w ~ p(w | s) only, K draws per state shared by the elites
        obs_k, action_k, proxy_w = self.proxy_w_sampler.shared_draws(obs, action, k, rng)
        inputs = self.normalizers["inputs"](th.cat([obs_k, action_k, proxy_w], dim=-1))
        mean, logvar = self.network(inputs, self.elites)
        targets = self.normalizers["targets"]
        mean = targets.inverse(mean).view(self.n_elites, n, k, self.output_dim)
        var = (logvar.exp() * targets.std**2).view(self.n_elites, n, k, self.output_dim)
        average = mean.mean(dim=2)
        return average, var.mean(dim=2) + ((mean - average[:, :, None]) ** 2).mean(dim=2)

    def _sample(self, obs: th.Tensor, action: th.Tensor, rng: np.random.Generator) -> th.Tensor:
        proxy_w = self.proxy_w_sampler.sample(obs, 1, rng)[:, 0]
        return super()._sample(obs, th.cat([action, proxy_w], dim=-1), rng)

    @th.no_grad()
    def conditional_prediction(
        self, obs: np.ndarray, action: np.ndarray, proxy_w: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """
        The fitted regression E[s', r | s, a, w] at given proxies, averaged over the elites (what :meth:`predict`
        integrates over p(w | s)).

        :param obs: (n, ds) or (ds,)
        :param action: (n, da) or (da,)
        :param proxy_w: (n, dw) or (dw,)
        :return: next_obs (n, ds) and reward (n,) (or (ds,) and a 0-d array for 1-D inputs)
        """
        obs_t, action_t, single = self._as_tensors(obs, action)
        proxy_w = proxy_rows(proxy_w, obs_t.shape[0], self.proxy_w_dim, single)
        inputs = self.normalizers["inputs"](th.cat([obs_t, action_t, th.as_tensor(proxy_w, device=self.device)], dim=-1))
        mean, _ = self.network(inputs, self.elites)
        out = self.normalizers["targets"].inverse(mean).mean(dim=0)
        out[:, : self.obs_dim] += obs_t
        out_np = out.cpu().numpy()
        out_np = out_np[0] if single else out_np
        return out_np[..., : self.obs_dim], out_np[..., self.obs_dim]

    def _extra_state(self) -> dict[str, Any]:
        return {**super()._extra_state(), "proxy_w_sampler": self.proxy_w_sampler.tensors}

    def _load_extra_state(self, state: dict[str, Any]) -> None:
        super()._load_extra_state(state)
        self.proxy_w_sampler.tensors = {key: value.to(self.device) for key, value in state["proxy_w_sampler"].items()}
