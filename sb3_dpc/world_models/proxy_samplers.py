"""Samplers of the outcome proxy W given the state, for the interventional integral of DESIGN.md §3.

E[s' | s, do(a)] = ∫ h_D(s, a, w) p(w | s) dw: W is drawn given s *only*, never given the action or Z
(conditioning on the action would bring the confounding back).
"""

from abc import ABC, abstractmethod
from typing import Any

import numpy as np
import torch as th


class ProxySampler(ABC):
    """
    Draws proxy_w rows from the training data as samples of p(w | s).

    :param max_rows: keep at most this many training rows (a uniform random subset) to bound memory and
        query cost; None keeps all
    """

    name: str

    def __init__(self, max_rows: int | None = None) -> None:
        if max_rows is not None and max_rows < 1:
            raise ValueError(f"max_rows must be >= 1 or None, got {max_rows}")
        self.max_rows = max_rows
        self.tensors: dict[str, th.Tensor] = {}

    @property
    def is_fitted(self) -> bool:
        return "proxy_w" in self.tensors

    def fit(self, obs: th.Tensor, proxy_w: th.Tensor, generator: th.Generator) -> None:
        """
        Store the training rows (replacing earlier ones).

        :param obs: (n, ds) states
        :param proxy_w: (n, dw) their outcome proxies
        :param generator: randomness of the ``max_rows`` subset
        """
        if obs.ndim != 2 or proxy_w.ndim != 2 or obs.shape[0] != proxy_w.shape[0] or obs.shape[0] < 1:
            raise ValueError(
                f"expected obs (n, ds) and proxy_w (n, dw) with n >= 1, got {tuple(obs.shape)}, {tuple(proxy_w.shape)}"
            )
        if self.max_rows is not None and obs.shape[0] > self.max_rows:
            keep = th.randperm(obs.shape[0], generator=generator)[: self.max_rows].to(obs.device)
            obs, proxy_w = obs[keep], proxy_w[keep]
        self.tensors = self._fit_tensors(obs, proxy_w)

    def _fit_tensors(self, obs: th.Tensor, proxy_w: th.Tensor) -> dict[str, th.Tensor]:
        return {"proxy_w": proxy_w.clone()}

    def sample(self, obs: th.Tensor, n_samples: int, rng: np.random.Generator) -> th.Tensor:
        """
        :param obs: (n, ds) states to sample w for
        :param n_samples: draws per state
        :param rng: source of the draws
        :return: (n, n_samples, dw) proxy draws
        """
        if not self.is_fitted:
            raise RuntimeError(f"{type(self).__name__} has no data yet: fit the world model first")
        rows = self._sample_rows(obs, n_samples, rng)
        return self.tensors["proxy_w"][rows]

    def shared_draws(
        self, obs: th.Tensor, action: th.Tensor, n_samples: int, rng: np.random.Generator
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """
        ``n_samples`` independent draws of w ~ p(w | s) per state, with the states and actions repeated to match: the
        inputs of a w integral that every ensemble member evaluates on the same draws (one batched forward, and the
        members' integrals differ by their functions alone, not by Monte-Carlo noise).

        :param obs: (n, ds)
        :param action: (n, da)
        :return: obs, action and proxy_w, each (n * n_samples, .), the rows of one state contiguous
        """
        proxy_w = self.sample(obs, n_samples, rng).flatten(0, 1)  # (n * n_samples, dw)
        return obs.repeat_interleave(n_samples, dim=0), action.repeat_interleave(n_samples, dim=0), proxy_w

    @abstractmethod
    def _sample_rows(self, obs: th.Tensor, n_samples: int, rng: np.random.Generator) -> th.Tensor:
        """(n, n_samples) indices into the stored rows."""


class MarginalProxySampler(ProxySampler):
    """
    w drawn uniformly from all training rows, i.e. from the marginal p(w). Exact when W ⊥ S, as in the
    confounded environments of this package (U_t is fresh every step).

    :param max_rows: keep at most this many training rows (None: all)
    """

    name = "marginal"

    def _sample_rows(self, obs: th.Tensor, n_samples: int, rng: np.random.Generator) -> th.Tensor:
        n_rows = self.tensors["proxy_w"].shape[0]
        return th.as_tensor(rng.integers(n_rows, size=(obs.shape[0], n_samples)), device=obs.device)


class KNNProxySampler(ProxySampler):
    """
    w drawn uniformly from the rows of the ``n_neighbors`` training states nearest to s (Euclidean
    distance on states standardised with the training statistics): a nonparametric p(w | s) for data
    where W depends on S. A query costs O(n_rows) per state.

    :param n_neighbors: neighbours k (fewer if there are fewer rows)
    :param max_rows: keep at most this many training rows (None: all)
    """

    name = "knn"

    #: distance entries per chunk of queries
    _distance_budget = 2**24

    def __init__(self, n_neighbors: int = 10, max_rows: int | None = None) -> None:
        super().__init__(max_rows)
        if n_neighbors < 1:
            raise ValueError(f"n_neighbors must be >= 1, got {n_neighbors}")
        self.n_neighbors = n_neighbors

    def _fit_tensors(self, obs: th.Tensor, proxy_w: th.Tensor) -> dict[str, th.Tensor]:
        mean, std = obs.mean(0), obs.std(0, unbiased=False).clamp_min(1e-6)
        return {"proxy_w": proxy_w.clone(), "obs": (obs - mean) / std, "obs_mean": mean, "obs_std": std}

    def _sample_rows(self, obs: th.Tensor, n_samples: int, rng: np.random.Generator) -> th.Tensor:
        stored = self.tensors["obs"]
        k = min(self.n_neighbors, stored.shape[0])
        queries = (obs - self.tensors["obs_mean"]) / self.tensors["obs_std"]
        chunk = max(1, self._distance_budget // stored.shape[0])
        neighbours = th.cat(
            [
                th.cdist(queries[i : i + chunk], stored).topk(k, largest=False).indices
                for i in range(0, max(len(queries), 1), chunk)
            ]
        )
        picks = th.as_tensor(rng.integers(k, size=(obs.shape[0], n_samples)), device=obs.device)
        return neighbours.gather(1, picks)


def proxy_rows(proxy_w: np.ndarray, n: int, proxy_w_dim: int, single: bool) -> np.ndarray:
    """
    Validated float32 (n, dw) proxies given with ``n`` query rows (a 1-D ``proxy_w`` when the query was one row).

    :raises ValueError: unless the shape is (n, proxy_w_dim)
    """
    proxy_w = np.asarray(proxy_w, dtype=np.float32)
    proxy_w = proxy_w[None] if single and proxy_w.ndim == 1 else proxy_w
    if proxy_w.shape != (n, proxy_w_dim):
        raise ValueError(f"proxy_w must be ({n}, {proxy_w_dim}) like obs, got {proxy_w.shape}")
    return proxy_w


PROXY_SAMPLERS: dict[str, type[ProxySampler]] = {
    MarginalProxySampler.name: MarginalProxySampler,
    KNNProxySampler.name: KNNProxySampler,
}


def make_proxy_sampler(name: str, **kwargs: Any) -> ProxySampler:
    """
    :param name: "marginal" or "knn"
    :param kwargs: constructor arguments of that sampler
    """
    if name not in PROXY_SAMPLERS:
        raise ValueError(f"unknown proxy sampler {name!r}; allowed: {sorted(PROXY_SAMPLERS)}")
    return PROXY_SAMPLERS[name](**kwargs)
