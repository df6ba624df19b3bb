"""The smallest SAC settings the tests train agents with (model-based tests add their world-model keys)."""

import copy
from typing import Any

_TINY_SAC = {
    "learning_starts": 100,
    "batch_size": 32,
    "buffer_size": 2000,
    "gradient_steps": 1,
    "policy_kwargs": {"net_arch": [16, 16]},
}


def tiny_sac() -> dict[str, Any]:
    """A fresh copy each call: SB3 writes into the ``policy_kwargs`` it is given (e.g. ``use_sde``)."""
    return copy.deepcopy(_TINY_SAC)
