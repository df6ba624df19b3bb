"""
Does the physics survive the confounder? Episodes of a uniform random and a zero policy in every task, at
kappa = 0 (deployment) and kappa = 1, for a grid of outcome channels and scales (issue: outcome channel v2):

    python benchmarks/env_sanity.py --channels actuated_velocity:0.5 velocity:1 --structures paper complex \\
        --episodes 3 --json results/envs/channel_sanity.json
    python benchmarks/env_sanity.py --channels actuated_velocity:default --episodes 10 --json results/envs/sanity.json

Per (channel, c, task, structure, policy, kappa) it records, over ``--episodes`` 1000-step episodes: whether every
observation and reward stayed finite and MuJoCo raised no warning (run with the health termination off, so all
1000 steps are simulated), and the deployed return and episode length with the task's own termination, beside
the same at c = 0 (the shift of the return that the confounder's outcome channel causes). Rows are appended to
``--json`` as they finish, and a rerun skips the rows already there (resumable).
"""

import argparse
import json
import os
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import sb3_dpc  # noqa: F401  (registers the envs)
from sb3_dpc.envs import CONFOUNDING_STRUCTURES, STATE_EFFECTS, TASKS, env_id_for
from sb3_dpc.envs.scales import DEFAULT_STATE_CONFOUNDING
from sb3_dpc.utils import atomic_write_json, atomic_write_text

POLICIES = ("random", "zero")
_HEALTH_TERMINATION = ("Hopper", "Walker2d", "Ant")


def run_episode(env: gym.Env, policy: str, seed: int) -> dict[str, Any]:
    """One episode; its return, length, whether everything stayed finite, and MuJoCo's warning count."""
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    base = env.unwrapped.base
    episode_return, length, finite = 0.0, 0, bool(np.isfinite(obs).all())
    done = False
    while not done:
        action = env.action_space.sample() if policy == "random" else np.zeros(env.action_space.shape, np.float32)
        try:
            obs, reward, terminated, truncated, _ = env.step(action)
        except Exception:  # MuJoCo or gymnasium giving up on a diverged state counts as non-finite
            finite = False
            break
        finite &= bool(np.isfinite(obs).all() and np.isfinite(reward))
        episode_return += float(reward)
        length += 1
        done = terminated or truncated or not finite
    return {"return": episode_return, "length": length, "finite": finite, "warnings": int(base.data.warning.number.sum())}


_BASELINES: dict[tuple, list[dict[str, Any]]] = {}


def episodes_of(task: str, kwargs: dict[str, Any], policy: str, episodes: int) -> list[dict[str, Any]]:
    """``episodes`` episodes (seeds 0 .. episodes - 1) of ``policy`` in ``env_id_for(task)`` built with ``kwargs``."""
    env = gym.make(env_id_for(task), **kwargs)
    runs = [run_episode(env, policy, seed) for seed in range(episodes)]
    env.close()
    return runs


def cell(task: str, structure: str, effect: str, scale: float, policy: str, kappa: float, episodes: int) -> dict[str, Any]:
    """Sanity and return statistics of one (task, structure, channel, scale, policy, kappa) cell."""
    kwargs = {"confounding": structure, "state_effect": effect, "action_confounding": kappa}
    runs = episodes_of(task, {**kwargs, "state_confounding": scale}, policy, episodes)
    # c = 0 displaces nothing whatever the channel: one baseline per (task, structure, policy, kappa)
    key = (task, structure, policy, kappa, episodes)
    if key not in _BASELINES:
        _BASELINES[key] = episodes_of(task, {**kwargs, "state_confounding": 0.0}, policy, episodes)
    stats: dict[str, Any] = {}
    for label, group in (("c", runs), ("c0", _BASELINES[key])):
        stats[f"return_{label}"] = float(np.mean([r["return"] for r in group]))
        stats[f"return_std_{label}"] = float(np.std([r["return"] for r in group]))
        stats[f"length_{label}"] = float(np.mean([r["length"] for r in group]))
    # the finiteness / warning check simulates all 1000 steps: health termination off where the task has it
    checks = runs
    if task in _HEALTH_TERMINATION:
        checks = episodes_of(task, {**kwargs, "state_confounding": scale, "terminate_when_unhealthy": False}, policy, episodes)
    return {
        "task": task,
        "confounding": structure,
        "state_effect": effect,
        "state_confounding": scale,
        "policy": policy,
        "action_confounding": kappa,
        "episodes": episodes,
        "finite": all(r["finite"] for r in checks),
        "mujoco_warnings": sum(r["warnings"] for r in checks),
        "checked_steps": int(sum(r["length"] for r in checks)),
        **stats,
        "return_shift": stats["return_c"] - stats["return_c0"],
    }


def markdown_table(rows: list[dict[str, Any]], command: str) -> str:
    """Every row: finite / warnings over the checked steps, return and length at c beside c = 0."""
    lines = [
        "# Physics sanity of the confounded envs",
        "",
        f"Command: `{command}`",
        "",
        "Per cell, over the episodes: `finite` — every observation and reward finite; `warnings` — MuJoCo warnings",
        "(e.g. unstable QACC), both over `checked steps` simulated with the health termination off; return and length",
        "with the task's termination, mean ± std at c, the same at c = 0 in brackets.",
        "",
        "| task | structure | channel | c | policy | κ | finite | warnings | checked steps | return | return at c = 0 "
        "| shift | length (c = 0) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['task']} | {r['confounding']} | {r['state_effect']} | {r['state_confounding']:g} | {r['policy']} | "
            f"{r['action_confounding']:g} | {'yes' if r['finite'] else 'NO'} | {r['mujoco_warnings']} | "
            f"{r['checked_steps']} | "
            f"{r['return_c']:.1f} ± {r['return_std_c']:.1f} | {r['return_c0']:.1f} ± {r['return_std_c0']:.1f} | "
            f"{r['return_shift']:+.1f} | {r['length_c']:.0f} ({r['length_c0']:.0f}) |"
        )
    return "\n".join(lines) + "\n"


def parse_channel(text: str) -> tuple[str, float | None]:
    """``state_effect:c``, or ``actuated_velocity:default`` for each task's shipped default c (None)."""
    effect, _, scale = text.partition(":")
    if effect not in STATE_EFFECTS or not scale:
        raise ValueError(f"--channels expects state_effect:c with state_effect in {STATE_EFFECTS}, got {text!r}")
    if scale == "default":
        if effect != "actuated_velocity":
            raise ValueError(f"only actuated_velocity has per-task defaults, got {text!r}")
        return effect, None
    return effect, float(scale)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--channels", nargs="+", default=["actuated_velocity:1"], help="state_effect:c pairs")
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    parser.add_argument("--structures", nargs="+", default=list(CONFOUNDING_STRUCTURES), choices=CONFOUNDING_STRUCTURES)
    parser.add_argument("--kappas", nargs="+", type=float, default=[0.0, 1.0])
    parser.add_argument("--policies", nargs="+", default=list(POLICIES), choices=POLICIES)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--json", required=True, help="rows are appended here (resumable)")
    parser.add_argument("--markdown", default=None, help="write the table of every row in --json here at the end")
    args = parser.parse_args(argv)
    try:
        channels = [parse_channel(text) for text in args.channels]
    except ValueError as error:
        parser.error(str(error))
    path = Path(args.json)
    rows: list[dict[str, Any]] = json.loads(path.read_text()) if path.exists() else []
    key = ("task", "confounding", "state_effect", "state_confounding", "policy", "action_confounding", "episodes")
    done = {tuple(r[k] for k in key) for r in rows}
    for effect, channel_scale in channels:
        for task in args.tasks:
            scale = DEFAULT_STATE_CONFOUNDING[task] if channel_scale is None else channel_scale
            for structure in args.structures:
                for policy in args.policies:
                    for kappa in args.kappas:
                        if (task, structure, effect, scale, policy, kappa, args.episodes) in done:
                            continue
                        start = time.perf_counter()
                        row = cell(task, structure, effect, scale, policy, kappa, args.episodes)
                        row["seconds"] = time.perf_counter() - start
                        rows.append(row)
                        atomic_write_json(path, rows)
                        print(
                            f"{effect}:{scale} {task} {structure} {policy} kappa={kappa}: finite={row['finite']} "
                            f"warnings={row['mujoco_warnings']} return {row['return_c']:.1f} (c=0: {row['return_c0']:.1f}) "
                            f"length {row['length_c']:.0f} (c=0: {row['length_c0']:.0f})",
                            flush=True,
                        )
    if args.markdown:
        command = "python benchmarks/env_sanity.py " + shlex.join(sys.argv[1:] if argv is None else argv)
        atomic_write_text(args.markdown, markdown_table(rows, command))
    return 0


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    sys.exit(main())
