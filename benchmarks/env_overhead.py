"""
Env steps/s of every confounded task against its plain gymnasium ``-v5`` task (the wrapper's overhead).

    python benchmarks/env_overhead.py --n-steps 5000 --out results/envs/overhead.md
"""

import argparse
import time

import gymnasium as gym
import numpy as np

import sb3_dpc  # noqa: F401
from sb3_dpc.envs import TASKS, env_id_for
from sb3_dpc.utils import atomic_write_text


def steps_per_second(env: gym.Env, n_steps: int, seed: int = 0) -> float:
    env.action_space.seed(seed)
    env.reset(seed=seed)
    actions = [env.action_space.sample() for _ in range(n_steps)]
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return n_steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n-steps", type=int, default=5000)
    parser.add_argument("--repeats", type=int, default=3, help="best of N timings per env")
    parser.add_argument("--out", default="results/envs/overhead.md")
    args = parser.parse_args()
    rows = []
    for task in TASKS:
        plain = max(steps_per_second(gym.make(f"{task}-v5"), args.n_steps) for _ in range(args.repeats))
        confounded = max(steps_per_second(gym.make(env_id_for(task)), args.n_steps) for _ in range(args.repeats))
        rows.append((task, plain, confounded))
        print(f"{task:24s} plain {plain:8.0f}/s  confounded {confounded:8.0f}/s  ratio {plain / confounded:.2f}")
    lines = [
        "# Env steps/s: confounded (default kwargs: paper structure, kappa = 1, actuated_velocity at the task's c) vs plain"
        " gymnasium -v5",
        "",
        f"Command: `python benchmarks/env_overhead.py --n-steps {args.n_steps} --out {args.out}` "
        f"(uniform random actions, best of {args.repeats}, one CPU core of this 2-core machine).",
        "",
        "| task | plain steps/s | confounded steps/s | slowdown |",
        "|---|---|---|---|",
    ]
    lines += [f"| {task} | {p:.0f} | {c:.0f} | {p / c:.2f}x |" for task, p, c in rows]
    lines.append(f"\nMean slowdown: {np.mean([p / c for _, p, c in rows]):.2f}x\n")
    atomic_write_text(args.out, "\n".join(lines))


if __name__ == "__main__":
    main()
