"""
The proxy-noise summary table of issue 10 ("DPC below adjusted wherever ``proxy_noise`` >= 0.3") from model-error
sweep folders: per folder and horizon the raw MSE of each model (mean over seeds), DPC / adjusted as the ratio of the
seed means with the number of seeds in which dpc is below adjusted, the paired difference dpc - adjusted (mean and
its standard error over seeds), DPC / naive, and the share of the removable bias removed, (naive - dpc) /
(naive - oracle). Reads only the rows the sweeps wrote::

    python benchmarks/proxy_noise_table.py results/model_error/proxy_noise_v3/*_0.3 results/model_error/proxy_noise_v3/*_1.0 \
        --out results/model_error/proxy_noise_v3/table.md

``--replace-from`` (alias ``--oracle``) takes the rows of the models other sweep folders measured from there, one
folder per folder and in the same order (e.g. an oracle-only sweep of the same cells after the oracle's data changed,
or a dpc-only sweep with other bridge kwargs), as ``python -m sb3_dpc.report --replace-from`` does: the benchmark must
be the same (only the models, their kwargs and the seeds may differ), and the folders' own rows of those models are
not used. It may be given more than once; later groups replace earlier ones. The last column is the median fit
seconds of dpc and naive. ``--compare-dpc`` takes dpc-only sweeps of the same cells (one folder per folder; e.g. the
same bridge with another solver) and adds their dpc's mean, the paired difference of the table's dpc from it (with the
seeds where the table's is below) and its median fit seconds.
"""

import argparse
import math
from collections import defaultdict
from pathlib import Path

import numpy as np

from sb3_dpc.experiments.replace import check_sweep_rows, model_error_rows
from sb3_dpc.experiments.sweep import read_grid
from sb3_dpc.utils import atomic_write_text

MODELS = ("naive", "adjusted", "dpc", "oracle")


Values = dict[tuple[str, int], dict[int, float]]  # (model, horizon) -> seed -> value


def load_folder(folder: Path, replace_from: list[Path] = ()) -> tuple[dict[str, object], Values, Values]:
    """
    The folder's environment kwargs, its errors and its fit seconds, each (model, horizon) -> seed -> the rows' raw
    MSE / ``fit_seconds``; the rows of the models each sweep in ``replace_from`` measured come from there, in order
    (the report's ``--replace-from``: the same benchmark required).
    """
    rows = check_sweep_rows(folder)
    for row in rows:
        if row.get("status") != "done":
            raise ValueError(f"{folder}: cell {row['cell']} is not finished (status {row.get('status')!r})")
    env_kwargs = read_grid(folder)["cells"][0]["spec"]["env_kwargs"]
    model_rows, _, _ = model_error_rows(folder, rows, replace_from)
    errors: Values = defaultdict(dict)
    seconds: Values = defaultdict(dict)
    for row in model_rows:
        errors[(row["model"], row["horizon"])][row["seed"]] = row["mse"]
        seconds[(row["model"], row["horizon"])][row["seed"]] = row["fit_seconds"]
    return env_kwargs, errors, seconds


def _paired(values: dict[int, float], others: dict[int, float], seeds: list[int]) -> str:
    """'mean ± s.e. (seeds below)' of the paired differences values - others over ``seeds``."""
    diff = np.array([values[s] - others[s] for s in seeds])
    stderr = float(diff.std(ddof=1) / math.sqrt(len(diff))) if len(diff) > 1 else float("nan")
    return f"{diff.mean():+.3f} ± {stderr:.3f} ({int((diff < 0).sum())}/{len(seeds)})"


def table(folders: list[Path], replace_from: list[list[Path]] = (), compare_dpc: list[Path] | None = None) -> str:
    """
    The summary table of ``folders``; each group of ``replace_from`` has one folder per folder, same order, and so has
    ``compare_dpc``: sweeps whose dpc rows (another bridge, the same data and seeds) the table's dpc is compared with.
    """
    for group in [*replace_from, *([compare_dpc] if compare_dpc else [])]:
        if len(group) != len(folders):
            raise ValueError(f"--replace-from / --compare-dpc need one folder per folder ({len(folders)}), got {len(group)}")
    header = (
        "| task | σ | horizon | seeds | naive | adjusted | dpc | oracle | DPC / adjusted (seeds below) "
        "| dpc − adjusted ± s.e. | DPC / naive | share | fit s, dpc / naive (medians) |"
    )
    if compare_dpc:
        header += " compared dpc | dpc − compared ± s.e. (seeds below) | compared fit s |"
    lines = [header, "|---" * header.count(" | ") + "|---|"]
    for index, folder in enumerate(folders):
        replacing = [group[index] for group in replace_from]
        env_kwargs, errors, seconds = load_folder(folder, replacing)
        if compare_dpc:
            _, compared, compared_seconds = load_folder(compare_dpc[index])
        task = folder.name.rsplit("_", 1)[0]
        for horizon in sorted({h for _, h in errors}):
            per_model = {model: errors.get((model, horizon), {}) for model in MODELS}
            seeds = sorted(set.intersection(*(set(values) for values in per_model.values())))
            if any(len(values) != len(seeds) for values in per_model.values()):
                raise ValueError(f"{folder}: the models were not all measured on the same seeds at horizon {horizon}")
            mean = {model: float(np.mean([per_model[model][s] for s in seeds])) for model in MODELS}
            diff = np.array([per_model["dpc"][s] - per_model["adjusted"][s] for s in seeds])
            below = int((diff < 0).sum())
            stderr = float(diff.std(ddof=1) / math.sqrt(len(diff))) if len(diff) > 1 else float("nan")
            gap = mean["naive"] - mean["oracle"]
            share = (mean["naive"] - mean["dpc"]) / gap if gap != 0 else float("nan")
            fit = {model: float(np.median(list(seconds[(model, horizon)].values()))) for model in ("dpc", "naive")}
            line = (
                f"| {task} | {env_kwargs.get('proxy_noise')} | {horizon} | {len(seeds)} | {mean['naive']:.3f} | "
                f"{mean['adjusted']:.3f} | {mean['dpc']:.3f} | {mean['oracle']:.3f} | "
                f"{mean['dpc'] / mean['adjusted']:.2f} ({below}/{len(seeds)}) | {diff.mean():+.3f} ± {stderr:.3f} | "
                f"{mean['dpc'] / mean['naive']:.2f} | {share:.2f} | {fit['dpc']:.0f} / {fit['naive']:.0f} |"
            )
            if compare_dpc:
                other = compared.get(("dpc", horizon), {})
                if set(other) != set(seeds):
                    raise ValueError(f"{compare_dpc[index]}: dpc was not measured on the seeds {seeds} at horizon {horizon}")
                other_fit = float(np.median(list(compared_seconds[("dpc", horizon)].values())))
                line += (
                    f" {np.mean([other[s] for s in seeds]):.3f} | {_paired(per_model['dpc'], other, seeds)} |"
                    f" {other_fit:.0f} |"
                )
            lines.append(line)
    return "\n".join(lines) + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folders", nargs="+", type=Path, help="model-error sweep folders (each with grid.json and rows/)")
    parser.add_argument(
        "--replace-from",
        "--oracle",
        dest="replace_from",
        nargs="+",
        type=Path,
        action="append",
        default=[],
        help="take the rows of the models these folders measured from them, one folder per folder, same order "
        "(repeatable; later groups win)",
    )
    parser.add_argument(
        "--compare-dpc",
        nargs="+",
        type=Path,
        default=None,
        help="dpc-only sweeps of the same cells (one folder per folder, same order) to compare the table's dpc with",
    )
    parser.add_argument("--out", type=Path, default=None, help="markdown file to write (default: print only)")
    args = parser.parse_args()
    text = table(args.folders, args.replace_from, args.compare_dpc)
    print(text, end="")
    if args.out is not None:
        atomic_write_text(args.out, text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
