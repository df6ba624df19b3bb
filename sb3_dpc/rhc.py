"""
Off-policy evaluation on the RHC data (seed §4.2, Fig. 3, Table 7), beside the standard proximal analysis:

    python -m sb3_dpc.rhc --data ../shared/data/rhc/rhc.csv --proxies 2 4 6 8 --runs 20 --out results/rhc/

For each proxy set (the top 2 / 4 / 6 / 8 of the seed's preset or of our screening, or one explicit ``--z`` /
``--w`` choice) and each estimator (ols, p2sls, vanilla, pFQE, PCI, DPC): fit on all rows and on ``--runs``
bootstrap resamples of the patients (resample r: rows and model seed from ``seed + 1 + r``, the same resamples for
every estimator), estimating the value of always-treat, never-treat and the clinicians' observed policy. X is coded
by ``--covariates`` (default: the 68-covariate coding of the standard analysis) and Y by ``--outcome``. Outputs in
``--out``: the log-MSE of the clinicians' policy value against the factual mean outcome (the seed's reference,
appendix I.1) per resample as CSV and boxplots, the bootstrap ATEs as boxplots, every value as CSV, the ATE
V(always) - V(never) per estimator with its bootstrap standard error and 95 % interval (and for ols / p2sls the
sandwich standard error and interval) and each estimator's runtime as CSV and markdown (the command that regenerates
them at the top), and the screening table. An estimator that does not apply to a proxy set (p2sls with fewer Z than
W columns) is reported as such and skipped. ``--json PATH`` writes the value and ATE rows. All files are written
atomically.
"""

import argparse
import os
import shlex
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch as th  # noqa: E402
from tqdm import tqdm  # noqa: E402

from sb3_dpc.cli import int_at_least, positive_float, positive_int, torch_device  # noqa: E402
from sb3_dpc.ope.data import CODINGS, DEFAULT_RHC_PATH, OUTCOMES, Table, encode_rhc, read_rhc_csv, rhc_outcome  # noqa: E402
from sb3_dpc.ope.estimators import (  # noqa: E402
    ESTIMATORS,
    LINEAR_ESTIMATORS,
    ReplicatedValues,
    bootstrap_rows,
    make_estimator,
    replicate_values,
)
from sb3_dpc.ope.policies import POLICIES  # noqa: E402
from sb3_dpc.ope.screening import SEED_PROXY_W, SEED_PROXY_Z, Screening, proxy_set, rank_proxies, screen_proxies  # noqa: E402
from sb3_dpc.utils import atomic_write_json, atomic_write_text  # noqa: E402

SELECTIONS: tuple[str, ...] = ("seed", "screening")
#: the policy whose value is compared with the factual mean outcome (seed appendix I.1)
REFERENCE_POLICY = "clinicians"
ProxySets = dict[int, tuple[tuple[str, ...], tuple[str, ...]]]
Results = dict[tuple[str, int], ReplicatedValues]
#: (estimator, proxy-set size) -> why the estimator was not applied
Skipped = dict[tuple[str, int], str]


def _names(value: str) -> tuple[str, ...]:
    names = tuple(name.strip() for name in value.split(",") if name.strip())
    if not names:
        raise argparse.ArgumentTypeError(f"expected comma-separated column names, got {value!r}")
    return names


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m sb3_dpc.rhc", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data", type=Path, default=DEFAULT_RHC_PATH, help="the RHC csv (default: %(default)s)")
    parser.add_argument("--proxies", type=positive_int, nargs="+", help="proxy-set sizes (even; default 2 4 6 8)")
    parser.add_argument(
        "--selection", choices=SELECTIONS, help="rank proxies as the seed chose them (default), or by our screening"
    )
    parser.add_argument("--z", type=_names, help="explicit action-inducing proxies, e.g. pafi1,paco21 (with --w)")
    parser.add_argument("--w", type=_names, help="explicit outcome-inducing proxies, e.g. ph1,hema1 (with --z)")
    parser.add_argument(
        "--covariates", choices=CODINGS, default="standard", help="coding of X: the standard analysis' 68, or every column"
    )
    parser.add_argument("--outcome", choices=OUTCOMES, default="t3d30", help="Y (see sb3_dpc.ope.data)")
    parser.add_argument("--estimators", nargs="+", default=list(ESTIMATORS), help=f"subset of {list(ESTIMATORS)}")
    parser.add_argument("--runs", type=int_at_least(2), default=20, help="bootstrap resamples per estimator and proxy set")
    parser.add_argument("--seed", type=int_at_least(0), default=0, help="base seed")
    parser.add_argument("--max-gradient-steps", type=positive_int, default=400, help="gradient steps per fitted network")
    parser.add_argument("--hidden-sizes", type=positive_int, nargs="+", default=[64, 64], help="hidden widths of each network")
    parser.add_argument("--ensemble-size", type=positive_int, default=1, help="networks per fitted function")
    parser.add_argument("--learning-rate", type=positive_float, default=3e-3, help="Adam step size")
    parser.add_argument("--batch-size", type=positive_int, default=512, help="minibatch rows (kernel losses: >= 512)")
    parser.add_argument("--device", type=torch_device, default="cpu", help="torch device")
    parser.add_argument("--threads", type=positive_int, help="torch CPU threads (default: torch's)")
    parser.add_argument("--out", type=Path, default=Path("results/rhc"), help="output folder")
    parser.add_argument("--json", type=Path, help="also write the value and ATE rows to this JSON file")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def resolve_proxy_sets(args: argparse.Namespace, screening: Sequence[Screening]) -> ProxySets:
    """Proxy-set size -> (Z, W) from ``--z`` / ``--w`` or ``--proxies`` with ``--selection``."""
    if (args.z is None) != (args.w is None):
        raise ValueError("--z and --w go together (e.g. --z pafi1,paco21 --w ph1,hema1)")
    if args.z is not None:
        if args.proxies is not None:
            raise ValueError("use either --proxies (sizes) or an explicit --z / --w choice, not both")
        if args.selection is not None:
            raise ValueError("--selection ranks proxies for --proxies; an explicit --z / --w choice takes none")
        return {len(args.z) + len(args.w): (args.z, args.w)}
    selection = args.selection or "seed"
    z_ranking, w_ranking = (SEED_PROXY_Z, SEED_PROXY_W) if selection == "seed" else rank_proxies(screening)
    sizes = args.proxies if args.proxies is not None else [2, 4, 6, 8]
    return {size: proxy_set(size, z_ranking, w_ranking) for size in sizes}


def run_experiment(
    table: Table,
    proxy_sets: ProxySets,
    estimators: Sequence[str],
    n_runs: int,
    seed: int,
    estimator_kwargs: dict[str, Any],
    progress: bool = True,
    covariates: str = "standard",
    outcome: str = "t3d30",
) -> tuple[Results, Skipped]:
    """
    Every estimator on every proxy set: values of the built-in policies on all rows and on ``n_runs`` bootstrap
    resamples.

    :return: (estimator, proxy-set size) -> its replicated values, and the pairs skipped with the reason
    """
    results: Results = {}
    skipped: Skipped = {}
    with tqdm(total=len(proxy_sets) * len(estimators) * (n_runs + 1), disable=not progress, desc="rhc") as bar:
        for size, (proxy_z, proxy_w) in proxy_sets.items():
            data = encode_rhc(table, proxy_z, proxy_w, covariates, outcome)
            for name in estimators:
                bar.set_postfix_str(f"{size} proxies, {name}")
                reason = make_estimator(name).unsupported(data)
                if reason is not None:
                    skipped[name, size] = reason
                    bar.update(n_runs + 1)
                    continue
                results[name, size] = replicate_values(name, data, POLICIES, n_runs, seed, estimator_kwargs, bar.update)
    return results, skipped


def value_rows(results: Results) -> list[dict[str, Any]]:
    """JSON rows {"estimator", "policy", "proxies", "run", "value"} of every bootstrap resample."""
    return [
        {"estimator": name, "policy": policy, "proxies": size, "run": run, "value": value}
        for (name, size), result in results.items()
        for run, values in enumerate(result.runs)
        for policy, value in values.items()
    ]


def _ate(values: Mapping[str, float]) -> float:
    return values["always"] - values["never"]


ATE_FIELDS: tuple[str, ...] = (
    "estimator", "proxies", "ate", "se", "ci_low", "ci_high", "sandwich_se", "sandwich_low", "sandwich_high",
    "classical_se", "seconds",
)  # fmt: skip


def ate_rows(results: Results) -> list[dict[str, Any]]:
    """
    JSON rows of :data:`ATE_FIELDS`: the full-sample ATE, its robust bootstrap SE and 95 % percentile interval, and for ols /
    p2sls the sandwich SE with its interval and the classical SE (None for the others).
    """
    rows = []
    for (name, size), result in results.items():
        ate, se, low, high = result.interval(_ate)
        effect = result.effect
        analytic = (
            (None, None, None, None) if effect is None else (effect.se, effect.ci_low, effect.ci_high, effect.se_classical)
        )
        rows.append(dict(zip(ATE_FIELDS, (name, size, ate, se, low, high, *analytic, result.seconds), strict=True)))
    return rows


def log_mse(results: Results, reference: float) -> dict[tuple[str, int], np.ndarray]:
    """Per resample, log of the squared error of the clinicians' policy value against the factual mean outcome."""
    return {
        key: np.log(np.array([(values[REFERENCE_POLICY] - reference) ** 2 for values in result.runs]))
        for key, result in results.items()
    }


def bootstrap_floor(outcome: np.ndarray, n_runs: int, seed: int, reference: float) -> np.ndarray:
    """
    Per resample, the log squared deviation of the resample's own factual mean from the reference: the log-MSE an
    estimator reproducing each resample's mean outcome exactly would get (the resolution of the protocol; ols and
    p2sls, with an intercept, sit on it).
    """
    return np.log(
        np.array([(outcome[bootstrap_rows(len(outcome), seed + 1 + run)].mean() - reference) ** 2 for run in range(n_runs)])
    )


def _atomic_savefig(figure: plt.Figure, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        figure.savefig(tmp_name, format="png", dpi=120, bbox_inches="tight")
        os.replace(tmp_name, path)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise


def plot_boxes(
    samples: Mapping[tuple[str, int], np.ndarray],
    estimators: Sequence[str],
    sizes: Sequence[int],
    ylabel: str,
    path: Path,
    line: float | None = None,
) -> None:
    """Fig. 3 layout: one panel per proxy-set size, one box per estimator (those with samples), an optional dashed line."""
    figure, axes = plt.subplots(1, len(sizes), figsize=(3.4 * len(sizes), 3.4), sharey=True, squeeze=False)
    for ax, size in zip(axes[0], sizes, strict=True):
        names = [name for name in estimators if (name, size) in samples]
        ax.boxplot([samples[name, size] for name in names], tick_labels=names)
        if line is not None:
            ax.axhline(line, color="grey", linestyle="--", linewidth=1)
        ax.set_title(f"{size} proxies")
        ax.tick_params(axis="x", rotation=30)
    axes[0][0].set_ylabel(ylabel)
    _atomic_savefig(figure, path)
    plt.close(figure)


def _csv(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    def cell(value: Any) -> str:
        if value is None:
            return ""
        return f"{value:.6g}" if isinstance(value, float) else str(value)

    return "\n".join([",".join(header), *(",".join(cell(value) for value in row) for row in rows)]) + "\n"


def markdown_report(
    command: str,
    data_path: Path,
    n_rows: int,
    reference: float,
    proxy_sets: ProxySets,
    results: Results,
    skipped: Skipped,
    errors: dict[tuple[str, int], np.ndarray],
    floor: np.ndarray,
    estimators: Sequence[str],
    n_runs: int,
    covariates: str,
    outcome: str,
    x_columns: int,
) -> str:
    sizes = list(proxy_sets)
    header = "| estimator | " + " | ".join(f"{size} proxies" for size in sizes) + " |"
    rule = "|---|" + "---|" * len(sizes)
    lines = [
        "# RHC off-policy evaluation (seed §4.2, Fig. 3, Table 7)",
        "",
        "Regenerate with:",
        "",
        f"    {command}",
        "",
        f"Data: `{data_path}` ({n_rows} patients). Covariates: the `{covariates}` coding ({x_columns} columns of X with "
        f"the first proxy set); outcome Y = `{outcome}`. Reference: the factual mean of Y (the clinicians' policy), "
        f"{reference:.3f} days. Each estimator is fitted on all rows (point estimates) and on {n_runs} bootstrap "
        "resamples of the patients (the same resamples for every estimator); log-MSE = log((V_clinicians - "
        "reference)^2) per resample; intervals are 95 % bootstrap percentile intervals, the bootstrap SE is the robust "
        "one (interquartile range / 1.349: the just-identified p2sls has no finite moments, and a few resamples land "
        "far out), for ols and p2sls also the sandwich (HC0) SE and interval ± 1.96 SE.",
        "",
        "| proxies | Z (action-inducing) | W (outcome-inducing) |",
        "|---|---|---|",
        *(f"| {size} | {', '.join(z)} | {', '.join(w)} |" for size, (z, w) in proxy_sets.items()),
        "",
        "## ATE = V(always) - V(never), days of 30-day survival: estimate (bootstrap SE) [95 % interval]",
        "",
        header,
        rule,
    ]

    def cell(name: str, size: int, analytic: bool = False) -> str:
        if (name, size) in skipped:
            return "n/a"
        result = results[name, size]
        if analytic:
            effect = result.effect
            assert effect is not None
            return f"{effect.ate:+.2f} ({effect.se:.2f}) [{effect.ci_low:+.2f}, {effect.ci_high:+.2f}]"
        ate, se, low, high = result.interval(_ate)
        return f"{ate:+.2f} ({se:.2f}) [{low:+.2f}, {high:+.2f}]"

    for name in estimators:
        lines.append(f"| {name} | " + " | ".join(cell(name, size) for size in sizes) + " |")
        if name in LINEAR_ESTIMATORS:
            lines.append(f"| {name} (sandwich) | " + " | ".join(cell(name, size, analytic=True) for size in sizes) + " |")
    for (name, size), reason in skipped.items():
        lines += ["", f"n/a: {name} with {size} proxies: {reason}."]
    neural = [name for name in estimators if name not in LINEAR_ESTIMATORS]
    if neural:
        lines += [
            "",
            "## Median log-MSE of the clinicians' policy value (lower is better; best per size in bold)",
            "",
            "| estimator | " + " | ".join(f"{size} proxies" for size in sizes) + " |",
            rule,
        ]
        medians = {key: float(np.median(value)) for key, value in errors.items()}
        best = {size: min(neural, key=lambda name: medians[name, size]) for size in sizes}
        for name in neural:
            cells = [
                f"**{medians[name, size]:.2f}**" if best[size] == name else f"{medians[name, size]:.2f}" for size in sizes
            ]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines += [
            "| *each resample's own factual mean* | " + " | ".join(f"*{np.median(floor):.2f}*" for _ in sizes) + " |",
            "",
            "The last row is the resolution of the protocol: the log-MSE of an estimate that reproduces each resample's "
            "own mean outcome exactly (ols and p2sls do, by their intercept, and are left out). The dashed line in "
            "`logmse_boxplot.png` marks it.",
        ]
    lines += [
        "",
        "## Policy values on all rows (days)",
        "",
        "| estimator | proxies | " + " | ".join(POLICIES) + " |",
        "|---|---|" + "---|" * len(POLICIES),
    ]
    for size in sizes:
        for name in estimators:
            if (name, size) in results:
                point = results[name, size].point
                lines.append(f"| {name} | {size} | " + " | ".join(f"{point[policy]:.2f}" for policy in POLICIES) + " |")
    lines += [
        "",
        f"## Runtime (seconds for all {n_runs + 1} fits of one estimator and proxy set; per fit in brackets)",
        "",
        "| estimator | " + " | ".join(f"{size} proxies" for size in sizes) + " | total |",
        "|---|" + "---|" * (len(sizes) + 1),
    ]
    for name in estimators:
        seconds = [results[name, size].seconds for size in sizes if (name, size) in results]
        cells = [
            "n/a"
            if (name, size) not in results
            else f"{results[name, size].seconds:.1f} ({results[name, size].seconds / (n_runs + 1):.2f})"
            for size in sizes
        ]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {sum(seconds):.0f} |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> None:
    parser = make_parser()
    args = parser.parse_args(argv)
    try:
        unknown = sorted(set(args.estimators) - set(ESTIMATORS))
        if unknown:
            raise ValueError(f"unknown estimator(s) {unknown}; allowed: {list(ESTIMATORS)}")
        for flag, values in (("--estimators", args.estimators), ("--proxies", args.proxies or [])):
            if len(set(values)) < len(values):
                raise ValueError(f"{flag} names a value twice ({values}); give each once")
        table = read_rhc_csv(args.data)
        screening = screen_proxies(table)
        proxy_sets = resolve_proxy_sets(args, screening)
        encoded = [encode_rhc(table, z, w, args.covariates, args.outcome) for z, w in proxy_sets.values()]
    except (ValueError, FileNotFoundError) as error:
        parser.error(str(error))
    if args.threads is not None:
        th.set_num_threads(args.threads)
    estimator_kwargs = {
        "hidden_sizes": tuple(args.hidden_sizes),
        "ensemble_size": args.ensemble_size,
        "max_gradient_steps": args.max_gradient_steps,
        "learning_rate": args.learning_rate,
        "batch_size": args.batch_size,
        "device": args.device,
    }
    start = time.perf_counter()
    results, skipped = run_experiment(
        table,
        proxy_sets,
        args.estimators,
        args.runs,
        args.seed,
        estimator_kwargs,
        not args.no_progress,
        args.covariates,
        args.outcome,
    )
    outcome = rhc_outcome(table, args.outcome).astype(np.float64)
    reference = float(outcome.mean())
    errors = log_mse({key: value for key, value in results.items() if key[0] not in LINEAR_ESTIMATORS}, reference)
    floor = bootstrap_floor(outcome, args.runs, args.seed, reference)
    sizes = list(proxy_sets)
    command = shlex.join(["python", "-m", "sb3_dpc.rhc", *(sys.argv[1:] if argv is None else argv)])

    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    values, ates = value_rows(results), ate_rows(results)
    atomic_write_text(
        out / "values.csv", _csv(["estimator", "policy", "proxies", "run", "value"], [list(row.values()) for row in values])
    )
    atomic_write_text(
        out / "logmse.csv",
        _csv(
            ["estimator", "proxies", "run", "log_mse"],
            [[name, size, run, float(error)] for (name, size), runs in errors.items() for run, error in enumerate(runs)],
        ),
    )
    atomic_write_text(out / "ate.csv", _csv(ATE_FIELDS, [list(row.values()) for row in ates]))
    atomic_write_text(
        out / "screening.csv",
        _csv(
            ["name", "test", "statistic_a", "log10_p_a", "statistic_y", "log10_p_y", "z_score"],
            [[*row, row.z_score] for row in sorted(screening, key=lambda row: -row.z_score)],
        ),
    )
    neural = [name for name in args.estimators if name not in LINEAR_ESTIMATORS]
    if neural:
        plot_boxes(
            errors, neural, sizes, "log-MSE vs factual mean (clinicians)", out / "logmse_boxplot.png", float(np.median(floor))
        )
    elif (out / "logmse_boxplot.png").exists():  # an earlier run's figure would sit beside a README without its estimators
        (out / "logmse_boxplot.png").unlink()
        print(f"removed {out / 'logmse_boxplot.png'} of an earlier run: this run has no neural estimator")
    bootstrap_ates = {key: np.array([_ate(values) for values in result.runs]) for key, result in results.items()}
    plot_boxes(bootstrap_ates, args.estimators, sizes, "bootstrap ATE (days)", out / "ate_boxplot.png", 0.0)
    report = markdown_report(
        command,
        args.data,
        len(outcome),
        reference,
        proxy_sets,
        results,
        skipped,
        errors,
        floor,
        args.estimators,
        args.runs,
        args.covariates,
        args.outcome,
        encoded[0].x.shape[1],
    )
    atomic_write_text(out / "README.md", report)
    if args.json is not None:
        atomic_write_json(args.json, values + ates)
    print(report)
    print(f"wrote {out} in {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
