"""
Several agents' runs at the same seeds, side by side: the deployed return (or an in-run model error) every
``--every`` env steps, and its mean over ``--window`` (a steadier endpoint than one evaluation), as markdown.

Each ``--rows NAME=PATH`` is one table line per seed, in the order given; ``{seed}`` in PATH stands for the seed. A
file is a sweep row (``rows/<cell>.json``): a finished cell's, or an unfinished one's from a snapshot
(``python -m sb3_dpc.sweep snapshot``, ``"status": "partial"``), so a run still in progress, or stopped, is read
where it stands; a window it has entered but not reached to its end is marked with the last step it has (one it has
not entered is left blank). ``--metric`` is ``deployed_return`` or a key of the runs' logged held-out model errors
(``kstep_error_1``, ``reward_kstep_error_5``, ...); a column shows the latest value logged in the ``--every`` steps
up to it.

    python -m sb3_dpc.sweep snapshot --out /work/logs/hopdo_s0 --to /tmp/hopdo_s0
    python benchmarks/same_seed_table.py --seeds 0 \
        --rows "sac-mbpo-do=/tmp/hopdo_s{seed}/rows/ConfoundedHopper-v0-sac-mbpo-do-seed{seed}.json" \
        --rows "sac-mbpo=results/policy/hopper_60k/sweep/rows/ConfoundedHopper-v0-sac-mbpo-seed{seed}.json"
"""

import argparse
import json
import shlex
import sys
from pathlib import Path

import numpy as np

from sb3_dpc.experiments.aggregate import error_keys
from sb3_dpc.utils import atomic_write_text

RETURN = "deployed_return"


def read_curve(path: Path, metric: str = RETURN) -> tuple[np.ndarray, np.ndarray]:
    """(timesteps, values) of ``metric`` in a sweep row (finished or partial)."""
    if path.suffix != ".json":
        raise ValueError(f"{path}: expected a sweep row (rows/<cell>.json), got {path.suffix or 'no suffix'}")
    row = json.loads(path.read_text())
    if row.get("kind") != "train" or row.get("status") not in ("done", "partial"):
        raise ValueError(f"{path}: not a done or partial training row (kind {row.get('kind')}, status {row.get('status')})")
    if metric == RETURN:
        if RETURN not in row:
            raise ValueError(f"{path}: no deployed_return (the run has no evaluations yet)")
        return np.asarray(row["timesteps"]), np.asarray(row[RETURN], dtype=float)
    entries = row.get("timing", {}).get("kstep_errors") or []
    logged = error_keys([entries])
    entries = [entry for entry in entries if metric in entry]
    if not entries:
        raise ValueError(f"{path}: no logged {metric}; it has {', '.join(logged) or 'no model errors'}")
    return np.array([entry["timesteps"] for entry in entries]), np.array([entry[metric] for entry in entries], dtype=float)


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
            path = Path(pattern.format(seed=seed))
            if not path.exists():
                parser.error(f"--rows {name}: no file {path} for seed {seed}")
            try:
                series = read_curve(path, args.metric)
            except ValueError as error:
                parser.error(f"--rows {name}: {error}")
            lines.append(table_line(seed, name, *series, columns, args.window, digits))
    text = "\n".join(lines) + "\n"
    print(text, end="")
    if args.out:
        atomic_write_text(args.out, text)


if __name__ == "__main__":
    main()
