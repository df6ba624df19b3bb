"""
Bridge estimator variants side by side: the k-step interventional error of bridge models with different
constructor kwargs, beside naive / adjusted / oracle fitted on the same data (one data set and one oracle truth
per cell and seed). Resumable: the models a (cell, seed) already has in ``--json`` are skipped, so a later run with
more variants fits only those (on the same data: collection is seeded).

    python benchmarks/bridge_variants.py --cells HalfCheetah: Swimmer: Hopper:proxy_noise=1.0 \\
        --variants 'mmr=' 'anchor 0.1=regression_weight:0.1' --seeds 0 1 2 \\
        --json results/model_error/bridge_variants.json --markdown results/model_error/bridge_variants.md

``--agent RUN`` (a run folder of ``python -m sb3_dpc.run``, or an agent zip inside one, e.g. ``best_model.zip``) collects
all three data sets with that agent's stochastic policy instead of the uniform random one: the state distribution of
a training run, where the SB3 loop measures its models' error (``model/kstep_error_*``).

A variant is ``label=key:value,key:value`` (the kwargs on top of the benchmark's CPU scale, ``CPU_MODEL_KWARGS``;
an empty list is the default bridge); a cell is ``Task:key=value,...`` (env kwargs).
"""

import argparse
import json
import re
import shlex
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

from sb3_dpc.data import Policy
from sb3_dpc.model_error import CPU_MODEL_KWARGS, run_benchmark
from sb3_dpc.utils import atomic_write_json, atomic_write_text, parse_key_values


def _split(text: str) -> list[str]:
    """Split on the commas outside brackets, so that list values such as ``hidden_sizes:[64,64]`` stay whole."""
    return [item for item in re.split(r",(?![^\[]*\])", text) if item]


def parse_cell(text: str) -> tuple[str, dict[str, Any]]:
    """``Task:key=value,key=value`` -> (task, env kwargs)."""
    task, _, rest = text.partition(":")
    return task, parse_key_values([item.replace("=", ":", 1) for item in _split(rest)], "--cells")


def parse_variant(text: str) -> tuple[str, dict[str, Any]]:
    """``label=key:value,key:value`` -> (label, bridge kwargs)."""
    label, sep, rest = text.partition("=")
    if not sep or not label:
        raise SystemExit(f"--variants: expected 'label=key:value,...', got {text!r}")
    return label, parse_key_values(_split(rest), "--variants")


def agent_policy(path: str) -> tuple[Any, Policy]:
    """The agent of a run (folder or zip) and its stochastic policy on raw observations, as a behaviour policy."""
    from sb3_dpc.zoo.deployment import load_run

    agent, config = load_run(path, device="cpu")
    if config.get("normalize") or config.get("frame_stack"):
        raise SystemExit(f"--agent: {path} was trained with normalize or frame_stack; only plain observations are supported")
    return agent, lambda obs: agent.predict(obs, deterministic=False)[0]


def markdown(rows: list[dict[str, Any]], command: str, horizons: list[int]) -> str:
    behaviour = rows[0].get("behaviour", "uniform") if rows else "uniform"
    cells = list(dict.fromkeys(r["cell"] for r in rows))
    models = list(dict.fromkeys(r["model"] for r in rows))
    values: dict[tuple[str, str, int], list[float]] = defaultdict(list)
    naive: dict[tuple[str, int, int], float] = {}
    for r in rows:
        values[(r["cell"], r["model"], r["horizon"])].append(r["mse_standardised"])
        if r["model"] == "naive":
            naive[(r["cell"], r["horizon"], r["seed"])] = r["mse_standardised"]
    ratios: dict[tuple[str, str, int], list[float]] = defaultdict(list)
    for r in rows:
        if (base := naive.get((r["cell"], r["horizon"], r["seed"]))) is not None:
            ratios[(r["cell"], r["model"], r["horizon"])].append(r["mse_standardised"] / base)
    seeds = sorted({r["seed"] for r in rows})
    lines = [
        "# Bridge estimator variants",
        "",
        f"Command: `{command}`",
        "",
        f"k-step interventional MSE in standardised units (Monte-Carlo protocol), mean over seeds {seeds}; in brackets the "
        "mean over seeds of the per-seed ratio to naive. CPU scale: 5 members, 3 elites, 3 × 200, ≤ 1500 gradient steps, "
        "patience 10 epochs (not counted during the bridge's warm start). Behaviour policy: "
        + ("uniform random" if behaviour == "uniform" else f"the stochastic policy of `{behaviour}`")
        + ".",
    ]
    for horizon in horizons:
        lines += ["", f"## {horizon}-step", "", "| model | " + " | ".join(cells) + " |", "|---|" + "---|" * len(cells)]
        for model in models:
            text = []
            for cell in cells:
                vals, rat = values.get((cell, model, horizon)), ratios.get((cell, model, horizon))
                cell_text = f"{np.mean(vals):.4f}" if vals else "–"
                text.append(f"{cell_text} ({np.mean(rat):.2f})" if vals and rat else cell_text)
            lines.append(f"| {model} | " + " | ".join(text) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cells", nargs="+", required=True, help="Task:key=value,... (env kwargs per cell)")
    parser.add_argument("--variants", nargs="+", required=True, help="label=key:value,... (bridge kwargs per variant)")
    parser.add_argument("--baselines", nargs="*", default=["naive", "adjusted", "oracle"])
    parser.add_argument("--n-steps", type=int, default=10000)
    parser.add_argument("--horizons", nargs="+", type=int, default=[1, 5])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--agent", default=None, help="behaviour policy: a trained run (folder or agent zip)")
    parser.add_argument(
        "--evaluation-actions",
        choices=["data", "deterministic"],
        default="data",
        help="the truth's actions: the held-out data's, or (with --agent) the agent's deterministic ones at its states",
    )
    parser.add_argument("--json", required=True)
    parser.add_argument("--markdown", required=True)
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    agent, behaviour = agent_policy(args.agent) if args.agent else (None, None)
    variants = {label: ("dpc", kwargs) for label, kwargs in map(parse_variant, args.variants)}
    path = Path(args.json)
    rows: list[dict[str, Any]] = json.loads(path.read_text()) if path.exists() else []
    if args.evaluation_actions == "deterministic" and agent is None:
        raise SystemExit("--evaluation-actions deterministic needs --agent")
    evaluation_policy = (
        (lambda obs: agent.predict(obs, deterministic=True)[0]) if args.evaluation_actions == "deterministic" else None
    )
    behaviour_label = args.agent or "uniform"
    if evaluation_policy is not None:
        behaviour_label += ", evaluated on its deterministic actions"
    mixed = {r.get("behaviour", "uniform") for r in rows} - {behaviour_label}
    if mixed:
        raise SystemExit(
            f"{path} holds rows of another behaviour policy ({sorted(mixed)}), not {behaviour_label!r}; use another --json"
        )
    done = {(r["cell"], r["seed"], r["model"]) for r in rows}
    command = "python benchmarks/bridge_variants.py " + shlex.join(sys.argv[1:] if argv is None else argv)
    for seed in args.seeds:
        for text in args.cells:
            models = [model for model in [*args.baselines, *variants] if (text, seed, model) not in done]
            if not models:
                continue
            task, env_kwargs = parse_cell(text)
            if agent is not None:
                agent.set_random_seed(seed)  # the policy's sampling
            new = run_benchmark(
                [task],
                ["paper"],
                [args.n_steps],
                args.horizons,
                [seed],
                models,
                env_kwargs,
                {"naive": CPU_MODEL_KWARGS, "dpc": CPU_MODEL_KWARGS},
                progress=False,
                variants=variants,
                behaviour=behaviour,
                evaluation_policy=evaluation_policy,
            )
            rows += [{**row, "cell": text, "behaviour": behaviour_label} for row in new]
            atomic_write_json(path, rows)
            atomic_write_text(args.markdown, markdown(rows, command, args.horizons))
            summary = ", ".join(f"{r['model']} {r['mse_standardised']:.4f}" for r in new if r["horizon"] == args.horizons[0])
            print(f"{text} seed {seed}: {summary}", flush=True)
    atomic_write_text(args.markdown, markdown(rows, command, args.horizons))
    return 0


if __name__ == "__main__":
    sys.exit(main())
