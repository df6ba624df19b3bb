"""World models: the naive (confounded) MBPO ensemble, the proximal bridge ensemble (DESIGN.md §3-4) and the
backdoor-adjusted ensemble (W treated as if it were U), the baseline the bridge must beat."""

from typing import Any

from sb3_dpc.world_models.adjusted import AdjustedWorldModel
from sb3_dpc.world_models.base import Transitions, WorldModel
from sb3_dpc.world_models.bridge import BridgeWorldModel
from sb3_dpc.world_models.kernels import median_bandwidth, mmr_loss, product_rbf_kernel
from sb3_dpc.world_models.layers import EnsembleLinear, EnsembleMLP, Normalizer
from sb3_dpc.world_models.naive import NaiveWorldModel
from sb3_dpc.world_models.proxy_samplers import KNNProxySampler, MarginalProxySampler

#: model names accepted by :func:`make_world_model` ("dpc" and "bridge" are the same model)
WORLD_MODELS: tuple[str, ...] = ("naive", "dpc", "bridge", "adjusted")


def make_world_model(name: str, obs_dim: int, action_dim: int, proxy_dim: int | tuple[int, int], **kwargs: Any) -> WorldModel:
    """
    Build a world model by name.

    :param name: "naive" (MBPO's confounded ensemble), "dpc" / "bridge" (the proximal bridge ensemble) or
        "adjusted" (the naive ensemble on (s, a, w), w integrated over p(w | s))
    :param obs_dim: observation size
    :param action_dim: action size
    :param proxy_dim: size of the proxies, one int for dw = dz or a pair (dw, dz); unused by "naive", only dw by
        "adjusted"
    :param kwargs: further constructor arguments of the model
    """
    if name == "naive":
        return NaiveWorldModel(obs_dim, action_dim, **kwargs)
    if name in ("dpc", "bridge"):
        proxy_w_dim, proxy_z_dim = (proxy_dim, proxy_dim) if isinstance(proxy_dim, int) else proxy_dim
        return BridgeWorldModel(obs_dim, action_dim, proxy_w_dim, proxy_z_dim, **kwargs)
    if name == "adjusted":
        proxy_w_dim = proxy_dim if isinstance(proxy_dim, int) else proxy_dim[0]
        return AdjustedWorldModel(obs_dim, action_dim, proxy_w_dim, **kwargs)
    raise ValueError(f"unknown world model {name!r}; allowed: {list(WORLD_MODELS)}")


__all__ = [
    "WORLD_MODELS",
    "AdjustedWorldModel",
    "BridgeWorldModel",
    "EnsembleLinear",
    "EnsembleMLP",
    "KNNProxySampler",
    "MarginalProxySampler",
    "NaiveWorldModel",
    "Normalizer",
    "Transitions",
    "WorldModel",
    "make_world_model",
    "median_bandwidth",
    "mmr_loss",
    "product_rbf_kernel",
]
