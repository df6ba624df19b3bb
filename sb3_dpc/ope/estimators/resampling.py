"""
Intervals on one protocol for every estimator: the nonparametric bootstrap.

Resample r draws n patients with replacement (``bootstrap_rows(n, seed + 1 + r)``); every estimator is fitted on
the same resamples, with model seed ``seed + 1 + r``, and the point estimate on all rows with model seed ``seed``.
Repeated rows are the multinomial weights of the bootstrap: the closed forms see them as weighted least squares,
the kernel losses of the MMR estimators drop the pairs of copies of one patient (:mod:`moments`), the bridge world
model of DPC takes them as they are (:mod:`dpc`). The interval of a statistic is the percentile interval of its
resample values, and its bootstrap standard error the robust one, interquartile range / 1.349 (the standard deviation
for normal draws): the just-identified p2sls, like any just-identified IV estimator, has no finite moments, and on
RHC a few resamples with a weak first stage land 10-15 days out, which a standard deviation turns into a useless
interval.
"""

import time
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import numpy as np

from sb3_dpc.ope.data import ProximalData
from sb3_dpc.ope.estimators.linear import LinearEffect, OLSEstimator, P2SLSEstimator
from sb3_dpc.ope.estimators.registry import make_estimator
from sb3_dpc.ope.policies import Policy

#: interquartile range of a normal distribution in standard deviations
IQR_PER_SD = 1.3489795003921634


class ReplicatedValues(NamedTuple):
    """
    Policy values fitted on the full sample and on bootstrap resamples of it.

    :param point: policy name -> V(pi) fitted on all rows
    :param runs: one dict per bootstrap resample
    :param seconds: wall time of all fits (point + resamples)
    :param effect: for the closed forms, the full-sample effect of A with its analytic standard errors
    """

    point: dict[str, float]
    runs: list[dict[str, float]]
    seconds: float
    effect: LinearEffect | None = None

    def interval(
        self, statistic: Callable[[Mapping[str, float]], float], confidence: float = 0.95
    ) -> tuple[float, float, float, float]:
        """
        (point, se, low, high): a statistic of the full-sample values, its robust bootstrap standard error
        (interquartile range of the resample values / 1.349) and the bootstrap percentile interval.

        :param statistic: e.g. ``lambda v: v["always"] - v["never"]`` for the ATE
        :param confidence: coverage of the interval
        """
        if not 0.0 < confidence < 1.0:
            raise ValueError(f"confidence must be in (0, 1), got {confidence}")
        values = np.array([statistic(run) for run in self.runs])
        tail = 100.0 * (1.0 - confidence) / 2.0
        low, q25, q75, high = np.percentile(values, [tail, 25.0, 75.0, 100.0 - tail])
        return statistic(self.point), float(q75 - q25) / IQR_PER_SD, float(low), float(high)


def bootstrap_rows(n_rows: int, seed: int) -> np.ndarray:
    """The sorted rows of a bootstrap resample: ``n_rows`` draws with replacement, seeded by ``seed``."""
    return np.sort(np.random.default_rng(seed).integers(0, n_rows, size=n_rows))


def replicate_values(
    estimator: str,
    data: ProximalData,
    policies: Mapping[str, Policy],
    n_runs: int,
    seed: int = 0,
    estimator_kwargs: dict[str, Any] | None = None,
    on_fit: Callable[[], None] | None = None,
) -> ReplicatedValues:
    """
    Fit ``estimator`` on all rows (model seed ``seed``) and on ``n_runs`` bootstrap resamples (resample r: rows and
    model seed from ``seed + 1 + r``), each time estimating every policy's value.

    :param estimator: estimator name (see :data:`ESTIMATORS`)
    :param data: the sample
    :param policies: name -> policy
    :param n_runs: bootstrap resamples (>= 2)
    :param seed: base seed
    :param estimator_kwargs: constructor arguments of the estimator (``seed`` is set here)
    :param on_fit: called after every fit (e.g. a progress bar's update)
    """
    if n_runs < 2:
        raise ValueError(f"n_runs must be >= 2, got {n_runs}")
    kwargs = {key: value for key, value in (estimator_kwargs or {}).items() if key != "seed"}
    start = time.perf_counter()
    model = make_estimator(estimator, **kwargs, seed=seed)
    reason = model.unsupported(data)
    if reason is not None:
        raise ValueError(f"{estimator}: {reason}")
    point = model.estimate(data, policies)
    effect = model.effect(data) if isinstance(model, OLSEstimator | P2SLSEstimator) else None
    if on_fit is not None:
        on_fit()
    runs = []
    for run in range(n_runs):
        rows = bootstrap_rows(data.n_rows, seed + 1 + run)
        runs.append(make_estimator(estimator, **kwargs, seed=seed + 1 + run).estimate(data.index(rows), policies))
        if on_fit is not None:
            on_fit()
    return ReplicatedValues(point, runs, time.perf_counter() - start, effect)
