"""
``ProxyReplayBuffer``: SAC's real-data replay buffer, also storing the applied action, the proxies W and Z and
the simulator state from ``infos``; its ``sample()`` mixes in the model buffer's synthetic rows (MBPO).
``RetainedReplayBuffer``: SB3's ``ReplayBuffer`` as MBPO's model pool, whose size follows the rollout horizon.
``ModelReplayBuffer``: a model buffer taking any number of rows per ``add()`` (the M2AC and MACURA hosts).
"""

from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize

from sb3_dpc.envs.wrappers import InterventionalOutcome
from sb3_dpc.world_models.base import Transitions

_INFO_KEYS = ("applied_action", "proxy_w", "proxy_z")


class ProxyReplayBufferSamples(NamedTuple):
    """Real rows with what proximal learning needs; ``actions`` are the (scaled) applied actions."""

    observations: th.Tensor
    actions: th.Tensor
    next_observations: th.Tensor
    dones: th.Tensor
    rewards: th.Tensor
    discounts: th.Tensor | None
    applied_actions: th.Tensor
    proxy_w: th.Tensor
    proxy_z: th.Tensor


class ProxyReplayBuffer(ReplayBuffer):
    """
    A ``ReplayBuffer`` for confounded envs. ``add()`` reads ``applied_action``, ``proxy_w``, ``proxy_z`` and (if
    ``store_sim_state``) ``sim_state`` — the state *after* the step — from each env's info.

    ``sample()`` serves policy training (seed Algorithm 1 line 7): once a model buffer is attached
    (:meth:`attach_model_buffer`), a batch is ``real_ratio`` real rows and the rest model rows; real rows carry the
    executed (applied) action, scaled to [-1, 1] like SB3's buffer actions, since that is the action that caused
    the stored transition. Before a model buffer holds data, batches are all real.

    :param real_ratio: share of real rows in a training batch once model data exist (0 = model data only)
    :param store_sim_state: keep ``info["sim_state"]`` (float64) for oracle evaluation from real states
    :param interventional_outcomes: keep ``info["do_next_obs"]`` and ``info["do_reward"]`` of an env wrapped in
        :class:`~sb3_dpc.envs.wrappers.InterventionalOutcome` (:meth:`interventional_transitions`, reference agents)
    """

    interventional_outcomes: bool = False  # buffers pickled before the option read as without it

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        real_ratio: float = 0.0,
        store_sim_state: bool = True,
        interventional_outcomes: bool = False,
    ):
        if optimize_memory_usage:
            raise ValueError("ProxyReplayBuffer does not support optimize_memory_usage=True")
        if not isinstance(action_space, spaces.Box):
            raise ValueError(f"ProxyReplayBuffer needs a Box action space, got {action_space}")
        super().__init__(buffer_size, observation_space, action_space, device, n_envs, False, handle_timeout_termination)
        self.real_ratio = float(real_ratio)
        if not 0.0 <= self.real_ratio <= 1.0:
            raise ValueError(f"real_ratio must be in [0, 1], got {real_ratio}")
        self.store_sim_state = store_sim_state
        self.interventional_outcomes = interventional_outcomes
        # Allocated on the first add(), when the proxy and state sizes are known.
        self.extras: dict[str, np.ndarray] = {}
        self.model_buffer: ReplayBuffer | None = None

    def __getstate__(self) -> dict[str, Any]:
        """Pickled without the attached model buffer (``save_replay_buffer`` keeps real data only; the next
        ``learn`` attaches a fresh model buffer)."""
        state = self.__dict__.copy()
        state["model_buffer"] = None
        return state

    def _allocate(self, info: dict[str, Any]) -> None:
        keys = _INFO_KEYS + (("sim_state",) if self.store_sim_state else ())
        keys += InterventionalOutcome.INFO_KEYS if self.interventional_outcomes else ()
        missing = [key for key in keys if key not in info]
        if missing:
            raise ValueError(
                f"ProxyReplayBuffer needs {list(keys)} in every info; missing {missing}. Use a sb3_dpc confounded env "
                "(or store_sim_state=False if only sim_state is missing; with interventional_outcomes=True, wrapped in "
                "InterventionalOutcome)."
            )
        for key in keys:
            value = np.asarray(info[key])
            dtype = np.float64 if key == "sim_state" else np.float32
            self.extras[key] = np.zeros((self.buffer_size, self.n_envs, *value.shape), dtype=dtype)

    def add(
        self,
        obs: np.ndarray,
        next_obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        if not self.extras:
            self._allocate(infos[0])
        for key, storage in self.extras.items():
            storage[self.pos] = np.array([info[key] for info in infos])
        super().add(obs, next_obs, action, reward, done, infos)

    def scale_action(self, action: np.ndarray) -> np.ndarray:
        """Env units -> [-1, 1], as ``BasePolicy.scale_action``."""
        low, high = self.action_space.low, self.action_space.high
        return 2.0 * ((action - low) / (high - low)) - 1.0

    def unscale_action(self, scaled_action: np.ndarray) -> np.ndarray:
        """[-1, 1] -> env units, as ``BasePolicy.unscale_action``."""
        low, high = self.action_space.low, self.action_space.high
        return low + 0.5 * (scaled_action + 1.0) * (high - low)

    def attach_model_buffer(self, model_buffer: ReplayBuffer) -> None:
        """Serve training batches from ``model_buffer`` too (``real_ratio`` of each batch stays real)."""
        self.model_buffer = model_buffer

    def _stored(self) -> int:
        return self.buffer_size if self.full else self.pos

    def _real_rows(self, batch_inds: np.ndarray, env_indices: np.ndarray, env: VecNormalize | None) -> tuple:
        applied = self.extras["applied_action"][batch_inds, env_indices]
        dones = self.dones[batch_inds, env_indices] * (1 - self.timeouts[batch_inds, env_indices])
        return (
            self._normalize_obs(self.observations[batch_inds, env_indices], env),
            self.scale_action(applied).astype(np.float32),
            self._normalize_obs(self.next_observations[batch_inds, env_indices], env),
            dones.reshape(-1, 1),
            self._normalize_reward(self.rewards[batch_inds, env_indices].reshape(-1, 1), env),
        )

    def sample_real(self, batch_size: int, env: VecNormalize | None = None) -> ProxyReplayBufferSamples:
        """Real rows only, with applied actions and proxies."""
        if not self.extras:
            raise ValueError("the buffer is empty")
        batch_inds = np.random.randint(0, self._stored(), size=batch_size)
        env_indices = np.random.randint(0, high=self.n_envs, size=(batch_size,))
        rows = self._real_rows(batch_inds, env_indices, env)
        extras = tuple(self.extras[key][batch_inds, env_indices] for key in _INFO_KEYS)
        tensors = tuple(map(self.to_torch, rows + extras))
        return ProxyReplayBufferSamples(*tensors[:5], None, *tensors[5:])

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> ReplayBufferSamples:
        """A policy-training batch: ``real_ratio`` real rows, the rest from the model buffer once it has data."""
        model_rows = 0
        if self.model_buffer is not None and self.model_buffer.size() > 0:
            model_rows = batch_size - int(round(batch_size * self.real_ratio))
        real_rows = batch_size - model_rows
        parts = []
        if real_rows > 0:
            real = self.sample_real(real_rows, env)
            parts.append(real[:5])
        if model_rows > 0:
            parts.append(tuple(self.model_buffer.sample(model_rows, env))[:5])
        if len(parts) == 1:
            return ReplayBufferSamples(*parts[0])
        return ReplayBufferSamples(*(th.cat(fields, dim=0) for fields in zip(*parts, strict=True)))

    def real_transitions(self) -> Transitions:
        """Every stored real row as :class:`Transitions` (applied actions; terminated = done and not a time-out)."""
        n = self._stored()
        if n == 0:
            raise ValueError("the buffer is empty")

        def flat(array: np.ndarray) -> np.ndarray:
            return array[:n].reshape(n * self.n_envs, *array.shape[2:])

        terminated = (self.dones[:n] * (1 - self.timeouts[:n])) > 0
        return Transitions(
            obs=flat(self.observations).astype(np.float32),
            action=flat(self.extras["applied_action"]),
            next_obs=flat(self.next_observations).astype(np.float32),
            reward=flat(self.rewards),
            proxy_w=flat(self.extras["proxy_w"]),
            proxy_z=flat(self.extras["proxy_z"]),
            terminated=flat(terminated),
        )

    def interventional_transitions(self) -> Transitions:
        """
        Every stored real row with its outcome under do(A = a_t) in place of the observed one (``interventional_outcomes``):
        the row's observation, the agent's action a_t (env units) and the wrapper's draw of the next observation and
        reward at kappa = 0; proxies and terminal flags as :meth:`real_transitions`.
        """
        if not self.interventional_outcomes:
            raise ValueError("this buffer does not store interventional outcomes (interventional_outcomes=False)")
        real = self.real_transitions()
        n = self._stored()
        agent_actions = self.unscale_action(self.actions[:n].reshape(n * self.n_envs, -1)).astype(np.float32)
        return real._replace(
            action=agent_actions,
            next_obs=self.extras["do_next_obs"][:n].reshape(n * self.n_envs, -1),
            reward=self.extras["do_reward"][:n].reshape(-1),
        )

    def real_next_sim_states(self) -> np.ndarray:
        """``sim_state`` of every stored row's next observation, in :meth:`real_transitions` order."""
        if "sim_state" not in self.extras:
            raise ValueError("this buffer does not store sim_state (store_sim_state=False) or is empty")
        n = self._stored()
        return self.extras["sim_state"][:n].reshape(n * self.n_envs, -1)


class RetainedReplayBuffer(ReplayBuffer):
    """
    SB3's ``ReplayBuffer`` as MBPO's model pool: batches come from the newest :attr:`retained` slots only. MBPO
    reallocates its pool every epoch to ``model_retain_epochs`` x rollouts per epoch x the epoch's horizon, keeping
    the newest rows when it shrinks and all it holds when it grows; :meth:`retain` does the same on a ring of
    ``buffer_size`` slots (the largest pool), so a horizon that grows over the schedule does not leave older models'
    rollouts in the pool. Without a :meth:`retain` call it is SB3's buffer (every slot written, up to ``buffer_size``).
    """

    def __init__(self, *args: Any, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.retained = self.buffer_size
        self.n_retained = 0  # slots batches come from: the newest ones written, at most ``retained``

    def retain(self, slots: int) -> None:
        """Serve only the newest ``slots`` slots from now on (rows older than the pool's size are dropped for good)."""
        if not 1 <= slots <= self.buffer_size:
            raise ValueError(f"retain() takes 1 to buffer_size ({self.buffer_size}) slots, got {slots}")
        self.retained = int(slots)
        self.n_retained = min(self.n_retained, self.retained)

    def _written(self, slots: int) -> None:
        self.n_retained = min(self.n_retained + slots, self.retained)

    def add(self, *args: Any, **kwargs: Any) -> None:
        super().add(*args, **kwargs)
        self._written(1)

    def reset(self) -> None:
        super().reset()
        self.n_retained = 0

    def size(self) -> int:
        return self.n_retained

    def retained_slots(self) -> np.ndarray:
        """The slots batches come from, oldest first."""
        return (self.pos - self.n_retained + np.arange(self.n_retained)) % self.buffer_size

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> ReplayBufferSamples:
        # uniform over the retained slots, from numpy's global generator as SB3's sample()
        offsets = np.random.randint(0, self.n_retained, size=batch_size)
        return self._get_samples((self.pos - 1 - offsets) % self.buffer_size, env=env)


class ModelReplayBuffer(RetainedReplayBuffer):
    """
    A model buffer whose ``add()`` takes any number of rows: the uncertainty-aware hosts (M2AC, MACURA) store a
    varying share of each rollout step. Storage is SB3's with a single env column (``n_envs = 1``), a ring of
    ``buffer_size`` rows served as a :class:`RetainedReplayBuffer` (one row per slot).

    :param buffer_size: rows kept (the oldest are overwritten)
    :param observation_space: the real env's observation space
    :param action_space: the real env's action space
    :param device: where sampled batches go
    :param handle_timeout_termination: read ``info["TimeLimit.truncated"]`` of each row as in SB3
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        handle_timeout_termination: bool = True,
    ):
        super().__init__(buffer_size, observation_space, action_space, device, 1, False, handle_timeout_termination)

    def add(
        self,
        obs: np.ndarray,
        next_obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """Store ``len(obs)`` rows (zero rows is a no-op); ``action`` is in [-1, 1] like SB3's buffer actions."""
        n = len(obs)
        if len(infos) != n:
            raise ValueError(f"add() needs one info per row, got {len(infos)} infos for {n} rows")
        first = max(n - self.buffer_size, 0)  # only the newest buffer_size rows fit
        kept = n - first
        if kept == 0:
            return
        rows = (self.pos + np.arange(kept)) % self.buffer_size
        self.observations[rows, 0] = np.asarray(obs)[first:]
        self.next_observations[rows, 0] = np.asarray(next_obs)[first:]
        self.actions[rows, 0] = np.asarray(action)[first:].reshape(kept, self.action_dim)
        self.rewards[rows, 0] = np.asarray(reward)[first:]
        self.dones[rows, 0] = np.asarray(done)[first:]
        if self.handle_timeout_termination:
            self.timeouts[rows, 0] = [info.get("TimeLimit.truncated", False) for info in infos[first:]]
        self.full = self.full or self.pos + kept >= self.buffer_size
        self.pos = (self.pos + kept) % self.buffer_size
        self._written(kept)
