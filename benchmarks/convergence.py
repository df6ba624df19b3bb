"""
How many gradient steps do the world models need? (issue 10: the convergence benchmark behind the SB3 loop's
per-fit cap, ``model_fit_kwargs: {max_gradient_steps: 300}`` in ``zoo_configs/cpu``.)

    python benchmarks/convergence.py --tasks Hopper HalfCheetah --n-steps 1000 10000 --max-steps 3000 \\
        --seeds 3 --json results/model_error/convergence.json --markdown results/model_error/convergence.md

Each model (naive, adjusted, dpc at the CPU size of :data:`sb3_dpc.model_error.CPU_MODEL_KWARGS`, patience
effectively off) is fitted on the first n rows of the model-error benchmark's data in chunks: ``model.fit(data,
max_gradient_steps=chunk)`` again and again, each call continuing from the current weights, which is what the SB3
loop's :class:`~sb3_dpc.callbacks.DPCDynamicsCallback` does every ``model_train_freq`` env steps (there on a growing
buffer). After every chunk the script records the cumulative gradient steps, the cumulative rows seen (steps x the
model's batch size: 512 for the bridge, 256 for naive / adjusted), the fit's held-out loss, and the 1- and 5-step
interventional error (:func:`sb3_dpc.evaluation.kstep_error`, Monte-Carlo protocol, standardised units) against
the oracle on one fixed held-out set of start states per task (shared by every model, seed and checkpoint).
Resumable: curves already in ``--json`` are skipped; each finished curve is written at once.
"""

import argparse
import json
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

from sb3_dpc.data import CollectedData, collect
from sb3_dpc.evaluation import InterventionalTruth, interventional_truth, kstep_error
from sb3_dpc.model_error import CPU_MODEL_KWARGS, make_env
from sb3_dpc.utils import atomic_write_json, atomic_write_text
from sb3_dpc.world_models import make_world_model

MODELS = ("naive", "adjusted", "dpc")
HORIZON = 5
CONCLUSION = "## Conclusion"  # the report's hand-written section, kept when the tables are rewritten
EVAL_SEED = 10_000  # the held-out data and the oracle: one fixed set per task, whatever the data seed


def model_kwargs(patience: int) -> dict[str, Any]:
    """The CPU model size with no per-fit cap and patience (in epochs) out of reach."""
    kwargs = {**CPU_MODEL_KWARGS, "patience": patience}
    kwargs.pop("max_gradient_steps")
    return kwargs


def build_truth(task: str, args: argparse.Namespace) -> tuple[InterventionalTruth, np.ndarray]:
    """The fixed held-out start states of ``task``, the oracle's interventional means and the per-coordinate std."""
    env = make_env(task, "paper", args.episode_length, {})
    held_out = collect(env, args.eval_steps, EVAL_SEED)
    truth = interventional_truth(env, held_out, HORIZON, args.n_starts, args.mc_samples, EVAL_SEED)
    return truth, held_out.transitions.next_obs.std(axis=0)


def run_curve(
    task: str,
    model_name: str,
    data: CollectedData,
    n: int,
    seed: int,
    max_steps: int,
    truth: InterventionalTruth,
    obs_std: np.ndarray,
    args: argparse.Namespace,
) -> dict[str, Any]:
    """Fit one model in chunks up to ``max_steps`` gradient steps, evaluating after every chunk."""
    source = data.transitions.index(slice(0, n))
    obs_dim, action_dim = source.obs.shape[1], source.action.shape[1]
    model = make_world_model(
        model_name, obs_dim, action_dim, source.proxy_w.shape[1], seed=seed, **model_kwargs(args.patience)
    )
    points: list[dict[str, Any]] = []
    steps = 0
    while steps < max_steps:
        start = time.perf_counter()
        stats = model.fit(source, max_gradient_steps=min(args.chunk, max_steps - steps))
        fit_seconds = time.perf_counter() - start
        steps += int(stats["gradient_steps"])
        start = time.perf_counter()
        error = kstep_error(model, truth, "monte_carlo", args.rollouts, seed + 20_000, obs_std)
        points.append(
            {
                "gradient_steps": steps,
                "rows_seen": steps * min(model.batch_size, int(stats["n_train"])),
                "epochs": int(stats["epochs"]),
                "holdout_loss": float(stats["holdout_loss"]),
                "train_loss": float(stats["train_loss"]),
                "mse_standardised": [float(v) for v in error.mse_standardised],
                "floor_standardised": [float(v) for v in error.floor_standardised],
                "mse": [float(v) for v in error.mse],
                "reward_mse": [float(v) for v in error.reward_mse],
                "fit_seconds": fit_seconds,
                "eval_seconds": time.perf_counter() - start,
            }
        )
    return {
        "task": task,
        "confounding": "paper",
        "model": model_name,
        "n_steps": int(n),
        "seed": int(seed),
        "batch_size": int(model.batch_size),
        "chunk": int(args.chunk),
        "patience": int(args.patience),
        "model_kwargs": {k: v for k, v in model_kwargs(args.patience).items()},
        "warm_start_steps": int(getattr(model, "warm_start_steps", 0)),
        "protocol": "monte_carlo",
        "n_rollouts": int(args.rollouts),
        "n_starts": len(truth.start_obs),
        "mc_samples": int(args.mc_samples),
        "points": points,
    }


# ------------------------------------------------------------------------------------------------------------
# the report
def mean_curve(curves: list[dict[str, Any]], horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Checkpoints common to all seeds and the seed-mean standardised error at ``horizon`` there."""
    common = sorted(set.intersection(*({p["gradient_steps"] for p in c["points"]} for c in curves)))
    values = np.array(
        [
            [next(p for p in c["points"] if p["gradient_steps"] == s)["mse_standardised"][horizon - 1] for s in common]
            for c in curves
        ]
    )
    return np.array(common), values.mean(axis=0)


def steps_to_within(steps: np.ndarray, errors: np.ndarray, tolerance: float = 0.05) -> tuple[int, float]:
    """The first checkpoint whose error is within ``tolerance`` of the curve's best, and that best."""
    best = float(errors.min())
    return int(steps[np.argmax(errors <= (1 + tolerance) * best)]), best


def shown_steps(steps: np.ndarray) -> list[int]:
    """The checkpoints a table shows: 100, 200, 300, 500, 700, then every 500."""
    wanted = {100, 200, 300, 500, 700} | set(range(1000, int(steps.max()) + 1, 500))
    return [int(s) for s in steps if s in wanted]


def markdown_report(curves: list[dict[str, Any]], command: str, conclusion: str = "") -> str:
    """The tables of ``curves``, then ``conclusion`` (the hand-written section an earlier report ended with)."""
    lines = [
        "# Convergence of the world models: interventional error against gradient steps",
        "",
        f"Command: `{command}`",
        "",
        "Each model is fitted in chunks of "
        f"{curves[0]['chunk']} gradient steps (`model.fit(data, max_gradient_steps={curves[0]['chunk']})` repeated, each "
        "call continuing from the current weights, a fresh held-out split per call and the per-member best-snapshot "
        "restore of each call: what the SB3 loop's `DPCDynamicsCallback` does at every refit), here on a fixed buffer "
        "of n rows. Model size: 5 members, 3 elites, 3 × 200, MBPO's weight decays, patience "
        f"{curves[0]['patience']} epochs (off); the bridge with its default warm start "
        f"({max(c['warm_start_steps'] for c in curves)} steps of the (s, a, w) regression before the moment loss) and "
        "batch 512, naive and adjusted batch 256 (rows seen = steps × batch). Error: `kstep_error`, Monte-Carlo "
        f"protocol ({curves[0]['n_rollouts']} model rollouts, oracle mean over {curves[0]['mc_samples']} simulator "
        f"copies) from one fixed set of {curves[0]['n_starts']} held-out start states per task, mean squared error in "
        "standardised units (each coordinate divided by its std in the held-out data), mean over seeds "
        f"({', '.join(str(s) for s in sorted({c['seed'] for c in curves}))}). Default env (`confounding=paper`, the "
        "model-error benchmark's env: termination off, 200-step episodes).",
        "",
    ]
    cells = list(dict.fromkeys((c["task"], c["n_steps"]) for c in curves))
    summary = []
    for task, n in cells:
        group = {m: [c for c in curves if (c["task"], c["n_steps"], c["model"]) == (task, n, m)] for m in MODELS}
        group = {m: g for m, g in group.items() if g}
        lines += [f"## {task}, n = {n} rows", ""]
        means = {m: {h: mean_curve(g, h) for h in (1, HORIZON)} for m, g in group.items()}
        steps = max((means[m][1][0] for m in means), key=len)
        header = " | ".join(f"{m} 1-step" for m in group) + " | " + " | ".join(f"{m} {HORIZON}-step" for m in group)
        batches = " / ".join(f"{m} ×{g[0]['batch_size']}" for m, g in group.items())
        lines += [f"| gradient steps | rows seen ({batches}) | {header} |", "|---|---|" + "---|" * (2 * len(group))]
        for s in shown_steps(steps):
            row = [" / ".join(f"{s * g[0]['batch_size'] / 1000:g}k" for g in group.values())]
            for h in (1, HORIZON):
                for m in group:
                    s_m, e_m = means[m][h]
                    row.append(f"{e_m[list(s_m).index(s)]:.4f}" if s in s_m else "–")
            lines.append(f"| {s} | " + " | ".join(row) + " |")
        floor = np.mean([c["points"][-1]["floor_standardised"][0] for g in group.values() for c in g])
        lines += ["", f"Monte-Carlo floor of a perfect model at 1 step: {floor:.4f}.", ""]
        for m, g in group.items():
            for h in (1, HORIZON):
                s_m, e_m = means[m][h]
                at, best = steps_to_within(s_m, e_m)
                per_seed = [steps_to_within(*mean_curve([c], h))[0] for c in g]
                at300 = e_m[list(s_m).index(300)] if 300 in s_m else float("nan")
                summary.append(
                    (task, n, m, h, best, int(s_m[np.argmin(e_m)]), at, at * g[0]["batch_size"], per_seed, at300, e_m[-1])
                )
    lines += [
        "## Steps to within 5 % of the best error",
        "",
        "Best = the lowest seed-mean error over the checkpoints; 'within 5 %' = the first checkpoint whose seed-mean "
        "error is ≤ 1.05 × best (per seed in brackets, each against its own best); rows seen = steps × batch size.",
        "",
        "| task | n | model | horizon | best error (at step) | steps to within 5 % (per seed) | rows seen "
        "| error at 300 steps | error at the last step |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for task, n, m, h, best, best_at, at, rows, per_seed, at300, last in summary:
        lines.append(
            f"| {task} | {n} | {m} | {h} | {best:.4f} ({best_at}) | {at} ({', '.join(map(str, per_seed))}) | {rows} | "
            f"{at300:.4f} | {last:.4f} |"
        )
    lines += ["", "## Held-out loss of the fits (mean over seeds; the bridge's is its MMR U-statistic, naive's NLL)", ""]
    lines += ["| task | n | model | " + " | ".join(f"step {s}" for s in (100, 300, 500, 1000, 2000, 3000)) + " |"]
    lines += ["|---|---|---|" + "---|" * 6]
    for task, n in cells:
        for m in MODELS:
            g = [c for c in curves if (c["task"], c["n_steps"], c["model"]) == (task, n, m)]
            if not g:
                continue
            text = []
            for s in (100, 300, 500, 1000, 2000, 3000):
                values = [p["holdout_loss"] for c in g for p in c["points"] if p["gradient_steps"] == s]
                text.append(f"{np.mean(values):.4g}" if len(values) == len(g) else "–")
            lines.append(f"| {task} | {n} | {m} | " + " | ".join(text) + " |")
    seconds = {}
    for c in curves:
        key = (c["n_steps"], c["model"])
        seconds.setdefault(key, []).append(sum(p["fit_seconds"] for p in c["points"]) / c["points"][-1]["gradient_steps"])
    lines += ["", "Fit seconds per gradient step (one CPU thread, both tasks and seeds): "]
    lines[-1] += ", ".join(f"{m} n={n}: {1000 * np.mean(v):.1f} ms" for (n, m), v in sorted(seconds.items())) + "."
    return "\n".join(lines) + "\n" + (f"\n{conclusion.strip()}\n" if conclusion.strip() else "")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=["Hopper", "HalfCheetah"])
    parser.add_argument("--n-steps", nargs="+", type=int, default=[1000, 10000])
    parser.add_argument("--max-steps", nargs="+", type=int, default=[3000], help="cumulative gradient steps per n")
    parser.add_argument("--models", nargs="+", default=list(MODELS), choices=MODELS)
    parser.add_argument("--seeds", nargs="+", type=int, default=[2], help="number of seeds (0 .. N-1) per n, or one for all")
    parser.add_argument("--chunk", type=int, default=100, help="gradient steps per fit call")
    parser.add_argument("--patience", type=int, default=10**6, help="patience in epochs (default: off)")
    parser.add_argument("--n-starts", type=int, default=100)
    parser.add_argument("--mc-samples", type=int, default=50)
    parser.add_argument("--rollouts", type=int, default=32)
    parser.add_argument("--episode-length", type=int, default=200)
    parser.add_argument("--eval-steps", type=int, default=2000)
    parser.add_argument("--json", required=True)
    parser.add_argument("--markdown", required=True)
    parser.add_argument("--report-only", action="store_true", help="rewrite the markdown from --json and stop")
    args = parser.parse_args(argv)
    for flag in ("max_steps", "seeds"):
        if len(getattr(args, flag)) not in (1, len(args.n_steps)):
            parser.error(f"--{flag.replace('_', '-')} takes one value or one per --n-steps")

    def per_n(values: list[int]) -> dict[int, int]:
        return dict(zip(args.n_steps, values * len(args.n_steps) if len(values) == 1 else values, strict=True))

    max_steps, n_seeds = per_n(args.max_steps), per_n(args.seeds)
    th.set_num_threads(1)
    command = "python benchmarks/convergence.py " + shlex.join(sys.argv[1:] if argv is None else argv)
    path = Path(args.json)
    curves: list[dict[str, Any]] = json.loads(path.read_text()) if path.exists() else []
    if not args.report_only:
        done = {(c["task"], c["n_steps"], c["model"], c["seed"]) for c in curves}
        truths: dict[str, tuple[InterventionalTruth, np.ndarray]] = {}
        datasets: dict[tuple[str, int], CollectedData] = {}
        for n in sorted(args.n_steps):  # the cheap cells first
            for seed in range(n_seeds[n]):
                for task in args.tasks:
                    for model_name in args.models:
                        if (task, n, model_name, seed) in done:
                            continue
                        if task not in truths:
                            truths[task] = build_truth(task, args)
                        if (task, seed) not in datasets:
                            env = make_env(task, "paper", args.episode_length, {})
                            datasets[task, seed] = collect(env, max(args.n_steps), seed)
                        start = time.perf_counter()
                        curve = run_curve(task, model_name, datasets[task, seed], n, seed, max_steps[n], *truths[task], args)
                        curves.append(curve)
                        atomic_write_json(path, curves)
                        errors = " ".join(f"{p['mse_standardised'][0]:.3f}" for p in curve["points"][2::5])
                        print(
                            f"{task} n={n} {model_name} seed={seed}: {time.perf_counter() - start:.0f} s; 1-step error at "
                            f"300, 800, ...: {errors}",
                            flush=True,
                        )
    if curves:
        # keep the hand-written conclusion of an earlier report (from its CONCLUSION heading to the end)
        previous = Path(args.markdown).read_text() if Path(args.markdown).exists() else ""
        conclusion = previous[previous.index(CONCLUSION) :] if CONCLUSION in previous else ""
        atomic_write_text(args.markdown, markdown_report(curves, command, conclusion))
    return 0


if __name__ == "__main__":
    sys.exit(main())
