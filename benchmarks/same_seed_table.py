"""
Several agents' runs at the same seeds, side by side: the deployed return (or an in-run model error) every
``--every`` env steps, and its mean over ``--window`` (a steadier endpoint than one evaluation), as markdown.

Each ``--rows NAME=PATH`` is one table line per seed, in the order given; ``{seed}`` in PATH stands for the seed, and
PATH may be a glob: the files it matches are one run's segments (a run continued from a checkpoint), each replacing
the earlier ones' values from its first step on. A file is a sweep row (``rows/<cell>.json``), a run's SB3
``evaluations.npz`` (``results`` averaged over episodes) or a run's ``timing.json`` / ``rl_model_timing_<k>_steps.json``,
so a run still in progress, or stopped, is read where it stands; a window it has entered but not reached to its end
is marked with the last step it has (one it has not entered is left blank). ``--metric`` is ``deployed_return``
(rows and evaluations) or a key of the runs' logged held-out model errors (``kstep_error_1``, ``reward_kstep_error_5``,
...: rows and timing files); a column shows the latest value logged in the ``--every`` steps up to it.

    python benchmarks/same_seed_table.py --seeds 0 1 \
        --rows "sac-mbpo-do=results/policy/hopper_60k_do/partial/seed{seed}/*/evaluations.npz" \
        --rows "sac-mbpo=results/policy/hopper_60k/sweep/rows/ConfoundedHopper-v0-sac-mbpo-seed{seed}.json" \
        --out results/policy/hopper_60k_do/same_seed.md
"""

import argparse
import glob
import json
import shlex
import sys
from pathlib import Path

import numpy as np

from sb3_dpc.utils import atomic_write_text

RETURN = "deployed_return"


def read_curve(path: Path, metric: str = RETURN) -> tuple[np.ndarray, np.ndarray]:
    """(timesteps, values) of ``metric`` in a sweep row JSON, an ``evaluations.npz`` or a run's timing JSON."""
    if path.suffix == ".npz":
        if metric != RETURN:
            raise ValueError(f"{path}: an evaluations.npz has only {RETURN}, not {metric}")
        with np.load(path) as data:
            return data["timesteps"], data["results"].mean(axis=1)
    if path.suffix != ".json":
        raise ValueError(
            f"{path}: expected a sweep row or timing (.json) or an evaluations.npz, got {path.suffix or 'no suffix'}"
        )
    payload = json.loads(path.read_text())
    if metric == RETURN:
        if "deployed_return" not in payload:
            raise ValueError(f"{path}: no deployed_return (a timing file has model errors only)")
        return np.asarray(payload["timesteps"]), np.asarray(payload["deployed_return"], dtype=float)
    entries = payload.get("timing", payload).get("kstep_errors") or []
    logged = sorted({key for entry in entries for key in entry if "kstep_error_" in key})
    entries = [entry for entry in entries if metric in entry]
    if not entries:
        raise ValueError(f"{path}: no logged {metric}; it has {', '.join(logged) or 'no model errors'}")
    return np.array([entry["timesteps"] for entry in entries]), np.array([entry[metric] for entry in entries], dtype=float)


def read_segments(paths: list[Path], metric: str = RETURN) -> tuple[np.ndarray, np.ndarray]:
    """
    One run's series from its segments: in the order of their first step, each replaces what the earlier ones have
    from its first step on (a run continued from a checkpoint evaluates again after it; the sweep's rows keep the
    continuation's values, ``sb3_dpc.experiments.cells``).
    """
    segments = sorted((read_curve(path, metric) for path in paths), key=lambda curve: curve[0][0] if len(curve[0]) else 0)
    merged: dict[int, float] = {}
    for steps, values in segments:
        if len(steps):
            merged = {step: value for step, value in merged.items() if step < steps[0]}
            merged.update(zip(steps.tolist(), values.tolist(), strict=True))
    ordered = sorted(merged)
    return np.array(ordered, dtype=int), np.array([merged[step] for step in ordered], dtype=float)


def kilo(step: int) -> str:
    """2500 -> '2.5k'."""
    return f"{step / 1000:g}k"


def table_line(seed: int, name: str, timesteps: np.ndarray, values: np.ndarray, columns: list[int], window, digits=0) -> str:
    spacing = columns[1] - columns[0] if len(columns) > 1 else columns[0]
    cells = []
    for column in columns:
        inside = (timesteps <= column) & (timesteps > column - spacing)
        cells.append(f"{values[inside][-1]:.{digits}f}" if inside.any() else "")
    in_window = (timesteps >= window[0]) & (timesteps <= window[1])
    mean = f"{values[in_window].mean():.{digits}f}" if in_window.any() else ""
    own_spacing = int(np.median(np.diff(timesteps))) if len(timesteps) > 1 else 0
    if in_window.any() and timesteps[-1] + own_spacing <= window[1]:
        mean += f" (to {kilo(timesteps[-1])})"
    return f"| {seed} | {name} | " + " | ".join(cells + [mean]) + " |"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rows", action="append", required=True, metavar="NAME=PATH", help="one line per seed")
    parser.add_argument("--seeds", nargs="+", type=int, required=True)
    parser.add_argument("--metric", default=RETURN, help=f"{RETURN} (default) or a logged model-error key")
    parser.add_argument("--every", type=int, default=4000, help="column spacing in env steps (default 4000)")
    parser.add_argument("--last", type=int, default=60000, help="last column's env step (default 60000)")
    parser.add_argument("--window", nargs=2, type=int, default=[30000, 60000], metavar=("FROM", "TO"))
    parser.add_argument("--digits", type=int, default=None, help="decimals (default 0 for returns, 4 for errors)")
    parser.add_argument("--out", help="markdown file (default: print only)")
    args = parser.parse_args()
    if args.metric != RETURN and "kstep_error_" not in args.metric:
        parser.error(f"--metric must be {RETURN} or a model-error key such as kstep_error_1, got {args.metric!r}")
    sources = []
    for spec in args.rows:
        name, sep, pattern = spec.partition("=")
        if not sep or not name or "{seed}" not in pattern:
            parser.error(f"--rows takes NAME=PATH with {{seed}} in PATH, got {spec!r}")
        sources.append((name, pattern))
    if not 0 <= args.window[0] <= args.window[1]:
        parser.error(f"--window takes FROM TO with 0 <= FROM <= TO, got {args.window[0]} {args.window[1]}")
    if args.every <= 0 or args.last < args.every:
        parser.error(f"--every must be positive and at most --last, got {args.every} and {args.last}")
    digits = args.digits if args.digits is not None else (0 if args.metric == RETURN else 4)
    columns = list(range(args.every, args.last + 1, args.every))
    lines = [
        "Command: `python benchmarks/same_seed_table.py " + shlex.join(sys.argv[1:]) + "`",
        "",
        f"| seed | {args.metric}: algo | " + " | ".join(kilo(step) for step in columns)
        + f" | mean {kilo(args.window[0])}–{kilo(args.window[1])} |",
        "|---|---|" + "---|" * (len(columns) + 1),
    ]  # fmt: skip
    for seed in args.seeds:
        for name, pattern in sources:
            paths = [Path(path) for path in sorted(glob.glob(pattern.format(seed=seed)))]
            if not paths:
                parser.error(f"--rows {name}: no file matches {pattern.format(seed=seed)} for seed {seed}")
            try:
                series = read_segments(paths, args.metric)
            except ValueError as error:
                parser.error(f"--rows {name}: {error}")
            lines.append(table_line(seed, name, *series, columns, args.window, digits))
    text = "\n".join(lines) + "\n"
    print(text, end="")
    if args.out:
        atomic_write_text(args.out, text)


if __name__ == "__main__":
    main()
