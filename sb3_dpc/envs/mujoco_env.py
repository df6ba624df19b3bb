"""
``ConfoundedMujoco-v0``: a gymnasium ``-v5`` MuJoCo task with a hidden confounder (DESIGN.md §2, seed appendix H).

The confounder U_t drives a hidden reflex on the executed action and a displacement of the simulator state that
is written into MuJoCo, so the next observation shows it and later steps inherit it.
"""

import inspect
from typing import Any, NamedTuple

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from sb3_dpc.envs.confounding import ConfounderDraw, ConfoundingProcess
from sb3_dpc.envs.scales import DEFAULT_STATE_CONFOUNDING, NATURAL_VELOCITY_SPREAD, actuated_dofs
from sb3_dpc.envs.termination import TerminationFn, termination_fn_for
from sb3_dpc.utils import is_int

TASKS: tuple[str, ...] = ("Swimmer", "Hopper", "HalfCheetah", "Ant", "Walker2d", "InvertedPendulum", "InvertedDoublePendulum")
STATE_EFFECTS: tuple[str, ...] = ("actuated_velocity", "velocity", "all")
# Leading qpos entries the -v5 observation drops when exclude_current_positions_from_observation=True.
_EXCLUDED_POSITIONS = {"Swimmer": 2, "Hopper": 1, "HalfCheetah": 1, "Ant": 2, "Walker2d": 1}
_STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION


class InterventionalMean(NamedTuple):
    """Monte-Carlo mean of the next k observations and rewards under do(A = actions), with standard errors."""

    obs: np.ndarray  # (k, obs_dim)
    reward: np.ndarray  # (k,)
    obs_se: np.ndarray  # (k, obs_dim)
    reward_se: np.ndarray  # (k,)


def check_task(task: str) -> str:
    """Raise a ValueError naming the allowed tasks unless ``task`` is one of them."""
    if task not in TASKS:
        raise ValueError(f"task must be one of {TASKS}, got {task!r}")
    return task


def check_samples(n_samples: int) -> None:
    """Raise a ValueError unless ``n_samples`` (simulator copies of an oracle draw) is an integer >= 1."""
    if not is_int(n_samples) or n_samples < 1:
        raise ValueError(f"n_samples must be an integer >= 1, got {n_samples!r}")


def monte_carlo_mean(obs: np.ndarray, reward: np.ndarray) -> InterventionalMean:
    """Mean and standard error over the first axis (the M >= 2 Monte-Carlo samples) of (M, k, d) and (M, k) arrays."""
    if obs.shape[0] < 2:
        raise ValueError(f"n_samples must be >= 2 (standard errors need two copies), got {obs.shape[0]}")
    scale = 1.0 / np.sqrt(obs.shape[0])
    obs_se, reward_se = obs.std(axis=0, ddof=1) * scale, reward.std(axis=0, ddof=1) * scale
    return InterventionalMean(obs.mean(axis=0), reward.mean(axis=0), obs_se, reward_se)


class ConfoundedMujocoEnv(gym.Env):
    """
    A MuJoCo task whose executed action and next state share a hidden confounder.

    Per step (DESIGN.md §2, README "Environments"): U ~ N(0, I); proxies Z, W by ``confounding``; executed action
    A = clip(a + kappa (0.5 Z + 0.5 U)); the simulator steps with A; then the simulator state is displaced by the
    outcome channel ``state_effect``:

    - ``"actuated_velocity"`` (default): the velocity of the joint driven by actuator j gets
      c * sigma_j * [M (t(U) - E t(U))]_j, with t(U) the per-coordinate terms of shift(U) (paper U_i, complex
      psi(U_i), exclusion violation U_i + 0.5 Z_i), M the reflex matrix (identity when du = da: U_j pushes joint j
      as its reflex pushes action j) and sigma_j the joint's natural per-step velocity change
      (:data:`~sb3_dpc.envs.scales.NATURAL_VELOCITY_SPREAD`). The root's degrees of freedom are untouched, so the
      body's velocity cannot random-walk; the centring (it matters for ``complex`` only) keeps the displacement
      from acting as a constant torque;
    - ``"velocity"``: c * shift(U) on every generalized velocity (an impulse; the earlier default);
    - ``"all"``: c * shift(U) on every observed qpos and qvel coordinate.

    Termination is evaluated after the displacement; R += rho * sum(U).

    ``info`` carries ``proxy_w``, ``proxy_z``, ``applied_action`` and ``sim_state``: the full MuJoCo integration
    state *after* the step (``sim_state[0]`` is the task's index in ``TASKS``, the rest ``mj_getState`` with
    ``mjSTATE_INTEGRATION``); ``reset`` puts the initial ``sim_state`` in its info. U itself never leaves the env
    except through the oracle :meth:`interventional_mean`.

    :param task: one of ``TASKS``; the base is the gymnasium ``<task>-v5`` env
    :param confounding: one of ``CONFOUNDING_STRUCTURES`` ("paper", "complex", "exclusion_violation",
        "completeness_violation", "none")
    :param action_confounding: kappa >= 0 (0 is the intervention do(A = a): deployment and evaluation)
    :param state_confounding: c >= 0, scale of the state displacement; default (None): the task's
        :data:`~sb3_dpc.envs.scales.DEFAULT_STATE_CONFOUNDING` for ``"actuated_velocity"``, 1.0 for the others
    :param state_effect: the outcome channel, one of ``STATE_EFFECTS``
    :param reward_confounding: rho >= 0
    :param confounder_dim: du >= 1 (default: action dim)
    :param structure_seed: seeds the per-instance constants (complex Omega and phi, du != da reflex matrix)
    :param proxy_noise: std of the noise terms of Z and W (>= 0; None: the seed's 0.05, complex 0.08 / 0.07)
    :param independent_reflex: drive the reflex by an independent copy of (U, Z): the executed action keeps its
        confounded distribution but says nothing about the U that displaces the state (an unconfounded control with
        the confounded data's coverage; :class:`~sb3_dpc.envs.confounding.ConfoundingProcess`)
    :param render_mode: passed to the base task
    :param base_kwargs: passed to the base task (e.g. ``terminate_when_unhealthy=False``)
    """

    metadata = {"render_modes": ["human", "rgb_array", "depth_array"]}

    def __init__(
        self,
        task: str = "Hopper",
        confounding: str = "paper",
        action_confounding: float = 1.0,
        state_confounding: float | None = None,
        state_effect: str = "actuated_velocity",
        reward_confounding: float = 0.0,
        confounder_dim: int | None = None,
        structure_seed: int = 0,
        proxy_noise: float | None = None,
        independent_reflex: bool = False,
        render_mode: str | None = None,
        **base_kwargs: Any,
    ):
        self.task = check_task(task)
        if state_effect not in STATE_EFFECTS:
            raise ValueError(f"state_effect must be one of {STATE_EFFECTS}, got {state_effect!r}")
        self.state_effect = state_effect
        if state_confounding is None:
            state_confounding = DEFAULT_STATE_CONFOUNDING[self.task] if state_effect == "actuated_velocity" else 1.0
        self._base_kwargs = dict(base_kwargs)
        self.base = self._make_base(render_mode)
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": self.base.metadata.get("render_fps")}
        self.observation_space = self.base.observation_space
        self.action_space: spaces.Box = self.base.action_space
        self.confounding = ConfoundingProcess(
            structure=confounding,
            action_dim=self.action_space.shape[0],
            confounder_dim=confounder_dim,
            action_confounding=action_confounding,
            state_confounding=state_confounding,
            reward_confounding=reward_confounding,
            structure_seed=structure_seed,
            proxy_noise=proxy_noise,
            independent_reflex=independent_reflex,
        )
        excluded = self.base._exclude_current_positions_from_observation if self.task in _EXCLUDED_POSITIONS else False
        self._observed_qpos_start = _EXCLUDED_POSITIONS[self.task] if excluded else 0
        self._actuated_dofs = actuated_dofs(self.base.model)
        self._actuated_scale = np.asarray(NATURAL_VELOCITY_SPREAD[self.task])
        self.termination_fn: TerminationFn = termination_fn_for(self.task, self.base)
        self._oracle_base: gym.Env | None = None

    def _make_base(self, render_mode: str | None) -> Any:
        env_id = f"{self.task}-v5"
        env_cls = gym.spec(env_id).entry_point
        env_cls = env_cls if callable(env_cls) else gym.envs.registration.load_env_creator(env_cls)
        allowed = set(inspect.signature(env_cls.__init__).parameters) - {"self", "kwargs", "render_mode"}
        allowed |= {"camera_id", "camera_name", "default_camera_config", "width", "height", "max_geom", "visual_options"}
        unknown = sorted(set(self._base_kwargs) - allowed)
        if unknown:
            own = [name for name in inspect.signature(type(self).__init__).parameters if name not in ("self", "base_kwargs")]
            raise ValueError(
                f"unknown keyword argument(s) {unknown} for Confounded{self.task}; allowed: {own} and {env_id}'s "
                f"{sorted(allowed)}"
            )
        return env_cls(render_mode=render_mode, **self._base_kwargs)

    # --- the data-generating process ------------------------------------------------------------------------
    def _transition(self, base: Any, applied_action: np.ndarray, draw: ConfounderDraw) -> tuple[np.ndarray, float, bool]:
        """Steps ``base`` with the executed action, then displaces its state (DESIGN.md §2 steps 4-6)."""
        _, reward, _, _, _ = base.step(applied_action.astype(self.action_space.dtype))
        process = self.confounding
        if process.state_confounding > 0 and process.structure != "none":
            data = base.data
            if self.state_effect == "actuated_velocity":
                data.qvel[self._actuated_dofs] += self._actuated_scale * process.action_aligned_shift(draw)
            else:
                shift = process.state_shift(draw)
                data.qvel[:] += shift
                if self.state_effect == "all":
                    data.qpos[self._observed_qpos_start :] += shift
            # Recompute what the observation and the termination read (contacts, site positions, forces).
            mujoco.mj_forward(base.model, data)
            mujoco.mj_rnePostConstraint(base.model, data)
        obs = base._get_obs()
        return obs, float(reward) + self.confounding.reward_shift(draw), self._base_terminated(base, obs)

    def _base_terminated(self, base: Any, obs: np.ndarray) -> bool:
        """The -v5 task's own termination rule, evaluated on the (displaced) simulator state."""
        if self.task in ("Hopper", "Walker2d", "Ant"):
            return bool((not base.is_healthy) and base._terminate_when_unhealthy)
        if self.task == "InvertedPendulum":
            return bool(not np.isfinite(obs).all() or np.abs(obs[1]) > 0.2)
        if self.task == "InvertedDoublePendulum":
            return bool(base.data.site_xpos[0][2] <= 1)
        return False

    # --- gymnasium API ----------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        # the task's reset noise from its own stream: seeded alike, U's stream and the initial state's would share bits
        base_seed = None if seed is None else int(np.random.SeedSequence([seed, 1]).generate_state(1)[0])
        obs, info = self.base.reset(seed=base_seed, options=options)
        return obs, {**info, "sim_state": self.get_sim_state()}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        draw, applied = self.confounding.confound(action, self.np_random, self.action_space.low, self.action_space.high)
        obs, reward, terminated = self._transition(self.base, applied, draw)
        info = self.confounding.step_info(draw, applied, self.get_sim_state())
        if self.render_mode == "human":
            self.render()
        return obs, reward, terminated, False, info

    def render(self) -> Any:
        return self.base.render()

    def close(self) -> None:
        self.base.close()
        if self._oracle_base is not None:
            self._oracle_base.close()

    # --- simulator state and the oracle ------------------------------------------------------------------------
    def get_sim_state(self) -> np.ndarray:
        """The full integration state of the simulator, prefixed by the task's index in ``TASKS``."""
        return self._state_of(self.base)

    def set_sim_state(self, sim_state: np.ndarray) -> np.ndarray:
        """
        Restore the simulator exactly to ``sim_state`` (from ``info["sim_state"]`` of this task).

        :return: the observation at that state
        """
        self._restore(self.base, sim_state)
        return self.base._get_obs()

    def _state_of(self, base: Any) -> np.ndarray:
        state = np.empty(mujoco.mj_stateSize(base.model, _STATE_SPEC), dtype=np.float64)
        mujoco.mj_getState(base.model, base.data, state, _STATE_SPEC)
        return np.concatenate(([float(TASKS.index(self.task))], state))

    def _restore(self, base: Any, sim_state: np.ndarray) -> None:
        sim_state = np.asarray(sim_state, dtype=np.float64)
        size = mujoco.mj_stateSize(base.model, _STATE_SPEC) + 1
        if sim_state.shape != (size,) or sim_state[0] != TASKS.index(self.task):
            task = TASKS[int(sim_state[0])] if sim_state.ndim == 1 and sim_state[0] in range(len(TASKS)) else "unknown"
            raise ValueError(
                f"sim_state does not belong to {self.task} (expected shape ({size},) with sim_state[0] == "
                f"{TASKS.index(self.task)}; got shape {sim_state.shape} from task {task})"
            )
        mujoco.mj_setState(base.model, base.data, sim_state[1:], _STATE_SPEC)
        mujoco.mj_forward(base.model, base.data)
        mujoco.mj_rnePostConstraint(base.model, base.data)

    def physics_step(self, sim_state: np.ndarray, applied_action: np.ndarray) -> np.ndarray:
        """
        The observation the base physics alone would give from ``sim_state`` with ``applied_action``, without the
        confounder's displacement (diagnostics: ``next_obs - physics_step(...)`` is the displacement's footprint).
        Uses the oracle's private simulator.
        """
        if self._oracle_base is None:
            self._oracle_base = self._make_base(render_mode=None)
        self._restore(self._oracle_base, sim_state)
        self._oracle_base.step(np.asarray(applied_action, dtype=self.action_space.dtype))
        return self._oracle_base._get_obs()

    def interventional_mean(
        self, sim_state: np.ndarray, actions: np.ndarray, n_samples: int = 100, seed: int | None = None
    ) -> InterventionalMean:
        """
        Oracle, for evaluation only: the Monte-Carlo mean of the next k observations and rewards from ``sim_state``
        under do(A_t = actions[t]) (kappa forced to 0; U, and so the displacement and the proxies, drawn fresh for
        each of the ``n_samples`` simulator copies), with its standard errors. See :meth:`interventional_samples`.

        :param sim_state: a state from ``info["sim_state"]`` of this task
        :param actions: (k, action_dim) open-loop actions (or one action of shape (action_dim,))
        :param n_samples: M >= 2 Monte-Carlo copies
        :param seed: seed of the oracle's own generator
        :return: means (k, obs_dim) and (k,) with their standard errors
        """
        return monte_carlo_mean(*self.interventional_samples(sim_state, actions, n_samples, seed))

    def interventional_samples(
        self, sim_state: np.ndarray, actions: np.ndarray, n_samples: int = 100, seed: int | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """
        ``n_samples`` trajectories of the next k observations and rewards from ``sim_state`` under
        do(A_t = actions[t]) (kappa = 0, fresh U per copy and step). The task's termination is not applied: the
        copies keep stepping, so every horizon has a truth. Uses a private simulator; the env's own state and
        random stream are untouched.

        :param n_samples: M >= 1 copies
        :return: observations (M, k, obs_dim) and rewards (M, k)
        """
        actions = np.asarray(actions, dtype=np.float64)
        if actions.ndim == 1:
            actions = actions[None]
        if actions.ndim != 2 or actions.shape[1:] != self.action_space.shape or actions.shape[0] < 1:
            raise ValueError(f"actions must have shape (k, {self.action_space.shape[0]}) with k >= 1, got {actions.shape}")
        check_samples(n_samples)
        if self._oracle_base is None:
            self._oracle_base = self._make_base(render_mode=None)
        base, rng = self._oracle_base, np.random.default_rng(seed)
        # do(A = a): the same formula as step() with kappa = 0, i.e. the agent's action clipped to the bounds.
        applied = np.clip(actions, self.action_space.low, self.action_space.high)
        k = actions.shape[0]
        obs = np.empty((n_samples, k, self.observation_space.shape[0]))
        reward = np.empty((n_samples, k))
        for m in range(n_samples):
            self._restore(base, sim_state)
            for t in range(k):
                obs[m, t], reward[m, t], _ = self._transition(base, applied[t], self.confounding.draw(rng))
        return obs, reward
