"""
Per-task scales of the ``actuated_velocity`` outcome channel (README "Environments").

The displacement of actuated joint j is ``c * NATURAL_VELOCITY_SPREAD[task][j] * [M (t(U) - E t(U))]_j`` (see
:class:`~sb3_dpc.envs.mujoco_env.ConfoundedMujocoEnv`): in units of that joint's natural per-step velocity change, so
that one unit of c is, on every task, as large as what a uniform random action does to the joint in one step.
``NATURAL_VELOCITY_SPREAD`` was measured with :func:`natural_velocity_spread`
(``python benchmarks/natural_spread.py``); ``DEFAULT_STATE_CONFOUNDING`` is the largest c of the channel-choice grid
that meets the sanity criteria of ``results/envs/channel_choice.md`` on that task.
"""

import gymnasium as gym
import numpy as np


def actuated_dofs(model: "object") -> np.ndarray:
    """Indices into qvel of the joint each actuator drives, in actuator order (MuJoCo ``actuator_trnid``)."""
    joints = np.asarray(model.actuator_trnid)[:, 0]
    return np.asarray(model.jnt_dofadr)[joints].astype(int)


def natural_velocity_spread(task: str, n_steps: int = 5000, seed: int = 0) -> np.ndarray:
    """
    Std of the per-step change of each actuated joint's velocity in the plain gymnasium ``<task>-v5`` env under
    uniform random actions (the task's own termination and 1000-step episodes; reset when an episode ends).

    :param task: a MuJoCo task name
    :param n_steps: steps measured (>= 2)
    :param seed: seeds the env and the actions
    :return: (n_actuators,) in actuator order
    """
    if n_steps < 2:
        raise ValueError(f"n_steps must be >= 2, got {n_steps}")
    env = gym.make(f"{task}-v5")
    base = env.unwrapped
    dofs = actuated_dofs(base.model)
    env.action_space.seed(seed)
    env.reset(seed=seed)
    changes = np.empty((n_steps, len(dofs)))
    for t in range(n_steps):
        before = base.data.qvel[dofs].copy()
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        changes[t] = base.data.qvel[dofs] - before
        if terminated or truncated:
            env.reset()
    env.close()
    return changes.std(axis=0)


#: ``natural_velocity_spread(task)`` (5000 steps, seed 0), rounded to 3 significant digits, in actuator order.
NATURAL_VELOCITY_SPREAD: dict[str, tuple[float, ...]] = {
    "Swimmer": (0.879, 0.953),
    "Hopper": (0.805, 0.721, 0.796),
    "HalfCheetah": (8.24, 10.7, 11.4, 9.22, 10.5, 8.42),
    "Ant": (4.77, 4.77, 4.74, 4.83, 4.77, 4.71, 4.71, 4.9),
    "Walker2d": (6.21, 4.21, 7.9, 6.3, 4.39, 7.97),
    "InvertedPendulum": (0.574,),
    "InvertedDoublePendulum": (1.14,),
}

#: The default c of the ``actuated_velocity`` channel per task (the other channels default to 1.0): the largest c of
#: the grid 0.1, 0.25, 0.5, 1 that passes the sanity criteria of ``results/envs/channel_choice.md`` on the grid (3
#: episodes, paper and complex) and then on the confirmation run (10 episodes, all five structures); the grid stops
#: at 1, a confounder as strong as one uniform random action per step.
DEFAULT_STATE_CONFOUNDING: dict[str, float] = {
    "Swimmer": 1.0,
    "Hopper": 0.5,
    "HalfCheetah": 0.25,
    "Ant": 0.25,
    "Walker2d": 0.5,
    "InvertedPendulum": 1.0,
    "InvertedDoublePendulum": 1.0,
}
