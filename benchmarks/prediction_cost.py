"""
Cost per row of the world models' per-elite moments (``member_predictions``, what M2AC's and MACURA's rollouts call
every model step), for the naive, adjusted and bridge models at the cpu preset's size (5 members, 3 elites, 3 x 200)
on a rollout-sized batch, with one torch thread. The bridge and the adjusted model integrate w over
``n_proxy_samples`` (32) draws in ``predict``; the rollouts use ``proxy_samples = 1`` (one draw shared by the elites).

    python benchmarks/prediction_cost.py --out results/perf/prediction_cost.md

Works on another checkout (its ``member_predictions`` may lack ``proxy_samples``: then only the 32-draw row is
measured): ``PYTHONPATH=/tmp/landed python benchmarks/prediction_cost.py --label landed --out ...``.
"""

import argparse
import shlex
import sys
import time

import numpy as np
import torch as th

from sb3_dpc.data import collect
from sb3_dpc.model_error import make_env
from sb3_dpc.utils import atomic_write_text
from sb3_dpc.world_models import make_world_model

MODEL_KWARGS = {
    "ensemble_size": 5,
    "n_elites": 3,
    "hidden_sizes": [200, 200, 200],
    "weight_decays": [2.5e-5, 5e-5, 7.5e-5, 1e-4],
}


def seconds_per_call(call, repeats: int) -> float:
    call()
    start = time.perf_counter()
    for _ in range(repeats):
        call()
    return (time.perf_counter() - start) / repeats


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="Hopper")
    parser.add_argument("--rows", type=int, default=5000, help="rows per call (the cpu preset's rollout batch)")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--label", default="new")
    parser.add_argument("--out", default="results/perf/prediction_cost.md")
    args = parser.parse_args()
    th.set_num_threads(1)
    data = collect(make_env(args.task, "paper", 200, {}), 2000, seed=0).transitions
    obs, action = data.obs[: args.rows], data.action[: args.rows]
    obs = np.resize(obs, (args.rows, obs.shape[1])).astype(np.float32)
    action = np.resize(action, (args.rows, action.shape[1])).astype(np.float32)
    timings: dict[str, float] = {}
    for name in ("naive", "adjusted", "dpc"):
        model = make_world_model(name, obs.shape[1], action.shape[1], data.proxy_w.shape[1], seed=0, **MODEL_KWARGS)
        model.fit(data, max_gradient_steps=20)
        rng = np.random.default_rng(0)
        if name == "naive":
            timings["naive"] = seconds_per_call(lambda m=model, g=rng: m.member_predictions(obs, action, g), args.repeats)
            continue
        timings[f"{name}, 32 draws"] = seconds_per_call(
            lambda m=model, g=rng: m.member_predictions(obs, action, g), args.repeats
        )
        try:
            one = seconds_per_call(lambda m=model, g=rng: m.member_predictions(obs, action, g, proxy_samples=1), args.repeats)
        except TypeError:  # a checkout whose member_predictions has no proxy_samples
            continue
        timings[f"{name}, 1 shared draw (rollouts)"] = one
    lines = [
        f"# member_predictions per row ({args.label}): {args.task}, {args.rows} rows per call, 5 members / 3 elites, "
        "3 x 200, one thread",
        "",
        "Command: `python benchmarks/prediction_cost.py " + shlex.join(sys.argv[1:]) + "`",
        "",
        "| model | µs per row | / naive |",
        "|---|---|---|",
    ]
    for name, seconds in timings.items():
        lines.append(f"| {name} | {1e6 * seconds / args.rows:.2f} | {seconds / timings['naive']:.2f} |")
    print("\n".join(lines))
    atomic_write_text(args.out, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
