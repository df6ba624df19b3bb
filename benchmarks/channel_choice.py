"""
The outcome-channel choice table (issue: outcome channel v2) from the rows of ``benchmarks/env_sanity.py`` and
``benchmarks/channel_error.py``:

    python benchmarks/channel_choice.py --sanity results/envs/channel_sanity.json \\
        --error results/envs/channel_error.json --out results/envs/channel_choice.md

A (channel, c) passes on a task when, over every structure and both kappa in the sanity rows: (1) every observation
and reward stayed finite and MuJoCo raised no warning; (2) the zero policy's deployed (kappa = 0) return moved by at
most ``--max-return-shift`` (the issue's "a few hundred, not thousands"); (3) the zero policy's deployed episodes
are no shorter than the random policy's without the confounder (the confounder topples the robot no faster than
uniformly random actions do). The default c of ``actuated_velocity`` per task is the largest passing c.
"""

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

from sb3_dpc.utils import atomic_write_text


def passes(rows: list[dict[str, Any]], max_return_shift: float) -> tuple[bool, list[str]]:
    """Whether one (channel, c, task)'s sanity rows meet the criteria, and the failed ones."""
    failed = []
    if not all(r["finite"] for r in rows):
        failed.append("non-finite")
    if sum(r["mujoco_warnings"] for r in rows):
        failed.append(f"{sum(r['mujoco_warnings'] for r in rows)} MuJoCo warnings")
    for r in rows:
        if r["policy"] != "zero" or r["action_confounding"] != 0.0:
            continue
        where = f"{r['confounding']} ({r['episodes']} episodes)"
        if abs(r["return_shift"]) > max_return_shift:
            failed.append(f"{where}: zero-policy return moved {r['return_shift']:+.0f}")
        random = [q for q in rows if q["policy"] == "random" and q["action_confounding"] == 0.0]
        random = [q for q in random if q["confounding"] == r["confounding"] and q["episodes"] == r["episodes"]]
        if random and r["length_c"] < random[0]["length_c0"]:
            failed.append(f"{where}: zero-policy length {r['length_c']:.0f} < random's {random[0]['length_c0']:.0f}")
    return not failed, failed


def deployed(rows: list[dict[str, Any]], policy: str) -> dict[str, Any]:
    """The paper-structure, kappa = 0 row of ``policy`` (of the run with the most episodes)."""
    rows = [r for r in rows if r["policy"] == policy and r["action_confounding"] == 0.0 and r["confounding"] == "paper"]
    return max(rows, key=lambda r: r["episodes"])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sanity", required=True)
    parser.add_argument("--confirm", default=None, help="rows of the confirmation run at the defaults (sanity.json)")
    parser.add_argument("--error", required=True)
    parser.add_argument("--max-return-shift", type=float, default=300.0)
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    sanity = json.loads(Path(args.sanity).read_text())
    if args.confirm:
        sanity += json.loads(Path(args.confirm).read_text())
    errors = json.loads(Path(args.error).read_text()) if Path(args.error).exists() else []
    groups: dict[tuple, list[dict[str, Any]]] = defaultdict(list)
    for row in sanity:
        groups[(row["state_effect"], row["state_confounding"], row["task"])].append(row)
    error_index = {(r["state_effect"], r["state_confounding"], r["task"], r["model"]): r for r in errors}
    tasks = list(dict.fromkeys(r["task"] for r in sanity))
    channels = sorted({(e, c) for e, c, _ in groups}, key=lambda ec: (ec[0] != "actuated_velocity", ec[0], ec[1]))
    structures = sorted({r["confounding"] for r in sanity})
    lines = [
        "# Outcome channel choice",
        "",
        "Commands:",
        "",
        "```bash",
        "python benchmarks/env_sanity.py --channels actuated_velocity:0.25 actuated_velocity:0.5 actuated_velocity:1 "
        "velocity:1 --structures paper complex --episodes 3 --json results/envs/channel_sanity.json",
        "python benchmarks/channel_error.py --channels actuated_velocity:0.25 actuated_velocity:0.5 actuated_velocity:1 "
        "velocity:1 --json results/envs/channel_error.json",
        "python benchmarks/env_sanity.py --channels actuated_velocity:default --episodes 10 "
        "--json results/envs/sanity.json --markdown results/envs/sanity.md",
        f"python benchmarks/channel_choice.py --sanity {args.sanity} --confirm {args.confirm} --error {args.error} "
        f"--out {args.out}",
        "```",
        "",
        f"Grid: structures paper and complex, a uniform random and a zero policy, κ = 0 and κ = 1, 3 episodes of "
        "1000 steps per cell; confirmation of each task's candidate default: all five structures "
        f"({', '.join(structures)}), 10 episodes (finiteness and MuJoCo warnings checked with the health termination "
        "off, returns and lengths with the task's termination). A candidate that fails the confirmation is replaced "
        "by the next smaller c of the grid (Hopper 1 → 0.5, Ant 0.5 → 0.25), whose confirmation is in "
        "`results/envs/sanity.md`. Return: the zero policy's "
        "deployed (κ = 0) return at c → its shift from c = 0 (paper structure, from the run with the most episodes; "
        "the other structures in the JSON). Length: the zero "
        "policy's deployed episode length (c = 0 in brackets). 1-step error: the naive and oracle models' 1-step "
        "interventional MSE at 10k rows (paper structure, 1 seed, CPU scale, Monte-Carlo protocol), raw "
        "[standardised]; the gap naive − oracle is the confounding bias the benchmark can see.",
        "",
        "Criteria, over every structure and both κ: (1) every observation and reward finite and no MuJoCo warning; "
        f"(2) the zero policy's deployed return moved by at most {args.max_return_shift:.0f}; (3) the zero policy's "
        "deployed episodes no shorter than the random policy's without the confounder.",
        "",
        "| channel | c | task | passes | episodes | zero-policy return (shift) | zero-policy length "
        "| random-policy return shift | naive 1-step | oracle 1-step | gap naive − oracle |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    defaults: dict[str, float] = {}
    for effect, c in channels:
        for task in tasks:
            rows = groups.get((effect, c, task))
            if not rows:
                continue
            ok, failed = passes(rows, args.max_return_shift)
            if ok and effect == "actuated_velocity":
                defaults[task] = max(defaults.get(task, 0.0), c)
            zero, rand = (deployed(rows, policy) for policy in ("zero", "random"))
            naive, oracle = (error_index.get((effect, c, task, m)) for m in ("naive", "oracle"))
            err = (
                [f"{m['mse']:.3f} [{m['mse_standardised']:.3f}]" for m in (naive, oracle)]
                + [f"{naive['mse'] - oracle['mse']:+.3f} [{naive['mse_standardised'] - oracle['mse_standardised']:+.3f}]"]
                if naive and oracle
                else ["–", "–", "–"]
            )
            verdict = "yes" if ok else "no: " + "; ".join(failed)
            cells = [effect, f"{c:g}", task, verdict, str(zero["episodes"])]
            cells += [
                f"{zero['return_c']:.0f} ({zero['return_shift']:+.0f})",
                f"{zero['length_c']:.0f} ({zero['length_c0']:.0f})",
            ]
            cells += [f"{rand['return_shift']:+.0f}", *err]
            lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Largest passing c of `actuated_velocity` per task (the shipped `DEFAULT_STATE_CONFOUNDING`):", ""]
    lines += [f"- {task}: {defaults.get(task, 'none passes')}" for task in tasks]
    atomic_write_text(args.out, "\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
