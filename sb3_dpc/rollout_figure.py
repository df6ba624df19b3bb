"""
One state coordinate over an open-loop rollout: the true env under do(A = a) against the naive and the bridge
model, with 95% bands over sampled rollouts (the seed's Fig. 4):

    python -m sb3_dpc.rollout_figure --task Hopper --n-steps 10000 --horizon 30 --coordinate 5 \\
        --out results/model_error/rollouts_hopper.png
"""

import argparse
import os
import sys

import numpy as np
import torch as th
from matplotlib.figure import Figure

from sb3_dpc.data import collect
from sb3_dpc.envs.confounding import CONFOUNDING_STRUCTURES
from sb3_dpc.evaluation import sampled_rollouts
from sb3_dpc.model_error import make_env
from sb3_dpc.utils import parse_key_values
from sb3_dpc.world_models import make_world_model


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="Hopper")
    parser.add_argument("--confounding", default="paper", choices=CONFOUNDING_STRUCTURES)
    parser.add_argument("--n-steps", type=int, default=10000, help="real env steps to fit on")
    parser.add_argument("--horizon", type=int, default=30)
    parser.add_argument("--coordinate", type=int, default=5, help="observation index to plot")
    parser.add_argument("--rollouts", type=int, default=50)
    parser.add_argument("--episode-length", type=int, default=200)
    parser.add_argument("--model-kwargs", nargs="*", default=[], help="kwargs for both models, as key:value")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="results/model_error/rollouts.png")
    args = parser.parse_args(argv)
    try:
        model_kwargs = parse_key_values(args.model_kwargs, "--model-kwargs")
    except ValueError as error:
        parser.error(str(error))
    th.set_num_threads(1)
    env = make_env(args.task, args.confounding, args.episode_length, {})
    if not 0 <= args.coordinate < env.observation_space.shape[0]:
        parser.error(f"--coordinate must be in [0, {env.observation_space.shape[0]}), got {args.coordinate}")
    data = collect(env, args.n_steps, args.seed).transitions
    held_out = collect(make_env(args.task, args.confounding, args.episode_length, {}), args.episode_length, args.seed + 1)
    start = held_out.start_indices(args.horizon)[0]
    actions = held_out.action_sequences(np.array([start]), args.horizon)[0]
    truth, _ = env.unwrapped.interventional_samples(held_out.sim_state[start], actions, args.rollouts, seed=args.seed)
    curves = {"true env, do(a)": truth}
    for label, name in (("naive (confounded MBPO)", "naive"), ("bridge (DPC)", "dpc")):
        model = make_world_model(
            name, data.obs.shape[1], data.action.shape[1], data.proxy_w.shape[1], seed=args.seed, **model_kwargs
        )
        model.fit(data)
        rollouts, _ = sampled_rollouts(
            model, held_out.transitions.obs[start][None], actions[None], args.rollouts, np.random.default_rng(args.seed)
        )
        curves[label] = rollouts[:, 0]
    fig = Figure(figsize=(7, 4))
    ax = fig.subplots()
    steps = np.arange(1, args.horizon + 1)
    for (label, rollouts), color in zip(curves.items(), ("black", "tab:red", "tab:blue"), strict=True):
        values = rollouts[:, :, args.coordinate]
        low, high = np.percentile(values, [2.5, 97.5], axis=0)
        ax.plot(steps, values.mean(axis=0), color=color, label=label)
        ax.fill_between(steps, low, high, color=color, alpha=0.15)
    ax.set_xlabel("rollout step")
    ax.set_ylabel(f"observation[{args.coordinate}]")
    ax.set_title(f"{args.task}, {args.confounding}: {args.rollouts} rollouts, 95% bands ({args.n_steps} steps of data)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(args.out + ".tmp.png", dpi=120)
    os.replace(args.out + ".tmp.png", args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
