"""
The one-step predictive distribution that model rollouts sample, against the env's own do() draws, for world models
saved in agent checkpoints, at the same states and actions.

The states are the real next observations of the last ``--recent`` rows of one run's saved replay buffer (where that
run's rollouts start at its latest fits), the actions its policy's stochastic ones (as a rollout takes them;
``--deterministic-actions``: its mean actions, where the training loop's held-out k-step error is measured). At each
state the env's oracle draws ``--draws`` next observations and rewards under do(a) (kappa = 0, fresh U); each model
draws as many with ``world_model.sample`` (the MBPO host's step: a random elite's Gaussian for the naive model, the
bridge at one w ~ p(w | s) for the bridge, whatever its ``sample_residual_noise``); for a bridge, the uncertainty-aware
hosts' step (the bridge at one shared draw plus its held-out residual noise, which is MBPO's step with
``sample_residual_noise``) is scored as well, as ``<name>+residual``. Per model: the squared error of the
draws' mean (state in units of the buffer's per-dimension std, summed over dimensions then averaged over states;
reward raw), the draws' variance (the same units) beside the oracle's, the energy score of the state draws
(lower is better; the oracle against its own independent draws is the floor), and where the task terminates (Hopper)
the share of draws the task's termination function ends (a rollout row's done flag) and the mean over states of the
absolute difference between the model's and the oracle's termination probabilities (the floor: the oracle's two
halves of draws against each other).

    python benchmarks/rollout_spread.py --env ConfoundedHalfCheetah-v0 --env-kwargs reward_confounding:0.3 \
        --states RUN/rl_model_50000_steps.zip RUN/rl_model_replay_buffer_50000_steps.pkl \
        --model sac-mbpo-do=RUN/rl_model_50000_steps.zip --model sac-dpc=OTHER/rl_model_50000_steps.zip \
        --out results/policy/halfcheetah_60k_do/rollout_spread_seed0.json
"""

import argparse
import pickle
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th

import sb3_dpc  # noqa: F401 (registers the envs)
from sb3_dpc.algos import SACDPC
from sb3_dpc.buffers import ProxyReplayBuffer
from sb3_dpc.envs.termination import never
from sb3_dpc.utils import atomic_write_json, parse_key_values
from sb3_dpc.world_models.bridge import BridgeWorldModel

METRICS = ("state_mean_se", "state_var", "reward_mean_se", "reward_var", "energy_score")
TERMINATION_METRICS = ("terminated", "terminated_prob_ae")


def energy_score(draws: np.ndarray, truth: np.ndarray) -> float:
    """Mean over states of E|X - Y| - E|X - X'| / 2 for (M, n, d) model draws X (M even) and oracle draws Y."""
    half = draws.shape[0] // 2
    cross = np.linalg.norm(draws[:half, None] - truth[None, :half], axis=-1).mean()
    spread = np.linalg.norm(draws[:half, None] - draws[None, half : 2 * half], axis=-1).mean()
    return float(cross - 0.5 * spread)


def scores(
    obs: np.ndarray, reward: np.ndarray, true_obs: np.ndarray, true_reward: np.ndarray, scale: np.ndarray
) -> dict[str, float]:
    """The METRICS of (M, n, ds) / (M, n) draws against the oracle's draws of the same shapes."""
    obs, true_obs = obs / scale, true_obs / scale
    return {
        "state_mean_se": float(((obs.mean(0) - true_obs.mean(0)) ** 2).sum(-1).mean()),
        "state_var": float(obs.var(0).sum(-1).mean()),
        "reward_mean_se": float(((reward.mean(0) - true_reward.mean(0)) ** 2).mean()),
        "reward_var": float(reward.var(0).mean()),
        "energy_score": energy_score(obs, true_obs),
    }


def termination_scores(done: np.ndarray, true_done: np.ndarray) -> dict[str, float]:
    """The TERMINATION_METRICS of (M, n) done flags of model draws against the oracle's of the same shape."""
    return {
        "terminated": float(done.mean()),
        "terminated_prob_ae": float(np.abs(done.mean(0) - true_done.mean(0)).mean()),
    }


def oracle_scores(true_obs: np.ndarray, true_reward: np.ndarray, scale: np.ndarray) -> dict[str, float]:
    """
    The floors of :func:`scores`: a perfect model's, the oracle's draws against themselves. Its energy score pairs
    each half of the draws with the other; its mean errors are half the squared difference of the two halves' means,
    an unbiased estimate of what a perfect model's ``M`` draws score against ``M`` true ones (2 var / M).
    """
    half = true_obs.shape[0] // 2
    order = np.r_[half : 2 * half, 0:half]
    floor = scores(true_obs[order], true_reward[order], true_obs, true_reward, scale)
    halves = scores(true_obs[:half], true_reward[:half], true_obs[half : 2 * half], true_reward[half : 2 * half], scale)
    return floor | {key: halves[key] / 2 for key in ("state_mean_se", "reward_mean_se")}


def residual_draws(world_model: BridgeWorldModel, obs: np.ndarray, action: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The uncertainty-aware hosts' step (``rollouts.base.model_step``): a random elite's bridge at one draw plus noise."""
    mean, var = world_model.member_predictions(obs, action, rng, proxy_samples=1)
    members, rows = rng.integers(mean.shape[0], size=mean.shape[1]), np.arange(mean.shape[1])
    return mean[members, rows] + np.sqrt(var[members, rows]) * rng.standard_normal(mean.shape[1:])


def parse_models(entries: list[str]) -> dict[str, str]:
    """``NAME=AGENT_ZIP`` entries as {name: path}; names distinct, not 'oracle' and not ending in '+residual'."""
    models: dict[str, str] = {}
    for entry in entries:
        name, sep, path = entry.partition("=")
        if not sep or not name or not path:
            raise ValueError(f"--model takes NAME=AGENT_ZIP, got {entry!r}")
        if name in models or name == "oracle" or name.endswith("+residual"):
            raise ValueError(f"--model names must be distinct, not 'oracle' and not end in '+residual', got {name!r}")
        models[name] = path
    for path in models.values():
        if list(Path(path).parent.glob("**/*vecnormalize*.pkl")):
            raise ValueError(f"{path}: the run normalized its observations (VecNormalize), which this script does not undo")
    return models


def load_states(buffer_path: str, recent: int, n_states: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """
    ``n_states`` real next observations drawn from the newest ``recent`` rows of a saved one-env replay buffer of a
    model-based run, their simulator states, and the buffer's per-dimension std of the next observation (1 where a
    dimension is constant): (n, ds), (n, d_sim), (ds,).
    """
    with open(buffer_path, "rb") as file:
        buffer = pickle.load(file)
    if not isinstance(buffer, ProxyReplayBuffer) or buffer.n_envs != 1:
        raise ValueError(f"{buffer_path} must hold a one-env ProxyReplayBuffer (a model-based run's)")
    if "sim_state" not in buffer.extras:
        raise ValueError(f"{buffer_path} has no simulator states (the run's buffer had store_sim_state=False)")
    stored = buffer.buffer_size if buffer.full else buffer.pos
    if stored < recent:
        raise ValueError(f"{buffer_path} holds {stored} rows, fewer than --recent {recent}")
    newest = (buffer.pos - 1 - np.arange(recent)) % buffer.buffer_size  # a full buffer's newest rows end at pos
    rows = np.sort(rng.choice(newest, n_states, replace=False))
    std = buffer.next_observations[:stored, 0].std(axis=0)
    scale = np.where(std > 1e-8, std, 1.0)  # a constant dimension in raw units
    return buffer.next_observations[rows, 0], buffer.extras["sim_state"][rows, 0], scale


def add_state_arguments(parser: argparse.ArgumentParser, n_states: int, models: bool = True) -> None:
    """
    The arguments every checkpoint-states benchmark takes: the env, the states' run, the states and (``models``) the
    checkpoints whose world models are scored.
    """
    parser.add_argument("--env", required=True, help="the training env id, e.g. ConfoundedHopper-v0")
    parser.add_argument("--env-kwargs", nargs="*", default=[], help="key:value pairs, as the training run's")
    parser.add_argument("--states", nargs=2, required=True, metavar=("AGENT_ZIP", "BUFFER_PKL"))
    if models:
        parser.add_argument("--model", action="append", required=True, metavar="NAME=AGENT_ZIP")
    parser.add_argument("--n-states", type=int, default=n_states)
    parser.add_argument("--recent", type=int, default=5000)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_state_arguments(parser, n_states=200)
    parser.add_argument("--draws", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--deterministic-actions", action="store_true", help="the policy's mean actions")
    parser.add_argument("--out", required=True, help="JSON file")
    args = parser.parse_args()
    if args.draws < 2 or args.draws % 2 or args.n_states < 1 or args.recent < args.n_states:
        parser.error("--draws must be even and >= 2, --n-states >= 1 and --recent >= --n-states")
    th.set_num_threads(1)
    rng = np.random.default_rng(args.seed)
    try:
        models = parse_models(args.model)
        parse_models([f"states={args.states[0]}"])  # the states' run must not be normalized either
        obs, sim_states, scale = load_states(args.states[1], args.recent, args.n_states, rng)
    except ValueError as error:
        parser.error(str(error))
    action, _ = SACDPC.load(args.states[0], device="cpu").predict(obs, deterministic=args.deterministic_actions)

    env: Any = gym.make(args.env, **parse_key_values(args.env_kwargs, "--env-kwargs")).unwrapped
    truth = [
        env.interventional_samples(s, a[None], args.draws, seed=args.seed + i)
        for i, (s, a) in enumerate(zip(sim_states, action, strict=True))
    ]
    true_obs, true_reward = np.stack([o[:, 0] for o, _ in truth], 1), np.stack([r[:, 0] for _, r in truth], 1)
    results = {"oracle": oracle_scores(true_obs, true_reward, scale)}
    terminates = env.termination_fn is not never

    def done_of(draw_obs: np.ndarray) -> np.ndarray:
        """(M, n) the task's termination of (M, n, ds) draws from the states with the actions."""
        states, actions = np.broadcast_to(obs, draw_obs.shape), np.broadcast_to(action, (*draw_obs.shape[:2], action.shape[1]))
        return np.asarray(env.termination_fn(states, actions, draw_obs), dtype=bool)

    def score(draw_obs: np.ndarray, draw_reward: np.ndarray) -> dict[str, float]:
        """Every metric of (M, n, ds) / (M, n) model draws against the oracle's."""
        found = scores(draw_obs, draw_reward, true_obs, true_reward, scale)
        return found | (termination_scores(done_of(draw_obs), true_done) if terminates else {})

    if terminates:
        true_done, half = done_of(true_obs), args.draws // 2
        floor = termination_scores(true_done[:half], true_done[half:])["terminated_prob_ae"]
        results["oracle"] |= {"terminated": float(true_done.mean()), "terminated_prob_ae": floor}

    flat_obs = np.repeat(obs[None], args.draws, 0).reshape(-1, obs.shape[1])
    flat_action = np.repeat(action[None], args.draws, 0).reshape(-1, action.shape[1])
    for name, path in models.items():
        world_model = SACDPC.load(path, device="cpu").world_model
        if isinstance(world_model, BridgeWorldModel):
            world_model.sample_residual_noise = False  # the w draw alone; "+residual" below scores the noisy step
        model_rng = np.random.default_rng(args.seed + 1)
        draw_obs, draw_reward = world_model.sample(flat_obs, flat_action, model_rng)
        shape = (args.draws, args.n_states)
        results[name] = score(draw_obs.reshape(*shape, -1), draw_reward.reshape(shape))
        if isinstance(world_model, BridgeWorldModel):
            draws = residual_draws(world_model, flat_obs, flat_action, model_rng).reshape(*shape, -1)
            results[f"{name}+residual"] = score(draws[..., :-1], draws[..., -1])
    for name, values in results.items():
        keys = METRICS + (TERMINATION_METRICS if terminates else ())
        print(f"{name:>24}", " ".join(f"{key} {values[key]:.4f}" for key in keys))
    payload = {"args": vars(args), "results": results}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out, payload)


if __name__ == "__main__":
    main()
