"""
How each world model's one-step prediction responds to the action, against the env's do() truth, for world models
saved in agent checkpoints: the signal SAC learns from in model rollouts is how the predicted reward and next state
change with the action at a state, not their level there.

States as ``benchmarks/rollout_spread.py`` takes them (real next observations from the newest ``--recent`` rows of one
run's saved replay buffer, with their simulator states). At each state ``--actions`` actions: that run's policy's mean
action and ``--actions`` - 1 perturbations of it (Gaussian, std ``--action-noise`` in the action space's units, clipped
to its bounds). Truth: the mean of ``--mc-samples`` oracle draws under do(a) (kappa = 0, fresh U); a model's prediction:
``world_model.predict`` (the naive ensemble's mean, the bridge integrated over w ~ p(w | s)). Per model, for the reward
and for the next state (in units of the buffer's per-dimension std, summed over dimensions): the MSE over all (state,
action) pairs, and the action-driven part, after removing each state's mean over its actions from the truth and from
the prediction: its MSE, the slope of the prediction's on the truth's (1: the response's size is right; below 1 it is
damped) and their correlation. The oracle row reports the truth's action-driven variance and the variance of its
Monte-Carlo means (which the truth's action-driven variance includes, damping every model's slope a little).
``--fit-naive`` adds the naive model of Table 1's protocol (``sb3_dpc.model_error.CPU_MODEL_KWARGS``: the cpu preset's
5 x 3 x 200 ensemble, up to 1 500 gradient steps) fitted here on every real row of the states' buffer, as
``naive (buffer)``: the confounded regression on that run's own data.

    python benchmarks/action_response.py --env ConfoundedHopper-v0 --env-kwargs reward_confounding:0.3 \\
        --states RUN/rl_model_20000_steps.zip RUN/rl_model_replay_buffer_20000_steps.pkl \\
        --model sac-mbpo-do=DO_RUN/rl_model_20000_steps.zip --model sac-dpc=RUN/rl_model_20000_steps.zip \\
        --out results/policy/hopper_60k_residual_noise/action_response/seed1_20k_states_rn.json
"""

import argparse
import pickle
from pathlib import Path
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch as th

# the sibling script's states (run from the repository root)
from rollout_spread import add_state_arguments, load_states, parse_models

import sb3_dpc  # noqa: F401 (registers the envs)
from sb3_dpc.algos import SACDPC
from sb3_dpc.model_error import CPU_MODEL_KWARGS
from sb3_dpc.utils import atomic_write_json, parse_key_values
from sb3_dpc.world_models import NaiveWorldModel, WorldModel

CHANNELS = ("reward", "state")
NAIVE = "naive (buffer)"  # the name of --fit-naive's model


def response_scores(prediction: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """
    (n_states, n_actions, d) predictions against truths: the MSE (summed over d), and of their action-driven parts
    (each state's mean over its actions removed) the MSE, the pooled slope of prediction on truth and the correlation.
    """
    centred_prediction = prediction - prediction.mean(axis=1, keepdims=True)
    centred_truth = truth - truth.mean(axis=1, keepdims=True)
    cross, truth_square = (centred_prediction * centred_truth).sum(), (centred_truth**2).sum()
    prediction_square = (centred_prediction**2).sum()
    flat = prediction_square <= 1e-12 * truth_square  # no response to the action, up to rounding
    return {
        "mse": float(((prediction - truth) ** 2).sum(-1).mean()),
        "action_mse": float(((centred_prediction - centred_truth) ** 2).sum(-1).mean()),
        "action_slope": float(cross / truth_square),
        "action_corr": 0.0 if flat else float(cross / np.sqrt(truth_square * prediction_square)),
    }


def perturbed_actions(
    mean_action: np.ndarray, n_actions: int, noise: float, low: np.ndarray, high: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """(n, n_actions, da): each row's mean action first, then ``n_actions - 1`` Gaussian perturbations, clipped."""
    jitter = noise * rng.standard_normal((mean_action.shape[0], n_actions - 1, mean_action.shape[1]))
    perturbed = np.clip(mean_action[:, None] + jitter, low, high)
    return np.concatenate([mean_action[:, None], perturbed], axis=1).astype(np.float32)


def add_response_arguments(parser: argparse.ArgumentParser, models: bool = True) -> None:
    """The arguments of the states, actions and truth (shared with ``benchmarks/overlap_control.py``)."""
    add_state_arguments(parser, n_states=100, models=models)
    parser.add_argument("--actions", type=int, default=8, help="actions per state (the mean action and perturbations)")
    parser.add_argument("--action-noise", type=float, default=0.3)
    parser.add_argument("--mc-samples", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", required=True, help="JSON file")


def check_response_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    if args.n_states < 1 or args.recent < args.n_states or args.actions < 2 or args.mc_samples < 2:
        parser.error("--n-states must be >= 1, --recent >= --n-states, --actions >= 2 and --mc-samples >= 2")
    if not args.action_noise > 0:
        parser.error(f"--action-noise must be > 0, got {args.action_noise}")


class ResponseProblem(NamedTuple):
    """The states, their perturbed actions and the do() truth every model is scored against."""

    obs: np.ndarray  # (n, ds)
    actions: np.ndarray  # (n, k, da)
    scale: np.ndarray  # (ds,) the buffer's per-dimension std of the next observation
    truths: dict[str, np.ndarray]  # channel -> (n, k, d), the state in units of scale
    oracle: dict[str, float]  # the truth's action-driven and Monte-Carlo variances


def response_problem(env: Any, args: argparse.Namespace, rng: np.random.Generator) -> ResponseProblem:
    """
    The states of ``--states``, its policy's mean action and perturbations there, and the do() truth of each pair.

    :raises ValueError: if the states' run normalized its observations, or its buffer cannot give the states
    """
    parse_models([f"states={args.states[0]}"])  # the states' run must not be normalized
    obs, sim_states, scale = load_states(args.states[1], args.recent, args.n_states, rng)
    mean_action, _ = SACDPC.load(args.states[0], device="cpu").predict(obs, deterministic=True)
    actions = perturbed_actions(mean_action, args.actions, args.action_noise, env.action_space.low, env.action_space.high, rng)
    n, k = actions.shape[:2]
    true_obs, true_reward = np.empty((n, k, obs.shape[1])), np.empty((n, k, 1))
    mc_var = {"reward": 0.0, "state": 0.0}
    for i in range(n):
        for j in range(k):
            seed = int(rng.integers(2**31))
            draws_obs, draws_reward = env.interventional_samples(sim_states[i], actions[i, j][None], args.mc_samples, seed)
            true_obs[i, j], true_reward[i, j] = draws_obs[:, 0].mean(0) / scale, draws_reward[:, 0].mean()
            mc_var["state"] += (draws_obs[:, 0] / scale).var(0, ddof=1).sum() / args.mc_samples / (n * k)
            mc_var["reward"] += draws_reward[:, 0].var(ddof=1) / args.mc_samples / (n * k)
    truths = {"reward": true_reward, "state": true_obs}
    oracle = {
        f"{channel}_{key}": float(value)
        for channel, truth in truths.items()
        for key, value in (
            ("action_var", ((truth - truth.mean(axis=1, keepdims=True)) ** 2).sum(-1).mean()),
            ("mc_var", mc_var[channel]),
        )
    }
    return ResponseProblem(obs, actions, scale, truths, oracle)


def score_model(world_model: WorldModel, problem: ResponseProblem) -> dict[str, float]:
    """:func:`response_scores` of ``world_model.predict`` at every (state, action) pair, per channel."""
    n, k = problem.actions.shape[:2]
    flat_obs, flat_action = np.repeat(problem.obs, k, axis=0), problem.actions.reshape(n * k, -1)
    predicted_obs, predicted_reward = world_model.predict(flat_obs, flat_action)
    predictions = {"reward": predicted_reward.reshape(n, k, 1), "state": predicted_obs.reshape(n, k, -1) / problem.scale}
    return {
        f"{channel}_{key}": value
        for channel in CHANNELS
        for key, value in response_scores(predictions[channel], problem.truths[channel]).items()
    }


def report(results: dict[str, dict[str, float]], args: argparse.Namespace) -> None:
    """Print the rows and write them with the arguments to ``--out``."""
    for name, values in results.items():
        print(f"{name:>16}", " ".join(f"{key} {value:.4f}" for key, value in values.items()))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out, {"args": vars(args), "results": results})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_response_arguments(parser)
    parser.add_argument("--fit-naive", action="store_true", help="also score a naive model fitted on the states' buffer")
    args = parser.parse_args()
    check_response_arguments(parser, args)
    th.set_num_threads(1)
    rng = np.random.default_rng(args.seed)
    try:
        models = parse_models(args.model)
        if args.fit_naive and NAIVE in models:
            raise ValueError(f"--fit-naive scores its model as {NAIVE!r}: give the --model of that name another name")
        env: Any = gym.make(args.env, **parse_key_values(args.env_kwargs, "--env-kwargs")).unwrapped
        problem = response_problem(env, args, rng)
    except ValueError as error:
        parser.error(str(error))
    world_models = {name: SACDPC.load(path, device="cpu").world_model for name, path in models.items()}
    if args.fit_naive:
        with open(args.states[1], "rb") as file:
            data = pickle.load(file).real_transitions()
        naive = NaiveWorldModel(problem.obs.shape[1], problem.actions.shape[2], **CPU_MODEL_KWARGS, seed=args.seed)
        naive.fit(data)
        world_models[NAIVE] = naive
    results = {"oracle": problem.oracle}
    results.update({name: score_model(world_model, problem) for name, world_model in world_models.items()})
    report(results, args)


if __name__ == "__main__":
    main()
