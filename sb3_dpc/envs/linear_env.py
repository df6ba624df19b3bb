"""
``ConfoundedLinear-v0``: a linear-Gaussian system with the same confounder, proxies and reflex as the MuJoCo tasks,
whose interventional dynamics are known in closed form (for fast tests of everything downstream).

    s_{t+1} = F s_t + G A_t + c * shift(U_t) * 1 + N(0, sigma^2 I),    r_t = -0.1 |s_t|^2 - 0.1 |A_t|^2 + rho * sum(U_t)

with the executed action A_t = clip(a_t + kappa (0.5 Z_t + 0.5 U_t), -1, 1) as in DESIGN.md §2.
"""

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_dpc.envs.confounding import ConfoundingProcess
from sb3_dpc.envs.mujoco_env import InterventionalMean, check_samples, monte_carlo_mean
from sb3_dpc.envs.termination import TerminationFn, never
from sb3_dpc.utils import is_int, is_number

LINEAR_TASK_CODE = -1.0  # sim_state[0] of the analytic env (MuJoCo tasks use their index in TASKS)


class ConfoundedLinearEnv(gym.Env):
    """
    The analytic confounded env. F (spectral radius ``spectral_radius``) and G are drawn from ``structure_seed``.

    :param state_dim: dimension of s
    :param action_dim: dimension of a (actions live in [-1, 1])
    :param confounding: as for ``ConfoundedMujoco-v0``
    :param action_confounding: kappa >= 0
    :param state_confounding: c >= 0 (the displacement is added to every state coordinate)
    :param reward_confounding: rho >= 0
    :param confounder_dim: du >= 1 (default: action dim)
    :param noise_std: sigma, the transition noise
    :param spectral_radius: of F, in (0, 1) so the system is stable
    :param structure_seed: seeds F, G and the confounding constants
    :param proxy_noise: std of the noise terms of Z and W (None: the seed's values), as for ``ConfoundedMujoco-v0``
    :param independent_reflex: the reflex driven by an independent copy of (U, Z), as for ``ConfoundedMujoco-v0``
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        state_dim: int = 3,
        action_dim: int = 2,
        confounding: str = "paper",
        action_confounding: float = 1.0,
        state_confounding: float = 1.0,
        reward_confounding: float = 0.0,
        confounder_dim: int | None = None,
        noise_std: float = 0.05,
        spectral_radius: float = 0.9,
        structure_seed: int = 0,
        proxy_noise: float | None = None,
        independent_reflex: bool = False,
    ):
        for name, dim in (("state_dim", state_dim), ("action_dim", action_dim)):
            if not is_int(dim) or dim < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {dim!r}")
        if not is_number(spectral_radius) or not 0 < spectral_radius < 1:
            raise ValueError(f"spectral_radius must be a number in (0, 1), got {spectral_radius!r}")
        if not is_number(noise_std) or not np.isfinite(noise_std) or noise_std < 0:
            raise ValueError(f"noise_std must be a finite number >= 0, got {noise_std!r}")
        self.task = "Linear"
        self.state_dim, self.noise_std = state_dim, float(noise_std)
        self.confounding = ConfoundingProcess(
            structure=confounding,
            action_dim=action_dim,
            confounder_dim=confounder_dim,
            action_confounding=action_confounding,
            state_confounding=state_confounding,
            reward_confounding=reward_confounding,
            structure_seed=structure_seed,
            proxy_noise=proxy_noise,
            independent_reflex=independent_reflex,
        )
        constants = np.random.default_rng([structure_seed, 1])
        f = constants.standard_normal((state_dim, state_dim))
        self.transition_matrix = spectral_radius * f / np.max(np.abs(np.linalg.eigvals(f)))
        self.control_matrix = constants.standard_normal((state_dim, action_dim)) / np.sqrt(action_dim)
        self.observation_space = spaces.Box(-np.inf, np.inf, (state_dim,), np.float64)
        self.action_space = spaces.Box(-1.0, 1.0, (action_dim,), np.float32)
        self.termination_fn: TerminationFn = never
        self._state = np.zeros(state_dim)

    def _step_state(self, state: np.ndarray, applied: np.ndarray, shift: float, rng: np.random.Generator) -> np.ndarray:
        noise = rng.normal(0.0, self.noise_std, self.state_dim) if self.noise_std > 0 else 0.0
        return self.transition_matrix @ state + self.control_matrix @ applied + shift + noise

    @staticmethod
    def _reward(state: np.ndarray, applied: np.ndarray) -> float:
        return float(-0.1 * state @ state - 0.1 * applied @ applied)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._state = self.np_random.normal(0.0, 0.5, self.state_dim)
        return self._state.copy(), {"sim_state": self.get_sim_state()}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        draw, applied = self.confounding.confound(action, self.np_random, self.action_space.low, self.action_space.high)
        reward = self._reward(self._state, applied) + self.confounding.reward_shift(draw)
        self._state = self._step_state(self._state, applied, self.confounding.state_shift(draw), self.np_random)
        return self._state.copy(), reward, False, False, self.confounding.step_info(draw, applied, self.get_sim_state())

    def get_sim_state(self) -> np.ndarray:
        """``[LINEAR_TASK_CODE, *s]``."""
        return np.concatenate(([LINEAR_TASK_CODE], self._state))

    def _check_state(self, sim_state: np.ndarray) -> np.ndarray:
        sim_state = np.asarray(sim_state, dtype=np.float64)
        if sim_state.shape != (self.state_dim + 1,) or sim_state[0] != LINEAR_TASK_CODE:
            raise ValueError(
                f"sim_state does not belong to this ConfoundedLinear env: expected shape ({self.state_dim + 1},) "
                f"with sim_state[0] == {LINEAR_TASK_CODE}, got shape {sim_state.shape}"
            )
        return sim_state[1:]

    def set_sim_state(self, sim_state: np.ndarray) -> np.ndarray:
        """Restore the state; returns the observation."""
        self._state = self._check_state(sim_state).copy()
        return self._state.copy()

    def physics_step(self, sim_state: np.ndarray, applied_action: np.ndarray) -> np.ndarray:
        """The noise-free, displacement-free next state F s + G A (same contract as the MuJoCo env's)."""
        return self.transition_matrix @ self._check_state(sim_state) + self.control_matrix @ np.asarray(applied_action)

    def _check_actions(self, actions: np.ndarray) -> np.ndarray:
        actions = np.asarray(actions, dtype=np.float64)
        actions = actions[None] if actions.ndim == 1 else actions
        if actions.ndim != 2 or actions.shape[1:] != self.action_space.shape or actions.shape[0] < 1:
            raise ValueError(f"actions must have shape (k, {self.action_space.shape[0]}) with k >= 1, got {actions.shape}")
        return np.clip(actions, self.action_space.low, self.action_space.high)

    def interventional_mean(
        self, sim_state: np.ndarray, actions: np.ndarray, n_samples: int = 100, seed: int | None = None
    ) -> InterventionalMean:
        """Monte-Carlo oracle with the same contract as :meth:`ConfoundedMujocoEnv.interventional_mean`."""
        return monte_carlo_mean(*self.interventional_samples(sim_state, actions, n_samples, seed))

    def interventional_samples(
        self, sim_state: np.ndarray, actions: np.ndarray, n_samples: int = 100, seed: int | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Trajectories under do(A = actions), as :meth:`ConfoundedMujocoEnv.interventional_samples`."""
        state0, applied = self._check_state(sim_state), self._check_actions(actions)
        check_samples(n_samples)
        rng = np.random.default_rng(seed)
        k = applied.shape[0]
        obs, reward = np.empty((n_samples, k, self.state_dim)), np.empty((n_samples, k))
        for m in range(n_samples):
            state = state0
            for t in range(k):
                draw = self.confounding.draw(rng)
                reward[m, t] = self._reward(state, applied[t]) + self.confounding.reward_shift(draw)
                state = self._step_state(state, applied[t], self.confounding.state_shift(draw), rng)
                obs[m, t] = state
        return obs, reward

    def shift_moments(self) -> tuple[float, float]:
        """Mean and variance of the displacement c * shift(U) (:meth:`ConfoundingProcess.shift_moments`)."""
        return self.confounding.shift_moments()

    def analytic_interventional_mean(self, obs: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """
        Closed-form E[s_{t+j} | s_t = obs, do(A = actions)] and E[r_{t+j-1} | ...] for j = 1..k, from the mean and
        covariance recursions of the linear system.

        :return: (k, state_dim) means of the next observations and (k,) means of the rewards
        """
        applied = self._check_actions(actions)
        mean, cov = np.asarray(obs, dtype=np.float64).copy(), np.zeros((self.state_dim, self.state_dim))
        shift_mean, shift_var = self.shift_moments()
        ones = np.ones((self.state_dim, self.state_dim))
        f, g = self.transition_matrix, self.control_matrix
        means, rewards = [], []
        for a in applied:
            rewards.append(-0.1 * (mean @ mean + np.trace(cov)) - 0.1 * a @ a)
            mean = f @ mean + g @ a + shift_mean
            cov = f @ cov @ f.T + shift_var * ones + self.noise_std**2 * np.eye(self.state_dim)
            means.append(mean)
        return np.array(means), np.array(rewards)
