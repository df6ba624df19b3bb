"""
``SACDPC``: SAC with a world model in an MBPO loop (seed Algorithm 1), and the algorithm aliases of the CLI.

The agent acts in the real (confounded) env; :class:`DPCDynamicsCallback` fits the world model on the real
replay buffer every ``model_train_freq`` steps and fills the model buffer by rollouts of the host's strategy
(MBPO, M2AC or MACURA, :mod:`sb3_dpc.rollouts`); SAC's gradient steps sample ``real_ratio`` real rows and the rest
model rows. The agent's zip holds what continuing its training needs, as SB3's hold their optimisers: the world
model (and a reference model) with its optimiser state, and the dynamics callback's schedule (the step of the last
fit, the fits so far, the rollout strategy's running statistics); the rollout strategy is rebuilt from its name and
kwargs. The model buffer is not saved: a continued ``learn`` refits at its first step to refill it.
"""

from collections.abc import Sequence
from typing import Any, NamedTuple, TypeVar

import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.save_util import load_from_zip_file, recursive_getattr
from stable_baselines3.common.type_aliases import MaybeCallback

from sb3_dpc.buffers import ProxyReplayBuffer
from sb3_dpc.callbacks import DPCDynamicsCallback, check_fit_on, check_schedule_sizes
from sb3_dpc.envs.termination import TerminationFn
from sb3_dpc.rollouts import RolloutStrategy, check_rollout_strategy, check_schedule, make_rollout_strategy
from sb3_dpc.sac_step import critic_frozen_in_actor_loss
from sb3_dpc.utils import WORLD_MODEL_STREAM, continuation_seed, spawned_seed
from sb3_dpc.world_models import WORLD_MODELS, WorldModel, make_world_model
from sb3_dpc.world_models.base import check_fit_budget

SelfSACDPC = TypeVar("SelfSACDPC", bound="SACDPC")


class SACDPC(SAC):
    """
    SAC trained on world-model rollouts, with the bridge (``world_model="dpc"``) or the naive MBPO ensemble
    (``"naive"``) as the dynamics model, under the host's rollout strategy (``rollout_strategy``: MBPO's scheduled
    horizon, M2AC's masking or MACURA's uncertainty-aware rollout lengths).

    :param policy: as SAC
    :param env: as SAC; a sb3_dpc confounded env (its infos carry proxies, applied actions, sim states)
    :param world_model: "dpc" (bridge) or "naive"
    :param world_model_kwargs: constructor kwargs of the world model
    :param model_fit_kwargs: kwargs of ``world_model.fit`` (e.g. ``max_epochs``)
    :param proxy_dim: size of W and Z (default: read from the env's ``confounding.proxy_dim``)
    :param model_train_freq: env steps between model fits (MBPO 250)
    :param rollout_batch_size: start states per rollout round (MBPO 100k)
    :param rollout_schedule: ``[e0, e1, k0, k1]`` horizon schedule over epochs since ``learning_starts`` (MBPO per task;
        used by ``rollout_strategy="mbpo"``)
    :param epoch_length: env steps per epoch of the schedule (MBPO 1000)
    :param model_retain_epochs: epochs of model rollouts kept
    :param real_ratio: share of real rows in SAC's batches (seed Algorithm 1: 0; MBPO 0.05)
    :param oracle_env: optional env with the interventional oracle, for logging ``model/kstep_error_*``
    :param kstep_horizon: see :class:`DPCDynamicsCallback`
    :param kstep_eval_freq: see :class:`DPCDynamicsCallback`
    :param reference_world_model: optional second world model ("naive", "adjusted" or "dpc"), fitted beside the one in
        use on the same real data at every fit and evaluated on the same k-step truth (``model/reference_kstep_error_*``;
        needs ``oracle_env``): an in-run comparison of two models on the states this policy visits, at the cost of a
        second fit; it never feeds the rollouts
    :param reference_world_model_kwargs: its constructor kwargs (default: ``world_model_kwargs``)
    :param rollout_strategy: the host: "mbpo" (:class:`~sb3_dpc.rollouts.MBPORollout`), "m2ac"
        (:class:`~sb3_dpc.rollouts.M2ACRollout`) or "macura" (:class:`~sb3_dpc.rollouts.MACURARollout`)
    :param rollout_kwargs: the strategy's constructor arguments (M2AC: ``horizon``, ``penalty_coef``; MACURA:
        ``zeta``, ``xi``, ``max_horizon``, ``border_history``; missing ζ, ξ come from the env's ``task``)
    :param termination_fn: the task's vectorised termination ``(obs, action, next_obs) -> bool (n,)`` for the model
        rollouts (default: the env's ``termination_fn`` attribute, as sb3_dpc's envs have; an env without one needs it,
        e.g. ``sb3_dpc.envs.termination.never`` for a task whose episodes only end by time-out)
    :param fit_on: "observed" (the real transitions) or "interventional": the world model is fitted on the real states and
        the agent's actions with their outcomes under do(a), which the training env, wrapped in
        :class:`~sb3_dpc.envs.wrappers.InterventionalOutcome`, draws from its oracle (the reference agent
        ``sac-mbpo-do``: a perfectly deconfounded model's data under this behaviour; not a method of the confounded
        setting)
    :param kwargs: SAC's arguments (``learning_starts`` is MBPO's warm-up, ``gradient_steps`` its G)
    """

    def __init__(
        self,
        policy: Any,
        env: Any,
        world_model: str = "dpc",
        world_model_kwargs: dict[str, Any] | None = None,
        model_fit_kwargs: dict[str, Any] | None = None,
        proxy_dim: int | None = None,
        model_train_freq: int = 250,
        rollout_batch_size: int = 100_000,
        rollout_schedule: Sequence[int] = (20, 100, 1, 1),
        epoch_length: int = 1000,
        model_retain_epochs: int = 1,
        real_ratio: float = 0.0,
        oracle_env: Any | None = None,
        kstep_horizon: int = 5,
        kstep_eval_freq: int = 10,
        reference_world_model: str | None = None,
        reference_world_model_kwargs: dict[str, Any] | None = None,
        rollout_strategy: str = "mbpo",
        rollout_kwargs: dict[str, Any] | None = None,
        termination_fn: TerminationFn | None = None,
        fit_on: str = "observed",
        _init_setup_model: bool = True,
        **kwargs: Any,
    ):
        if world_model not in WORLD_MODELS:
            raise ValueError(f"world_model must be one of {list(WORLD_MODELS)}, got {world_model!r}")
        if reference_world_model is not None and reference_world_model not in WORLD_MODELS:
            raise ValueError(
                f"reference_world_model must be one of {list(WORLD_MODELS)} or None, got {reference_world_model!r}"
            )
        if reference_world_model is not None and oracle_env is None:
            raise ValueError("reference_world_model is evaluated against the oracle: pass oracle_env too")
        check_rollout_strategy(rollout_strategy)
        check_fit_on(fit_on)
        replay_buffer_kwargs = {
            **(kwargs.pop("replay_buffer_kwargs", None) or {}),
            "real_ratio": real_ratio,
            "interventional_outcomes": fit_on == "interventional",
        }
        kwargs.pop("replay_buffer_class", None)
        super().__init__(
            policy,
            env,
            replay_buffer_class=ProxyReplayBuffer,
            replay_buffer_kwargs=replay_buffer_kwargs,
            _init_setup_model=False,
            **kwargs,
        )
        self.world_model_name = world_model
        self.world_model_kwargs = dict(world_model_kwargs or {})
        self.model_fit_kwargs = dict(model_fit_kwargs or {})
        self.proxy_dim = proxy_dim
        self.model_train_freq = model_train_freq
        self.rollout_batch_size = rollout_batch_size
        self.rollout_schedule = check_schedule(rollout_schedule)
        self.epoch_length = epoch_length
        self.model_retain_epochs = model_retain_epochs
        self.real_ratio = real_ratio
        self.oracle_env = oracle_env
        self.kstep_horizon = kstep_horizon
        self.kstep_eval_freq = kstep_eval_freq
        self.reference_world_model_name = reference_world_model
        self.reference_world_model_kwargs = (
            None if reference_world_model_kwargs is None else dict(reference_world_model_kwargs)
        )
        self.reference_world_model: WorldModel | None = None
        self.rollout_strategy_name = rollout_strategy
        self.rollout_kwargs = dict(rollout_kwargs or {})
        self.env_task: str | None = None  # the env's task (MACURA's per-task defaults), saved with the agent
        self.rollout_strategy: RolloutStrategy | None = None
        self.fit_on = fit_on
        self.termination_fn = termination_fn  # None: the callback reads the env's (and refuses an env without one)
        self.dynamics_callback: DPCDynamicsCallback | None = None
        #: the dynamics callback's schedule when the agent was saved (:meth:`DPCDynamicsCallback.schedule_state`)
        self.dynamics_state: dict[str, Any] | None = None
        # what the dynamics callback would refuse at the first learn(), refused here
        check_schedule_sizes(self)
        check_fit_budget(self.model_fit_kwargs)
        if _init_setup_model:
            self._setup_model()

    def _env_attr(self, name: str) -> Any | None:
        if self.env is None:
            return None
        try:
            return self.env.get_attr(name)[0]
        except AttributeError:
            return None

    def _setup_model(self) -> None:
        super()._setup_model()
        if self.proxy_dim is None:
            confounding = self._env_attr("confounding")
            if confounding is None:
                raise ValueError("cannot read the proxy size from the env (no `confounding` attribute): pass proxy_dim")
            self.proxy_dim = int(confounding.proxy_dim)
        self.env_task = self._env_attr("task") or self.env_task
        self.rollout_strategy = make_rollout_strategy(
            self.rollout_strategy_name, self.rollout_kwargs, rollout_schedule=self.rollout_schedule, task=self.env_task
        )
        if self.dynamics_state is not None:  # a loaded agent: the strategy's running statistics when it was saved
            self.rollout_strategy.set_state(self.dynamics_state["rollout_strategy"])
        self.world_model = self._make_world_model(self.world_model_name, self.world_model_kwargs)
        if self.world_model.n_elites < self.rollout_strategy.min_elites:
            raise ValueError(
                f"{self.rollout_strategy_name} rollouts need a world model with n_elites >= "
                f"{self.rollout_strategy.min_elites}, got {self.world_model.n_elites}"
            )
        if self.reference_world_model_name is not None:
            kwargs = (
                self.world_model_kwargs if self.reference_world_model_kwargs is None else self.reference_world_model_kwargs
            )
            self.reference_world_model = self._make_world_model(self.reference_world_model_name, kwargs)

    def _make_world_model(self, name: str, kwargs: dict[str, Any]) -> WorldModel:
        return make_world_model(
            name,
            int(np.prod(self.observation_space.shape)),
            int(np.prod(self.action_space.shape)),
            self.proxy_dim,
            device=self.device,
            # not the agent's seed itself: torch.manual_seed(seed) (SAC's networks, its action noise) reads those words
            seed=None if self.seed is None else spawned_seed(self.seed, WORLD_MODEL_STREAM),
            **kwargs,
        )

    def make_dynamics_callback(self, continued: bool = False) -> DPCDynamicsCallback:
        """
        The callback that fits the world model and fills the model buffer (built anew for every ``learn``).

        :param continued: go on with the schedule of the previous ``learn`` (in this process, or the one saved with
            the agent), as ``learn(reset_num_timesteps=False)`` does
        """
        callback = DPCDynamicsCallback(
            self.world_model,
            model_train_freq=self.model_train_freq,
            rollout_batch_size=self.rollout_batch_size,
            rollout_schedule=self.rollout_schedule,
            epoch_length=self.epoch_length,
            model_retain_epochs=self.model_retain_epochs,
            fit_kwargs=self.model_fit_kwargs,
            termination_fn=self.termination_fn,
            oracle_env=self.oracle_env,
            kstep_horizon=self.kstep_horizon,
            kstep_eval_freq=self.kstep_eval_freq,
            reference_world_model=self.reference_world_model,
            seed=self._callback_seed(),
            rollout_strategy=self.rollout_strategy,
            fit_on=self.fit_on,
            verbose=self.verbose,
        )
        state = self.dynamics_state if self.dynamics_callback is None else self.dynamics_callback.schedule_state()
        if continued and state is not None:
            callback.resume_schedule(state)
        return callback

    def _callback_seed(self) -> int | None:
        # the agent's seed for the first learn; a continued run (learn again) gets a new stream, not the first one again
        if self.seed is None or self.num_timesteps == 0:
            return self.seed
        return continuation_seed(self.seed, self.num_timesteps)

    def learn(
        self: SelfSACDPC,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "SACDPC",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfSACDPC:
        self.dynamics_callback = self.make_dynamics_callback(continued=not reset_num_timesteps and self.num_timesteps > 0)
        callbacks: list[BaseCallback] = [self.dynamics_callback]
        if isinstance(callback, list):
            callbacks += callback
        elif callback is not None:
            callbacks.append(callback)
        return super().learn(
            total_timesteps, CallbackList(callbacks), log_interval, tb_log_name, reset_num_timesteps, progress_bar
        )

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        # SB3's SAC updates, without the critic weight gradients of the actor loss that SB3 computes and discards
        with critic_frozen_in_actor_loss(self):
            super().train(gradient_steps, batch_size)

    def _excluded_save_params(self) -> list[str]:
        excluded = ["world_model", "reference_world_model", "oracle_env", "dynamics_callback", "rollout_strategy"]
        return [*super()._excluded_save_params(), *excluded]

    def save(self, path: Any, exclude: Any = None, include: Any = None) -> None:
        if self.dynamics_callback is not None:
            self.dynamics_state = self.dynamics_callback.schedule_state()
        super().save(path, exclude, include)

    def _world_model_names(self) -> list[str]:
        return ["world_model"] + (["reference_world_model"] if self.reference_world_model is not None else [])

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        models = self._world_model_names()
        return [*state_dicts, *models, *(f"{name}.optimizer" for name in models)], variables

    def set_parameters(self, load_path_or_dict: Any, exact_match: bool = True, device: th.device | str = "auto") -> None:
        params = load_path_or_dict
        if not isinstance(params, dict):
            _, params, _ = load_from_zip_file(load_path_or_dict, device=device, load_data=False)
        # zips saved before the world models' optimisers (and a reference model) were saved: those keep their state
        # as built, a fresh optimiser as those zips always gave
        models = self._world_model_names()
        optional = [*models[1:], *(f"{name}.optimizer" for name in models)]
        kept = {name: recursive_getattr(self, name).state_dict() for name in optional if name not in params}
        super().set_parameters({**params, **kept}, exact_match=exact_match, device=device)


class AlgoSpec(NamedTuple):
    """What an ``--algo`` name means."""

    agent_class: type[SAC]
    world_model: str | None  # None: model-free
    train_action_confounding: float | None  # None: the env's own kappa; 0.0: the unconfounded reference
    rollout_strategy: str = "mbpo"  # the host of a model-based agent (unused by model-free ones)
    fit_on: str = "observed"  # "interventional": the world model sees outcomes under do(a) (InterventionalOutcome)


ALGOS: dict[str, AlgoSpec] = {
    "sac": AlgoSpec(SAC, None, None),
    "sac-mbpo": AlgoSpec(SACDPC, "naive", None),
    "sac-dpc": AlgoSpec(SACDPC, "dpc", None),
    "sac-mbpo-oracle": AlgoSpec(SACDPC, "naive", 0.0),
    "sac-mbpo-do": AlgoSpec(SACDPC, "naive", None, "mbpo", "interventional"),
    "sac-m2ac": AlgoSpec(SACDPC, "naive", None, "m2ac"),
    "sac-dpc-m2ac": AlgoSpec(SACDPC, "dpc", None, "m2ac"),
    "sac-macura": AlgoSpec(SACDPC, "naive", None, "macura"),
    "sac-dpc-macura": AlgoSpec(SACDPC, "dpc", None, "macura"),
}
