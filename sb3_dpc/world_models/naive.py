"""The naive (confounded) world model: MBPO's probabilistic ensemble on (s, a) (Janner et al. 2019)."""

from collections.abc import Sequence

import numpy as np
import torch as th
from torch import nn
from torch.nn import functional as F

from sb3_dpc.world_models.base import TensorDict, Transitions, WorldModel
from sb3_dpc.world_models.layers import EnsembleMLP, Normalizer

MBPO_HIDDEN_SIZES = (200, 200, 200, 200)
MBPO_WEIGHT_DECAYS = (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4)


def gaussian_nll(mean: th.Tensor, logvar: th.Tensor, targets: th.Tensor) -> th.Tensor:
    """(E,) Gaussian negative log-likelihood up to constants, averaged over rows and outputs (MBPO's model loss)."""
    return (((mean - targets) ** 2) * th.exp(-logvar) + logvar).mean(dim=(1, 2))


class GaussianEnsemble(nn.Module):
    """
    E MLPs each outputting a diagonal Gaussian over ``out_features`` targets, with learned, soft-clamped
    log-variance bounds (MBPO appendix C; Chua et al. 2018). The bounds are per member, so a member's
    snapshot holds everything that member learned.

    :param ensemble_size: number of members E
    :param in_features: input size
    :param out_features: target size
    :param hidden_sizes: hidden layer widths
    :param weight_decays: one l2 coefficient per layer
    :param generator: torch generator for the initialisation
    """

    def __init__(
        self,
        ensemble_size: int,
        in_features: int,
        out_features: int,
        hidden_sizes: Sequence[int],
        weight_decays: Sequence[float],
        generator: th.Generator,
    ) -> None:
        super().__init__()
        self.mlp = EnsembleMLP(ensemble_size, in_features, 2 * out_features, hidden_sizes, weight_decays, generator)
        self.max_logvar = nn.Parameter(th.full((ensemble_size, 1, out_features), 0.5))
        self.min_logvar = nn.Parameter(th.full((ensemble_size, 1, out_features), -10.0))

    def forward(self, x: th.Tensor, members: th.Tensor | None = None) -> tuple[th.Tensor, th.Tensor]:
        """
        :param x: (M, n, in) or (n, in) standardised inputs
        :param members: the M members to evaluate (default: all)
        :return: mean and log-variance, each (M, n, out)
        """
        mean, raw_logvar = self.mlp(x, members).chunk(2, dim=-1)
        max_logvar = self.max_logvar if members is None else self.max_logvar[members]
        min_logvar = self.min_logvar if members is None else self.min_logvar[members]
        logvar = max_logvar - F.softplus(max_logvar - raw_logvar)
        logvar = min_logvar + F.softplus(logvar - min_logvar)
        return mean, logvar

    def logvar_bound_penalty(self) -> th.Tensor:
        """0.01 * (sum max_logvar - sum min_logvar), which keeps the learned bounds tight (MBPO)."""
        return 0.01 * (self.max_logvar.sum() - self.min_logvar.sum())


class NaiveWorldModel(WorldModel):
    """
    MBPO's dynamics model: an ensemble of Gaussian MLPs on standardised (s, a) predicting the mean and
    log-variance of standardised [Δs, r], trained with the Gaussian negative log-likelihood on bootstrapped
    rows. It regresses on the applied action and ignores the proxies, so on confounded data it learns the
    *confounded* E[s', r | s, a]; the held-out criterion is the MSE of the mean in standardised target units.

    :param obs_dim: observation size
    :param action_dim: action size
    :param ensemble_size: members (MBPO: 7)
    :param n_elites: members used for prediction (MBPO: 5)
    :param hidden_sizes: hidden widths (MBPO: 4 x 200, swish)
    :param weight_decays: per-layer l2 coefficients (MBPO: 2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4)
    :param learning_rate: Adam step size (MBPO: 1e-3)
    :param batch_size: minibatch rows per member (MBPO: 256)
    :param holdout_ratio: held-out fraction (MBPO: 0.2)
    :param max_holdout: cap on held-out rows (MBPO: 5000)
    :param patience: epochs without improvement before stopping (MBPO: 5)
    :param improvement_threshold: relative held-out improvement that counts (MBPO: 0.01)
    :param max_epochs: cap on the epochs of one fit (None: patience only, as MBPO)
    :param max_gradient_steps: cap on the gradient steps of one fit
    :param bootstrap: resample each member's rows with replacement (MBPO: True)
    :param device: "auto", "cpu", "cuda", ...
    :param seed: seed of the model's torch generator
    """

    network: GaussianEnsemble

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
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
        self._setup_model()

    def _build_network(self) -> GaussianEnsemble:
        return GaussianEnsemble(
            self.ensemble_size,
            self.obs_dim + self.action_dim,
            self.output_dim,
            self.hidden_sizes,
            self.weight_decays,
            self._generator,
        )

    def _build_normalizers(self) -> dict[str, Normalizer]:
        return {"inputs": Normalizer(self.obs_dim + self.action_dim), "targets": Normalizer(self.output_dim)}

    def _prepare_fit(
        self, data: Transitions, train_rows: np.ndarray, holdout_rows: np.ndarray
    ) -> tuple[TensorDict, TensorDict]:
        inputs = th.as_tensor(np.concatenate([data.obs, data.action], axis=1), device=self.device)
        targets = th.as_tensor(np.concatenate([data.next_obs - data.obs, data.reward[:, None]], axis=1), device=self.device)
        train_t = th.as_tensor(train_rows, device=self.device)
        holdout_t = th.as_tensor(holdout_rows, device=self.device)
        self.normalizers["inputs"].fit(inputs[train_t])
        self.normalizers["targets"].fit(targets[train_t])
        inputs, targets = self.normalizers["inputs"](inputs), self.normalizers["targets"](targets)
        return (
            {"inputs": inputs[train_t], "targets": targets[train_t]},
            {"inputs": inputs[holdout_t], "targets": targets[holdout_t]},
        )

    def _training_loss(self, train: TensorDict, rows: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        mean, logvar = self.network(train["inputs"][rows])
        nll = gaussian_nll(mean, logvar, train["targets"][rows])  # summed over members below (MBPO)
        loss = nll.sum() + self.network.mlp.weight_decay_loss() + self.network.logvar_bound_penalty()
        return loss, nll

    def _holdout_loss(self, holdout: TensorDict) -> th.Tensor:
        mean, _ = self.network(holdout["inputs"])
        return ((mean - holdout["targets"]) ** 2).mean(dim=(1, 2))

    def _standardised_inputs(self, obs: th.Tensor, action: th.Tensor) -> th.Tensor:
        return self.normalizers["inputs"](th.cat([obs, action], dim=-1))

    def _member_moments(
        self, obs: th.Tensor, action: th.Tensor, rng: np.random.Generator, proxy_samples: int | None = None
    ) -> tuple[th.Tensor, th.Tensor]:
        mean, logvar = self.network(self._standardised_inputs(obs, action), self.elites)
        targets = self.normalizers["targets"]
        return targets.inverse(mean), logvar.exp() * targets.std**2

    def _sample(self, obs: th.Tensor, action: th.Tensor, rng: np.random.Generator) -> th.Tensor:
        members = self._random_elites(obs.shape[0], rng)
        noise = th.as_tensor(rng.standard_normal((obs.shape[0], self.output_dim), dtype=np.float32), device=self.device)
        inputs = self._standardised_inputs(obs, action)
        out = th.empty(obs.shape[0], self.output_dim, device=self.device)
        for member in members.unique():
            rows = members == member
            mean, logvar = self.network(inputs[rows], member[None])
            out[rows] = mean[0] + (0.5 * logvar[0]).exp() * noise[rows]
        return self.normalizers["targets"].inverse(out)
