"""
The conditional-moment fit shared by the neural estimators: an ensemble of MLPs f with E[eps(f) | instruments] = 0
under the kernel maximum-moment-restriction risk (seed eq. 9 / 24), or a least-squares regression without
instruments.

A binary action enters every kernel as the delta kernel 1{a = a'}: the median heuristic of a 0 / 1 block is 0 or the
full gap depending on whether the batch's treated fraction p has 2 p (1 - p) below or above 1/2 (RHC: p = 0.38,
2 p (1 - p) = 0.47), so an RBF on it switches between conditioning on A and blurring it.

Rows may repeat (a bootstrap resample): given the patient of every row, the kernel drops every pair of copies of one
patient (not only i = j), so the U-statistic stays a sum over distinct patients, weighted by their multiplicities
(the multinomial-weight bootstrap of the loss), and a regression's early-stopping split is drawn over patients, so no
patient is on both sides.
"""

from collections.abc import Callable, Sequence

import torch as th

from sb3_dpc.world_models.bridge import MEDIAN_HEURISTIC_ROWS
from sb3_dpc.world_models.kernels import STATISTICS, Statistic, median_bandwidth, mmr_loss, product_rbf_kernel
from sb3_dpc.world_models.layers import EnsembleMLP, Normalizer

#: residual of a fitted function: (network outputs (E, B, k), global row indices (E, B)) -> residuals (E, B, k)
Residual = Callable[[th.Tensor, th.Tensor], th.Tensor]


def rbf_delta_kernel(blocks: Sequence[th.Tensor], multiplier: float, discrete: th.Tensor | None = None) -> th.Tensor:
    """
    Product RBF kernel of standardised blocks (DESIGN.md §4) times the delta kernel 1{a_i = a_j} of a discrete
    action. Each block's bandwidth is ``multiplier`` x its median heuristic on the first ``MEDIAN_HEURISTIC_ROWS``
    rows (rows are in random order; the median costs rows^2).

    :param blocks: (..., m, d_b) instrument blocks
    :param multiplier: bandwidth multiplier
    :param discrete: (..., m) discrete action values, or None
    :return: (..., m, m) kernel
    """
    bandwidths = [multiplier * median_bandwidth(block[..., :MEDIAN_HEURISTIC_ROWS, :]) for block in blocks]
    kernel = product_rbf_kernel(blocks, bandwidths=bandwidths)
    if discrete is not None:
        kernel = kernel * (discrete[..., :, None] == discrete[..., None, :])
    return kernel


class MomentModel:
    """
    An ensemble of MLPs f fitted so that a residual eps(f) satisfies E[eps | instruments] = 0.

    With instruments, the loss is the kernel maximum-moment-restriction risk (seed eq. 9 / 24; Kompa et al.
    2022), mmr(eps, K) + l2 with K = :func:`rbf_delta_kernel` of the minibatch's instruments, minimised for
    ``max_gradient_steps`` on all rows; the final weights are kept. (A held-out U-statistic of a few hundred rows
    is too noisy to early-stop on: picking its minimum favours bridges that run away along the U-statistic's
    negative directions, clamping it at 0 stops after an epoch. The l2 term is what bounds the risk.) Without
    instruments (the instruments are the inputs themselves: a regression), the loss is the mean squared residual,
    and each member keeps its snapshot at the best held-out MSE (one evaluation per epoch, MBPO's 1 % rule,
    stopping after ``patience`` epochs without improvement). Each member draws its own minibatches; predictions
    average the members.

    :param in_features: input size
    :param out_features: output size (one residual column per output)
    :param hidden_sizes: hidden widths (swish)
    :param weight_decay: l2 coefficient of every layer
    :param learning_rate: Adam step size
    :param batch_size: minibatch rows (a kernel needs many: DESIGN.md §4)
    :param statistic: "U" or "V" training statistic of the MMR risk
    :param bandwidth_multiplier: RBF bandwidth as a multiple of the median pairwise distance
    :param ensemble_size: members
    :param max_gradient_steps: gradient steps of one fit
    :param holdout_ratio: held-out fraction for early stopping a regression
    :param patience: held-out evaluations (one per epoch) without improvement before a regression stops
    :param seed: seed of the initialisation, split and minibatches
    :param device: torch device
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        hidden_sizes: Sequence[int] = (64, 64),
        weight_decay: float = 1e-4,
        learning_rate: float = 3e-3,
        batch_size: int = 512,
        statistic: Statistic = "U",
        bandwidth_multiplier: float = 0.5,
        ensemble_size: int = 1,
        max_gradient_steps: int = 400,
        holdout_ratio: float = 0.2,
        patience: int = 10,
        seed: int | None = None,
        device: th.device | str = "cpu",
    ) -> None:
        if statistic not in STATISTICS:
            raise ValueError(f"statistic must be one of {STATISTICS}, got {statistic!r}")
        if bandwidth_multiplier <= 0:
            raise ValueError(f"bandwidth_multiplier must be > 0, got {bandwidth_multiplier}")
        if batch_size < 2:
            raise ValueError(f"batch_size must be >= 2, got {batch_size}")
        counts = {"max_gradient_steps": max_gradient_steps, "ensemble_size": ensemble_size, "patience": patience}
        for name, value in counts.items():
            if value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        if not 0.0 < holdout_ratio < 1.0:
            raise ValueError(f"holdout_ratio must be in (0, 1), got {holdout_ratio}")
        self.batch_size = batch_size
        self.statistic = statistic
        self.bandwidth_multiplier = bandwidth_multiplier
        self.ensemble_size = ensemble_size
        self.max_gradient_steps = max_gradient_steps
        self.holdout_ratio = holdout_ratio
        self.patience = patience
        self.device = th.device(device)
        self._generator = th.Generator()
        self._generator.manual_seed(0 if seed is None else seed)
        decays = (weight_decay,) * (len(hidden_sizes) + 1)
        self.network = EnsembleMLP(ensemble_size, in_features, out_features, hidden_sizes, decays, self._generator)
        self.network.to(self.device)
        self.optimizer = th.optim.Adam(self.network.parameters(), lr=learning_rate)
        self.inputs = Normalizer(in_features).to(self.device)

    def fit(
        self,
        inputs: th.Tensor,
        residual: Residual,
        instruments: Sequence[th.Tensor] = (),
        discrete: th.Tensor | None = None,
        patients: th.Tensor | None = None,
    ) -> dict[str, float]:
        """
        :param inputs: (n, in_features) inputs of f
        :param residual: the moment residual of the outputs at the given rows
        :param instruments: (n, d_b) instrument blocks of the kernel, standardised here one by one; none: a
            least-squares regression
        :param discrete: (n,) discrete action values entering the kernel as 1{a = a'} (None: no such block)
        :param patients: (n,) the patient of every row when rows repeat (None: every row its own patient)
        :return: ``train_loss`` (mean over the last epoch and the members), ``gradient_steps``
        """
        n = inputs.shape[0]
        regression = len(instruments) == 0
        patient_ids = th.arange(n, device=self.device) if patients is None else patients.to(self.device)
        unique, inverse = th.unique(patient_ids, return_inverse=True)
        copies = len(unique) < n
        if regression:
            # the early-stopping split, drawn over patients
            order = th.randperm(len(unique), generator=self._generator).to(self.device)
            held = th.zeros(len(unique), dtype=th.bool, device=self.device)
            held[order[: max(int(len(unique) * self.holdout_ratio), 1)]] = True
            holdout, train = th.nonzero(held[inverse])[:, 0], th.nonzero(~held[inverse])[:, 0]
        else:
            holdout, train = th.zeros(0, dtype=th.long, device=self.device), th.arange(n, device=self.device)
        if len(train) < 2:
            raise ValueError(f"need at least 2 training rows, got {len(train)} of {n}")
        self.inputs.fit(inputs[train])
        standardised = self.inputs(inputs)
        blocks = []
        for block in instruments:
            normalizer = Normalizer(block.shape[1]).to(self.device)
            normalizer.fit(block[train])
            blocks.append(normalizer(block))

        def member_losses(rows: th.Tensor) -> th.Tensor:
            """(E,) loss of every member on its rows (E, B)."""
            eps = residual(self.network(standardised[rows]), rows)
            if regression:
                return eps.pow(2).mean(dim=(1, 2))
            with th.no_grad():
                kernel = rbf_delta_kernel(
                    [block[rows] for block in blocks], self.bandwidth_multiplier, None if discrete is None else discrete[rows]
                )
                if copies:
                    # drop every pair of copies of one patient (the diagonal included)
                    batch_patients = patient_ids[rows]
                    kernel = kernel * (batch_patients[..., :, None] != batch_patients[..., None, :])
            return mmr_loss(eps, kernel, self.statistic)

        holdout_rows = holdout.expand(self.ensemble_size, -1)
        best = member_losses(holdout_rows).detach() if regression else None
        snapshot = [param.detach().clone() for param in self.network.parameters()]
        batch_size = min(self.batch_size, len(train))
        steps = stale = 0
        epoch_losses: list[th.Tensor] = []
        while steps < self.max_gradient_steps and stale < self.patience:
            order = th.rand(self.ensemble_size, len(train), generator=self._generator).argsort(dim=1).to(self.device)
            epoch_losses = []
            for first in range(0, len(train) - batch_size + 1, batch_size):
                losses = member_losses(train[order[:, first : first + batch_size]])
                self.optimizer.zero_grad()
                (losses.sum() + self.network.weight_decay_loss()).backward()
                self.optimizer.step()
                epoch_losses.append(losses.detach().mean())
                steps += 1
                if steps >= self.max_gradient_steps:
                    break
            if best is not None:
                with th.no_grad():
                    current = member_losses(holdout_rows)
                    improved = current < (1 - 0.01) * best
                    best = th.where(improved, current, best)
                    for param, saved in zip(self.network.parameters(), snapshot, strict=True):
                        saved[improved] = param.detach()[improved]
                stale = 0 if bool(improved.any()) else stale + 1
        if best is not None:
            with th.no_grad():
                for param, saved in zip(self.network.parameters(), snapshot, strict=True):
                    param.copy_(saved)
        return {"train_loss": th.stack(epoch_losses).mean().item(), "gradient_steps": float(steps)}

    @th.no_grad()
    def __call__(self, inputs: th.Tensor) -> th.Tensor:
        """(n, out_features) outputs at ``inputs``, averaged over the members."""
        return self.network(self.inputs(inputs)).mean(dim=0)
