"""
The confounding gap each outcome channel leaves for the benchmark to see: the naive (confounded MBPO) and the
oracle (kappa = 0 data) models' 1-step interventional error at 10k rows, per channel and scale (issue: outcome
channel v2). Resumable: rows already in ``--json`` are skipped.

    python benchmarks/channel_error.py --channels actuated_velocity:0.25 actuated_velocity:0.5 velocity:1 \\
        --tasks Swimmer Hopper HalfCheetah Ant --json results/envs/channel_error.json
"""

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import torch as th

from sb3_dpc.model_error import CPU_MODEL_KWARGS, run_benchmark
from sb3_dpc.utils import atomic_write_json


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--channels", nargs="+", required=True, help="state_effect:c pairs")
    parser.add_argument("--tasks", nargs="+", default=["Swimmer", "Hopper", "HalfCheetah", "Ant"])
    parser.add_argument("--n-steps", type=int, default=10000)
    parser.add_argument("--seeds", type=int, default=1)
    parser.add_argument("--json", required=True)
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    path = Path(args.json)
    rows: list[dict[str, Any]] = json.loads(path.read_text()) if path.exists() else []
    done = {(r["state_effect"], r["state_confounding"], r["task"]) for r in rows}
    for text in args.channels:
        effect, _, scale = text.partition(":")
        for task in args.tasks:
            if (effect, float(scale), task) in done:
                continue
            env_kwargs = {"state_effect": effect, "state_confounding": float(scale)}
            new = run_benchmark(
                [task], ["paper"], [args.n_steps], [1], list(range(args.seeds)), ["naive", "oracle"], env_kwargs,
                {"naive": CPU_MODEL_KWARGS}, progress=False,
            )  # fmt: skip
            rows += [{**row, "state_effect": effect, "state_confounding": float(scale)} for row in new]
            atomic_write_json(path, rows)
            by_model = {r["model"]: r for r in new}
            print(
                f"{effect}:{scale} {task}: naive {by_model['naive']['mse']:.4f} [{by_model['naive']['mse_standardised']:.4f}] "
                f"oracle {by_model['oracle']['mse']:.4f} [{by_model['oracle']['mse_standardised']:.4f}]",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
