"""
``InterventionalOutcome``: a wrapper that adds to each step's info what the step would have given under do(A = a_t).

It serves ``sac-mbpo-do``, a reference agent beside ``sac-mbpo-oracle``: it acts in the confounded env like
``sac-mbpo`` and ``sac-dpc``, but its world model is fitted on unconfounded outcomes at its own real states and
actions. Its return is what a perfectly deconfounded world model would reach from the data this behaviour collects,
the ceiling of any deconfounding method in that env; ``sac-mbpo-oracle`` (trained in the kappa = 0 env) also collects
its real data without the hidden reflex, a difference no world model can make up.
"""

from typing import Any

import gymnasium as gym
import numpy as np

# the wrapper's own stream of U draws, apart from the env's: the confounded trajectory is the unwrapped env's own
OUTCOME_STREAM = 7


class InterventionalOutcome(gym.Wrapper):
    """
    Adds ``info["do_next_obs"]`` (float32) and ``info["do_reward"]``: one draw of the step's next observation and
    reward under do(A = a_t) from the simulator state before the step (the env's oracle
    ``interventional_samples``: kappa = 0, fresh U from the wrapper's own generator, seeded by ``reset(seed=...)``;
    the env's own state and random stream are untouched, so the confounded trajectory is the same as without the
    wrapper). For reference agents only: no learner of the confounded setting may read these keys.

    :param env: an env with ``unwrapped.get_sim_state`` and ``unwrapped.interventional_samples`` (sb3_dpc's)
    """

    INFO_KEYS: tuple[str, str] = ("do_next_obs", "do_reward")

    def __init__(self, env: gym.Env):
        missing = [name for name in ("get_sim_state", "interventional_samples") if not hasattr(env.unwrapped, name)]
        if missing:
            raise ValueError(f"InterventionalOutcome needs an env with the oracle methods {missing} (a sb3_dpc env)")
        super().__init__(env)
        self._sim_state: np.ndarray | None = None
        self._rng = np.random.default_rng()

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        if seed is not None:
            self._rng = np.random.default_rng(np.random.SeedSequence([seed, OUTCOME_STREAM]))
        self._sim_state = self.env.unwrapped.get_sim_state()
        return obs, info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._sim_state is None:
            raise RuntimeError("InterventionalOutcome: call reset() before step()")
        before = self._sim_state
        obs, reward, terminated, truncated, info = self.env.step(action)
        oracle = self.env.unwrapped
        next_obs, rewards = oracle.interventional_samples(
            before, np.asarray(action), n_samples=1, seed=int(self._rng.integers(2**63))
        )
        self._sim_state = oracle.get_sim_state()
        info = {**info, "do_next_obs": next_obs[0, 0].astype(np.float32), "do_reward": float(rewards[0, 0])}
        return obs, reward, terminated, truncated, info
