"""The transition batch type, the world-model interface and the ensemble fitting loop both models share."""

import inspect
import math
import os
import tempfile
import time
from abc import ABC, abstractmethod
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple, TypeVar

import numpy as np
import torch as th
from stable_baselines3.common.utils import get_device
from torch import nn

from sb3_dpc.utils import check_flag, check_number, is_int, is_number, is_sequence
from sb3_dpc.world_models.layers import Normalizer

WorldModelT = TypeVar("WorldModelT", bound="WorldModel")
TensorDict = dict[str, th.Tensor]


class Transitions(NamedTuple):
    """
    Real transitions with their proxies, the data a world model is fitted on.

    :param obs: (n, ds) observations s_t
    :param action: (n, da) the *applied* action A_t (after the hidden reflex), not the agent's
    :param next_obs: (n, ds) observations s_{t+1}
    :param reward: (n,) rewards R_t
    :param proxy_w: (n, dw) outcome-inducing proxies W_t (dw may be 0 for data without proxies)
    :param proxy_z: (n, dz) action-inducing proxies Z_t (dz may be 0)
    :param terminated: (n,) bool, true terminal transitions
    """

    obs: np.ndarray
    action: np.ndarray
    next_obs: np.ndarray
    reward: np.ndarray
    proxy_w: np.ndarray
    proxy_z: np.ndarray
    terminated: np.ndarray

    @classmethod
    def from_arrays(
        cls,
        obs: np.ndarray,
        action: np.ndarray,
        next_obs: np.ndarray,
        reward: np.ndarray,
        proxy_w: np.ndarray | None = None,
        proxy_z: np.ndarray | None = None,
        terminated: np.ndarray | None = None,
    ) -> "Transitions":
        """
        Build validated float32 transitions; missing proxies become (n, 0) arrays, missing flags all false.

        :param obs: (n, ds)
        :param action: (n, da) applied actions
        :param next_obs: (n, ds)
        :param reward: (n,) or (n, 1)
        :param proxy_w: (n, dw) or None
        :param proxy_z: (n, dz) or None
        :param terminated: (n,) or None
        """
        n = np.shape(obs)[0] if np.ndim(obs) > 0 else 0
        reward = np.asarray(reward, dtype=np.float32)
        transitions = cls(
            obs=np.asarray(obs, dtype=np.float32),
            action=np.asarray(action, dtype=np.float32),
            next_obs=np.asarray(next_obs, dtype=np.float32),
            reward=reward.reshape(-1) if reward.ndim == 2 and reward.shape[1] == 1 else reward,
            proxy_w=np.zeros((n, 0), np.float32) if proxy_w is None else np.asarray(proxy_w, dtype=np.float32),
            proxy_z=np.zeros((n, 0), np.float32) if proxy_z is None else np.asarray(proxy_z, dtype=np.float32),
            terminated=np.zeros(n, bool) if terminated is None else np.asarray(terminated, dtype=bool),
        )
        transitions.validate()
        return transitions

    @property
    def n_transitions(self) -> int:
        return self.obs.shape[0]

    def validate(self) -> None:
        """Raise ValueError unless every field has its documented shape, dtype and row count, all finite."""
        if self.obs.ndim != 2:
            raise ValueError(f"obs must be (n, obs_dim), got shape {self.obs.shape}")
        n, obs_dim = self.obs.shape
        expected = {
            "action": "(n, action_dim)",
            "next_obs": f"(n, {obs_dim})",
            "reward": "(n,)",
            "proxy_w": "(n, proxy_w_dim)",
            "proxy_z": "(n, proxy_z_dim)",
            "terminated": "(n,)",
        }
        for name, shape in expected.items():
            value = getattr(self, name)
            ndim = 1 if shape == "(n,)" else 2
            if value.ndim != ndim or value.shape[0] != n or (name == "next_obs" and value.shape[1] != obs_dim):
                raise ValueError(f"{name} must be {shape} with n = {n} rows (from obs), got shape {value.shape}")
        for name in ("obs", "action", "next_obs", "reward", "proxy_w", "proxy_z"):
            value = getattr(self, name)
            if value.dtype != np.float32:
                raise ValueError(f"{name} must be float32, got {value.dtype} (use Transitions.from_arrays)")
            if not np.isfinite(value).all():
                raise ValueError(f"{name} contains NaN or inf")
        if self.terminated.dtype != np.bool_:
            raise ValueError(f"terminated must be bool, got {self.terminated.dtype}")

    def index(self, rows: np.ndarray | slice) -> "Transitions":
        """The transitions at ``rows`` (an index array, boolean mask or slice)."""
        return Transitions(*(field[rows] for field in self))

    @classmethod
    def concatenate(cls, parts: Sequence["Transitions"]) -> "Transitions":
        """Stack transition batches row-wise (feature sizes must agree)."""
        if len(parts) == 0:
            raise ValueError("concatenate needs at least one Transitions batch")
        joined = cls(*(np.concatenate(fields, axis=0) for fields in zip(*parts, strict=True)))
        joined.validate()
        return joined


#: the budget caps of :meth:`WorldModel.fit` (each an integer >= 1, or None: no cap)
FIT_BUDGET_KEYS = ("max_epochs", "max_gradient_steps", "max_rows")


def check_fit_budget(budget: dict[str, Any]) -> None:
    """Raise a ValueError naming what is allowed unless ``budget`` maps keys of ``FIT_BUDGET_KEYS`` to caps."""
    unknown = sorted(set(budget) - set(FIT_BUDGET_KEYS))
    if unknown:
        raise ValueError(f"unknown fit budget keys {unknown}; allowed: {list(FIT_BUDGET_KEYS)}")
    for name, cap in budget.items():
        if cap is not None:
            check_number(name, cap, 1, integer=True, what=" or None")


class WorldModel(ABC):
    """
    A learned model of (s, a) -> (s', r), fitted on :class:`Transitions`, with one interface for the naive
    (confounded) MBPO ensemble and the proximal bridge ensemble.

    Both are ensembles of E networks predicting standardised [Δs, r] and share the fitting loop (MBPO
    appendix C): a random holdout split, per-member minibatch orders, a per-member snapshot whenever its
    held-out loss improves by more than ``improvement_threshold`` (relative), early stopping after
    ``patience`` epochs in which no member improved, and elites = the ``n_elites`` members with the lowest
    held-out loss. Fitting again continues from the current weights and optimiser state (MBPO never
    re-initialises its model); the normalisers are refitted on each call's training rows.

    :param obs_dim: observation size ds
    :param action_dim: action size da
    :param ensemble_size: number of members E
    :param n_elites: members used for prediction
    :param hidden_sizes: hidden layer widths
    :param weight_decays: one l2 coefficient per layer (``len(hidden_sizes) + 1`` values)
    :param learning_rate: Adam step size
    :param batch_size: minibatch rows per member and gradient step
    :param holdout_ratio: fraction of the rows held out for early stopping and elite selection
    :param max_holdout: cap on the held-out rows
    :param patience: epochs without improvement of any member before stopping
    :param improvement_threshold: relative improvement of a member's held-out loss that counts
    :param max_epochs: cap on the epochs of one fit (None: stop by patience only)
    :param max_gradient_steps: cap on the gradient steps of one fit (None: no cap)
    :param bootstrap: resample each member's training rows with replacement once per fit
    :param device: "auto" (cuda if available), "cpu", "cuda", ...
    :param seed: seed of the model's torch generator (initialisation, splits, minibatches)
    """

    #: member x row evaluations per prediction chunk: bounds the memory of large prediction batches
    _prediction_rows_budget = 2**17

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        ensemble_size: int,
        n_elites: int,
        hidden_sizes: Sequence[int],
        weight_decays: Sequence[float],
        learning_rate: float,
        batch_size: int,
        holdout_ratio: float,
        max_holdout: int,
        patience: int,
        improvement_threshold: float,
        max_epochs: int | None,
        max_gradient_steps: int | None,
        bootstrap: bool,
        device: th.device | str,
        seed: int | None,
    ) -> None:
        for name, value in (("obs_dim", obs_dim), ("action_dim", action_dim), ("ensemble_size", ensemble_size)):
            check_number(name, value, 1, integer=True)
        check_number("n_elites", n_elites, 1, ensemble_size, integer=True, what=" (at most ensemble_size)")
        check_number("learning_rate", learning_rate, 0.0, open_low=True)
        if not (is_number(holdout_ratio) and 0.0 < holdout_ratio < 1.0):
            raise ValueError(f"holdout_ratio must be a number in (0, 1), got {holdout_ratio!r}")
        for name, value in (("batch_size", batch_size), ("max_holdout", max_holdout), ("patience", patience)):
            check_number(name, value, 1, integer=True)
        check_number("improvement_threshold", improvement_threshold, 0.0)
        check_fit_budget({"max_epochs": max_epochs, "max_gradient_steps": max_gradient_steps})
        if not is_sequence(hidden_sizes) or not all(is_int(size) and size >= 1 for size in hidden_sizes):
            raise ValueError(f"hidden_sizes must be a list of integers >= 1, got {hidden_sizes!r}")
        if not is_sequence(weight_decays) or not all(
            is_number(decay) and math.isfinite(decay) and decay >= 0 for decay in weight_decays
        ):
            raise ValueError(f"weight_decays must be a list of finite numbers >= 0, got {weight_decays!r}")
        check_flag("bootstrap", bootstrap)
        if seed is not None and not (is_int(seed) and seed >= 0):
            raise ValueError(f"seed must be an integer >= 0 or None, got {seed!r}")
        self.obs_dim = obs_dim
        self.action_dim = action_dim
        self.ensemble_size = ensemble_size
        self.n_elites = n_elites
        self.hidden_sizes = tuple(int(size) for size in hidden_sizes)
        self.weight_decays = tuple(float(decay) for decay in weight_decays)
        self.learning_rate = learning_rate
        self.batch_size = batch_size
        self.holdout_ratio = holdout_ratio
        self.max_holdout = max_holdout
        self.patience = patience
        self.improvement_threshold = improvement_threshold
        self.max_epochs = max_epochs
        self.max_gradient_steps = max_gradient_steps
        self.bootstrap = bootstrap
        self.seed = seed
        self._device = get_device(device)
        self._generator = th.Generator()
        if seed is None:
            self._generator.seed()
        else:
            self._generator.manual_seed(seed)

    def _setup_model(self) -> None:
        """Build the networks, normalisers and optimiser; subclasses call this at the end of ``__init__``."""
        self.network = self._build_network().to(self._device)
        if any(param.shape[0] != self.ensemble_size for param in self.network.parameters()):
            raise RuntimeError("every network parameter must have the ensemble size as its leading dimension")
        self.normalizers = nn.ModuleDict(self._build_normalizers()).to(self._device)
        self.optimizer = th.optim.Adam(self.network.parameters(), lr=self.learning_rate)
        self.elites = th.arange(self.n_elites, device=self._device)

    @property
    def device(self) -> th.device:
        return self._device

    @property
    def output_dim(self) -> int:
        """Size of the predicted [Δs, r]."""
        return self.obs_dim + 1

    # ----------------------------------------------------------------------------------------------------
    # what a concrete model provides
    @abstractmethod
    def _build_network(self) -> nn.Module:
        """The ensemble network (all parameters with leading dimension E), initialised from ``_generator``."""

    @abstractmethod
    def _build_normalizers(self) -> dict[str, Normalizer]:
        """The normalisers the model standardises its inputs and targets with."""

    @abstractmethod
    def _prepare_fit(
        self, data: Transitions, train_rows: np.ndarray, holdout_rows: np.ndarray
    ) -> tuple[TensorDict, TensorDict]:
        """Refit the normalisers on the training rows; return standardised training and held-out tensors."""

    @abstractmethod
    def _training_loss(self, train: TensorDict, rows: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """
        :param rows: (E, B) training rows of each member's minibatch
        :return: the loss to minimise (data terms of all members + regularisers) and the (E,) data losses
        """

    @abstractmethod
    def _holdout_loss(self, holdout: TensorDict) -> th.Tensor:
        """(E,) held-out loss of every member (lower is better), under ``th.no_grad``."""

    def _patience_paused(self) -> bool:
        """True while patience does not count, e.g. during a warm start (default: never)."""
        return False

    def _finish_fit(self, holdout: TensorDict) -> None:  # noqa: B027 (an optional hook)
        """Hook after the snapshots of the best members are restored and the elites chosen."""

    @abstractmethod
    def _member_moments(
        self, obs: th.Tensor, action: th.Tensor, rng: np.random.Generator, proxy_samples: int | None
    ) -> tuple[th.Tensor, th.Tensor]:
        """
        (n_elites, n, ds + 1) mean and variance of [Δs, r] per elite, in the data's units.

        :param proxy_samples: draws of w ~ p(w | s) per state, shared by the elites, for models that integrate over
            the outcome proxy (None: the model's ``n_proxy_samples``); ignored by models that do not
        """

    @abstractmethod
    def _sample(self, obs: th.Tensor, action: th.Tensor, rng: np.random.Generator) -> th.Tensor:
        """(n, ds + 1) sampled [Δs, r] in the data's units, a random elite per row."""

    def _prediction_chunk_rows(self, proxy_samples: int | None = None) -> int:
        """Rows per prediction chunk (``proxy_samples`` as in :meth:`_member_moments`)."""
        return max(1, self._prediction_rows_budget // self.n_elites)

    def _check_transitions(self, data: Transitions) -> None:
        data.validate()
        if data.obs.shape[1] != self.obs_dim or data.action.shape[1] != self.action_dim:
            raise ValueError(
                f"the model expects obs (n, {self.obs_dim}) and action (n, {self.action_dim}), "
                f"got {data.obs.shape} and {data.action.shape}"
            )

    # ----------------------------------------------------------------------------------------------------
    # fitting
    def _n_holdout(self, n: int) -> int:
        return max(min(int(n * self.holdout_ratio), self.max_holdout), 2)

    def _split_rows(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """A random split of ``n`` rows into (training rows, held-out rows), drawn from the model's generator."""
        n_holdout = self._n_holdout(n)
        permutation = th.randperm(n, generator=self._generator).numpy()
        return permutation[n_holdout:], permutation[:n_holdout]

    def min_fit_transitions(self) -> int:
        """The fewest transitions :meth:`fit` accepts: at least 2 held out and 2 for training."""
        n = 4
        while n - self._n_holdout(n) < 2:
            n += 1
        return n

    def fit(
        self,
        data: Transitions,
        max_epochs: int | None = None,
        max_gradient_steps: int | None = None,
        max_rows: int | None = None,
    ) -> dict[str, float]:
        """
        Fit (or keep fitting) the ensemble on ``data``.

        :param data: real transitions (the applied action, with proxies for the bridge model)
        :param max_epochs: override of the constructor's ``max_epochs`` for this call
        :param max_gradient_steps: override of the constructor's ``max_gradient_steps`` for this call
        :param max_rows: cap on the training rows this call processes per member (gradient steps x minibatch rows,
            rounded up to whole steps): a budget that means the same work for models with different ``batch_size``
            (the bridge's 512 rows against the naive model's 256); with ``max_gradient_steps`` the tighter cap applies
        :return: ``train_loss`` (mean data loss of the last epoch, over members), ``holdout_loss`` (mean
            held-out loss of the elites), ``fit_seconds``, ``epochs``, ``gradient_steps``, ``n_train``,
            ``n_holdout``, ``updated_members`` (members whose weights this fit changed; the others keep theirs)
        """
        start = time.perf_counter()
        self._check_transitions(data)
        check_fit_budget({"max_epochs": max_epochs, "max_gradient_steps": max_gradient_steps, "max_rows": max_rows})
        max_epochs = self.max_epochs if max_epochs is None else max_epochs
        max_gradient_steps = self.max_gradient_steps if max_gradient_steps is None else max_gradient_steps
        n = data.n_transitions
        n_holdout = self._n_holdout(n)
        n_train = n - n_holdout
        if n < (minimum := self.min_fit_transitions()):
            raise ValueError(f"need at least {minimum} transitions to fit (2 held out, 2 for training), got {n}")
        train_rows, holdout_rows = self._split_rows(n)
        train, holdout = self._prepare_fit(data, train_rows, holdout_rows)
        batch_size = min(self.batch_size, n_train)
        if max_rows is not None:
            row_steps = -(-max_rows // batch_size)
            max_gradient_steps = row_steps if max_gradient_steps is None else min(max_gradient_steps, row_steps)
        if self.bootstrap:
            member_rows = th.randint(n_train, (self.ensemble_size, n_train), generator=self._generator)
        else:
            member_rows = th.arange(n_train).expand(self.ensemble_size, n_train)

        with th.no_grad():
            best_loss = self._holdout_loss(holdout)
        snapshot = [param.detach().clone() for param in self.network.parameters()]
        updated = th.zeros_like(best_loss, dtype=th.bool)
        epochs = gradient_steps = epochs_since_improvement = 0
        train_loss = float("nan")
        while max_epochs is None or epochs < max_epochs:
            # each member its own order over its (bootstrapped) rows
            order = th.rand(self.ensemble_size, n_train, generator=self._generator).argsort(dim=1)
            rows = member_rows.gather(1, order).to(self._device)
            epoch_losses = []
            for first in range(0, n_train - batch_size + 1, batch_size):
                loss, member_losses = self._training_loss(train, rows[:, first : first + batch_size])
                self.optimizer.zero_grad()
                loss.backward()
                self.optimizer.step()
                epoch_losses.append(member_losses.detach().mean())
                gradient_steps += 1
                if max_gradient_steps is not None and gradient_steps >= max_gradient_steps:
                    break
            epochs += 1
            train_loss = th.stack(epoch_losses).mean().item()
            with th.no_grad():
                holdout_loss = self._holdout_loss(holdout)
                # MBPO's snapshot rule, written so it also holds for a (possibly negative) U-statistic
                improved = holdout_loss < best_loss - self.improvement_threshold * best_loss.abs()
                best_loss = th.where(improved, holdout_loss, best_loss)
                updated |= improved
                for param, saved in zip(self.network.parameters(), snapshot, strict=True):
                    saved[improved] = param.detach()[improved]
            epochs_since_improvement = 0 if bool(improved.any()) or self._patience_paused() else epochs_since_improvement + 1
            if epochs_since_improvement >= self.patience:
                break
            if max_gradient_steps is not None and gradient_steps >= max_gradient_steps:
                break

        with th.no_grad():
            for param, saved in zip(self.network.parameters(), snapshot, strict=True):
                param.copy_(saved)
        self.elites = best_loss.argsort()[: self.n_elites].sort().values
        self._finish_fit(holdout)
        return {
            "train_loss": train_loss,
            "holdout_loss": best_loss[self.elites].mean().item(),
            "fit_seconds": time.perf_counter() - start,
            "epochs": float(epochs),
            "gradient_steps": float(gradient_steps),
            "n_train": float(n_train),
            "n_holdout": float(n_holdout),
            "updated_members": float(updated.sum()),
        }

    # ----------------------------------------------------------------------------------------------------
    # prediction
    def _as_tensors(self, obs: np.ndarray, action: np.ndarray) -> tuple[th.Tensor, th.Tensor, bool]:
        obs = np.asarray(obs, dtype=np.float32)
        action = np.asarray(action, dtype=np.float32)
        expected = (
            f"obs ({self.obs_dim},) and action ({self.action_dim},), "
            f"or obs (n, {self.obs_dim}) and action (n, {self.action_dim})"
        )
        single = obs.ndim == 1 and action.ndim == 1
        if single:
            obs, action = obs[None], action[None]
        if obs.ndim != 2 or action.ndim != 2:
            raise ValueError(f"expected {expected}; got obs {obs.shape} and action {action.shape}")
        if obs.shape[1] != self.obs_dim or action.shape[1] != self.action_dim or obs.shape[0] != action.shape[0]:
            raise ValueError(f"expected {expected}; got obs {obs.shape} and action {action.shape}")
        return th.as_tensor(obs, device=self._device), th.as_tensor(action, device=self._device), single

    def _default_rng(self, rng: np.random.Generator | None) -> np.random.Generator:
        # a fixed seed makes predictions a deterministic function of the inputs (common random numbers)
        return np.random.default_rng(0 if self.seed is None else self.seed) if rng is None else rng

    @th.no_grad()
    def member_predictions(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        rng: np.random.Generator | None = None,
        proxy_samples: int | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """
        Per-elite predictive mean and variance of [s', r], e.g. for uncertainty-aware rollouts (M2AC, MACURA).

        :param obs: (n, ds) or (ds,)
        :param action: (n, da) or (da,) applied (interventional) actions
        :param rng: randomness of models that integrate over sampled quantities (the bridge's w draws);
            default: a fixed-seed generator, so the result is a deterministic function of the inputs
        :param proxy_samples: for the models that integrate over w ~ p(w | s) (bridge, adjusted): draws per state,
            the same draws for every elite (None: the model's ``n_proxy_samples``); the naive model ignores it
        :return: mean and variance, each (n_elites, n, ds + 1) (or (n_elites, ds + 1) for 1-D inputs); the
            last column is the reward
        """
        if proxy_samples is not None and proxy_samples < 1:
            raise ValueError(f"proxy_samples must be >= 1 or None, got {proxy_samples}")
        obs_t, action_t, single = self._as_tensors(obs, action)
        rng = self._default_rng(rng)
        means, variances = [], []
        chunk_rows = self._prediction_chunk_rows(proxy_samples)
        for first in range(0, max(obs_t.shape[0], 1), chunk_rows):
            chunk = slice(first, first + chunk_rows)
            mean, var = self._member_moments(obs_t[chunk], action_t[chunk], rng, proxy_samples)
            mean[..., : self.obs_dim] += obs_t[chunk]
            means.append(mean)
            variances.append(var)
        mean_np, var_np = th.cat(means, dim=1).cpu().numpy(), th.cat(variances, dim=1).cpu().numpy()
        return (mean_np[:, 0], var_np[:, 0]) if single else (mean_np, var_np)

    def predict(
        self, obs: np.ndarray, action: np.ndarray, rng: np.random.Generator | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """
        Mean next observation and reward, averaged over the elites (for the bridge: the interventional mean
        E[s', r | s, do(a)]).

        :param obs: (n, ds) or (ds,)
        :param action: (n, da) or (da,)
        :param rng: see :meth:`member_predictions`
        :return: next_obs (n, ds) and reward (n,) (or (ds,) and a 0-d array for 1-D inputs), float32
        """
        mean, _ = self.member_predictions(obs, action, rng)
        mean = mean.mean(axis=0)
        return mean[..., : self.obs_dim], mean[..., self.obs_dim]

    @th.no_grad()
    def sample(self, obs: np.ndarray, action: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """
        One stochastic model step per row, for rollouts: a random elite per row (and the model's own noise).

        :param obs: (n, ds) or (ds,)
        :param action: (n, da) or (da,)
        :param rng: source of all randomness of the step
        :return: next_obs (n, ds) and reward (n,) (or (ds,) and a 0-d array for 1-D inputs), float32
        """
        obs_t, action_t, single = self._as_tensors(obs, action)
        steps = []
        chunk_rows = self._prediction_chunk_rows(proxy_samples=1)  # one draw per row
        for first in range(0, max(obs_t.shape[0], 1), chunk_rows):
            chunk = slice(first, first + chunk_rows)
            step = self._sample(obs_t[chunk], action_t[chunk], rng)
            step[:, : self.obs_dim] += obs_t[chunk]
            steps.append(step)
        out = th.cat(steps).cpu().numpy()
        out = out[0] if single else out
        return out[..., : self.obs_dim], out[..., self.obs_dim]

    def _random_elites(self, n: int, rng: np.random.Generator) -> th.Tensor:
        """(n,) a uniformly random elite (member index) per row."""
        return self.elites[th.as_tensor(rng.integers(self.n_elites, size=n), device=self._device)]

    # ----------------------------------------------------------------------------------------------------
    # saving
    def _constructor_kwargs(self) -> dict[str, Any]:
        """Every constructor argument but ``device``, read from the attribute of the same name."""
        names = inspect.signature(type(self).__init__).parameters
        return {name: getattr(self, name) for name in names if name not in ("self", "device")}

    def _with_defaults(self, kwargs: dict[str, Any]) -> dict[str, Any]:
        """
        Saved constructor arguments completed by the defaults of arguments added since (models saved before them). The
        defaults are compared as written in the signature: an argument added later must default to the value its
        attribute holds (not a list an ``__init__`` turns into a tuple), or older states stop loading.
        """
        parameters = inspect.signature(type(self).__init__).parameters
        added = {
            name: parameter.default
            for name, parameter in parameters.items()
            if name not in kwargs and name not in ("self", "device") and parameter.default is not inspect.Parameter.empty
        }
        return {**added, **kwargs}

    def _extra_state(self) -> dict[str, Any]:
        """Model-specific state beyond the networks, normalisers, optimiser and elites."""
        return {}

    def _load_extra_state(self, state: dict[str, Any]) -> None:  # noqa: B027 (an optional hook)
        """Restore what :meth:`_extra_state` returned."""

    def state_dict(self, include_optimizer: bool = False) -> dict[str, Any]:
        """
        Everything needed to rebuild the model (constructor arguments, weights, normalisers, elites, generator,
        proxy data), as tensors and plain containers. SB3 stores this inside an agent's zip
        (``SACDPC._get_torch_save_params``), and the optimiser beside it as its own entry (``world_model.optimizer``, as
        SB3 saves its optimisers); here the optimiser state is left out unless asked for.
        """
        payload = {
            "class_name": type(self).__name__,
            "kwargs": self._constructor_kwargs(),
            "network": self.network.state_dict(),
            "normalizers": self.normalizers.state_dict(),
            "elites": self.elites,
            "generator": self._generator.get_state(),
            "extra": self._extra_state(),
        }
        if include_optimizer:
            payload["optimizer"] = self.optimizer.state_dict()
        return payload

    def load_state_dict(self, state: dict[str, Any], strict: bool = True) -> None:
        """
        Restore what :meth:`state_dict` returned into this (identically configured) model.

        :param state: the payload
        :param strict: also require the same class and constructor arguments
        """
        if strict and (
            state["class_name"] != type(self).__name__ or self._with_defaults(state["kwargs"]) != self._constructor_kwargs()
        ):
            raise ValueError(
                f"state of a {state['class_name']} with {self._with_defaults(state['kwargs'])} does not fit this "
                f"{type(self).__name__} with {self._constructor_kwargs()}"
            )
        self.network.load_state_dict(state["network"])
        self.normalizers.load_state_dict(state["normalizers"])
        if "optimizer" in state:
            self.optimizer.load_state_dict(state["optimizer"])
        self.elites = state["elites"].to(self.device)
        self._generator.set_state(state["generator"])
        self._load_extra_state(state["extra"])

    def save(self, path: str | os.PathLike[str]) -> None:
        """
        Save the model (constructor arguments, weights, normalisers, optimiser, elites, generator) to one file,
        written to a temporary file first and then moved into place, so a crash never leaves a partial file.

        :param path: destination file (parent folders are created)
        """
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        payload = self.state_dict(include_optimizer=True)
        fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        os.close(fd)
        try:
            th.save(payload, tmp_name)
            os.chmod(tmp_name, 0o644)  # mkstemp creates 0600
            os.replace(tmp_name, path)
        except BaseException:
            Path(tmp_name).unlink(missing_ok=True)
            raise

    @classmethod
    def load(cls: type[WorldModelT], path: str | os.PathLike[str], device: th.device | str = "auto") -> WorldModelT:
        """
        Load a model written by :meth:`save`. ``WorldModel.load`` returns whichever model class was saved.

        :param path: file written by :meth:`save`
        :param device: device to put the model on
        """
        payload = th.load(path, map_location=get_device(device), weights_only=True)
        model_class = _world_model_classes().get(payload["class_name"])
        if model_class is None or not issubclass(model_class, cls):
            raise ValueError(f"{path} holds a {payload['class_name']}, not a {cls.__name__}")
        model = model_class(**payload["kwargs"], device=device)
        model.load_state_dict(payload)
        return model


def _world_model_classes() -> dict[str, type[WorldModel]]:
    """Every concrete subclass of WorldModel, by class name."""
    found: dict[str, type[WorldModel]] = {}
    pending: list[type[WorldModel]] = [WorldModel]
    while pending:
        for subclass in pending.pop().__subclasses__():
            pending.append(subclass)
            if not inspect.isabstract(subclass):
                found[subclass.__name__] = subclass
    return found
