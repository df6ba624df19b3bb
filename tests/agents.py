"""The smallest SAC settings the tests train agents with (model-based tests add their world-model keys)."""

TINY_SAC = {
    "learning_starts": 100,
    "batch_size": 32,
    "buffer_size": 2000,
    "gradient_steps": 1,
    "policy_kwargs": {"net_arch": [16, 16]},
}
