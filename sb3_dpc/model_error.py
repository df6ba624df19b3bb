"""
The k-step interventional model-error benchmark (DESIGN.md §5; seed Tables 1, 4-6):

    python -m sb3_dpc.model_error --task Hopper --confounding paper --n-steps 1000 10000 20000 30000 \\
        --horizons 1 5 10 15 --seeds 5 --models naive dpc oracle --json out.json --markdown out.md

For each task, structure and seed: collect real data with a uniform random behaviour policy through the hidden
reflex, fit each model on the first n steps, and compare its open-loop interventional rollout with the env
oracle from held-out start states. ``naive`` is the MBPO ensemble on the confounded data, ``adjusted`` the same
learner on (s, a, w) with w integrated over p(w | s) (backdoor adjustment treating W as U), ``dpc`` the bridge
model, ``oracle`` the MBPO ensemble on data whose reflex is driven by an independent copy of U (``independent_reflex``: the
confounded data's action distribution and coverage without the confounding; the floor). The base tasks' termination is
switched off (``terminate_when_unhealthy=False``) so that every horizon has a truth.
"""

import argparse
import json
import shlex
import sys
import time
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from tqdm import tqdm

import sb3_dpc  # noqa: F401  (registers the envs)
from sb3_dpc.cli import int_at_least, positive_int
from sb3_dpc.data import Policy, collect
from sb3_dpc.envs.confounding import CONFOUNDING_STRUCTURES
from sb3_dpc.envs.registration import resolve_env_id
from sb3_dpc.evaluation import PROTOCOLS, interventional_truth, kstep_error
from sb3_dpc.utils import atomic_write_json, atomic_write_text, parse_key_values
from sb3_dpc.world_models import make_world_model

MODELS: tuple[str, ...] = ("naive", "adjusted", "dpc", "oracle")
#: the CPU scale of the model-error results (results/README.md): MBPO's ensemble, smaller and capped
CPU_MODEL_KWARGS: dict[str, Any] = {
    "ensemble_size": 5,
    "n_elites": 3,
    "hidden_sizes": [200, 200, 200],
    "weight_decays": [2.5e-5, 5e-5, 7.5e-5, 1e-4],
    "max_gradient_steps": 1500,
    "patience": 10,
}
_HAS_HEALTH_TERMINATION = ("Hopper", "Walker2d", "Ant")


def make_env(task: str, confounding: str, episode_length: int, env_kwargs: dict[str, Any], **overrides: Any) -> gym.Env:
    """The benchmark's env: termination off where the task has it, ``episode_length`` steps per episode."""
    kwargs = {"confounding": confounding, **env_kwargs, **overrides}
    if task in _HAS_HEALTH_TERMINATION:
        kwargs.setdefault("terminate_when_unhealthy", False)
    return gym.make(resolve_env_id(task), max_episode_steps=episode_length, **kwargs)


#: the columns that name one row of the benchmark (one model's error at one cell, size, horizon and seed)
ROW_KEY = ("task", "confounding", "model", "n_steps", "horizon", "seed")


def _model_spec(
    model_name: str, model_kwargs: dict[str, dict[str, Any]], variants: dict[str, tuple[str, dict[str, Any]]]
) -> tuple[str, dict[str, Any]]:
    """The world model kind and constructor kwargs of one of the benchmark's models (see :func:`run_benchmark`)."""
    kind, extra = variants.get(model_name, ("naive" if model_name == "oracle" else model_name, {}))
    kwargs = model_kwargs.get(kind, {})
    if kind == "adjusted":
        kwargs = {**model_kwargs.get("naive", {}), **kwargs}
    return kind, {**kwargs, **extra}


def check_benchmark(
    tasks: Sequence[str],
    confoundings: Sequence[str],
    seeds: Sequence[int],
    n_steps: Sequence[int],
    horizons: Sequence[int],
    models: Sequence[str] = MODELS,
    env_kwargs: dict[str, Any] | None = None,
    model_kwargs: dict[str, dict[str, Any]] | None = None,
    protocol: str = "monte_carlo",
    episode_length: int = 200,
    variants: dict[str, tuple[str, dict[str, Any]]] | None = None,
    **_: Any,
) -> None:
    """
    Check a benchmark grid before anything is collected: names, duplicates, and each task's env and each model built
    once with the given kwargs (the arguments as :func:`run_benchmark`'s; others are ignored).

    :raises ValueError: bad input, named with what is allowed
    """
    env_kwargs, model_kwargs, variants = env_kwargs or {}, model_kwargs or {}, variants or {}
    for label, (kind, _) in variants.items():
        if label in MODELS or kind not in ("naive", "adjusted", "dpc"):
            raise ValueError(
                f"variant {label!r}: the label must not be one of {MODELS} and its model one of naive, adjusted, dpc "
                f"(got {kind!r})"
            )
    unknown = sorted(set(models) - set(MODELS) - set(variants))
    if unknown:
        raise ValueError(f"unknown model(s) {unknown}; allowed: {MODELS} or a variant's label")
    for structure in confoundings:
        if structure not in CONFOUNDING_STRUCTURES:
            raise ValueError(f"confounding must be one of {CONFOUNDING_STRUCTURES}, got {structure!r}")
    if min(n_steps) < 1 or min(horizons) < 1:
        raise ValueError("n_steps and horizons must be >= 1")
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {PROTOCOLS}, got {protocol!r}")
    for name, values in (("tasks", tasks), ("confoundings", confoundings), ("seeds", seeds), ("n_steps", n_steps),
                         ("horizons", horizons), ("models", models)):  # fmt: skip
        if len(set(values)) < len(values):
            raise ValueError(f"{name} names a value twice ({list(values)}); give each once")
    for task in tasks:
        for structure in confoundings:
            try:
                env = make_env(task, structure, episode_length, env_kwargs)
            except TypeError as error:
                raise ValueError(f"env kwargs {env_kwargs} rejected by {resolve_env_id(task)}: {error}") from error
            dims = env.observation_space.shape[0], env.action_space.shape[0], env.unwrapped.confounding.proxy_dim
            env.close()
            for model_name in models:
                kind, kwargs = _model_spec(model_name, model_kwargs, variants)
                try:
                    make_world_model(kind, *dims, **kwargs)
                except (TypeError, ValueError) as error:
                    raise ValueError(f"the {model_name} model's kwargs {kwargs}: {error}") from error


def run_benchmark(
    tasks: Sequence[str],
    confoundings: Sequence[str],
    n_steps: Sequence[int],
    horizons: Sequence[int],
    seeds: Sequence[int],
    models: Sequence[str] = MODELS,
    env_kwargs: dict[str, Any] | None = None,
    model_kwargs: dict[str, dict[str, Any]] | None = None,
    n_starts: int = 100,
    mc_samples: int = 50,
    episode_length: int = 200,
    eval_steps: int = 2000,
    progress: bool = True,
    protocol: str = "monte_carlo",
    n_rollouts: int = 32,
    variants: dict[str, tuple[str, dict[str, Any]]] | None = None,
    behaviour: Policy | None = None,
    evaluation_policy: Policy | None = None,
) -> list[dict[str, Any]]:
    """
    Run the benchmark grid; returns one row per (task, confounding, model, n_steps, horizon, seed).

    :param model_kwargs: constructor kwargs per model name ("naive", "dpc", "adjusted"; "oracle" uses "naive"'s,
        "adjusted" "naive"'s updated by its own)
    :param protocol: "monte_carlo" or "mean" (:func:`sb3_dpc.evaluation.kstep_error`)
    :param n_rollouts: sampled model rollouts per start under "monte_carlo"
    :param variants: further models by label: label -> (one of "naive", "adjusted", "dpc", its kwargs on top of that
        model's ``model_kwargs``), fitted on the confounded data; a label may then appear in ``models``
    :param behaviour: the behaviour policy (obs -> agent action) of all three data sets (confounded, unconfounded,
        held-out): default the uniform random policy; e.g. a trained agent's stochastic policy, for the state
        distribution of a training run
    :param evaluation_policy: batched policy whose actions at the held-out data's observations make the truth's action
        sequences (e.g. a trained agent's deterministic actions, as the SB3 loop evaluates); default the data's actions
    """
    env_kwargs, model_kwargs, variants = env_kwargs or {}, model_kwargs or {}, variants or {}
    check_benchmark(
        tasks, confoundings, seeds, n_steps, horizons, models, env_kwargs, model_kwargs, protocol, episode_length, variants
    )
    max_steps, max_horizon = max(n_steps), max(horizons)
    rows: list[dict[str, Any]] = []
    total = len(tasks) * len(confoundings) * len(seeds) * len(models) * len(n_steps)
    with tqdm(total=total, disable=not progress, desc="model error") as bar:
        for task in tasks:
            for structure in confoundings:
                for seed in seeds:
                    env = make_env(task, structure, episode_length, env_kwargs)
                    data = {"confounded": collect(env, max_steps, seed, behaviour)}
                    held_out = collect(
                        make_env(task, structure, episode_length, env_kwargs), eval_steps, seed + 10_000, behaviour
                    )
                    truth = interventional_truth(
                        env, held_out, max_horizon, n_starts, mc_samples, seed, action_policy=evaluation_policy
                    )
                    obs_std = held_out.transitions.next_obs.std(axis=0)
                    if "oracle" in models:
                        plain = make_env(task, structure, episode_length, env_kwargs, independent_reflex=True)
                        data["unconfounded"] = collect(plain, max_steps, seed, behaviour)
                    obs_dim, action_dim = env.observation_space.shape[0], env.action_space.shape[0]
                    proxy_dim = data["confounded"].transitions.proxy_w.shape[1]
                    for model_name in models:
                        kind, kwargs = _model_spec(model_name, model_kwargs, variants)
                        source = data["unconfounded" if model_name == "oracle" else "confounded"].transitions
                        for n in n_steps:
                            bar.set_postfix_str(f"{task} {structure} seed={seed} {model_name} n={n}")
                            model = make_world_model(kind, obs_dim, action_dim, proxy_dim, seed=seed, **kwargs)
                            start = time.perf_counter()
                            stats = model.fit(source.index(slice(0, n)))
                            fit_seconds = time.perf_counter() - start
                            error = kstep_error(model, truth, protocol, n_rollouts, seed + 20_000, obs_std)
                            for horizon in horizons:
                                rows.append(
                                    {
                                        "task": task,
                                        "confounding": structure,
                                        "model": model_name,
                                        "n_steps": int(n),
                                        "horizon": int(horizon),
                                        "seed": int(seed),
                                        "mse": float(error.mse[horizon - 1]),
                                        "reward_mse": float(error.reward_mse[horizon - 1]),
                                        "truth_floor": float(error.truth_floor[horizon - 1]),
                                        "mse_standardised": float(error.mse_standardised[horizon - 1]),
                                        "floor_standardised": float(error.floor_standardised[horizon - 1]),
                                        "reward_floor": float(error.reward_floor[horizon - 1]),
                                        "protocol": protocol,
                                        "fit_seconds": float(fit_seconds),
                                        "epochs": int(stats["epochs"]),
                                    }
                                )
                            bar.update()
    return rows


def aggregate(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Mean and std over seeds of every (task, confounding, model, n_steps, horizon) cell."""
    cells: dict[tuple, list[dict[str, Any]]] = defaultdict(list)
    for row in rows:
        cells[(row["task"], row["confounding"], row["model"], row["n_steps"], row["horizon"])].append(row)
    out = []
    for (task, structure, model, n, horizon), group in cells.items():
        mse = np.array([r["mse"] for r in group])
        standardised = np.array([r.get("mse_standardised", np.nan) for r in group])
        out.append(
            {
                "aggregate": True,
                "task": task,
                "confounding": structure,
                "model": model,
                "n_steps": n,
                "horizon": horizon,
                "n_seeds": len(group),
                "mse_mean": float(mse.mean()),
                "mse_std": float(mse.std()),
                "mse_standardised_mean": float(standardised.mean()),
                "mse_standardised_std": float(standardised.std()),
                "reward_mse_mean": float(np.mean([r["reward_mse"] for r in group])),
                "truth_floor": float(np.mean([r["truth_floor"] for r in group])),
                "floor_standardised": float(np.mean([r.get("floor_standardised", np.nan) for r in group])),
                "protocol": group[0].get("protocol", "mean"),
                "fit_seconds_mean": float(np.mean([r["fit_seconds"] for r in group])),
            }
        )
    return out


def _cells(n_steps: Sequence[int], horizons: Sequence[int], grid: bool = False) -> list[tuple[int, int]]:
    """The seed's layout pairs data sizes with horizons (1k -> 1, 10k -> 5, ...); otherwise (or asked) the full grid."""
    if len(n_steps) == len(horizons) and not grid:
        return list(zip(n_steps, horizons, strict=True))
    return [(n, h) for n in n_steps for h in horizons]


def markdown_report(
    aggregates: Sequence[dict[str, Any]], n_steps: Sequence[int], horizons: Sequence[int], grid: bool = False
) -> str:
    """
    Tables of mean ± std per structure (rows model × (n_steps, horizon), columns task; each cell the raw MSE and, in
    brackets, the MSE in standardised units), a row with a perfect model's error under the protocol, and DPC's
    ratios.
    """
    index = {(a["task"], a["confounding"], a["model"], a["n_steps"], a["horizon"]): a for a in aggregates}
    tasks = list(dict.fromkeys(a["task"] for a in aggregates))
    models = [m for m in MODELS if any(a["model"] == m for a in aggregates)]
    lines: list[str] = []
    protocols = sorted({a.get("protocol", "mean") for a in aggregates})
    for structure in dict.fromkeys(a["confounding"] for a in aggregates):
        lines += [
            f"### confounding = {structure}",
            "",
            f"Protocol: {', '.join(protocols)}. Cells: raw MSE mean ± std over seeds [standardised units].",
            "",
            "| model | env steps (horizon) | " + " | ".join(tasks) + " |",
        ]
        lines.append("|---|---|" + "---|" * len(tasks))
        for model in models:
            for n, h in _cells(n_steps, horizons, grid):
                cells = [index.get((t, structure, model, n, h)) for t in tasks]
                text = [
                    f"{c['mse_mean']:.3f} ± {c['mse_std']:.3f} [{c.get('mse_standardised_mean', float('nan')):.3f}]"
                    if c
                    else "–"
                    for c in cells
                ]
                lines.append(f"| {model} | {n} ({h}) | " + " | ".join(text) + " |")
        for n, h in _cells(n_steps, horizons, grid):
            floors = [
                [a for a in aggregates if (a["task"], a["confounding"], a["n_steps"], a["horizon"]) == (t, structure, n, h)]
                for t in tasks
            ]
            text = [
                f"{np.mean([a['truth_floor'] for a in f]):.4f} "
                f"[{np.mean([a.get('floor_standardised', np.nan) for a in f]):.4f}]"
                if f
                else "–"
                for f in floors
            ]
            lines.append(f"| perfect model (floor) | {n} ({h}) | " + " | ".join(text) + " |")
        if {"naive", "dpc"} <= set(models):
            lines += [
                "",
                "DPC / naive error ratio / share of the removable bias removed, (naive − dpc) / (naive − oracle)"
                + (" (DPC / adjusted in brackets)" if "adjusted" in models else "")
                + ":",
            ]
            lines.append("")
            lines += ["| env steps (horizon) | " + " | ".join(tasks) + " |", "|---|" + "---|" * len(tasks)]
            for n, h in _cells(n_steps, horizons, grid):
                text = []
                for t in tasks:
                    naive, dpc, oracle = (index.get((t, structure, m, n, h)) for m in ("naive", "dpc", "oracle"))
                    if not (naive and dpc):
                        text.append("–")
                        continue
                    ratio = dpc["mse_mean"] / naive["mse_mean"]
                    removed = ""
                    if oracle and naive["mse_mean"] > oracle["mse_mean"]:
                        removed = f" / {(naive['mse_mean'] - dpc['mse_mean']) / (naive['mse_mean'] - oracle['mse_mean']):.2f}"
                    adjusted = index.get((t, structure, "adjusted", n, h))
                    versus = f" ({dpc['mse_mean'] / adjusted['mse_mean']:.2f})" if adjusted else ""
                    text.append(f"{ratio:.2f}{removed}{versus}")
                lines.append(f"| {n} ({h}) | " + " | ".join(text) + " |")
            pairs = [
                (index[(t, structure, "dpc", n, h)]["mse_mean"], index[(t, structure, "naive", n, h)]["mse_mean"])
                for n, h in _cells(n_steps, horizons, grid)
                for t in tasks
                if (t, structure, "dpc", n, h) in index and (t, structure, "naive", n, h) in index
            ]
            below = sum(dpc < naive for dpc, naive in pairs)
            lines += ["", f"DPC below naive in {below} of {len(pairs)} cells ({100 * below / max(len(pairs), 1):.0f} %)."]
        lines += ["", "Reward MSE (mean over seeds) of the same rollouts:", ""]
        lines += ["| model | env steps (horizon) | " + " | ".join(tasks) + " |", "|---|---|" + "---|" * len(tasks)]
        for model in models:
            for n, h in _cells(n_steps, horizons, grid):
                cells = [index.get((t, structure, model, n, h)) for t in tasks]
                text = [f"{c['reward_mse_mean']:.4g}" if c else "–" for c in cells]
                lines.append(f"| {model} | {n} ({h}) | " + " | ".join(text) + " |")
        lines.append("")
    return "\n".join(lines)


def add_benchmark_arguments(parser: argparse.ArgumentParser) -> None:
    """The benchmark's grid and protocol flags (shared by ``python -m sb3_dpc.sweep model-error``)."""
    parser.add_argument("--task", nargs="+", default=["Hopper"], help="task names (Hopper, ..., Linear) or env ids")
    parser.add_argument("--confounding", nargs="+", default=["paper"], choices=CONFOUNDING_STRUCTURES)
    parser.add_argument("--n-steps", nargs="+", type=positive_int, default=[1000, 10000, 20000, 30000])
    parser.add_argument("--horizons", nargs="+", type=positive_int, default=[1, 5, 10, 15])
    parser.add_argument("--seeds", type=positive_int, default=3, help="number of seeds (0 .. N-1)")
    parser.add_argument("--models", nargs="+", default=list(MODELS), choices=MODELS)
    parser.add_argument("--env-kwargs", nargs="*", default=[], help="env kwargs as key:value")
    parser.add_argument("--naive-kwargs", nargs="*", default=[], help="NaiveWorldModel kwargs as key:value (naive, oracle)")
    parser.add_argument("--dpc-kwargs", nargs="*", default=[], help="BridgeWorldModel kwargs as key:value")
    parser.add_argument(
        "--adjusted-kwargs", nargs="*", default=[], help="AdjustedWorldModel kwargs beyond --naive-kwargs, as key:value"
    )
    parser.add_argument("--model-kwargs", nargs="*", default=[], help="kwargs for every model, as key:value")
    parser.add_argument("--n-starts", type=positive_int, default=100, help="held-out start states")
    parser.add_argument("--mc-samples", type=int_at_least(2), default=50, help="oracle Monte-Carlo copies per start (M)")
    parser.add_argument("--episode-length", type=positive_int, default=200, help="steps per collected episode")
    parser.add_argument("--eval-steps", type=positive_int, default=2000, help="held-out steps the start states come from")
    parser.add_argument("--protocol", default="monte_carlo", choices=PROTOCOLS, help="model rollout protocol")
    parser.add_argument("--rollouts", type=positive_int, default=32, help="sampled model rollouts per start (monte_carlo)")
    parser.add_argument("--threads", type=positive_int, default=1, help="torch threads (1 is fastest here)")


def benchmark_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """
    :func:`run_benchmark`'s keyword arguments other than the tasks, structures and seeds, from the flags of
    :func:`add_benchmark_arguments`.

    :raises ValueError: a bad ``key:value`` pair
    """
    common = parse_key_values(args.model_kwargs, "--model-kwargs")
    model_kwargs = {
        "naive": {**common, **parse_key_values(args.naive_kwargs, "--naive-kwargs")},
        "dpc": {**common, **parse_key_values(args.dpc_kwargs, "--dpc-kwargs")},
        "adjusted": parse_key_values(args.adjusted_kwargs, "--adjusted-kwargs"),
    }
    return {
        "n_steps": args.n_steps, "horizons": args.horizons, "models": args.models,
        "env_kwargs": parse_key_values(args.env_kwargs, "--env-kwargs"), "model_kwargs": model_kwargs,
        "n_starts": args.n_starts, "mc_samples": args.mc_samples, "episode_length": args.episode_length,
        "eval_steps": args.eval_steps, "protocol": args.protocol, "n_rollouts": args.rollouts,
    }  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_benchmark_arguments(parser)
    parser.add_argument("--json", default=None, help="write the rows (and aggregates) here")
    parser.add_argument("--markdown", default=None, help="write the tables here")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--grid", action="store_true", help="tables over every (n_steps, horizon), not the seed's pairs")
    parser.add_argument(
        "--report-from", nargs="+", default=None, metavar="JSON", help="no run: merge the rows of earlier --json outputs"
    )
    args = parser.parse_args(argv)
    command = "python -m sb3_dpc.model_error " + shlex.join(sys.argv[1:] if argv is None else argv)
    if args.report_from:
        try:
            rows = [row for path in args.report_from for row in json.loads(Path(path).read_text()) if not row.get("aggregate")]
        except (OSError, json.JSONDecodeError) as error:
            parser.error(f"--report-from: {error}")
        keys = [tuple(row[key] for key in ROW_KEY) for row in rows]
        repeated = sorted({key for key in keys if keys.count(key) > 1})
        if repeated:
            example = dict(zip(ROW_KEY, repeated[0], strict=True))
            parser.error(f"--report-from: the files give {len(repeated)} rows twice, e.g. {example}")
        n_steps = sorted({row["n_steps"] for row in rows})
        horizons = sorted({row["horizon"] for row in rows})
        return _write_outputs(rows, n_steps, horizons, args, command)
    seeds = list(range(args.seeds))
    try:
        kwargs = benchmark_kwargs(args)
        check_benchmark(args.task, args.confounding, seeds, **kwargs)
    except ValueError as error:
        parser.error(str(error))
    th.set_num_threads(args.threads)
    rows = run_benchmark(args.task, args.confounding, seeds=seeds, progress=not args.no_progress, **kwargs)
    return _write_outputs(rows, args.n_steps, args.horizons, args, command)


def _write_outputs(
    rows: list[dict[str, Any]], n_steps: Sequence[int], horizons: Sequence[int], args: argparse.Namespace, command: str
) -> int:
    aggregates = aggregate(rows)
    report = markdown_report(aggregates, n_steps, horizons, args.grid)
    if args.json:
        atomic_write_json(args.json, rows + aggregates)
    if args.markdown:
        atomic_write_text(args.markdown, f"Command: `{command}`\n\n{report}")
    print(report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
