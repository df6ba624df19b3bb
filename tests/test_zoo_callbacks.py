"""The atomic file-writing callbacks: what they write, and that a save that fails leaves the previous files whole."""

import os

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.monitor import Monitor

from sb3_dpc.zoo.callbacks import AtomicCheckpointCallback, AtomicEvalCallback


@pytest.fixture
def agent() -> SAC:
    th.set_num_threads(1)
    return SAC("MlpPolicy", "Pendulum-v1", learning_starts=10**6, buffer_size=1000, seed=0)


def _broken_save(path, *args, **kwargs) -> None:
    """A save killed halfway: a truncated file, then the error."""
    path = str(path)
    with open(path if path.endswith((".zip", ".pkl")) else f"{path}.zip", "wb") as handle:
        handle.write(b"PK\x03")
    raise OSError("disk full")


def test_eval_callback_writes_the_zoo_files_and_keeps_them_when_a_save_fails(agent, tmp_path, monkeypatch) -> None:
    eval_env = Monitor(gym.make("Pendulum-v1", max_episode_steps=20))
    callback = AtomicEvalCallback(
        eval_env, n_eval_episodes=1, eval_freq=1, log_path=str(tmp_path), best_model_save_path=str(tmp_path)
    )
    agent.learn(2, callback=callback)
    assert sorted(os.listdir(tmp_path)) == ["best_model.zip", "evaluations.npz"]
    assert list(np.load(tmp_path / "evaluations.npz")["timesteps"]) == [1, 2]
    best = SAC.load(tmp_path / "best_model.zip")

    callback.best_mean_reward = -np.inf  # the next evaluation is a new best, whose save fails
    monkeypatch.setattr(agent, "save", _broken_save)
    with pytest.raises(OSError, match="disk full"):
        callback.on_step()
    assert sorted(os.listdir(tmp_path)) == ["best_model.zip", "evaluations.npz"]
    assert list(np.load(tmp_path / "evaluations.npz")["timesteps"]) == [1, 2]
    restored = SAC.load(tmp_path / "best_model.zip")
    for mine, theirs in zip(restored.policy.parameters(), best.policy.parameters(), strict=True):
        assert th.equal(mine, theirs)


def test_checkpoint_callback_writes_whole_checkpoints_only(agent, tmp_path, monkeypatch) -> None:
    callback = AtomicCheckpointCallback(1, str(tmp_path), name_prefix="rl_model", save_replay_buffer=True)
    agent.learn(2, callback=callback)
    expected = ["rl_model_1_steps.zip", "rl_model_2_steps.zip", "rl_model_replay_buffer_1_steps.pkl",
                "rl_model_replay_buffer_2_steps.pkl"]  # fmt: skip
    assert sorted(os.listdir(tmp_path)) == expected
    SAC.load(tmp_path / "rl_model_2_steps.zip")

    monkeypatch.setattr(agent, "save", _broken_save)
    agent.num_timesteps = 3
    with pytest.raises(OSError, match="disk full"):
        callback.on_step()
    assert sorted(os.listdir(tmp_path)) == expected  # no truncated rl_model_3_steps.zip for --load-last-checkpoint


def test_a_checkpoints_model_lands_after_its_replay_buffer(agent, tmp_path, monkeypatch) -> None:
    callback = AtomicCheckpointCallback(1, str(tmp_path), name_prefix="rl_model", save_replay_buffer=True)
    moved = []
    replace = os.replace
    monkeypatch.setattr(os, "replace", lambda source, final: (moved.append(os.path.basename(final)), replace(source, final)))
    agent.learn(1, callback=callback)
    assert moved == ["rl_model_replay_buffer_1_steps.pkl", "rl_model_1_steps.zip"]


def test_a_best_model_left_in_the_staging_folder_is_not_moved_into_place(agent, tmp_path) -> None:
    eval_env = Monitor(gym.make("Pendulum-v1", max_episode_steps=20))
    callback = AtomicEvalCallback(
        eval_env, n_eval_episodes=1, eval_freq=1, log_path=str(tmp_path), best_model_save_path=str(tmp_path)
    )
    agent.learn(1, callback=callback)
    best = (tmp_path / "best_model.zip").read_bytes()
    (tmp_path / ".partial").mkdir()
    (tmp_path / ".partial" / "best_model.zip").write_bytes(b"PK\x03")  # left by a process killed while it saved
    callback.best_mean_reward = np.inf  # the next evaluation is not a new best: it saves nothing
    callback.on_step()
    assert (tmp_path / "best_model.zip").read_bytes() == best


def test_a_checkpoint_is_written_after_the_evaluation_due_at_its_step(agent, tmp_path, monkeypatch) -> None:
    """The run's callbacks evaluate before they checkpoint: the checkpoint's timing counts that evaluation, and a run
    killed between the two never leaves a checkpoint whose step's evaluation is missing."""
    from sb3_dpc.zoo.experiment import _callbacks
    from sb3_dpc.zoo.layout import RunFolder

    eval_env = Monitor(gym.make("Pendulum-v1", max_episode_steps=20))
    resolved = {"n_envs": 1, "eval_freq": 1}
    callbacks = _callbacks(RunFolder(tmp_path, "Pendulum-v1"), eval_env, resolved, 1, 1, False, False, 0)
    evaluated_at_checkpoint = []
    checkpoint_step = AtomicCheckpointCallback._checkpoint_step

    def recording(self) -> bool:
        evaluated_at_checkpoint.append(int(np.load(tmp_path / "evaluations.npz")["timesteps"].max()))
        return checkpoint_step(self)

    monkeypatch.setattr(AtomicCheckpointCallback, "_checkpoint_step", recording)
    agent.learn(2, callback=callbacks)
    assert evaluated_at_checkpoint == [1, 2]
