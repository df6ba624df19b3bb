"""
Fit cost of the bridge model against the naive MBPO ensemble on the same data, epochs and ensemble size
(MBPO's 7 members, 4 x 200): seconds per epoch and per 10k transitions.

    python benchmarks/fit_cost.py --tasks Hopper Ant --n-steps 10000 30000 --epochs 5 --out results/model_error/fit_cost.md

With ``--repeats R`` each (task, rows) cell fits both models R times, alternating which goes first, and reports the
median seconds, the median of the R per-repeat ratios and their range: one fit pair is as noisy as the ratio's
target (a neighbour's load or the first fit's cold caches move it by 10 %).
"""

import argparse
import shlex
import statistics
import sys
import time
from collections.abc import Callable
from functools import partial

import torch as th

from sb3_dpc.data import collect
from sb3_dpc.model_error import make_env
from sb3_dpc.utils import atomic_write_text, machine
from sb3_dpc.world_models import make_world_model

MODELS = ("naive", "dpc")
HEADER = "| task | rows | naive s | bridge s | {ratio} | naive s per 10k rows per epoch | bridge s per 10k rows per epoch |"


def fit_seconds(name: str, data, n: int, epochs: int) -> float:
    model = make_world_model(name, data.obs.shape[1], data.action.shape[1], data.proxy_w.shape[1], seed=0, patience=10**6)
    start = time.perf_counter()
    model.fit(data.index(slice(0, n)), max_epochs=epochs)
    return time.perf_counter() - start


def time_pairs(fit: Callable[[str], float], repeats: int) -> dict[str, list[float]]:
    """Seconds of ``repeats`` fits of each model, pair i in the order naive, dpc when i is even and dpc, naive when odd."""
    runs: dict[str, list[float]] = {name: [] for name in MODELS}
    for repeat in range(repeats):
        for name in MODELS if repeat % 2 == 0 else MODELS[::-1]:
            runs[name].append(fit(name))
    return runs


def summarize(runs: dict[str, list[float]]) -> tuple[dict[str, float], list[float]]:
    """Median seconds per model and the bridge / naive ratio of each pair."""
    return {name: statistics.median(values) for name, values in runs.items()}, [
        dpc / naive for naive, dpc in zip(runs["naive"], runs["dpc"], strict=True)
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=["Hopper", "Ant"])
    parser.add_argument("--n-steps", nargs="+", type=int, default=[10000, 30000])
    parser.add_argument("--epochs", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=1, help="fit pairs per cell, alternating the order (default 1)")
    parser.add_argument("--out", default="results/model_error/fit_cost.md")
    args = parser.parse_args()
    if args.repeats < 1:
        parser.error(f"--repeats must be at least 1, got {args.repeats}")
    th.set_num_threads(1)
    lines = [
        "# Fit cost: bridge vs naive, same data, epochs and ensemble (7 members, 5 elites, 4 x 200, one CPU thread)",
        "",
        "Command: `python benchmarks/fit_cost.py " + shlex.join(sys.argv[1:]) + "`",
        "",
        "Machine: {cpu}, {cores} cores, torch {torch}".format(**machine()),
        "",
    ]
    if args.repeats == 1:
        lines += [
            HEADER.format(ratio="ratio"),
            "|---|---|---|---|---|---|---|",
        ]
    else:
        lines += [
            f"{args.repeats} fit pairs per cell, the first model alternating; seconds are medians, the ratio the median "
            "of the per-pair ratios [their range].",
            "",
            HEADER.format(ratio="ratio [range]"),
            "|---|---|---|---|---|---|---|",
        ]
    for task in args.tasks:
        env = make_env(task, "paper", 200, {})
        data = collect(env, max(args.n_steps), seed=0).transitions
        for n in args.n_steps:
            runs = time_pairs(partial(fit_seconds, data=data, n=n, epochs=args.epochs), args.repeats)
            seconds, ratios = summarize(runs)
            per = {name: s / args.epochs / (n / 10_000) for name, s in seconds.items()}
            ratio = f"{statistics.median(ratios):.2f}"
            if args.repeats > 1:
                ratio += f" [{min(ratios):.2f}, {max(ratios):.2f}]"
            lines.append(
                f"| {task} | {n} | {seconds['naive']:.1f} | {seconds['dpc']:.1f} | {ratio} | "
                f"{per['naive']:.2f} | {per['dpc']:.2f} |"
            )
            print(lines[-1], flush=True)
    atomic_write_text(args.out, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
