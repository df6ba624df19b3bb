"""
A cheaper SB3 SAC gradient step with the same updates: the actor loss's backward skips the critic's weight gradients.

SB3's ``SAC.train`` backpropagates the actor loss through the critic and lets it accumulate gradients in the critic's
parameters, which the critic's next ``zero_grad`` discards unread. :func:`critic_frozen_in_actor_loss` makes those
parameters stop requiring grad from the critic's optimiser step to the actor's, i.e. exactly over the actor loss, so the
backward computes only what the actor's update reads; every update stays bitwise the same (tested against SB3's own
``SAC.train``) and the step does 11 % fewer floating-point operations at the cpu preset's sizes
(``benchmarks/sac_update.py``).
"""

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from stable_baselines3 import SAC


@contextmanager
def critic_frozen_in_actor_loss(agent: SAC) -> Iterator[None]:
    """
    Within the block, the critic's optimised parameters are frozen after each critic optimiser step and released after
    each actor optimiser step (the order of SB3's ``SAC.train``); on exit the optimisers' ``step`` are SB3's again and
    every parameter requires grad as before.

    :param agent: a SAC agent (or subclass) whose ``train`` is called inside the block
    """
    critic_optimizer, actor_optimizer = agent.critic.optimizer, agent.actor.optimizer
    critic_params = [param for group in critic_optimizer.param_groups for param in group["params"]]
    required = [param.requires_grad for param in critic_params]
    critic_step, actor_step = critic_optimizer.step, actor_optimizer.step

    def critic_step_then_freeze(*args: Any, **kwargs: Any) -> Any:
        loss = critic_step(*args, **kwargs)
        for param in critic_params:
            param.requires_grad_(False)
        return loss

    def actor_step_then_release(*args: Any, **kwargs: Any) -> Any:
        loss = actor_step(*args, **kwargs)
        for param, requires_grad in zip(critic_params, required, strict=True):
            param.requires_grad_(requires_grad)
        return loss

    own_steps = {optimizer: vars(optimizer).get("step") for optimizer in (critic_optimizer, actor_optimizer)}
    critic_optimizer.step = critic_step_then_freeze  # type: ignore[method-assign]
    actor_optimizer.step = actor_step_then_release  # type: ignore[method-assign]
    try:
        yield
    finally:
        for optimizer, own_step in own_steps.items():
            if own_step is None:
                del optimizer.step  # back to the class's method
            else:
                optimizer.step = own_step  # type: ignore[method-assign]
        for param, requires_grad in zip(critic_params, required, strict=True):
            param.requires_grad_(requires_grad)
