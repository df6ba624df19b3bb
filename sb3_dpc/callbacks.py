"""
``DPCDynamicsCallback``: the model-based part of seed Algorithm 1 / MBPO inside SB3's SAC loop.

Every ``model_train_freq`` env steps (after the warm-up): fit the world model on the real replay buffer, then
run a rollout round from real start states with the current policy into the model buffer, which the
:class:`ProxyReplayBuffer` mixes into SAC's training batches. The host's rollout strategy (:mod:`sb3_dpc.rollouts`:
MBPO by default, M2AC, MACURA) decides how far rows are propagated and which transitions are stored.

Spaces under ``VecNormalize``: the replay buffer keeps raw observations and rewards (as SB3 does), so the world
model is fitted, rolled out, terminated and compared with the oracle in the env's raw space, and the model buffer
stores raw rows too; the policy acts on the normalised observation of every synthetic row
(:class:`NormalizedObsPolicy`), and both buffers are normalised with the same running statistics when SAC samples a
batch.
"""

import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import TrainFrequencyUnit
from stable_baselines3.common.vec_env import VecNormalize

from sb3_dpc.buffers import ProxyReplayBuffer, RetainedReplayBuffer
from sb3_dpc.envs.termination import TerminationFn
from sb3_dpc.evaluation import kstep_error, oracle_truth
from sb3_dpc.rollouts.base import RolloutStrategy
from sb3_dpc.rollouts.mbpo import MBPORollout, check_schedule
from sb3_dpc.utils import KSTEP_STREAM, ROLLOUT_STREAM, check_number
from sb3_dpc.world_models.base import WorldModel, check_fit_budget

#: the dynamics loop's schedule sizes, attributes of :class:`DPCDynamicsCallback` and of ``SACDPC`` alike
SCHEDULE_SIZES = (
    "model_train_freq",
    "rollout_batch_size",
    "epoch_length",
    "model_retain_epochs",
    "kstep_horizon",
    "kstep_eval_freq",
)


FIT_DATA: tuple[str, ...] = ("observed", "interventional")


def check_fit_on(fit_on: str) -> str:
    """Raise a ValueError naming the allowed values unless ``fit_on`` is one of :data:`FIT_DATA`."""
    if fit_on not in FIT_DATA:
        raise ValueError(f"fit_on must be one of {list(FIT_DATA)}, got {fit_on!r}")
    return fit_on


def check_schedule_sizes(owner: Any, extra: Sequence[str] = ()) -> None:
    """Raise a ValueError naming what is allowed unless each of ``owner``'s ``SCHEDULE_SIZES`` (and ``extra``) is >= 1."""
    for name in (*SCHEDULE_SIZES, *extra):
        check_number(name, getattr(owner, name), 1, integer=True)


class NormalizedObsPolicy:
    """
    The agent's policy seen from raw observations: ``predict`` normalises them with the training env's
    ``VecNormalize`` statistics first, as the real env does before the policy acts. Model rollouts step the world
    model in raw space and ask this object for actions.

    :param policy: the agent's policy
    :param vec_normalize: the training env's ``VecNormalize`` (``None``: observations pass unchanged)
    """

    def __init__(self, policy: BasePolicy, vec_normalize: VecNormalize | None):
        self.policy = policy
        self.vec_normalize = vec_normalize
        self.observation_space = policy.observation_space
        self.action_space = policy.action_space

    def predict(self, observation: np.ndarray, deterministic: bool = False) -> tuple[np.ndarray, None]:
        """
        Actions (env units) for raw observations.

        :param observation: (n, ds) raw observations
        :param deterministic: the policy's mean action instead of a sample
        """
        if self.vec_normalize is not None:
            observation = self.vec_normalize.normalize_obs(observation)
        action, _ = self.policy.predict(observation, deterministic=deterministic)
        return action, None

    def scale_action(self, action: np.ndarray) -> np.ndarray:
        """Env units -> [-1, 1], as the policy's."""
        return self.policy.scale_action(action)


class DPCDynamicsCallback(BaseCallback):
    """
    Fit the world model on real data and fill the model buffer with rollouts (seed Algorithm 1, MBPO, M2AC, MACURA).

    Logs ``model/*`` scalars with a dump at the fit's step (see the README for every key). A fit that is due while
    the replay buffer holds fewer real transitions than the world model needs (``min_fit_transitions``, e.g. right
    after continuing a run without its saved replay buffer) is skipped, with its rollout round: counted in
    ``model/skipped_fits``, reported once per ``learn`` when ``verbose >= 1``, and tried again at the next step.

    :param world_model: the bridge or naive world model (fitted in place)
    :param model_train_freq: env steps between fits (MBPO: 250)
    :param rollout_batch_size: rows (start states) per rollout round (MBPO: 100k)
    :param rollout_schedule: ``[e0, e1, k0, k1]`` horizon schedule over epochs of ``epoch_length`` env steps counted
        from ``learning_starts`` (as MBPO's, from the end of its initial exploration), of the default MBPO strategy
        (unused when ``rollout_strategy`` is given)
    :param epoch_length: env steps per epoch (MBPO: 1000)
    :param model_retain_epochs: epochs of rollouts the model buffer keeps: a :class:`RetainedReplayBuffer` serves the
        newest ``model_retain_epochs`` x rounds per epoch x the current epoch's round bound (MBPO's pool, which follows
        the scheduled horizon); its storage is sized for the strategy's largest round
    :param learning_starts: first env step at which the model is fitted (default: the agent's ``learning_starts``)
    :param fit_kwargs: passed to ``world_model.fit`` (e.g. ``max_epochs``)
    :param termination_fn: vectorised termination of the task for the rollouts (default: the training env's
        ``termination_fn`` attribute, as sb3_dpc's envs have; an env without one needs it given)
    :param oracle_env: an env with ``unwrapped.interventional_mean`` (same task and kwargs as the training env):
        then the k-step interventional error of the model on the current policy's actions is logged
    :param kstep_horizon: longest horizon of that error (logged at 1 and at this horizon)
    :param kstep_eval_freq: fits between two k-step evaluations (each just before a fit, of the model fitted at the
        previous one, from the real states that arrived in between)
    :param kstep_n_starts: real start states (their ``sim_state`` from the buffer) per evaluation
    :param kstep_mc_samples: oracle Monte-Carlo copies per start
    :param seed: seeds the rollouts and the k-step evaluation, each from its own child of ``SeedSequence(seed)``
    :param verbose: as SB3's callbacks
    :param rollout_strategy: the host's rollout strategy (default: :class:`MBPORollout` with ``rollout_schedule``)
    :param reference_world_model: optional second model, fitted after ``world_model`` on the same real data with the
        same ``fit_kwargs`` at every fit, never used for rollouts; each k-step evaluation also scores it on the same
        truth (the same start states and actions), logged as ``model/reference_kstep_error_<k>`` and kept in
        :attr:`kstep_errors` as ``reference_kstep_error_<k>``: two models compared where this policy goes
    :param fit_on: the data the models are fitted on: "observed" (the real transitions) or "interventional" (the same
        states and the agent's actions with their outcomes under do(a), from a ``ProxyReplayBuffer`` with
        ``interventional_outcomes``: the reference agent ``sac-mbpo-do``); rollouts start from the real states either way
    """

    def __init__(
        self,
        world_model: WorldModel,
        model_train_freq: int = 250,
        rollout_batch_size: int = 100_000,
        rollout_schedule: Sequence[int] = (20, 100, 1, 1),
        epoch_length: int = 1000,
        model_retain_epochs: int = 1,
        learning_starts: int | None = None,
        fit_kwargs: dict[str, Any] | None = None,
        termination_fn: TerminationFn | None = None,
        oracle_env: Any | None = None,
        kstep_horizon: int = 5,
        kstep_eval_freq: int = 10,
        kstep_n_starts: int = 20,
        kstep_mc_samples: int = 20,
        seed: int | None = None,
        verbose: int = 0,
        rollout_strategy: RolloutStrategy | None = None,
        reference_world_model: WorldModel | None = None,
        fit_on: str = "observed",
    ):
        super().__init__(verbose)
        check_fit_on(fit_on)
        check_number("kstep_mc_samples", kstep_mc_samples, 2, integer=True, what=" (the oracle's mean and its spread)")
        if learning_starts is not None:
            check_number("learning_starts", learning_starts, 0, integer=True, what=" or None (the agent's)")
        check_fit_budget(fit_kwargs or {})
        if reference_world_model is not None and (reference_world_model is world_model or oracle_env is None):
            raise ValueError("reference_world_model must be a second model (not world_model itself) and needs oracle_env")
        self.world_model = world_model
        self.reference_world_model = reference_world_model
        self.fit_on = fit_on
        self.model_train_freq = model_train_freq
        self.rollout_batch_size = rollout_batch_size
        self.rollout_schedule = check_schedule(rollout_schedule)
        self.rollout_strategy = MBPORollout(self.rollout_schedule) if rollout_strategy is None else rollout_strategy
        self.epoch_length = epoch_length
        self.model_retain_epochs = model_retain_epochs
        self.learning_starts = learning_starts
        self.fit_kwargs = dict(fit_kwargs or {})
        self.termination_fn = termination_fn
        self.oracle_env = oracle_env
        self.kstep_horizon = kstep_horizon
        self.kstep_eval_freq = kstep_eval_freq
        self.kstep_n_starts = kstep_n_starts
        self.kstep_mc_samples = kstep_mc_samples
        check_schedule_sizes(self, extra=("kstep_n_starts",))
        # spawned streams: the first training env, seeded with the agent's seed too, draws from default_rng(seed)
        self.rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(ROLLOUT_STREAM,)))
        # the k-step evaluation draws from its own stream, so measuring the model does not change the training run
        self.kstep_rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(KSTEP_STREAM,)))
        self.model_buffer: ReplayBuffer | None = None
        self.rounds_per_epoch = 1
        self.n_fits = 0
        self.total_fit_seconds = 0.0
        self.total_rollout_seconds = 0.0
        self.total_rollout_transitions = 0
        self.n_skipped_fits = 0
        self.kstep_errors: list[dict[str, float]] = []
        self._last_fit_step: int | None = None  # the schedule's: the step of the last due fit
        self._model_fitted_step: int | None = None  # the model's: its last fit, a continued run's refill included
        #: due fits since training began, a continued run's included (:meth:`resume_schedule`): the k-step schedule
        self.fit_index = 0
        self._refill = False  # a continued run's model buffer starts empty: fit at the first chance, due or not
        self._start_step = 0
        # between a step's callbacks and its rollout end: the step's transition is not stored yet (an agent saved by a
        # checkpoint callback then lacks it, and so does the replay buffer saved with it)
        self._mid_step = False
        self._resumed_without_a_row = False

    def schedule_state(self) -> dict[str, Any]:
        """
        What a continued run needs to keep this run's schedule (``SACDPC`` saves it with the agent): the step of the
        last due fit, the step the model was last fitted at, the due fits so far, and the rollout strategy's running
        statistics.
        """
        return {
            "last_fit_step": self._last_fit_step,
            "model_fitted_step": self._model_fitted_step,
            "fit_index": self.fit_index,
            "rollout_strategy": self.rollout_strategy.get_state(),
            "saved_mid_step": self._mid_step,
        }

    def resume_schedule(self, state: dict[str, Any]) -> None:
        """
        Go on with a previous run's schedule (:meth:`schedule_state`): fits and k-step evaluations fall on the steps
        the run would have used uninterrupted. The model buffer is not saved with an agent, so the first rollout end
        from ``learning_starts`` with enough data fits and refills it even when no fit is due; that extra fit leaves
        the schedule as it was. A fit that fell due at the first rollout end stands for the uninterrupted run's,
        at the step that run made it (the learn's first step, or one ``n_envs`` steps later, …), so later fits keep
        that run's steps with any ``n_envs``.
        """
        self._last_fit_step = state["last_fit_step"]
        self._model_fitted_step = state.get("model_fitted_step", self._last_fit_step)  # older zips: the due fit's
        self._resumed_without_a_row = bool(state.get("saved_mid_step", False))
        self.fit_index = int(state["fit_index"])
        self.rollout_strategy.set_state(state["rollout_strategy"])
        self._refill = True

    def _init_callback(self) -> None:
        buffer = self.model.replay_buffer
        if not isinstance(buffer, ProxyReplayBuffer):
            raise ValueError(
                f"DPCDynamicsCallback needs the agent's replay buffer to be a ProxyReplayBuffer, got {type(buffer)}"
            )
        if self.fit_on == "interventional" and not buffer.interventional_outcomes:
            raise ValueError(
                "fit_on='interventional' needs a ProxyReplayBuffer with interventional_outcomes=True (and a training env "
                "wrapped in InterventionalOutcome)"
            )
        if self.learning_starts is None:
            self.learning_starts = int(self.model.learning_starts)
        if self.termination_fn is None:
            try:
                self.termination_fn = self.training_env.get_attr("termination_fn")[0]
            except AttributeError as error:
                raise ValueError(
                    "the training env has no `termination_fn` attribute: pass SACDPC(termination_fn=...) or "
                    "DPCDynamicsCallback(termination_fn=...), e.g. sb3_dpc.envs.termination.never for a task whose "
                    "episodes only end by time-out"
                ) from error
        self.rounds_per_epoch = max(self.epoch_length // self.model_train_freq, 1)
        round_size = self.rollout_strategy.max_stored_per_round(self.rollout_batch_size)
        self.model_buffer = self.rollout_strategy.make_model_buffer(
            self.model_retain_epochs * self.rounds_per_epoch * round_size,
            self.model.observation_space,
            self.model.action_space,
            self.model.device,
            self.rollout_batch_size,
        )
        buffer.attach_model_buffer(self.model_buffer)

    def _on_training_start(self) -> None:
        self._start_step = self.num_timesteps

    def _on_step(self) -> bool:
        self._mid_step = True
        return True

    def _due_steps(self, last: int) -> list[int]:
        """
        The steps after ``last`` and up to now at which an uninterrupted run would have made its due fits: its rollout
        ends from this ``learn``'s first step (a checkpoint is saved before its step's fit) ``n_envs`` × ``train_freq``
        steps apart, each fit at the first of them ``model_train_freq`` past the previous one. With a ``train_freq``
        in episodes the rollout ends are not on a grid: the fit stands for one at the current step.
        """
        train_freq = self.model.train_freq
        if train_freq.unit != TrainFrequencyUnit.STEP:
            return [self.num_timesteps]
        steps, stride = [], self.model.n_envs * train_freq.frequency
        while True:
            behind = last + self.model_train_freq - self._start_step  # env steps from the learn's start to the next due
            due = self._start_step + max(-(-behind // stride), 0) * stride
            if due > self.num_timesteps:
                return steps
            steps.append(due)
            last = due

    def epoch(self) -> int:
        """The schedule's epoch: whole ``epoch_length`` spans since ``learning_starts`` (MBPO counts its epochs from
        the end of its initial exploration, so Hopper's [20, 150, 1, 15] starts growing 20 epochs after it)."""
        return max(self.num_timesteps - self.learning_starts, 0) // self.epoch_length

    def rollout_policy(self) -> NormalizedObsPolicy:
        """The agent's policy acting on raw observations (normalised first when the training env is a VecNormalize)."""
        return NormalizedObsPolicy(self.model.policy, self.model.get_vec_normalize_env())

    def _enough_data(self, buffer: ProxyReplayBuffer) -> bool:
        n_real = buffer.size() * buffer.n_envs
        needed = self.world_model.min_fit_transitions()
        if n_real >= needed:
            return True
        if self.verbose >= 1 and self.n_skipped_fits == 0:
            print(
                f"DPCDynamicsCallback: world-model fit skipped at step {self.num_timesteps}: the replay buffer holds "
                f"{n_real} real transitions, the model needs {needed}; trying again at the next step"
            )
        self.n_skipped_fits += 1
        return False

    def _on_rollout_end(self) -> None:
        self._mid_step = False
        last = self._last_fit_step
        due = last is None or self.num_timesteps - last >= self.model_train_freq
        if self.num_timesteps < self.learning_starts or not (due or self._refill):
            return
        buffer: ProxyReplayBuffer = self.model.replay_buffer
        if not self._enough_data(buffer):
            return
        held_out, fitted = None, self._model_fitted_step
        if due and self.oracle_env is not None and fitted is not None and (self.fit_index - 1) % self.kstep_eval_freq == 0:
            # the model in use since its last fit, from the real states that arrived since (it was not fitted on them);
            # a continued run without its replay buffer has only those, one from a checkpoint lacks that step's
            written = (self.num_timesteps - fitted) // buffer.n_envs
            written -= int(self._resumed_without_a_row and fitted < self._start_step)
            written = min(written, buffer.size())
            held_out = self.kstep_interventional_error(buffer, self._rows_since(buffer, written))
        if held_out:
            self.kstep_errors.append({"timesteps": self.num_timesteps, "model_fitted_at": fitted} | held_out)
        if due:
            # a continued run's first fit stands for the ones the uninterrupted run made by now (one, in practice)
            due_steps = self._due_steps(last) if self._refill and last is not None else [self.num_timesteps]
            self.fit_index += len(due_steps)
            self._last_fit_step = due_steps[-1]
        self._refill = False
        self._model_fitted_step = self.num_timesteps
        real = buffer.real_transitions() if self.fit_on == "observed" else buffer.interventional_transitions()
        start = time.perf_counter()
        stats = self.world_model.fit(real, **self.fit_kwargs)
        fit_seconds = time.perf_counter() - start
        if self.reference_world_model is not None:
            self.reference_world_model.fit(real, **self.fit_kwargs)
        self.n_fits += 1
        epoch = self.epoch()
        if isinstance(self.model_buffer, RetainedReplayBuffer):  # MBPO's pool size for this epoch (a plain buffer: its ring)
            rows = self.model_retain_epochs * self.rounds_per_epoch
            rows *= self.rollout_strategy.stored_per_round(self.rollout_batch_size, epoch)
            self.model_buffer.retain(min(max(rows // self.model_buffer.n_envs, 1), self.model_buffer.buffer_size))
        start = time.perf_counter()
        result = self.rollout_strategy.rollout(
            self.world_model,
            self.rollout_policy(),
            real.obs,
            self.model_buffer,
            self.termination_fn,
            self.rollout_batch_size,
            epoch,
            self.rng,
        )
        stored = result.n_stored
        rollout_seconds = time.perf_counter() - start
        self.total_fit_seconds += fit_seconds
        self.total_rollout_seconds += rollout_seconds
        self.total_rollout_transitions += stored
        self.logger.record("model/fit_loss", stats["train_loss"])
        self.logger.record("model/holdout_loss", stats["holdout_loss"])
        self.logger.record("model/fit_seconds", fit_seconds)
        self.logger.record("model/fit_epochs", stats["epochs"])
        self.logger.record("model/updated_members", stats["updated_members"])
        self.logger.record("model/real_transitions", len(real.obs))
        for name, value in result.metrics.items():
            self.logger.record(f"model/{name}", value)
        self.logger.record("model/rollout_steps_per_second", stored / max(rollout_seconds, 1e-9))
        self.logger.record("model/total_fit_seconds", self.total_fit_seconds)
        self.logger.record("model/total_rollout_seconds", self.total_rollout_seconds)
        self.logger.record("model/model_buffer_size", self.model_buffer.size() * self.model_buffer.n_envs)
        self.logger.record("model/skipped_fits", self.n_skipped_fits)
        for key, error in (held_out or {}).items():
            self.logger.record(f"model/{key}", error)
        self.logger.dump(self.num_timesteps)

    @staticmethod
    def _rows_since(buffer: ProxyReplayBuffer, written: int) -> np.ndarray:
        """Flat row indices (as in ``real_transitions``) of the last ``written`` slots the real buffer wrote."""
        slots = (buffer.pos - written + np.arange(written)) % buffer.buffer_size
        return (slots[:, None] * buffer.n_envs + np.arange(buffer.n_envs)).ravel()

    def kstep_interventional_error(self, buffer: ProxyReplayBuffer, rows: np.ndarray | None = None) -> dict[str, float]:
        """
        The model's interventional error against the oracle from real states of the buffer, on the current policy's
        deterministic actions (chosen along the model's own rollout, then fixed open-loop for the truth). The loop
        calls it just before each ``kstep_eval_freq``-th fit, from the states that arrived since the previous fit: the
        model's held-out error where the policy currently goes (logged as ``model/kstep_error_<k>`` and kept in
        :attr:`kstep_errors`).

        :param rows: candidate start rows (flat indices of ``real_transitions``; default: all); rows whose transition
            terminated are left out (their next state is no start state)
        :return: ``kstep_error_1`` and ``kstep_error_<kstep_horizon>`` (the next-state errors at those steps),
            ``reward_kstep_error_1`` and ``reward_kstep_error_<kstep_horizon>`` (the reward's, against the interventional
            reward: the confounded reward channel) and, with a ``reference_world_model``, the same four keys of it
            with a ``reference_`` prefix (on the same truth); {} when no start state is left
        """
        real = buffer.real_transitions()
        states = buffer.real_next_sim_states()
        candidates = np.arange(len(real.next_obs)) if rows is None else np.asarray(rows)
        candidates = candidates[~real.terminated[candidates]]
        if len(candidates) == 0:
            return {}
        next_obs = real.next_obs
        rows = self.kstep_rng.choice(candidates, size=min(self.kstep_n_starts, len(candidates)), replace=False)
        obs, actions = next_obs[rows], []
        policy = self.rollout_policy()
        for _ in range(self.kstep_horizon):
            action, _ = policy.predict(obs, deterministic=True)
            actions.append(action)
            obs, _ = self.world_model.predict(obs, action)
        truth = oracle_truth(
            self.oracle_env,
            states[rows],
            next_obs[rows],
            np.stack(actions, axis=1),
            self.kstep_mc_samples,
            int(self.kstep_rng.integers(2**31)),
        )
        models = {"": self.world_model} | (
            {"reference_": self.reference_world_model} if self.reference_world_model is not None else {}
        )
        errors = {}
        # one seed per evaluation, the same for both models: their errors are compared on the same sampling draws
        sampling_seed = int(self.kstep_rng.integers(2**31))
        k = self.kstep_horizon
        for prefix, model in models.items():
            error = kstep_error(model, truth, seed=sampling_seed)
            errors |= {f"{prefix}kstep_error_1": float(error.mse[0]), f"{prefix}kstep_error_{k}": float(error.mse[-1])}
            errors |= {
                f"{prefix}reward_kstep_error_1": float(error.reward_mse[0]),
                f"{prefix}reward_kstep_error_{k}": float(error.reward_mse[-1]),
            }
        return errors
