"""
Does warm-starting the bridge from the (s, a, w) regression help? The 1-step interventional error of the bridge
with ``warm_start_steps`` in a grid, beside naive / adjusted / oracle on the same data (issue: a bridge that wins
in high dimensions). Resumable: rows already in ``--json`` are skipped.

    python benchmarks/bridge_warm_start.py --cells HalfCheetah: Hopper:state_confounding=1.0 \\
        Linear:proxy_noise=0.05 Linear:proxy_noise=0.5 --warm-start 0 500 1000 \\
        --json results/model_error/warm_start.json --markdown results/model_error/warm_start.md
"""

import argparse
import json
import shlex
import sys
from pathlib import Path
from typing import Any

import torch as th
from bridge_variants import parse_cell  # the sibling script's cell syntax (run from the repository root)

from sb3_dpc.model_error import CPU_MODEL_KWARGS, run_benchmark
from sb3_dpc.utils import atomic_write_json, atomic_write_text


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cells", nargs="+", required=True, help="Task:key=value,... (env kwargs per cell)")
    parser.add_argument("--warm-start", nargs="+", type=int, default=[0, 500, 1000])
    parser.add_argument("--n-steps", type=int, default=10000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", required=True)
    parser.add_argument("--markdown", required=True)
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    path = Path(args.json)
    rows: list[dict[str, Any]] = json.loads(path.read_text()) if path.exists() else []
    done = {(r["cell"], r["variant"]) for r in rows}
    for text in args.cells:
        task, env_kwargs = parse_cell(text)
        jobs = [(name, name, {}) for name in ("naive", "adjusted", "oracle")]
        jobs += [("dpc", f"dpc, warm start {w}", {"warm_start_steps": w}) for w in args.warm_start]
        for model, variant, extra in jobs:
            if (text, variant) in done:
                continue
            kwargs = {"naive": CPU_MODEL_KWARGS, "dpc": {**CPU_MODEL_KWARGS, **extra}}
            [row] = run_benchmark(
                [task], ["paper"], [args.n_steps], [1], [args.seed], [model], env_kwargs, kwargs, progress=False
            )
            rows.append({**row, "cell": text, "variant": variant, "warm_start_steps": extra.get("warm_start_steps")})
            atomic_write_json(path, rows)
            print(f"{text} {variant}: {row['mse']:.4f} reward {row['reward_mse']:.4f} epochs {row['epochs']}", flush=True)
    command = "python benchmarks/bridge_warm_start.py " + shlex.join(sys.argv[1:] if argv is None else argv)
    cells = list(dict.fromkeys(r["cell"] for r in rows))
    variants = list(dict.fromkeys(r["variant"] for r in rows))
    index = {(r["cell"], r["variant"]): r for r in rows}
    lines = [
        "# Bridge warm start from the (s, a, w) regression",
        "",
        f"Command: `{command}`",
        "",
        f"1-step interventional MSE (Monte-Carlo protocol), {args.n_steps} rows, seed {args.seed}, paper structure, CPU scale "
        "(5 members, 3 elites, 3 × 200, ≤ 1500 gradient steps, patience 10 epochs, which do not count during the warm "
        "start). Cells: observation MSE / reward MSE (epochs).",
        "",
        "| variant | " + " | ".join(cells) + " |",
        "|---|" + "---|" * len(cells),
    ]
    for variant in variants:
        text = []
        for cell in cells:
            r = index.get((cell, variant))
            text.append(f"{r['mse']:.3f} / {r['reward_mse']:.3f} ({r['epochs']})" if r else "–")
        lines.append(f"| {variant} | " + " | ".join(text) + " |")
    atomic_write_text(args.markdown, "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
