"""The estimators by name (CLI, JSON rows)."""

from typing import Any

from sb3_dpc.ope.estimators.base import PolicyValueEstimator
from sb3_dpc.ope.estimators.dpc import DPCEstimator
from sb3_dpc.ope.estimators.linear import OLSEstimator, P2SLSEstimator
from sb3_dpc.ope.estimators.pci import PCIEstimator
from sb3_dpc.ope.estimators.pfqe import PFQEEstimator
from sb3_dpc.ope.estimators.vanilla import VanillaEstimator

ESTIMATORS: dict[str, type[PolicyValueEstimator]] = {
    cls.name: cls for cls in (OLSEstimator, P2SLSEstimator, VanillaEstimator, PFQEEstimator, PCIEstimator, DPCEstimator)
}
#: the estimators with a closed form (and an analytic standard error of the effect)
LINEAR_ESTIMATORS: tuple[str, ...] = (OLSEstimator.name, P2SLSEstimator.name)


def make_estimator(name: str, **kwargs: Any) -> PolicyValueEstimator:
    """
    :param name: "ols", "p2sls", "vanilla", "pfqe", "pci" or "dpc"
    :param kwargs: constructor arguments of that estimator
    """
    if name not in ESTIMATORS:
        raise ValueError(f"unknown estimator {name!r}; allowed: {list(ESTIMATORS)}")
    return ESTIMATORS[name](**kwargs)
