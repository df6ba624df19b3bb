"""
How far each RHC estimator lands from the known effect on the synthetic same-schema data with a linear outcome model
(``sb3_dpc.ope.make_synthetic_rhc``: true ATE 2 days, hidden U confounding treatment and survival, Z = 4 and W = 3
noisy measurements of U, the standard covariate coding), per data size, with the nuisance covariates held constant
or drawn as noise, over seeds:

    python benchmarks/rhc_synthetic_truth.py --sizes 2000 5735 --seeds 0 1 2 3 --out results/rhc/synthetic_truth.md

Writes a markdown table (and ``--json``) of ATE - truth per estimator: mean, range over the seeds, and for p2sls
how often its 95 % sandwich interval covers the truth.
"""

import argparse
import shlex
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

from sb3_dpc.ope.data import SYNTHETIC_W, SYNTHETIC_Z, encode_rhc, make_synthetic_rhc
from sb3_dpc.ope.estimators import ESTIMATORS, P2SLSEstimator, make_estimator
from sb3_dpc.ope.policies import always_treat, never_treat
from sb3_dpc.utils import atomic_write_json, atomic_write_text

POLICIES = {"always": always_treat, "never": never_treat}


def run(sizes: Sequence[int], seeds: Sequence[int], estimators: Sequence[str]) -> list[dict[str, Any]]:
    """One row per (size, nuisance, seed, estimator): the estimated ATE, the truth and the fit's seconds."""
    rows = []
    for size in sizes:
        for noise in (False, True):
            for seed in seeds:
                table, truth = make_synthetic_rhc(size, seed=seed, noise_covariates=noise, truth_samples=50_000)
                data = encode_rhc(table, SYNTHETIC_Z, SYNTHETIC_W)
                for name in estimators:
                    start = time.perf_counter()
                    estimator = make_estimator(name, seed=seed)
                    values = estimator.estimate(data, POLICIES)
                    row = {
                        "n": size,
                        "noise_covariates": noise,
                        "seed": seed,
                        "estimator": name,
                        "ate": values["always"] - values["never"],
                        "truth": truth.ate,
                        "seconds": time.perf_counter() - start,
                    }
                    if isinstance(estimator, P2SLSEstimator):
                        effect = estimator.effect(data)
                        row["covered"] = bool(effect.ci_low <= truth.ate <= effect.ci_high)
                    rows.append(row)
                    print(f"n={size} noise={noise} seed={seed} {name}: {row['ate'] - truth.ate:+.2f}", flush=True)
    return rows


def report(rows: list[dict[str, Any]], command: str, estimators: Sequence[str]) -> str:
    lines = [
        "# RHC estimators against the linear truth (synthetic same-schema data)",
        "",
        "Regenerate with:",
        "",
        f"    {command}",
        "",
        "`make_synthetic_rhc`: true ATE = 2 days; a hidden U ~ N(0, 1) raises the treatment's logit by 1.5 U and "
        "shortens survival by 4.5 U days; Y is linear in A, U and the measured confounder aps1; Z = pafi1, paco21, "
        "wtkilo1, hrt1 and W = ph1, hema1, age are U plus unit-variance noise (ca, an ordinal of U, stays in X); "
        "standard coding (about 70 columns of X, constant when the nuisance covariates are held constant). Every "
        "estimator at its CLI defaults (2 x 64 networks, 400 gradient steps, minibatch 512), point estimates on all "
        "rows, model seed = data seed. Cells: mean of ATE - truth over the seeds [min, max]; for p2sls also how "
        "many of its 95 % sandwich intervals cover the truth.",
        "",
        "| n | nuisance covariates | " + " | ".join(estimators) + " |",
        "|---|---|" + "---|" * len(estimators),
    ]
    configurations = sorted({(row["n"], row["noise_covariates"]) for row in rows})
    for size, noise in configurations:
        cells = []
        for name in estimators:
            selected = [row for row in rows if (row["n"], row["noise_covariates"], row["estimator"]) == (size, noise, name)]
            errors = np.array([row["ate"] - row["truth"] for row in selected])
            cell = f"{errors.mean():+.2f} [{errors.min():+.2f}, {errors.max():+.2f}]"
            if "covered" in selected[0]:
                cell += f", covered {sum(row['covered'] for row in selected)}/{len(selected)}"
            cells.append(cell)
        lines.append(f"| {size} | {'noise' if noise else 'constant'} | " + " | ".join(cells) + " |")
    seconds = {name: np.mean([row["seconds"] for row in rows if row["estimator"] == name]) for name in estimators}
    lines += ["", "Mean seconds per fit: " + ", ".join(f"{name} {value:.1f}" for name, value in seconds.items()) + "."]
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[2000, 5735], help="rows of the synthetic data")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3], help="data and model seeds")
    parser.add_argument("--estimators", nargs="+", default=list(ESTIMATORS), help=f"subset of {list(ESTIMATORS)}")
    parser.add_argument("--out", type=Path, default=Path("results/rhc/synthetic_truth.md"), help="markdown report")
    parser.add_argument("--json", type=Path, help="also write the rows to this JSON file")
    args = parser.parse_args(argv)
    unknown = sorted(set(args.estimators) - set(ESTIMATORS))
    if unknown:
        parser.error(f"unknown estimator(s) {unknown}; allowed: {list(ESTIMATORS)}")
    if min(args.sizes) < 10:
        parser.error(f"--sizes must be >= 10, got {args.sizes}")
    th.set_num_threads(1)
    rows = run(args.sizes, args.seeds, args.estimators)
    command = shlex.join(["python", "benchmarks/rhc_synthetic_truth.py", *(sys.argv[1:] if argv is None else argv)])
    text = report(rows, command, args.estimators)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out, text)
    if args.json is not None:
        atomic_write_json(args.json, rows)
    print(text)


if __name__ == "__main__":
    main()
