"""
How much of a model's action response a run's confounded data can teach, against the same rows without the
confounding: the question of ``benchmarks/action_response.py`` asked of models fitted here on data whose coverage of
states and actions is the run's own.

The run's saved real rows are replayed from their own start states (a row's start state is the recorded simulator state
of the previous row's next observation; rows that begin an episode are left out) with the agent's recorded action,
twice, each env seeded with ``--seed``:

- under the env's confounding: the executed action carries its reflex of the step's U, which displaces the state and
  shifts the reward (the run's own data, with fresh draws of U);
- with ``independent_reflex``: the same reflex distribution and clipping, driven by an independent copy of U, so the
  executed action says nothing about the U of its outcome (an unconfounded control with the same coverage).

The models of Table 1's protocol (``sb3_dpc.model_error.CPU_MODEL_KWARGS``, ``--max-gradient-steps`` and
``--patience`` overriding its caps) are fitted on the replayed rows:

- ``naive``: MBPO's ensemble on (s, a) of the confounded rows;
- ``adjusted``: the (s, a, w) regression of the confounded rows integrated over w ~ p(w | s), the backdoor adjustment
  that W allows where it pins down U;
- ``bridge``: :class:`~sb3_dpc.world_models.BridgeWorldModel` on the confounded rows with ``--bridge-kwargs``;
- ``control`` (its row: ``naive (independent reflex)``): MBPO's ensemble on the control's rows.

Each is scored at the states, actions and do() truth of ``benchmarks/action_response.py`` (the same arguments give the
same states, actions and truth). The control bounds what the coverage allows; the distance from it to the adjusted
model is what the confounding costs a model that sees U through W, and the distance to the naive model what it costs a
model that ignores the proxies.

    python benchmarks/overlap_control.py --env ConfoundedHopper-v0 --env-kwargs reward_confounding:0.3 \\
        --states RUN/rl_model_20000_steps.zip RUN/rl_model_replay_buffer_20000_steps.pkl \\
        --out results/policy/hopper_60k_residual_noise/overlap_control/seed1_20k.json
"""

import argparse
import pickle
import time
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th

# the sibling scripts' states, truth and scores (run from the repository root)
from action_response import add_response_arguments, check_response_arguments, report, response_problem, score_model

import sb3_dpc  # noqa: F401 (registers the envs)
from sb3_dpc.buffers import ProxyReplayBuffer
from sb3_dpc.model_error import CPU_MODEL_KWARGS
from sb3_dpc.utils import parse_key_values
from sb3_dpc.world_models import AdjustedWorldModel, BridgeWorldModel, NaiveWorldModel, Transitions, WorldModel

#: the bridge of the Hopper runs of results/policy/hopper_60k_residual_noise/ (its rollout noise plays no part here)
BRIDGE_KWARGS: dict[str, Any] = {
    "warm_start_loss": "nll",
    "moment_correction": "linear",
    "correction_solver": "closed_form",
    "batch_size": 256,
}
CONTROL = "naive (independent reflex)"  # the control's row in the output
MODELS = ("naive", "adjusted", "bridge", "control")  # --models' names


def load_proxy_buffer(path: str) -> ProxyReplayBuffer:
    """A saved model-based run's replay buffer (shared with the sibling scripts that read one)."""
    with open(path, "rb") as file:
        buffer = pickle.load(file)
    if not isinstance(buffer, ProxyReplayBuffer):
        raise ValueError(f"{path} must hold a ProxyReplayBuffer (a model-based run's)")
    return buffer


def recorded_starts(buffer: ProxyReplayBuffer) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    The rows of a one-env buffer whose start state was recorded, in the order they were added: each one's start
    simulator state (the previous row's ``sim_state``, that row not done), start observation (the previous row's next
    observation) and agent action (env units): (n, d_sim), (n, ds), (n, da).
    """
    if buffer.n_envs != 1:
        raise ValueError(f"the buffer must hold one env's rows, got {buffer.n_envs}")
    if "sim_state" not in buffer.extras:
        raise ValueError("the buffer has no simulator states (the run's buffer had store_sim_state=False)")
    stored = buffer.buffer_size if buffer.full else buffer.pos
    order = (buffer.pos + np.arange(stored)) % buffer.buffer_size if buffer.full else np.arange(stored)
    previous, rows = order[:-1], order[1:]
    kept = buffer.dones[previous, 0] == 0
    previous, rows = previous[kept], rows[kept]
    actions = buffer.unscale_action(buffer.actions[rows, 0])
    return buffer.extras["sim_state"][previous, 0], buffer.next_observations[previous, 0], actions


def replay(env: Any, sim_states: np.ndarray, actions: np.ndarray, seed: int) -> Transitions:
    """
    One step of ``env`` (an unwrapped confounded MuJoCo env) from each simulator state with its agent action, in order,
    the env's random stream seeded once with ``seed``: the transitions with their executed actions and proxies.
    """
    env.reset(seed=seed)
    obs, next_obs, applied, reward, proxy_w, proxy_z, terminated = ([] for _ in range(7))
    for sim_state, action in zip(sim_states, actions, strict=True):
        obs.append(env.set_sim_state(sim_state))
        step_obs, step_reward, step_terminated, _, info = env.step(action)
        next_obs.append(step_obs)
        reward.append(step_reward)
        terminated.append(step_terminated)
        applied.append(info["applied_action"])
        proxy_w.append(info["proxy_w"])
        proxy_z.append(info["proxy_z"])
    return Transitions.from_arrays(
        np.stack(obs),
        np.stack(applied),
        np.stack(next_obs),
        np.asarray(reward),
        np.stack(proxy_w),
        np.stack(proxy_z),
        np.asarray(terminated),
    )


def models_to_fit(
    confounded: Transitions, control: Transitions, model_kwargs: dict[str, Any], bridge_kwargs: dict[str, Any], seed: int
) -> dict[str, tuple[WorldModel, Transitions]]:
    """The four models of the module docstring by their ``--models`` names, unfitted, each with the rows it is fitted on."""
    obs_dim, action_dim = confounded.obs.shape[1], confounded.action.shape[1]
    proxy_w_dim, proxy_z_dim = confounded.proxy_w.shape[1], confounded.proxy_z.shape[1]
    return {
        "naive": (NaiveWorldModel(obs_dim, action_dim, **model_kwargs, seed=seed), confounded),
        "adjusted": (AdjustedWorldModel(obs_dim, action_dim, proxy_w_dim, **model_kwargs, seed=seed), confounded),
        "bridge": (
            BridgeWorldModel(obs_dim, action_dim, proxy_w_dim, proxy_z_dim, **{**model_kwargs, **bridge_kwargs}, seed=seed),
            confounded,
        ),
        "control": (NaiveWorldModel(obs_dim, action_dim, **model_kwargs, seed=seed), control),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_response_arguments(parser, models=False)
    parser.add_argument(
        "--bridge-kwargs", nargs="*", default=None, help=f"key:value on top of the Table-1 kwargs (default {BRIDGE_KWARGS})"
    )
    parser.add_argument("--max-gradient-steps", type=int, default=CPU_MODEL_KWARGS["max_gradient_steps"])
    parser.add_argument("--patience", type=int, default=CPU_MODEL_KWARGS["patience"])
    parser.add_argument("--models", nargs="+", choices=MODELS, default=list(MODELS), help="the models to fit")
    args = parser.parse_args()
    check_response_arguments(parser, args)
    if args.max_gradient_steps < 1 or args.patience < 1:
        parser.error("--max-gradient-steps and --patience must be >= 1")
    if len(set(args.models)) != len(args.models):
        parser.error(f"--models names a model twice: {args.models}")
    th.set_num_threads(1)
    try:
        env_kwargs = parse_key_values(args.env_kwargs, "--env-kwargs")
        if "independent_reflex" in env_kwargs:
            raise ValueError("--env-kwargs must be the run's confounded env's: the control sets independent_reflex itself")
        bridge_kwargs = (
            BRIDGE_KWARGS if args.bridge_kwargs is None else parse_key_values(args.bridge_kwargs, "--bridge-kwargs")
        )
        env: Any = gym.make(args.env, **env_kwargs).unwrapped
        control_env: Any = gym.make(args.env, **env_kwargs, independent_reflex=True).unwrapped
        sim_states, _, actions = recorded_starts(load_proxy_buffer(args.states[1]))
        confounded = replay(env, sim_states, actions, args.seed)
        control = replay(control_env, sim_states, actions, args.seed)
        model_kwargs = {**CPU_MODEL_KWARGS, "max_gradient_steps": args.max_gradient_steps, "patience": args.patience}
        try:
            models = models_to_fit(confounded, control, model_kwargs, bridge_kwargs, args.seed)
        except TypeError as error:  # a --bridge-kwargs key the bridge does not take
            raise ValueError(f"--bridge-kwargs: {error}") from error
        # the states, actions and truth of action_response.py (the replays use the envs' own seeded streams)
        problem = response_problem(env, args, np.random.default_rng(args.seed))
    except ValueError as error:
        parser.error(str(error))
    results: dict[str, dict[str, float]] = {"oracle": problem.oracle}
    for name in args.models:
        model, data = models[name]
        start = time.perf_counter()
        fit = model.fit(data)
        results[CONTROL if name == "control" else name] = {
            **score_model(model, problem),
            "fit_gradient_steps": float(fit["gradient_steps"]),
            "fit_seconds": time.perf_counter() - start,
        }
    results["oracle"]["replayed_rows"] = float(confounded.n_transitions)
    report(results, args)


if __name__ == "__main__":
    main()
