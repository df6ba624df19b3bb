"""The deconfounded world model: proximal bridge functions fitted with the kernel MMR loss (seed §3.2)."""

import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch as th
from torch import nn

from sb3_dpc.utils import check_flag, check_number
from sb3_dpc.world_models.base import TensorDict, Transitions, WorldModel
from sb3_dpc.world_models.kernels import STATISTICS, Statistic, median_bandwidth, mmr_loss, product_rbf_kernel
from sb3_dpc.world_models.layers import EnsembleLinear, EnsembleMLP, Normalizer
from sb3_dpc.world_models.naive import MBPO_HIDDEN_SIZES, MBPO_WEIGHT_DECAYS, GaussianEnsemble, gaussian_nll
from sb3_dpc.world_models.proxy_samplers import make_proxy_sampler, proxy_rows

#: rows the median heuristic of a minibatch is computed on: its cost grows as rows^2, and 128 random rows
#: give the median pairwise distance of standardised data to within a few percent (as a 512-row batch does)
MEDIAN_HEURISTIC_ROWS = 128

#: losses of the warm start: the squared error of h, or the Gaussian negative log-likelihood of a variance head
WARM_START_LOSSES = ("mse", "nll")

#: what the moment loss trains: the whole network (None), or a linear correction on top of the regression network
MOMENT_CORRECTIONS = (None, "linear")

#: how a linear correction is fitted: minibatch gradient steps on the moment loss, or the loss's exact minimiser
CORRECTION_SOLVERS = ("gradient", "closed_form")
#: the form of h: one network of (s, a, w), or f(s, a) + k(s, w)
BRIDGE_FORMS = ("joint", "additive")

#: ridge coefficients the closed-form correction chooses from by the held-out V-statistic, relative to the mean diagonal
#: of the correction's weight block of the moment matrix (scale-free; besides them δ = 0 is a candidate)
CORRECTION_RIDGES = (0.0, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0)


def _with_bias(x: th.Tensor) -> th.Tensor:
    """[x, 1]: the features of a linear map with a bias, (n, d + 1)."""
    return th.cat([x, x.new_ones(x.shape[0], 1)], dim=1)


class AdditiveBridge(nn.Module):
    """
    h(s, a, w) = f(s, a) + k(s, w): two networks of one class (ensemble MLPs, or Gaussian ensembles whose means add and
    whose variances add), each with the bridge's hidden sizes, on the standardised inputs x = (s, a, w) split. The
    interventional mean E[h | s, do(a)] = f(s, a) + E[k(s, W) | s] then never evaluates h at an (a, w) pair: how the
    prediction changes with the action is f's alone.

    :param network_class: :class:`~sb3_dpc.world_models.layers.EnsembleMLP` or
        :class:`~sb3_dpc.world_models.naive.GaussianEnsemble`
    :param ensemble_size: members E
    :param split: the sizes (ds, da, dw) of the input blocks
    :param out_features: output size
    :param hidden_sizes: hidden widths of each network
    :param weight_decays: per-layer l2 coefficients of each network
    :param generator: torch generator for the initialisation
    """

    def __init__(
        self,
        network_class: type[EnsembleMLP] | type[GaussianEnsemble],
        ensemble_size: int,
        split: tuple[int, int, int],
        out_features: int,
        hidden_sizes: Sequence[int],
        weight_decays: Sequence[float],
        generator: th.Generator,
    ) -> None:
        super().__init__()
        self.split = split
        obs_dim, action_dim, proxy_w_dim = split
        self.action_part = network_class(
            ensemble_size, obs_dim + action_dim, out_features, hidden_sizes, weight_decays, generator
        )
        self.proxy_part = network_class(
            ensemble_size, obs_dim + proxy_w_dim, out_features, hidden_sizes, weight_decays, generator
        )

    def forward(self, x: th.Tensor, members: th.Tensor | None = None) -> th.Tensor | tuple[th.Tensor, th.Tensor]:
        """f(s, a) + k(s, w), (M, n, out); with Gaussian parts the mean and the log of the summed variances."""
        obs, action, proxy_w = x.split(self.split, dim=-1)
        action_out = self.action_part(th.cat([obs, action], dim=-1), members)
        proxy_out = self.proxy_part(th.cat([obs, proxy_w], dim=-1), members)
        if isinstance(action_out, tuple):
            return action_out[0] + proxy_out[0], th.logaddexp(action_out[1], proxy_out[1])
        return action_out + proxy_out

    def _mlps(self) -> list[EnsembleMLP]:
        return [part.mlp if isinstance(part, GaussianEnsemble) else part for part in (self.action_part, self.proxy_part)]

    def weight_decay_loss(self) -> th.Tensor:
        """Both networks' l2 terms."""
        first, second = self._mlps()
        return first.weight_decay_loss() + second.weight_decay_loss()

    def logvar_bound_penalty(self) -> th.Tensor:
        """Both Gaussian parts' bound penalties (MBPO's)."""
        return self.action_part.logvar_bound_penalty() + self.proxy_part.logvar_bound_penalty()


RegressionNetwork = EnsembleMLP | GaussianEnsemble | AdditiveBridge


class CorrectedBridge(nn.Module):
    """
    h(x) = g(x) + δ(x): a regression network g (an ensemble MLP, a Gaussian ensemble whose mean is used, or an
    :class:`AdditiveBridge` of either) and, per member, a linear correction δ(x) = x W + b of the same standardised
    inputs x = (s, a, w), initialised to zero.

    :param base: the network g
    :param ensemble_size: members E
    :param in_features: input size
    :param out_features: output size
    :param generator: torch generator (the correction's initial weights are drawn, then zeroed)
    """

    def __init__(
        self,
        base: RegressionNetwork,
        ensemble_size: int,
        in_features: int,
        out_features: int,
        generator: th.Generator,
    ) -> None:
        super().__init__()
        self.base = base
        self.correction = EnsembleLinear(ensemble_size, in_features, out_features, generator)
        with th.no_grad():
            self.correction.weight.zero_()

    def base_mean(self, x: th.Tensor, members: th.Tensor | None = None) -> th.Tensor:
        """g(x), (M, n, out)."""
        out = self.base(x, members)
        return out[0] if isinstance(out, tuple) else out

    def forward(self, x: th.Tensor, members: th.Tensor | None = None) -> th.Tensor:
        """h(x) = g(x) + δ(x), (M, n, out)."""
        return self.base_mean(x, members) + self.correction(x, members)


class BridgeWorldModel(WorldModel):
    """
    Bridge functions h(s, a, w) = [h_D, h_R] -> standardised [Δs, r] that solve the conditional moment
    restrictions E[Y - h(S, A, W) | S, A, Z] = 0 (DESIGN.md §3), and the interventional prediction
    E[s', r | s, do(a)] = ∫ h(s, a, w) p(w | s) dw.

    h_D and h_R are the ds + 1 outputs of one ensemble MLP (the naive model's cost; two with
    ``bridge_form="additive"``). The MMR loss of the concatenated standardised residual, tr(Ξᵀ K Ξ) over its columns,
    is the sum of the h_D loss (seed eq. 9) and the h_R loss (seed eq. 24), so both bridges are fitted exactly as the
    seed fits them, with a shared kernel. The kernel is the product RBF on the standardised blocks (s, a, z), bandwidth
    per block = ``bandwidth_multiplier`` x the median heuristic of the minibatch. Every member draws its own
    minibatches (own order; optionally bootstrapped), and their E kernels are computed in one batched call; the median
    heuristic of a step is taken on ``MEDIAN_HEURISTIC_ROWS`` random rows (of the first member's minibatch) and shared
    by the E kernels, which keeps a fit within ~10 % of the naive model's time. The l2 term λ||θ||² of eq. 9 is the
    per-layer ``weight_decays``.

    Early stopping, snapshots and elites use the held-out U-statistic (whatever ``statistic`` trains),
    averaged over held-out chunks of about ``batch_size`` rows, each with its own kernel (computed once per
    fit). :meth:`predict` integrates w over ``n_proxy_samples`` draws from the proxy sampler given s only (never
    given a or z), the same draws for every elite, and averages the elites. :meth:`sample` uses one w draw and a random elite
    per row. :meth:`member_predictions` reports as variance each member's held-out residual variance per
    output (in data units, computed at the end of each fit): the noise of y around h(s, a, w), the bridge
    having no likelihood.

    :param obs_dim: observation size ds
    :param action_dim: action size da
    :param proxy_w_dim: outcome-inducing proxy size dw
    :param proxy_z_dim: action-inducing proxy size dz
    :param ensemble_size: members E
    :param n_elites: members used for prediction
    :param hidden_sizes: hidden widths (default MBPO's 4 x 200, swish)
    :param weight_decays: per-layer l2 coefficients (default MBPO's)
    :param learning_rate: Adam step size
    :param batch_size: minibatch rows per member; the kernel needs many rows (DESIGN.md §4: >= 512)
    :param statistic: training statistic, "U" (diagonal removed, Kompa et al.) or "V" (seed eq. 9)
    :param bandwidth_multiplier: RBF bandwidth per block as a multiple of the median pairwise distance
    :param n_proxy_samples: w draws per state in :meth:`predict` and :meth:`member_predictions` (the same draws for
        every elite)
    :param proxy_sampler: "marginal" (exact when W ⊥ S) or "knn" (see :mod:`proxy_samplers`)
    :param proxy_sampler_kwargs: constructor arguments of the proxy sampler
    :param discrete_action: the action takes a few discrete values (e.g. a 0/1 treatment): its kernel block is
        the delta 1{a = a'} instead of an RBF, whose median bandwidth on two values is 0 or the whole gap
    :param warm_start_steps: the model's first gradient steps (counted over all its fits) minimise the squared
        error of h(s, a, w) against y, the (s, a, w) regression, before the moment loss takes over (patience does not
        count during them, unless ``warm_start_patience``). That regression is itself a bridge when W pins down U, and a
        start from which the moment loss only corrects what W misses. The default 500 beat 0 (and matched 1000) on
        HalfCheetah, Hopper and the analytic env at proxy noise 0.05 and 0.5, for the state and the reward
        (``results/model_error/warm_start.md``); it hurts where W is a weak proxy and the budget is short (the RHC
        estimator turns it off, see :class:`~sb3_dpc.ope.estimators.dpc.DPCEstimator`)
    :param warm_start_loss: "mse": the warm start minimises the squared error of h; "nll": the network also has a
        log-variance head (MBPO's :class:`~sb3_dpc.world_models.naive.GaussianEnsemble`) and the warm start minimises
        the Gaussian negative log-likelihood, the naive model's learner on (s, a, w), which weights rows by their
        inverse noise variance; the moment loss then acts on the mean head only (the variance head is not trained
        further and never used for prediction). Measured (``results/model_error/bridge_variants/``, 10k rows, seed 0):
        where W nearly pins down U it closes about a third of the gap to the adjusted model on Swimmer (0.0204 -> 0.0169;
        adjusted 0.0110) and moves HalfCheetah within single-seed noise (0.100 -> 0.096); where W is noisy it is worse
        in 3 of 4 cells (proxy noise 0.3 and 1.0), so the default is "mse". On the analytic env
        (``bridge_variants/v6_linear.md``, 5k rows, 3 seeds) it is the regression and no more: 1-step standardised error
        0.022 where W pins down U (default 0.027, adjusted 0.037) and 0.056 with proxy noise 0.5, the adjusted model's
        0.059 (default 0.031): every fit stopped by patience right after the warm start (epoch 81 = 500 steps +
        patience 10), keeping the warm start's held-out snapshot
    :param warm_start_patience: with a ``moment_correction``, patience also counts during the warm start, so the
        regression stage stops as the naive model's fit does where the held-out loss stops improving within the first
        ``warm_start_steps`` (few rows: the naive model's fit is then a few epochs, and the uncounted warm start a floor
        on the bridge's fit time); the correction is fitted on that regression. False: patience counts after the warm
        start only
    :param refit_warm_steps: gradient steps at the start of every fit after the first warm start is over that minimise
        the warm-start loss again before the moment loss (0: none). In the SB3 loop each fit sees new states of the
        changing policy, and the moment loss, with its kernel over (s, a, z), is a weak learner of how y depends on s:
        without these steps the states that arrive after the warm start are learnt through the moment loss only
    :param regression_weight: λ >= 0: after the warm start the training loss per member is the MMR loss plus λ x the
        squared error of h(s, a, w) against y (summed over the outputs, as the MMR loss is), and the held-out criterion
        has the same λ term throughout, the warm start included; it anchors h to the (s, a, w) regression where the
        kernel moments carry little signal. Measured
        (``results/model_error/bridge_variants/``, 10k rows, seed 0): λ 0.03-0.3 cut the reward error 1.5-3.5x and
        Swimmer's state error 15-20 %, and raised HalfCheetah's state error 20-100 %, so the default is 0. At λ = 1 the
        squared error outweighs the moment loss by orders of magnitude, so the fit is the regression: with
        ``warm_start_loss="nll"`` it beats the default on MuJoCo at the seed's proxy noise
        (``bridge_variants/v5_nll_anchor.md``) but on the analytic env with proxy noise 0.5 it is the adjusted model
        (1-step 0.056 against adjusted 0.059 and the default's 0.031, ``v6_linear.md``): it does not deconfound
    :param moment_weight: μ >= 0, the weight of the MMR loss in the training loss after the warm start and in the
        held-out criterion (default 1). μ = 0 with ``regression_weight`` λ > 0 turns the moment loss off: the fit is the
        (s, a, w) regression with this network and warm start, integrated over p(w | s) as the bridge is — the
        ablation that tells a variant's moment loss from its learner
    :param reset_optimizer_on_phase_change: clear Adam's moment estimates whenever the training loss changes between
        the warm-start loss and the moment loss (at the end of the warm start, and at both ends of every fit's
        ``refit_warm_steps``): Adam's running moments are scaled to the gradients of the loss they were gathered on,
        and the two losses differ in scale. Measured on the analytic
        env (``bridge_variants/v6_linear.md``, 5k rows, 3 seeds): 1-step error as without (0.029 / 0.033 against 0.027 /
        0.031 at proxy noise 0.05 / 0.5), 5-step at proxy noise 0.5 twice as large (0.211 against 0.097); after a
        ``warm_start_loss="nll"`` warm start 1-step 0.033 at proxy noise 0.5 (the moment phase then runs) and 5-step
        0.273, so the default is False
    :param moment_learning_rate: Adam's step size while the moment loss trains (None: ``learning_rate`` throughout); the
        warm start and every ``refit_warm_steps`` use ``learning_rate``. Measured on the analytic env
        (``bridge_variants/v9_linear.md``, 5k rows, 3 seeds) after an NLL warm start with the optimizer reset: 3e-4 / 1e-4
        cut the 5-step error at proxy noise 0.5 from 0.273 to 0.073 (default bridge 0.097) but raised it where W pins down
        U (0.149 / 0.146 against the default's 0.105 and the NLL regression's 0.040); on HalfCheetah at the seed's proxy
        noise (seed 0) 1-step 0.105 against naive 0.089: the moment phase still degrades the regression. Default None
    :param moment_correction: None: the moment loss trains the whole network h. "linear": h(s, a, w) = g(s, a, w) +
        δ(s, a, w), where g is the (s, a, w) regression network and δ a linear map of the same standardised inputs per
        member (:class:`CorrectedBridge`, zero at the start), and every fit has two stages on one held-out split: g by
        the warm-start loss for the model's first ``warm_start_steps`` and the squared error summed over the outputs after
        them (the loss of ``regression_weight`` 1; early stopping on g's held-out squared error, patience not counted
        during the warm start unless ``warm_start_patience``), then δ alone by the moment loss on the residual y − g − δ
        (early stopping on the held-out U-statistic of h), each stage with the fit's caps. The regression learns how y
        depends on s from every row; the kernel moments, a weak learner of that dependence in high dimensions, fit only
        the low-dimensional correction that takes the regression on a noisy proxy to a bridge. Needs
        ``regression_weight`` 0 and ``refit_warm_steps`` 0; ``moment_weight`` 0 leaves the regression alone (the
        ablation); ``correction_solver`` picks how δ is fitted. Measured:
        ``results/model_error/bridge_variants/README.md`` (v10, v11)
    :param correction_solver: how the correction stage fits δ: "gradient" (minibatch steps on the moment loss, early
        stopping, the fit's caps) or "closed_form": δ is linear in its parameters, so the training statistic of
        y − g − δ summed over kernel blocks of ``correction_kernel_rows`` random training rows is a quadratic in them,
        minimised exactly by one linear solve per ridge coefficient of :data:`CORRECTION_RIDGES` (on the weights, not
        the bias); each member keeps the candidate with the lowest held-out V-statistic of h, δ = 0 among them (the
        V-statistic, not the U-statistic, which chose a blown-up correction, see :meth:`_solve_correction`). The blocks
        are the minibatches of one epoch, 4x larger by default, and the solve costs a few matrix products over the
        training rows instead of a second round of gradient steps. Measured:
        ``results/model_error/bridge_variants/README.md`` (v11)
    :param correction_kernel_rows: rows per kernel block of the closed-form correction (its cost is linear in the
        training rows and in this)
    :param bridge_form: "joint": h is one network of (s, a, w). "additive": h = f(s, a) + k(s, w)
        (:class:`AdditiveBridge`, twice the network's cost), the form of a confounder that acts additively (as in every
        env here). The do() integral of a joint h evaluates it at (a, w) pairs the confounded data make rare (w from
        p(w | s), not p(w | s, a)), where nothing constrains it; the additive form never does, and its action response
        is f's. Measured: ``results/policy/hopper_60k_residual_noise/README.md``
    :param sample_residual_noise: :meth:`sample` (MBPO's rollout step) adds to the random elite's bridge at one draw of
        w its held-out residual noise, N(0, diag σ²_k), as the uncertainty-aware hosts' step does
        (:func:`~sb3_dpc.rollouts.base.model_step`). False (default): the w draw is the step's only noise, so the draws
        are narrower than the env's do() draws where W does not carry all of the next state's noise, while the naive
        model's Gaussian draws are wider (the state's variance against the truth's: HalfCheetah 0.76-0.87x, with the
        noise 2.1-2.4x, the do() model 2.5-2.9x, ``results/policy/halfcheetah_60k_do/README.md``; Hopper 0.48x, with
        the noise 0.80x, the do() model 1.26x, ``results/policy/hopper_60k_residual_noise/README.md``). With the noise a
        Hopper sac-dpc run (seed 1, 60k) averaged 275 over 30k-60k against 260 without it (the do() model's 509)
    :param holdout_ratio: held-out fraction
    :param max_holdout: cap on held-out rows
    :param patience: epochs without improvement before stopping
    :param improvement_threshold: relative held-out improvement that counts
    :param max_epochs: cap on the epochs of one fit (None: patience only)
    :param max_gradient_steps: cap on the gradient steps of one fit
    :param bootstrap: resample each member's rows with replacement
    :param device: "auto", "cpu", "cuda", ...
    :param seed: seed of the model's torch generator
    """

    network: RegressionNetwork | CorrectedBridge

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        proxy_w_dim: int,
        proxy_z_dim: int,
        ensemble_size: int = 7,
        n_elites: int = 5,
        hidden_sizes: Sequence[int] = MBPO_HIDDEN_SIZES,
        weight_decays: Sequence[float] = MBPO_WEIGHT_DECAYS,
        learning_rate: float = 1e-3,
        batch_size: int = 512,
        statistic: Statistic = "U",
        bandwidth_multiplier: float = 1.0,
        n_proxy_samples: int = 32,
        proxy_sampler: str = "marginal",
        proxy_sampler_kwargs: dict[str, Any] | None = None,
        discrete_action: bool = False,
        warm_start_steps: int = 500,
        warm_start_loss: str = "mse",
        warm_start_patience: bool = False,
        refit_warm_steps: int = 0,
        regression_weight: float = 0.0,
        moment_weight: float = 1.0,
        reset_optimizer_on_phase_change: bool = False,
        moment_learning_rate: float | None = None,
        moment_correction: str | None = None,
        correction_solver: str = "gradient",
        correction_kernel_rows: int = 2048,
        bridge_form: str = "joint",
        sample_residual_noise: bool = False,
        holdout_ratio: float = 0.2,
        max_holdout: int = 5000,
        patience: int = 5,
        improvement_threshold: float = 0.01,
        max_epochs: int | None = None,
        max_gradient_steps: int | None = None,
        bootstrap: bool = False,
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
        for name, value in (("proxy_w_dim", proxy_w_dim), ("proxy_z_dim", proxy_z_dim)):
            check_number(name, value, 1, integer=True, what=" (the bridge needs both proxies)")
        check_number("batch_size", batch_size, 2, integer=True, what=" for a kernel loss (>= 512 recommended)")
        if statistic not in STATISTICS:
            raise ValueError(f"statistic must be one of {STATISTICS}, got {statistic!r}")
        check_number("bandwidth_multiplier", bandwidth_multiplier, 0.0, open_low=True)
        check_number("n_proxy_samples", n_proxy_samples, 1, integer=True)
        check_flag("discrete_action", discrete_action)
        check_number("warm_start_steps", warm_start_steps, 0, integer=True)
        if warm_start_loss not in WARM_START_LOSSES:
            raise ValueError(f"warm_start_loss must be one of {WARM_START_LOSSES}, got {warm_start_loss!r}")
        if warm_start_loss == "nll" and warm_start_steps == 0:
            raise ValueError('warm_start_loss="nll" needs warm_start_steps >= 1 (without a warm start it trains nothing)')
        check_flag("warm_start_patience", warm_start_patience)
        if warm_start_patience and moment_correction is None:
            raise ValueError(
                "warm_start_patience=True needs a moment_correction (without one, a fit stopped during the warm start "
                "would never train the moment loss)"
            )
        check_number("refit_warm_steps", refit_warm_steps, 0, integer=True)
        check_number("regression_weight", regression_weight, 0.0)
        check_number("moment_weight", moment_weight, 0.0)
        if moment_weight == 0 and regression_weight == 0 and moment_correction is None:
            raise ValueError(
                "moment_weight=0 needs regression_weight > 0 or a moment_correction (otherwise nothing is trained after "
                "the warm start)"
            )
        check_flag("reset_optimizer_on_phase_change", reset_optimizer_on_phase_change)
        self.proxy_w_dim = proxy_w_dim
        self.proxy_z_dim = proxy_z_dim
        self.statistic = statistic
        self.bandwidth_multiplier = bandwidth_multiplier
        self.n_proxy_samples = n_proxy_samples
        self.proxy_sampler = proxy_sampler
        self.proxy_sampler_kwargs = proxy_sampler_kwargs
        self.discrete_action = discrete_action
        self.warm_start_steps = warm_start_steps
        self.warm_start_loss = warm_start_loss
        self.warm_start_patience = bool(warm_start_patience)
        self.refit_warm_steps = refit_warm_steps
        self._fit_steps = 0  # gradient steps of the current fit
        self.regression_weight = regression_weight
        self.moment_weight = moment_weight
        self.reset_optimizer_on_phase_change = bool(reset_optimizer_on_phase_change)
        if moment_learning_rate is not None:
            check_number("moment_learning_rate", moment_learning_rate, 0.0, open_low=True, what=" or None")
        self.moment_learning_rate = moment_learning_rate
        if moment_correction not in MOMENT_CORRECTIONS:
            raise ValueError(f"moment_correction must be one of {MOMENT_CORRECTIONS}, got {moment_correction!r}")
        if moment_correction is not None and (regression_weight > 0 or refit_warm_steps > 0):
            raise ValueError(
                f"moment_correction={moment_correction!r} fits the regression in full at every fit: it needs "
                f"regression_weight=0 and refit_warm_steps=0, got {regression_weight!r} and {refit_warm_steps!r}"
            )
        self.moment_correction = moment_correction
        if correction_solver not in CORRECTION_SOLVERS:
            raise ValueError(f"correction_solver must be one of {CORRECTION_SOLVERS}, got {correction_solver!r}")
        if correction_solver != "gradient" and moment_correction is None:
            raise ValueError(f"correction_solver={correction_solver!r} needs a moment_correction (got None)")
        check_number("correction_kernel_rows", correction_kernel_rows, 2, integer=True)
        self.correction_solver = correction_solver
        self.correction_kernel_rows = correction_kernel_rows
        if bridge_form not in BRIDGE_FORMS:
            raise ValueError(f"bridge_form must be one of {BRIDGE_FORMS}, got {bridge_form!r}")
        self.bridge_form = bridge_form
        check_flag("sample_residual_noise", sample_residual_noise)
        self.sample_residual_noise = bool(sample_residual_noise)
        self._stage: str | None = None  # "regression" / "correction" while a corrected bridge fits
        self._warm_phase: bool | None = None  # the phase of the last gradient step (None: none yet)
        self.gradient_steps_done = 0
        self.proxy_w_sampler = make_proxy_sampler(proxy_sampler, **(proxy_sampler_kwargs or {}))
        self._setup_model()
        self.residual_var = th.ones(ensemble_size, self.output_dim, device=self.device)

    def _build_network(self) -> RegressionNetwork | CorrectedBridge:
        n_inputs = self.obs_dim + self.action_dim + self.proxy_w_dim
        network_class = GaussianEnsemble if self.warm_start_loss == "nll" else EnsembleMLP
        base: RegressionNetwork
        if self.bridge_form == "additive":
            split = (self.obs_dim, self.action_dim, self.proxy_w_dim)
            base = AdditiveBridge(
                network_class, self.ensemble_size, split, self.output_dim, self.hidden_sizes, self.weight_decays,
                self._generator,
            )  # fmt: skip
        else:
            base = network_class(
                self.ensemble_size, n_inputs, self.output_dim, self.hidden_sizes, self.weight_decays, self._generator
            )
        if self.moment_correction is None:
            return base
        return CorrectedBridge(base, self.ensemble_size, n_inputs, self.output_dim, self._generator)

    @property
    def _regression_network(self) -> RegressionNetwork:
        """The network the warm start trains (g of a :class:`CorrectedBridge`, else the whole network)."""
        return self.network.base if isinstance(self.network, CorrectedBridge) else self.network

    def _regression_mean(self, inputs: th.Tensor, members: th.Tensor | None = None) -> th.Tensor:
        """The regression network's mean in standardised target units, (M, n, ds + 1) (h itself without a correction)."""
        out = self._regression_network(inputs, members)
        return out[0] if isinstance(out, tuple) else out

    def _mean(self, inputs: th.Tensor, members: th.Tensor | None = None) -> th.Tensor:
        """h of standardised inputs in standardised target units, (M, n, ds + 1) (the mean head of an "nll" network)."""
        if isinstance(self.network, CorrectedBridge):
            return self.network(inputs, members)
        return self._regression_mean(inputs, members)

    def _weight_decay_loss(self) -> th.Tensor:
        """
        The l2 term λ||θ||² of seed eq. 9, of what the current step trains: a corrected bridge's g in its regression
        stage, its correction (with the output layer's coefficient) in the correction stage.
        """
        network = self._regression_network
        correction = self.network.correction if isinstance(self.network, CorrectedBridge) else None
        if correction is not None and self._stage == "correction":
            return 0.5 * self.weight_decays[-1] * correction.weight.pow(2).sum()
        return (network.mlp if isinstance(network, GaussianEnsemble) else network).weight_decay_loss()

    def _build_normalizers(self) -> dict[str, Normalizer]:
        return {
            "inputs": Normalizer(self.obs_dim + self.action_dim + self.proxy_w_dim),
            "targets": Normalizer(self.output_dim),
            "instruments": Normalizer(self.obs_dim + self.action_dim + self.proxy_z_dim),
        }

    def _check_transitions(self, data: Transitions) -> None:
        super()._check_transitions(data)
        if data.proxy_w.shape[1] != self.proxy_w_dim or data.proxy_z.shape[1] != self.proxy_z_dim:
            raise ValueError(
                f"the model expects proxy_w (n, {self.proxy_w_dim}) and proxy_z (n, {self.proxy_z_dim}), "
                f"got {data.proxy_w.shape} and {data.proxy_z.shape}"
            )

    def _kernel_blocks(self, instruments: th.Tensor) -> tuple[th.Tensor, list[th.Tensor]]:
        """The action block and the RBF blocks (s, a, z), or (s, z) with a discrete action, of standardised instruments."""
        obs, action, proxy_z = instruments.split([self.obs_dim, self.action_dim, self.proxy_z_dim], dim=-1)
        return action, [obs, proxy_z] if self.discrete_action else [obs, action, proxy_z]

    def _bandwidths(self, instruments: th.Tensor) -> list[th.Tensor]:
        """
        Per RBF block, ``bandwidth_multiplier`` x the median heuristic on the first ``MEDIAN_HEURISTIC_ROWS`` rows of the
        first batch of ``instruments`` (..., n, ds + da + dz).
        """
        first_rows = (slice(0, 1),) * (instruments.ndim - 2) + (slice(0, MEDIAN_HEURISTIC_ROWS),)
        _, blocks = self._kernel_blocks(instruments)
        return [self.bandwidth_multiplier * median_bandwidth(block[first_rows]).flatten()[0] for block in blocks]

    def _kernel(self, instruments: th.Tensor, bandwidths: list[th.Tensor] | None = None) -> th.Tensor:
        """
        Product RBF kernel on the standardised instrument blocks (s, a, z) (DESIGN.md §4).

        :param instruments: (..., n, ds + da + dz), rows in random order
        :param bandwidths: per block (default: :meth:`_bandwidths` of ``instruments``, shared by the batch)
        :return: (..., n, n)
        """
        action, blocks = self._kernel_blocks(instruments)
        bandwidths = self._bandwidths(instruments) if bandwidths is None else bandwidths
        kernel = product_rbf_kernel(blocks, bandwidths=bandwidths)
        if self.discrete_action:
            kernel = kernel * (action[..., :, None, :] == action[..., None, :, :]).all(dim=-1)
        return kernel

    def fit(
        self,
        data: Transitions,
        max_epochs: int | None = None,
        max_gradient_steps: int | None = None,
        max_rows: int | None = None,
    ) -> dict[str, float]:
        """
        See :meth:`WorldModel.fit`. With ``moment_correction`` a fit has two stages on one held-out split (the
        generator is replayed): the regression g with the warm-start loss, early stopping on g's held-out squared
        error, then the correction δ with the moment loss, early stopping on the held-out U-statistic of h = g + δ;
        each stage has the call's caps. The returned ``epochs``, ``gradient_steps`` and ``fit_seconds`` are the sums
        of both, ``regression_holdout_loss`` / ``regression_epochs`` are the first stage's, ``correction_seconds`` the
        second's time; the rest is the second's.
        """
        if self.moment_correction is None:
            return super().fit(data, max_epochs, max_gradient_steps, max_rows)
        generator_state = self._generator.get_state()
        try:
            self._stage = "regression"
            regression = super().fit(data, max_epochs, max_gradient_steps, max_rows)
            if self.moment_weight == 0:  # the ablation: the regression alone
                return {
                    **regression,
                    "regression_holdout_loss": regression["holdout_loss"],
                    "regression_epochs": regression["epochs"],
                }
            self._generator.set_state(generator_state)  # the same split, so δ is judged on rows g never saw
            self._stage = "correction"
            if self.correction_solver == "closed_form":
                correction = self._solve_correction(data)
            else:
                correction = super().fit(data, max_epochs, max_gradient_steps, max_rows)
        finally:
            self._stage = None
        summed = {key: regression[key] + correction[key] for key in ("epochs", "gradient_steps", "fit_seconds")}
        return {
            **correction,
            **summed,
            "regression_holdout_loss": regression["holdout_loss"],
            "regression_epochs": regression["epochs"],
            "correction_seconds": correction["fit_seconds"],
        }

    @th.no_grad()
    def _solve_correction(self, data: Transitions) -> dict[str, float]:
        """
        The closed-form correction stage (``correction_solver="closed_form"``), on the split of the regression stage.

        With x = [standardised (s, a, w), 1], e = y − g(x) (E members, each output a column) and δ(x) = x B, the
        training statistic (``statistic``) of y − g − δ summed over kernel blocks of random training rows is, per member,
        tr((E − XB)ᵀ K̃ (E − XB)), K̃ the block-diagonal kernel (its diagonal removed for the U-statistic; with
        ``bootstrap`` rows weighted by their multiplicity): a quadratic in B, minimised with the ridge λ ||W||² by
        (XᵀK̃X + λ D) B = XᵀK̃E, D the identity on the weights and 0 on the bias (a ridge whose matrix is not positive
        definite, which the U-statistic's can be, is skipped). Each member keeps, among δ = 0 and the solutions for
        :data:`CORRECTION_RIDGES`, the one with the lowest held-out V-statistic of h (which also ranks the elites). The
        choice is made by the V-statistic, a sum of squares (seed eq. 9), because the U-statistic can be negative: along
        a direction of (s, a, w) the instruments barely see, a near-singular solve gives a large correction whose
        held-out U-statistic is negative too, and selecting by it kept one (HalfCheetah, proxy noise 1.0, seed 0,
        ``batch_size`` 256: held-out U-statistic −0.036 against g's 0.002, correction weights of norm 7–13 in
        standardised units, 1-step error 14.6 against g's 2.6; with the V-statistic's choice 2.54).

        :return: the keys of :meth:`WorldModel.fit` (no epochs, no gradient steps; ``train_loss`` the training statistic,
            ``holdout_loss`` the elites' held-out V-statistic), ``corrected_members`` (members with δ ≠ 0) and
            ``correction_ridge`` (the median relative ridge of those, NaN if none)
        """
        start = time.perf_counter()
        train_rows, holdout_rows = self._split_rows(data.n_transitions)
        train, holdout = self._prepare_fit(data, train_rows, holdout_rows)
        inputs, instruments = train["inputs"], train["instruments"]
        n, device = inputs.shape[0], inputs.device
        features = _with_bias(inputs)  # (n, p)
        residuals = train["targets"] - self._regression_mean(inputs)  # (E, n, out)
        if self.bootstrap:  # the multiplicities of a resample per member, as the gradient solver's rows
            draws = th.randint(n, (self.ensemble_size, n), generator=self._generator)
            weights = th.zeros(self.ensemble_size, n).scatter_add_(1, draws, th.ones(self.ensemble_size, n)).to(device)
        else:
            weights = inputs.new_ones(1, n)
        n_blocks = max(1, n // self.correction_kernel_rows)
        block = n // n_blocks
        order = th.randperm(n, generator=self._generator)[: n_blocks * block].to(device)
        bandwidths = self._bandwidths(instruments[order])
        n_features = features.shape[1]
        gram = features.new_zeros(weights.shape[0], n_features, n_features, dtype=th.float64)
        cross = features.new_zeros(self.ensemble_size, n_features, self.output_dim, dtype=th.float64)
        quad = features.new_zeros(self.ensemble_size, dtype=th.float64)
        for first in range(0, n_blocks * block, block):
            rows = order[first : first + block]
            kernel = self._kernel(instruments[rows], bandwidths)
            if self.statistic == "U":
                kernel.fill_diagonal_(0.0)
            row_weights = weights[:, rows, None]
            weighted_features = row_weights * features[rows]  # (W, c, p)
            weighted_residuals = row_weights * residuals[:, rows]  # (E, c, out)
            kernel_residuals = kernel @ weighted_residuals
            gram += (weighted_features.transpose(1, 2) @ (kernel @ weighted_features)).double()
            cross += (weighted_features.transpose(1, 2) @ kernel_residuals).double()
            quad += (weighted_residuals * kernel_residuals).sum(dim=(1, 2)).double()
        pairs = n_blocks * (block * (block - 1) if self.statistic == "U" else block * block)
        gram, cross, quad = gram / pairs, cross / pairs, quad / pairs
        penalty = th.ones(n_features, dtype=th.float64, device=device)
        penalty[-1] = 0.0  # the bias is not penalised
        scale = gram[:, :-1, :-1].diagonal(dim1=1, dim2=2).mean(dim=1)  # (W,)

        base = self._holdout_residuals(holdout, regression=True)  # (E, chunks, chunk_size, out), g held
        holdout_features = _with_bias(holdout["inputs"])

        def holdout_statistic(solution: th.Tensor) -> th.Tensor:
            correction = (holdout_features @ solution.float()).view_as(base)
            return self.moment_weight * mmr_loss(base - correction, holdout["kernels"], "V").mean(dim=1)

        best = th.zeros_like(cross)
        best_loss = holdout_statistic(best)
        best_ridge = th.full_like(best_loss, float("nan"))
        for ridge in CORRECTION_RIDGES:
            matrix = gram + ridge * scale[:, None, None] * th.diag(penalty)
            cholesky, info = th.linalg.cholesky_ex(matrix)  # info != 0: not positive definite, skipped
            solution = th.cholesky_solve(cross, cholesky)  # (E, p, out), W broadcast to E
            loss = holdout_statistic(solution)
            better = (info == 0) & (loss < best_loss)
            best = th.where(better[:, None, None], solution, best)
            best_loss = th.where(better, loss, best_loss)
            best_ridge = th.where(better, th.full_like(best_ridge, ridge), best_ridge)
        correction = self.network.correction
        correction.weight.copy_(best[:, :-1].float())
        correction.bias.copy_(best[:, -1:].float())
        train_statistic = quad - 2 * (best * cross).sum(dim=(1, 2)) + (best * (gram @ best)).sum(dim=(1, 2))
        self.elites = best_loss.argsort()[: self.n_elites].sort().values
        self._finish_fit(holdout)
        corrected = ~best_ridge.isnan()
        return {
            "train_loss": (self.moment_weight * train_statistic).mean().item(),
            "holdout_loss": best_loss[self.elites].mean().item(),
            "fit_seconds": time.perf_counter() - start,
            "epochs": 0.0,
            "gradient_steps": 0.0,
            "n_train": float(n),
            "n_holdout": float(len(holdout_rows)),
            "updated_members": float(corrected.sum()),
            "corrected_members": float(corrected.sum()),
            "correction_ridge": best_ridge[corrected].median().item() if bool(corrected.any()) else float("nan"),
        }

    def _prepare_fit(
        self, data: Transitions, train_rows: np.ndarray, holdout_rows: np.ndarray
    ) -> tuple[TensorDict, TensorDict]:
        self._fit_steps = 0
        obs = th.as_tensor(data.obs, device=self.device)
        action = th.as_tensor(data.action, device=self.device)
        proxy_w = th.as_tensor(data.proxy_w, device=self.device)
        inputs = th.cat([obs, action, proxy_w], dim=1)
        targets = th.cat(
            [th.as_tensor(data.next_obs, device=self.device) - obs, th.as_tensor(data.reward, device=self.device)[:, None]],
            dim=1,
        )
        instruments = th.cat([obs, action, th.as_tensor(data.proxy_z, device=self.device)], dim=1)
        train_t = th.as_tensor(train_rows, device=self.device)
        for name, values in (("inputs", inputs), ("targets", targets), ("instruments", instruments)):
            self.normalizers[name].fit(values[train_t])
        inputs = self.normalizers["inputs"](inputs)
        targets = self.normalizers["targets"](targets)
        instruments = self.normalizers["instruments"](instruments)
        # the empirical p(w | s) of all rows, for the interventional integral
        self.proxy_w_sampler.fit(obs, proxy_w, self._generator)
        # held-out chunks of equal size (>= batch_size when possible), their kernels fixed for the whole fit
        n_chunks = max(1, len(holdout_rows) // self.batch_size)
        chunk_size = len(holdout_rows) // n_chunks
        holdout_t = th.as_tensor(holdout_rows[: n_chunks * chunk_size], device=self.device)
        holdout = {
            "inputs": inputs[holdout_t],
            "targets": targets[holdout_t].view(n_chunks, chunk_size, self.output_dim),
            "kernels": self._kernel(instruments[holdout_t].view(n_chunks, chunk_size, -1)),
        }
        train = {"inputs": inputs[train_t], "targets": targets[train_t], "instruments": instruments[train_t]}
        return train, holdout

    def _training_loss(self, train: TensorDict, rows: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        corrected = isinstance(self.network, CorrectedBridge)
        warming_up = self._stage == "regression" if corrected else self._warming_up()
        # a corrected bridge's regression stage: the warm-start loss for the first warm_start_steps, then the squared error
        nll_step = self.warm_start_loss == "nll" and (self._warming_up() if corrected else warming_up)
        if self.reset_optimizer_on_phase_change and self._warm_phase is not None and warming_up != self._warm_phase:
            self.optimizer.state.clear()  # Adam starts its moments (and bias correction) anew on the new loss
        if self.moment_learning_rate is not None and warming_up != self._warm_phase:
            for group in self.optimizer.param_groups:
                group["lr"] = self.learning_rate if warming_up else self.moment_learning_rate
        self._warm_phase = warming_up
        self.gradient_steps_done += 1
        self._fit_steps += 1
        inputs, targets = train["inputs"][rows], train["targets"][rows]
        if nll_step:
            # the warm start as the naive model's learner on (s, a, w)
            network = self._regression_network
            mean, logvar = network(inputs)
            member_losses = gaussian_nll(mean, logvar, targets)
            loss = member_losses.sum() + self._weight_decay_loss() + network.logvar_bound_penalty()
            return loss, member_losses
        if corrected and not warming_up:
            # the correction stage: the moment loss of y - g - δ trains δ; g needs no graph
            with th.no_grad():
                regression = self._regression_mean(inputs)
            residuals = targets - regression - self.network.correction(inputs)
        else:
            residuals = targets - self._regression_mean(inputs)
        if warming_up and corrected:  # summed over the outputs, as regression_weight's term (and the MMR loss) are
            member_losses = (residuals**2).sum(dim=2).mean(dim=1)
        elif warming_up:
            member_losses = (residuals**2).mean(dim=(1, 2))  # the warm start: the (s, a, w) regression
        else:
            member_losses = residuals.new_zeros(residuals.shape[0])
            if self.moment_weight > 0:  # moment_weight 0: no kernel to build on this hot path
                with th.no_grad():
                    kernel = self._kernel(train["instruments"][rows])
                # seed eq. 9 + eq. 24 per member (U- or V-statistic), plus the l2 term
                member_losses = self.moment_weight * mmr_loss(residuals, kernel, self.statistic)
            if self.regression_weight > 0:
                member_losses = member_losses + self.regression_weight * (residuals**2).sum(dim=2).mean(dim=1)
        return member_losses.sum() + self._weight_decay_loss(), member_losses

    def _warming_up(self) -> bool:
        """True while the warm-start loss trains (``refit_warm_steps`` included)."""
        if self.moment_correction is not None:
            return self._stage == "regression" and self.gradient_steps_done < self.warm_start_steps
        first = self.gradient_steps_done < self.warm_start_steps
        return first or self._fit_steps < self.refit_warm_steps

    def _patience_paused(self) -> bool:
        return self._warming_up() and not self.warm_start_patience

    def _holdout_residuals(self, holdout: TensorDict, regression: bool = False) -> th.Tensor:
        """(E, chunks, chunk_size, ds + 1) standardised held-out residuals of every member's h (``regression``: of g)."""
        mean = self._regression_mean if regression else self._mean
        predictions = mean(holdout["inputs"]).view(self.ensemble_size, *holdout["targets"].shape)
        return holdout["targets"] - predictions

    def _holdout_loss(self, holdout: TensorDict) -> th.Tensor:
        if self._stage == "regression":  # g's squared error
            return (self._holdout_residuals(holdout, regression=True) ** 2).sum(dim=3).mean(dim=(1, 2))
        residuals = self._holdout_residuals(holdout)
        loss = residuals.new_zeros(residuals.shape[0])
        if self.moment_weight > 0:
            loss = self.moment_weight * mmr_loss(residuals, holdout["kernels"], "U").mean(dim=1)
        if self.regression_weight > 0:
            loss = loss + self.regression_weight * (residuals**2).sum(dim=3).mean(dim=(1, 2))
        return loss

    @th.no_grad()
    def _finish_fit(self, holdout: TensorDict) -> None:
        residuals = self._holdout_residuals(holdout).flatten(1, 2) * self.normalizers["targets"].std
        self.residual_var = residuals.var(dim=1, unbiased=False)

    def _prediction_chunk_rows(self, proxy_samples: int | None = None) -> int:
        draws = self.n_proxy_samples if proxy_samples is None else proxy_samples
        return max(1, self._prediction_rows_budget // (self.n_elites * draws))

    def _bridge(self, obs: th.Tensor, action: th.Tensor, proxy_w: th.Tensor, members: th.Tensor) -> th.Tensor:
        """
        h(s, a, w) of the given members in data units.

        :param obs: (M, n, ds) or (n, ds)
        :param action: (M, n, da) or (n, da)
        :param proxy_w: (M, n, dw) or (n, dw)
        :param members: (M,) member indices
        :return: (M, n, ds + 1) [Δs, r]
        """
        inputs = self.normalizers["inputs"](th.cat([obs, action, proxy_w], dim=-1))
        return self.normalizers["targets"].inverse(self._mean(inputs, members))

    def _member_moments(
        self, obs: th.Tensor, action: th.Tensor, rng: np.random.Generator, proxy_samples: int | None = None
    ) -> tuple[th.Tensor, th.Tensor]:
        n, k = obs.shape[0], self.n_proxy_samples if proxy_samples is None else proxy_samples
        # w ~ p(w | s) only (DESIGN.md §3), K draws per state shared by the elites: one batched forward
        obs_k, action_k, proxy_w = self.proxy_w_sampler.shared_draws(obs, action, k, rng)
        bridge = self._bridge(obs_k, action_k, proxy_w, self.elites).view(self.n_elites, n, k, self.output_dim)
        mean = bridge.mean(dim=2)
        return mean, self.residual_var[self.elites, None, :].expand_as(mean)

    def _sample(self, obs: th.Tensor, action: th.Tensor, rng: np.random.Generator) -> th.Tensor:
        proxy_w = self.proxy_w_sampler.sample(obs, 1, rng)[:, 0]
        members = self._random_elites(obs.shape[0], rng)
        out = th.empty(obs.shape[0], self.output_dim, device=self.device)
        for member in members.unique():
            rows = members == member
            out[rows] = self._bridge(obs[rows], action[rows], proxy_w[rows], member[None])[0]
        if self.sample_residual_noise:
            noise = th.as_tensor(rng.standard_normal(out.shape), dtype=out.dtype, device=self.device)
            out += self.residual_var[members].sqrt() * noise
        return out

    @th.no_grad()
    def bridge_prediction(self, obs: np.ndarray, action: np.ndarray, proxy_w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """
        The fitted bridge h(s, a, w) at given proxies, averaged over the elites (not an interventional
        prediction by itself: :meth:`predict` integrates it over p(w | s)).

        :param obs: (n, ds) or (ds,)
        :param action: (n, da) or (da,)
        :param proxy_w: (n, dw) or (dw,)
        :return: next_obs (n, ds) and reward (n,) implied by h (or (ds,) and a 0-d array for 1-D inputs)
        """
        obs_t, action_t, single = self._as_tensors(obs, action)
        proxy_w = proxy_rows(proxy_w, obs_t.shape[0], self.proxy_w_dim, single)
        bridge = self._bridge(obs_t, action_t, th.as_tensor(proxy_w, device=self.device), self.elites).mean(dim=0)
        bridge[:, : self.obs_dim] += obs_t
        out = bridge.cpu().numpy()
        out = out[0] if single else out
        return out[..., : self.obs_dim], out[..., self.obs_dim]

    def _extra_state(self) -> dict[str, Any]:
        return {
            "residual_var": self.residual_var,
            "proxy_w_sampler": self.proxy_w_sampler.tensors,
            "gradient_steps_done": th.tensor(self.gradient_steps_done),
            "warm_phase": th.tensor(-1 if self._warm_phase is None else int(self._warm_phase)),
        }

    def _load_extra_state(self, state: dict[str, Any]) -> None:
        self.residual_var = state["residual_var"].to(self.device)
        self.gradient_steps_done = int(state.get("gradient_steps_done", 0))  # 0 for models saved before it existed
        phase = int(state.get("warm_phase", -1))  # unknown for models saved before it existed
        self._warm_phase = None if phase < 0 else bool(phase)
        self.proxy_w_sampler.tensors = {key: value.to(self.device) for key, value in state["proxy_w_sampler"].items()}
