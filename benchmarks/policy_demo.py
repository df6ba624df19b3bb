"""
Policy-learning demonstration (seed appendix H.4.4 / Fig. 9): learning curves of the deployed return (kappa = 0)
for sac-dpc, sac-mbpo, sac-mbpo-oracle and sac on a confounded task with reward confounding.

    python benchmarks/policy_demo.py --task HalfCheetah --algos sac-dpc sac-mbpo sac-mbpo-oracle sac --seeds 0 1 2 \\
        --preset cpu --env-kwargs reward_confounding:0.3 --out results/policy

The grid runs through ``python -m sb3_dpc.sweep``'s runner (:func:`sb3_dpc.experiments.run_sweep`, Ray tasks one
CPU each; ``--workers 1``: in this process) in the sweep folder ``--log-folder``, resumable: finished runs are
skipped. Then ``summary.json`` (rows ``{"task", "algo", "seed", "timesteps", "deployed_return"}``, one per evaluation
point) and ``timing.json`` are rewritten from the sweep's rows, and ``learning_curves.csv``,
``learning_curves.png``, ``timing.md`` (wall clock per env step and its split) and the rliable report in
``<out>/rliable/<task>/`` (``report.md``, ``report.json``, figures; :mod:`sb3_dpc.experiments.report`) are rebuilt.
"""

import argparse
import json
import shlex
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from matplotlib.figure import Figure

from sb3_dpc.cli import positive_int
from sb3_dpc.experiments import run_sweep, train_cells
from sb3_dpc.experiments.grid import checkpoint_flags
from sb3_dpc.experiments.report import write_report
from sb3_dpc.hyperparams import allowed_keys
from sb3_dpc.utils import atomic_write_json, atomic_write_text, parse_key_values


def _read(path: Path) -> list[dict[str, Any]]:
    return json.loads(path.read_text()) if path.exists() else []


def write_reports(out: Path, command: str) -> None:
    """Rebuild the CSV, the PNG and the timing table from ``summary.json`` and ``timing.json``."""
    rows, timings = _read(out / "summary.json"), _read(out / "timing.json")
    curves: dict[tuple[str, str], dict[int, list[float]]] = defaultdict(lambda: defaultdict(list))
    for row in rows:
        curves[(row["task"], row["algo"])][row["timesteps"]].append(row["deployed_return"])
    lines = ["task,algo,timesteps,mean_return,std_return,n_seeds"]
    fig = Figure(figsize=(7, 4))
    ax = fig.subplots()
    for (task, algo), by_step in sorted(curves.items()):
        steps = np.array(sorted(by_step))
        mean = np.array([np.mean(by_step[s]) for s in steps])
        std = np.array([np.std(by_step[s]) for s in steps])
        lines += [f"{task},{algo},{s},{m:.3f},{d:.3f},{len(by_step[s])}" for s, m, d in zip(steps, mean, std, strict=True)]
        name = algo if len({task for task, _ in curves}) == 1 else f"{task} {algo}"  # tasks on one plot: named
        ax.plot(steps, mean, label=f"{name} (n={len(by_step[steps[-1]])})")
        ax.fill_between(steps, mean - std, mean + std, alpha=0.15)
    ax.set_xlabel("env steps")
    ax.set_ylabel("deployed return (kappa = 0)")
    ax.set_title(", ".join(sorted({task for task, _ in curves})) + ": mean ± std over seeds")
    ax.legend()
    fig.tight_layout()
    atomic_write_text(out / "learning_curves.csv", "\n".join(lines) + "\n")
    fig.savefig(out / "learning_curves.tmp.png", dpi=120)
    (out / "learning_curves.tmp.png").replace(out / "learning_curves.png")
    table = [
        f"Command: `{command}`",
        "",
        "| task | algo | seeds | s per env step | model fit s | rollout s | rest (SAC updates, env, eval) s | model steps/s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    grouped: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for timing in timings:
        grouped[(timing["task"], timing["algo"])].append(timing)
    for (task, algo), group in sorted(grouped.items()):
        wall = np.mean([t["wall_seconds"] for t in group])
        fit = np.mean([t.get("model_fit_seconds", 0.0) for t in group])
        rollout = np.mean([t.get("rollout_seconds", 0.0) for t in group])
        per_step = np.mean([t["wall_seconds"] / t["n_timesteps"] for t in group])
        speed = [t["rollout_transitions"] / t["rollout_seconds"] for t in group if t.get("rollout_seconds")]
        speed_text = f"{np.mean(speed):.0f}" if speed else "–"
        table.append(
            f"| {task} | {algo} | {len(group)} | {per_step * 1000:.1f} ms | {fit:.0f} | {rollout:.0f} | "
            f"{wall - fit - rollout:.0f} | {speed_text} |"
        )
    atomic_write_text(out / "timing.md", "\n".join(table) + "\n")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="HalfCheetah")
    parser.add_argument("--algos", nargs="+", default=["sac-dpc", "sac-mbpo", "sac-mbpo-oracle", "sac"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--preset", default="cpu", choices=("full", "cpu"))
    parser.add_argument("-n", "--n-timesteps", type=int, default=None)
    parser.add_argument("--eval-freq", type=int, default=None)
    parser.add_argument("--eval-episodes", type=int, default=None)
    parser.add_argument("--env-kwargs", nargs="*", default=["reward_confounding:0.3"])
    parser.add_argument("-params", "--hyperparams", dest="params", nargs="*", default=[], help="overrides for every algo")
    parser.add_argument("--log-folder", default=None, help="the sweep folder (default logs/policy_demo/<task>)")
    parser.add_argument("--workers", type=int, default=None, help="runs at a time (default: all cores; 1: no Ray)")
    parser.add_argument("--max-cells", type=positive_int, default=None, help="run at most N unfinished runs now")
    parser.add_argument("--out", default="results/policy")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--save-freq", type=positive_int, default=None, help="checkpoints every K env steps: interrupted runs continue"
    )
    parser.add_argument("--report-only", action="store_true", help="rebuild the CSV / PNG / timing from summary.json")
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    command = "python benchmarks/policy_demo.py " + shlex.join(sys.argv[1:])
    if not args.report_only:
        sweep = args.log_folder or f"logs/policy_demo/{args.task}"
        env_kwargs = parse_key_values(args.env_kwargs, "--env-kwargs")
        overrides = parse_key_values(args.params, "-params")
        # Model-based keys (world_model_kwargs, rollout_*, ...) only go to the algorithms that take them.
        unused = sorted(key for key in overrides if not any(key in allowed_keys(algo) for algo in args.algos))
        if unused:
            allowed = sorted(set().union(*(allowed_keys(algo) for algo in args.algos)))
            parser.error(f"-params {unused}: no algorithm of --algos takes them; allowed: {allowed}")
        algo_params = {algo: {k: v for k, v in overrides.items() if k in allowed_keys(algo)} for algo in args.algos}
        # seed-major: a share of the grid (--max-cells) has every algorithm at the same seeds
        cells = [
            cell
            for seed in args.seeds
            for cell in train_cells(
                [args.task],
                args.algos,
                [seed],
                env_kwargs=env_kwargs,
                algo_params=algo_params,
                preset=args.preset,
                n_timesteps=args.n_timesteps,
                eval_freq=args.eval_freq,
                eval_episodes=args.eval_episodes,
                run_flags=checkpoint_flags(args.save_freq),
                threads=args.threads,
            )  # fmt: skip
        ]
        ran = run_sweep(cells, sweep, workers=args.workers, command=command, max_cells=args.max_cells)
        rows = [row for row in ran if row["status"] == "done"]
        summary = [
            {"task": args.task, "algo": row["algo"], "seed": row["seed"], "timesteps": step, "deployed_return": value}
            for row in rows
            for step, value in zip(row["timesteps"], row["deployed_return"], strict=True)
        ]
        timing = [{"task": args.task, "algo": r["algo"], "seed": r["seed"], **r["timing"]} for r in rows]
        for name, new in (("summary.json", summary), ("timing.json", timing)):  # other tasks' rows stay
            atomic_write_json(out / name, [r for r in _read(out / name) if r["task"] != args.task] + new)
        rliable_out = str(out / "rliable" / args.task)  # one report per task: each task is its own sweep
        write_report(sweep, rliable_out, command="python -m sb3_dpc.report " + shlex.join([sweep, "--out", rliable_out]))
    write_reports(out, command)
    return 0


if __name__ == "__main__":
    sys.exit(main())
