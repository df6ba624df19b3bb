"""
Estimators of a policy's value V(pi) = E[Y(pi(X))] in the one-step confounded problem (seed §4.2, Fig. 3), one
family per module: the linear anchors ``ols`` and ``p2sls`` (:mod:`linear`), the confounded regression ``vanilla``,
``pfqe``, the proximal doubly robust ``pci`` and the bridge world model's ``dpc``; the MMR fit they share
(:mod:`moments`) and the bootstrap protocol (:mod:`resampling`).
"""

from sb3_dpc.ope.estimators.base import PolicyValueEstimator, plug_in
from sb3_dpc.ope.estimators.dpc import DPCEstimator
from sb3_dpc.ope.estimators.linear import (
    LinearEffect,
    OLSEstimator,
    P2SLSEstimator,
    least_squares,
    two_stage_least_squares,
)
from sb3_dpc.ope.estimators.moments import MomentModel, rbf_delta_kernel
from sb3_dpc.ope.estimators.pci import PCIEstimator
from sb3_dpc.ope.estimators.pfqe import PFQEEstimator
from sb3_dpc.ope.estimators.registry import ESTIMATORS, LINEAR_ESTIMATORS, make_estimator
from sb3_dpc.ope.estimators.resampling import ReplicatedValues, bootstrap_rows, replicate_values
from sb3_dpc.ope.estimators.vanilla import VanillaEstimator

__all__ = [
    "DPCEstimator",
    "ESTIMATORS",
    "LINEAR_ESTIMATORS",
    "LinearEffect",
    "MomentModel",
    "OLSEstimator",
    "P2SLSEstimator",
    "PCIEstimator",
    "PFQEEstimator",
    "PolicyValueEstimator",
    "ReplicatedValues",
    "VanillaEstimator",
    "bootstrap_rows",
    "least_squares",
    "make_estimator",
    "plug_in",
    "rbf_delta_kernel",
    "replicate_values",
    "two_stage_least_squares",
]
