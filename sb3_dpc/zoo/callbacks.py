"""
The zoo's file-writing callbacks, writing every file through a partial file and ``os.replace``: a run killed while
it saves (a sweep's time limit, Ctrl-C twice, a lost node) keeps the previous complete ``evaluations.npz``,
``best_model.zip`` or ``vecnormalize.pkl`` instead of a truncated one, and never leaves a truncated checkpoint under
a name that ``--load-last-checkpoint`` would pick. SB3's and the zoo's callbacks write straight to the final name.
"""

import json
import os
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rl_zoo3.callbacks import SaveVecNormalizeCallback
from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback

PARTIAL = ".partial"
BEST_MODEL = "best_model.zip"  # the name EvalCallback gives it


def _staged_call(step: Callable[[], Any], staged: list[tuple[str, str]]) -> Any:
    """
    Run a callback step that writes to the staging names of ``staged`` (staging, final) pairs, then move what it wrote
    into place, last staged first (a checkpoint's model, staged before its replay buffer and VecNormalize, lands last:
    a kill between the moves never leaves a complete model without its companions); if the step raises, remove what it
    wrote instead (the final names keep their previous files).
    """
    try:
        result = step()
    except BaseException:
        for source, _ in staged:
            Path(source).unlink(missing_ok=True)
        raise
    for source, final in reversed(staged):
        if os.path.exists(source):
            os.replace(source, final)
    return result


def count_calls_from_step_zero(callback: Any) -> None:
    """
    Start a callback's call count where an uninterrupted run's would be at this step (``num_timesteps // n_envs``),
    so that a continued run (``-i``, ``reset_num_timesteps=False``) evaluates and checkpoints at the same env steps
    (multiples of the frequency) as a run that was never stopped, not at frequency multiples from its own start.
    """
    callback.n_calls = callback.model.num_timesteps // callback.model.n_envs


def atomic_save(save: Callable[[str], None], path: str | os.PathLike[str]) -> None:
    """Write ``path`` through ``save(tmp)`` and ``os.replace`` (a crash never leaves a partial file at ``path``)."""
    path = Path(path)
    tmp = str(path.with_name(f".{path.stem}{PARTIAL}{path.suffix}"))
    _staged_call(lambda: save(tmp), [(tmp, str(path))])


class AtomicSaveVecNormalizeCallback(SaveVecNormalizeCallback):
    """The zoo's callback on each new best model, writing ``vecnormalize.pkl`` atomically."""

    def _on_step(self) -> bool:
        vec_normalize = self.model.get_vec_normalize_env()
        if self.n_calls % self.save_freq == 0 and vec_normalize is not None:
            name = "vecnormalize.pkl" if self.name_prefix is None else f"{self.name_prefix}_{self.num_timesteps}_steps.pkl"
            atomic_save(vec_normalize.save, Path(self.save_path) / name)
        return True


class AtomicCheckpointCallback(CheckpointCallback):
    """
    SB3's ``CheckpointCallback`` whose checkpoints (agent, replay buffer, VecNormalize) are written atomically, each
    with ``rl_model_timing_<k>_steps.json`` when ``timing_fn`` is given: the wall seconds and env steps of this
    ``learn`` call up to the checkpoint (with the evaluation due at step k where the eval callback comes first in the
    list, as in ``python -m sb3_dpc.run``) and ``timing_fn(agent)`` (what ``timing.json`` would say had the run ended
    there, before step k's world-model refit, which comes after the step's callbacks; a run continued from the
    checkpoint adds its own). A continued run checkpoints at the env steps an uninterrupted one would (multiples of
    ``save_freq``). Replay buffers are kept for the latest
    ``keep_replay_buffers`` checkpoints only (each holds the whole buffer: tens of MB on MuJoCo); older checkpoints
    keep their agent.

    :param timing_fn: the agent's further timing entries (e.g. the world model's fit seconds and in-run errors)
    :param keep_replay_buffers: replay buffers kept (the latest checkpoints'); ``None``: all
    :param kwargs: ``CheckpointCallback``'s
    """

    def __init__(
        self,
        *args: Any,
        timing_fn: Callable[[Any], dict[str, Any]] | None = None,
        keep_replay_buffers: int | None = 2,
        **kwargs: Any,
    ) -> None:
        super().__init__(*args, **kwargs)
        if keep_replay_buffers is not None and keep_replay_buffers < 1:
            raise ValueError(f"keep_replay_buffers must be >= 1 or None (all), got {keep_replay_buffers}")
        self.timing_fn = timing_fn
        self.keep_replay_buffers = keep_replay_buffers

    def _init_callback(self) -> None:
        super()._init_callback()
        self._staged: list[tuple[str, str]] = []

    def _on_training_start(self) -> None:
        count_calls_from_step_zero(self)
        self._start, self._start_steps = time.perf_counter(), self.model.num_timesteps

    def _on_step(self) -> bool:
        self._staged.clear()
        result = _staged_call(self._checkpoint_step, self._staged)
        if self.save_replay_buffer and self.keep_replay_buffers is not None and self.n_calls % self.save_freq == 0:
            buffers = sorted(
                Path(self.save_path).glob(f"{self.name_prefix}_replay_buffer_*_steps.pkl"),
                key=lambda path: int(path.name.rsplit("_", 2)[1]),
            )
            for old in buffers[: -self.keep_replay_buffers]:
                old.unlink()
        return result

    def _checkpoint_step(self) -> bool:
        result = super()._on_step()
        if self.timing_fn is not None and self.n_calls % self.save_freq == 0:
            timing = {"wall_seconds": time.perf_counter() - self._start, "n_timesteps": self.num_timesteps - self._start_steps}
            timing.update(self.timing_fn(self.model))
            # staged after the agent: moved into place before it
            Path(self._checkpoint_path("timing_", extension="json")).write_text(json.dumps(timing, indent=1) + "\n")
        return result

    def _checkpoint_path(self, checkpoint_type: str = "", extension: str = "") -> str:
        final = super()._checkpoint_path(checkpoint_type, extension)
        folder, name = os.path.split(final)
        stem, suffix = os.path.splitext(name)
        staged = os.path.join(folder, f".{stem}{PARTIAL}{suffix}")
        self._staged.append((staged, final))
        return staged


class AtomicEvalCallback(EvalCallback):
    """
    SB3's ``EvalCallback`` whose ``evaluations.npz`` and ``best_model.zip`` are written atomically: an evaluation
    writes them into a staging name (``.evaluations.partial.npz``, a ``.partial/`` folder) and moves them into place.
    A continued run evaluates at the env steps an uninterrupted one would (multiples of ``eval_freq``).
    """

    def _on_training_start(self) -> None:
        super()._on_training_start()
        count_calls_from_step_zero(self)

    def _on_step(self) -> bool:
        if not (self.eval_freq > 0 and self.n_calls % self.eval_freq == 0):
            return super()._on_step()
        log_path, best_path = self.log_path, self.best_model_save_path
        staged: list[tuple[str, str]] = []
        if log_path is not None:
            folder, name = os.path.split(log_path)
            self.log_path = os.path.join(folder, f".{name}{PARTIAL}")
            staged.append((f"{self.log_path}.npz", f"{log_path}.npz"))
        if best_path is not None:
            # an empty staging folder: a best model left there by a killed process is never moved into place
            self.best_model_save_path = os.path.join(best_path, PARTIAL)
            shutil.rmtree(self.best_model_save_path, ignore_errors=True)
            os.makedirs(self.best_model_save_path)
            staged.append((os.path.join(self.best_model_save_path, BEST_MODEL), os.path.join(best_path, BEST_MODEL)))
        try:
            return _staged_call(super()._on_step, staged)
        finally:
            self.log_path, self.best_model_save_path = log_path, best_path
            if best_path is not None:
                shutil.rmtree(os.path.join(best_path, PARTIAL), ignore_errors=True)
