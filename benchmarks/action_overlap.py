"""
How much of the executed action a run's confounder explains: the overlap that decides whether a model can tell the
action's effect from the confounder's.

For each run (an agent zip and its saved ``ProxyReplayBuffer``), on the buffer's last ``--recent`` rows: the agent's
own exploration noise (its recorded action minus its policy's mean action at the row's observation, the policy of the
zip), the executed reflex (the applied action minus the agent's action, clipping included), and the R² of the executed
action's deviation from the policy's mean on [1, z, tanh z] by least squares per action coordinate: the share of the
action's variation at a state that the action-inducing proxy Z, and so the confounder U, predicts. Where it is near 1
the action's variation is mostly the confounder's, and a model of the outcome learns the action's effect from the rest
only; an agent whose noise shrinks makes its data more confounded. Also the share of executed coordinates at the action
bounds (clipped).

    python benchmarks/action_overlap.py --run NAME RUN/rl_model_20000_steps.zip RUN/rl_model_replay_buffer_20000_steps.pkl \\
        [--run ...] --out results/policy/hopper_60k_residual_noise/overlap_control/action_overlap.json
"""

import argparse
import pickle
from pathlib import Path

import numpy as np
import torch as th

import sb3_dpc  # noqa: F401 (registers the envs)
from sb3_dpc.algos import SACDPC
from sb3_dpc.buffers import ProxyReplayBuffer
from sb3_dpc.utils import atomic_write_json


def action_overlap(agent: SACDPC, buffer: ProxyReplayBuffer, recent: int) -> dict[str, float]:
    """The statistics of the module docstring on the last ``recent`` rows of a one-env ``buffer``."""
    if buffer.n_envs != 1:
        raise ValueError(f"the buffer must hold one env's rows, got {buffer.n_envs}")
    stored = buffer.buffer_size if buffer.full else buffer.pos
    if stored < recent:
        raise ValueError(f"--recent {recent} is more than the buffer's {stored} rows")
    rows = (buffer.pos - recent + np.arange(recent)) % buffer.buffer_size
    obs = buffer.observations[rows, 0]
    agent_action = buffer.unscale_action(buffer.actions[rows, 0])
    applied, proxy_z = buffer.extras["applied_action"][rows, 0], buffer.extras["proxy_z"][rows, 0]
    mean_action, _ = agent.predict(obs, deterministic=True)
    deviation = applied - mean_action
    features = np.c_[np.ones(recent), proxy_z, np.tanh(proxy_z)]
    coefficients, *_ = np.linalg.lstsq(features, deviation, rcond=None)
    r2 = 1.0 - ((deviation - features @ coefficients) ** 2).mean(0) / deviation.var(0)
    bounds = np.maximum(np.abs(buffer.action_space.low), np.abs(buffer.action_space.high))
    return {
        "noise_std": float((agent_action - mean_action).std(0).mean()),
        "reflex_std": float((applied - agent_action).std(0).mean()),
        "z_r2": float(r2.mean()),
        "z_r2_min": float(r2.min()),
        "z_r2_max": float(r2.max()),
        "clipped": float((np.abs(applied) >= bounds - 1e-6).mean()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", nargs=3, action="append", required=True, metavar=("NAME", "AGENT_ZIP", "BUFFER_PKL"))
    parser.add_argument("--recent", type=int, default=5000, help="the buffer's last rows")
    parser.add_argument("--out", required=True, help="JSON file")
    args = parser.parse_args()
    if args.recent < 2:
        parser.error(f"--recent must be >= 2, got {args.recent}")
    names = [name for name, _, _ in args.run]
    if len(set(names)) != len(names):
        parser.error(f"--run names a run twice: {names}")
    th.set_num_threads(1)
    results = {}
    for name, agent_path, buffer_path in args.run:
        with open(buffer_path, "rb") as file:
            buffer = pickle.load(file)
        if not isinstance(buffer, ProxyReplayBuffer):
            parser.error(f"{buffer_path} must hold a ProxyReplayBuffer (a model-based run's)")
        try:
            results[name] = action_overlap(SACDPC.load(agent_path, device="cpu"), buffer, args.recent)
        except ValueError as error:
            parser.error(f"--run {name}: {error}")
        print(f"{name:>28}", " ".join(f"{key} {value:.3f}" for key, value in results[name].items()))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out, {"args": vars(args), "results": results})


if __name__ == "__main__":
    main()
