"""
Deployed returns of several agents' runs at the same seeds, side by side: every ``--every`` env steps, and the mean of
every evaluation in ``--window`` (a steadier endpoint than one evaluation), as markdown.

Each ``--rows NAME=PATH`` is one table line per seed, in the order given; ``{seed}`` in PATH stands for the seed. PATH
is a sweep row (``rows/<cell>.json``: its ``timesteps`` and ``deployed_return``) or a run's SB3 ``evaluations.npz``
(``results`` averaged over episodes), so a run still in progress, or stopped, is read where it stands; a window it
has not reached to its end is marked with the last step it has.

    python benchmarks/same_seed_table.py --seeds 0 1 \
        --rows sac-mbpo-do=results/policy/hopper_60k_do/partial/seed{seed}/evaluations.npz \
        --rows sac-mbpo=results/policy/hopper_60k/sweep/rows/ConfoundedHopper-v0-sac-mbpo-seed{seed}.json \
        --out results/policy/hopper_60k_do/same_seed.md
"""

import argparse
import json
import shlex
import sys
from pathlib import Path

import numpy as np

from sb3_dpc.utils import atomic_write_text


def read_curve(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(timesteps, mean deployed return) of a sweep row JSON or an ``evaluations.npz``."""
    if path.suffix == ".json":
        row = json.loads(path.read_text())
        return np.asarray(row["timesteps"]), np.asarray(row["deployed_return"], dtype=float)
    if path.suffix == ".npz":
        with np.load(path) as data:
            return data["timesteps"], data["results"].mean(axis=1)
    raise ValueError(f"{path}: expected a sweep row (.json) or an evaluations.npz, got {path.suffix or 'no suffix'}")


def table_line(seed: int, name: str, timesteps: np.ndarray, returns: np.ndarray, columns: list[int], window) -> str:
    at = dict(zip(timesteps.tolist(), returns.tolist(), strict=True))
    cells = [f"{at[step]:.0f}" if step in at else "" for step in columns]
    inside = [value for step, value in at.items() if window[0] <= step <= window[1]]
    mean = f"{np.mean(inside):.0f}" if inside else ""
    if inside and max(at) < window[1]:
        mean += f" (to {max(at) // 1000}k)"
    return f"| {seed} | {name} | " + " | ".join(cells + [mean]) + " |"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rows", action="append", required=True, metavar="NAME=PATH", help="one line per seed")
    parser.add_argument("--seeds", nargs="+", type=int, required=True)
    parser.add_argument("--every", type=int, default=4000, help="column spacing in env steps (default 4000)")
    parser.add_argument("--last", type=int, default=60000, help="last column's env step (default 60000)")
    parser.add_argument("--window", nargs=2, type=int, default=[30000, 60000], metavar=("FROM", "TO"))
    parser.add_argument("--out", help="markdown file (default: print only)")
    args = parser.parse_args()
    sources = []
    for spec in args.rows:
        name, sep, pattern = spec.partition("=")
        if not sep or not name or "{seed}" not in pattern:
            parser.error(f"--rows takes NAME=PATH with {{seed}} in PATH, got {spec!r}")
        sources.append((name, pattern))
    if args.every <= 0 or args.last < args.every:
        parser.error(f"--every must be positive and at most --last, got {args.every} and {args.last}")
    columns = list(range(args.every, args.last + 1, args.every))
    lines = [
        "Command: `python benchmarks/same_seed_table.py " + shlex.join(sys.argv[1:]) + "`",
        "",
        "| seed | algo | " + " | ".join(f"{step // 1000}k" for step in columns)
        + f" | mean {args.window[0] // 1000}k–{args.window[1] // 1000}k |",
        "|---|---|" + "---|" * (len(columns) + 1),
    ]  # fmt: skip
    for seed in args.seeds:
        for name, pattern in sources:
            path = Path(pattern.format(seed=seed))
            if not path.is_file():
                parser.error(f"--rows {name}: no file {path} for seed {seed}")
            lines.append(table_line(seed, name, *read_curve(path), columns, args.window))
    text = "\n".join(lines) + "\n"
    print(text, end="")
    if args.out:
        atomic_write_text(args.out, text)


if __name__ == "__main__":
    main()
