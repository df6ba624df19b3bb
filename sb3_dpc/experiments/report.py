"""
Every table and figure of a sweep, from its rows alone (``<sweep>/rows/*.json`` and the command in ``grid.json``):

    python -m sb3_dpc.report results/sweeps/linear

Training rows: ``report.md`` (per task: IQM of the final deployed return with stratified-bootstrap 95 % CIs, the
probability of improvement of sac-dpc over sac-mbpo and over sac-mbpo-oracle, the share of the sac-mbpo →
sac-mbpo-oracle gap sac-dpc closes (and, with sac-mbpo-do runs, the share sac-mbpo-do closes and sac-dpc's share of
the sac-mbpo → sac-mbpo-do gap), all again on the mean of each run's last ``--last-evals`` evaluations, wall clock
per env step and the machines it was measured on, the world model's error inside the runs at the Table 3 steps and
averaged over each run with bridge / naive per host, the runs that end early, the cells left out with why and the grid's
cells without a row yet),
``report.json`` (the same numbers), ``learning_curves.png`` (IQM with 95 % CI bands) and
``performance_profiles.png``. Model-error rows: ``model_error.md`` (the tables of ``python -m sb3_dpc.model_error``).
``--replace-from`` takes some of the rows from other sweeps (:mod:`sb3_dpc.experiments.replace`).
"""

import argparse
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from rliable import plot_utils

from sb3_dpc.cli import OneLineArgumentParser, int_at_least, positive_int
from sb3_dpc.experiments.aggregate import (
    DEFAULT_PAIRS,
    GAPS,
    IN_RUN_MEAN_FROM,
    LAST_EVALUATIONS,
    Group,
    error_key_order,
    final_scores,
    gap_closed,
    group_rows,
    host_ratios,
    improvement_probabilities,
    in_run_error_means,
    in_run_model_errors,
    iqm_estimates,
    last_mean_scores,
    learning_curves,
    performance_profiles,
)
from sb3_dpc.experiments.replace import check_sweep_rows, model_error_rows, replacement_kinds, training_rows
from sb3_dpc.experiments.sweep import read_grid
from sb3_dpc.model_error import aggregate, markdown_report
from sb3_dpc.utils import atomic_write_json, atomic_write_text


def _save(fig: Figure, path: Path) -> None:
    tmp = path.with_name(f".{path.stem}.partial{path.suffix}")
    fig.savefig(tmp, dpi=120)
    tmp.replace(path)


def _timing(runs: list[dict[str, Any]]) -> dict[str, float]:
    timings = [row["timing"] for row in runs]
    return {
        "ms_per_env_step": 1000 * float(np.mean([t["wall_seconds"] / t["n_timesteps"] for t in timings])),
        "wall_seconds": float(np.mean([t["wall_seconds"] for t in timings])),
        "model_fit_seconds": float(np.mean([t.get("model_fit_seconds", 0.0) for t in timings])),
        "rollout_seconds": float(np.mean([t.get("rollout_seconds", 0.0) for t in timings])),
    }


#: the machine label of a timing written before timings recorded their machine
UNRECORDED_MACHINE = "not recorded"


def machine_label(machine: dict[str, Any] | None) -> str:
    """``"<cpu>, <cores> cores, <threads> torch threads"`` of a timing's ``machine``."""
    if machine is None:
        return UNRECORDED_MACHINE
    return f"{machine['cpu']}, {machine['cores']} cores, {machine['torch_threads']} torch threads"


def machine_counts(runs: list[dict[str, Any]]) -> dict[str, int]:
    """How many runs were timed on each machine; a continued run (``timing.segments``) once per machine it ran on."""
    counts: dict[str, int] = {}
    for row in runs:
        timing = row["timing"]
        segments = timing.get("segments", [timing])
        machines = [segment.get("machine") for segment in segments]
        for label in dict.fromkeys(machine_label(machine) for machine in machines):
            counts[label] = counts.get(label, 0) + 1
    return counts


def summarise(
    groups: list[Group], reps: int, seed: int, in_run_from: int = IN_RUN_MEAN_FROM, last: int = LAST_EVALUATIONS
) -> list[dict[str, Any]]:
    """
    Per group: IQM ± CI and timing per algo, the probabilities of improvement (on the final deployed return, and on
    the mean of each run's ``last`` evaluations), and the in-run model errors (at the table's steps, and averaged over
    each run from ``in_run_from`` env steps with the bridge / naive ratios per host), JSON-able.
    """
    out = []
    for group in groups:
        scores, last_scores = final_scores(group), last_mean_scores(group, last)
        iqm, last_iqm = iqm_estimates(scores, reps, seed), iqm_estimates(last_scores, reps, seed)
        algos = [
            {
                "algo": algo,
                "n_seeds": len(runs),
                "seeds": [row["seed"] for row in runs],
                "final_step": max(row["timesteps"][-1] for row in runs),
                "iqm": iqm[algo][0],
                "ci": _ci(iqm[algo], len(runs) > 1),
                "mean": float(scores[algo].mean()),
                "last_mean_iqm": last_iqm[algo][0],
                "last_mean_ci": _ci(last_iqm[algo], len(runs) > 1),
                "last_mean_mean": float(last_scores[algo].mean()),
                **_timing(runs),
            }
            for algo, runs in group.runs.items()
        ]
        n_runs = {algo: len(runs) for algo, runs in group.runs.items()}
        improvement, last_improvement = (
            [
                {"x": x, "y": y, "probability": p, "ci": _ci((p, low, high), max(n_runs[x], n_runs[y]) > 1)}
                for (x, y), (p, low, high) in improvement_probabilities(values, DEFAULT_PAIRS, reps, seed).items()
            ]
            for values in (scores, last_scores)
        )
        last_step = max(row["timesteps"][-1] for runs in group.runs.values() for row in runs)
        short = [
            {"algo": algo, "seed": row["seed"], "final_step": row["timesteps"][-1]}
            for algo, runs in group.runs.items()
            for row in runs
            if row["timesteps"][-1] < last_step
        ]
        means = in_run_error_means(group, in_run_from)
        points, last_points = ({a: v[0] for a, v in estimates.items()} for estimates in (iqm, last_iqm))
        out.append({
            "env": group.env, "variant": group.variant, "algos": algos, "probability_of_improvement": improvement,
            "machines": machine_counts([row for runs in group.runs.values() for row in runs]),
            "last_evaluations": last, "probability_of_improvement_last_mean": last_improvement, "short_runs": short,
            "gaps": [
                {"algos": list(gap), "final": gap_closed(points, gap), "last_mean": gap_closed(last_points, gap)}
                for gap in GAPS if set(gap) <= set(group.runs)
            ],
            "in_run_model_error": in_run_model_errors(group), "in_run_model_error_means": means,
            "host_ratios": host_ratios(means, {a["algo"]: a["ms_per_env_step"] for a in algos}),
        })  # fmt: skip
    return out


def _ci(estimate: tuple[float, float, float], resampled: bool) -> list[float] | None:
    """The CI of ``(point, low, high)``; ``None`` where a single run per side makes every resample the same."""
    return [estimate[1], estimate[2]] if resampled else None


def _estimate(point: float, ci: list[float] | None) -> str:
    return f"{point:.2f} [{ci[0]:.2f}, {ci[1]:.2f}]" if ci is not None else f"{point:.2f} [one run: no CI]"


def _gap_line(share: float | None, what: str, algos: Sequence[str]) -> list[str]:
    bridge, naive, reference = algos
    text = (
        f"{100 * share:.0f} %"
        if share is not None
        else f"undefined ({reference}'s IQM is not above {naive}'s: no gap to close)"
    )
    return [
        "",
        f"Share of the {naive} → {reference} gap that {bridge} closes on {what}, (IQM({bridge}) − IQM({naive})) / "
        f"(IQM({reference}) − IQM({naive})): {text}.",
    ]


def markdown(
    summary: list[dict[str, Any]],
    left_out: list[dict[str, Any]],
    commands: list[str],
    reps: int,
    not_run: list[str] | None = None,
    replacements: Sequence[str] = (),
) -> str:
    """
    ``report.md``: the commands (the sweep's, a line per sweep whose runs replace some of its runs, the report's),
    then per group the IQM table, the probabilities of improvement and the timing; the cells left out, and the grid's
    cells without a row (``not_run``).
    """
    lines = [f"Sweep: `{commands[0]}`", ""] + [line for text in replacements for line in (text, "")]
    lines += [f"Report: `{commands[1]}`", ""]
    lines += [
        f"Final deployed return (kappa = 0, the last evaluation of each run): IQM over seeds [stratified-bootstrap "
        f"95 % CI, {reps} resamples] (rliable). Probability of improvement P(X > Y): the chance that a run of X beats "
        "a run of Y, with its 95 % CI.",
        "",
    ]
    for entry in summary:
        name = entry["env"] + (f" [{entry['variant']}]" if entry["variant"] else "")
        lines += [f"### {name}", "", "| algo | seeds | env steps | IQM [95 % CI] | mean | ms per env step | model fit s | "
                  "rollout s |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for algo in entry["algos"]:
            lines.append(
                f"| {algo['algo']} | {algo['n_seeds']} | {algo['final_step']} | {_estimate(algo['iqm'], algo['ci'])} "
                f"| {algo['mean']:.2f} | {algo['ms_per_env_step']:.1f} | {algo['model_fit_seconds']:.1f} | "
                f"{algo['rollout_seconds']:.1f} |"
            )
        lines += _machines_line(entry["machines"])
        if entry["short_runs"]:
            runs = ", ".join(f"{r['algo']} seed {r['seed']} ({r['final_step']})" for r in entry["short_runs"])
            lines += [
                "",
                f"Runs whose last evaluation is before the group's last one ({max(a['final_step'] for a in entry['algos'])} "
                f"env steps): {runs}; their final return is from that step, and the learning curves stop at the "
                "steps every run evaluated at.",
            ]
        lines += _improvement_table(entry["probability_of_improvement"])
        for gap in entry["gaps"]:
            lines += _gap_line(gap["final"], "the final return", gap["algos"])
        lines += [
            "",
            f"The mean of each run's last {entry['last_evaluations']} evaluations (all of them in a run with fewer; a "
            "steadier endpoint than the last evaluation alone): IQM over seeds [95 % CI] and P(X > Y) on it.",
            "",
            "| algo | IQM [95 % CI] | mean |",
            "|---|---|---|",
        ]
        for algo in entry["algos"]:
            lines.append(
                f"| {algo['algo']} | {_estimate(algo['last_mean_iqm'], algo['last_mean_ci'])} | {algo['last_mean_mean']:.2f} |"
            )
        lines += _improvement_table(entry["probability_of_improvement_last_mean"])
        for gap in entry["gaps"]:
            lines += _gap_line(gap["last_mean"], f"the mean of the last {entry['last_evaluations']} evaluations", gap["algos"])
        if entry["in_run_model_error"]:
            lines += _in_run_table(entry["in_run_model_error"])
        if entry["in_run_model_error_means"]:
            lines += _in_run_means_table(entry["in_run_model_error_means"], entry["host_ratios"])
        lines.append("")
    if left_out:
        lines += ["Cells left out of the aggregates:", ""]
        lines += [f"- {row['cell']}: {row['left_out']}" for row in left_out]
        lines.append("")
    if not_run:
        lines += [f"Cells of the grid without a row yet (not run, or running): {len(not_run)}", ""]
        lines += [f"- {cell}" for cell in not_run]
        lines.append("")
    return "\n".join(lines)


def _machines_line(machines: dict[str, int]) -> list[str]:
    """Where the wall clocks above were measured: they compare only between runs on one machine."""
    counts = "; ".join(f"{label}: {n}" for label, n in machines.items())
    return ["", f"Wall clock measured on (runs per machine; a continued run once per machine it ran on): {counts}."]


def _improvement_table(pairs: list[dict[str, Any]]) -> list[str]:
    if not pairs:
        return []
    lines = ["", "| X | Y | P(X > Y) [95 % CI] |", "|---|---|---|"]
    for pair in pairs:
        lines.append(f"| {pair['x']} | {pair['y']} | {_estimate(pair['probability'], pair['ci'])} |")
    return lines


def _in_run_table(errors: list[dict[str, Any]]) -> list[str]:
    """The seed's Table 3 layout: algo x env steps, the held-out k-step errors the runs logged."""
    steps = sorted({e["step"] for e in errors})
    keys = sorted({e["key"] for e in errors}, key=error_key_order)
    cells = {(e["algo"], e["step"], e["key"]): e for e in errors}
    lines = [
        "",
        "World-model error inside the runs (seed Table 3 analogue): held-out interventional MSE against the oracle, "
        "the model of the previous fit from the real states since, at the logged evaluation nearest each step; mean "
        "± std over seeds (seeds). Keys: " + ", ".join(f"`{key}`" for key in keys) + ".",
        "",
        "| algo | key | " + " | ".join(str(step) for step in steps) + " |",
        "|---|---|" + "---|" * len(steps),
    ]
    for algo in dict.fromkeys(e["algo"] for e in errors):
        for key in keys:
            row = [
                f"{c['mean']:.4g} ± {c['std']:.2g} ({c['n_seeds']})" if (c := cells.get((algo, step, key))) else "–"
                for step in steps
            ]
            lines.append(f"| {algo} | {key} | " + " | ".join(row) + " |")
    return lines


def _in_run_means_table(means: list[dict[str, Any]], ratios: list[dict[str, Any]]) -> list[str]:
    """The in-run errors averaged over each run, per algo; then bridge / naive per host."""
    keys = list(dict.fromkeys(m["key"] for m in means))
    cells = {(m["algo"], m["key"]): m for m in means}
    start = means[0]["from"]
    lines = [
        "",
        f"The same errors averaged over each run from {start} env steps to its end (per seed the mean of its logged "
        "evaluations, then mean ± std over seeds (seeds); the per-seed means in brackets):",
        "",
        "| algo | " + " | ".join(f"`{key}`" for key in keys) + " |",
        "|---|" + "---|" * len(keys),
    ]
    for algo in dict.fromkeys(m["algo"] for m in means):
        row = []
        for key in keys:
            if (c := cells.get((algo, key))) is None:
                row.append("–")
                continue
            seeds = " / ".join(f"{value:.3g}" for value in c["per_seed"].values())
            row.append(f"{c['mean']:.4g} ± {c['std']:.2g} ({c['n_seeds']}) [{seeds}]")
        lines.append(f"| {algo} | " + " | ".join(row) + " |")
    if ratios:
        ratio_keys = list(dict.fromkeys(key for r in ratios for key in r["error_ratio"]))
        lines += [
            "",
            "Bridge / naive in each host (ratio of the seed means above; wall clock per env step from the first table):",
            "",
            "| bridge | naive | " + " | ".join(f"`{key}`" for key in ratio_keys) + " | ms per env step |",
            "|---|---|" + "---|" * (len(ratio_keys) + 1),
        ]
        for r in ratios:
            cols = [f"{r['error_ratio'][key]:.2f}" if key in r["error_ratio"] else "–" for key in ratio_keys]
            lines.append(f"| {r['bridge']} | {r['naive']} | " + " | ".join(cols) + f" | {r['ms_per_env_step_ratio']:.2f} |")
    return lines


def plot_learning_curves(groups: list[Group], reps: int, seed: int) -> tuple[Figure, dict[str, dict[str, int]]]:
    """IQM learning curves with 95 % CI bands, one panel per group; also the evaluation steps dropped per algo."""
    fig = Figure(figsize=(6 * len(groups), 4.5))
    axes = np.atleast_1d(fig.subplots(1, len(groups)))
    dropped = {}
    for ax, group in zip(axes, groups, strict=True):
        curves = learning_curves(group, reps, seed)
        plot_utils.plot_sample_efficiency_curve(
            curves.timesteps, curves.iqm, curves.ci, algorithms=list(curves.iqm), ax=ax, xlabel="env steps",
            ylabel="deployed return (IQM)", labelsize="medium", ticklabelsize="small",
        )  # fmt: skip
        ax.set_title(f"{group.name}: IQM, 95 % CI")
        ax.legend(fontsize="small")
        dropped[group.name] = curves.dropped_steps
    fig.tight_layout()
    return fig, dropped


def plot_performance_profiles(groups: list[Group], reps: int, seed: int = 0) -> Figure:
    """Score distributions (fraction of runs with a final deployed return above tau), one panel per group."""
    fig = Figure(figsize=(6 * len(groups), 4.5))
    axes = np.atleast_1d(fig.subplots(1, len(groups)))
    for ax, group in zip(axes, groups, strict=True):
        taus, profiles, cis = performance_profiles(final_scores(group), reps=reps, seed=seed)
        plot_utils.plot_performance_profiles(
            profiles, taus, performance_profile_cis=cis, ax=ax, xlabel=r"final deployed return ($\tau$)",
            ylabel=r"fraction of runs with return > $\tau$", labelsize="medium", ticklabelsize="small",
        )  # fmt: skip
        ax.set_title(group.name)
        ax.legend(ax.get_lines(), list(profiles), fontsize="small")
    fig.tight_layout()
    return fig


def write_report(
    sweep: str | Path,
    out: str | Path | None = None,
    reps: int = 2000,
    seed: int = 0,
    command: str = "",
    replace_from: list[str | Path] | None = None,
    in_run_from: int = IN_RUN_MEAN_FROM,
    last_evaluations: int = LAST_EVALUATIONS,
) -> list[Path]:
    """
    Regenerate the sweep's tables and figures from its rows; returns the files written.

    :param sweep: the sweep's results folder
    :param out: where to write (default ``<sweep>/report``)
    :param reps: bootstrap resamples
    :param seed: the bootstrap's seed
    :param command: the report command, written into ``report.md``
    :param replace_from: model-error sweeps whose rows replace the sweep's rows of the same (task, confounding, model),
        in order (e.g. one model re-measured after a change to it); their commands are listed in ``model_error.md``
    :param in_run_from: first env step of the in-run model error averaged over each run
    :param last_evaluations: evaluations averaged into the second endpoint score (the mean of each run's last ones)
    :raises ValueError: not a sweep folder, or no rows
    """
    if last_evaluations < 1:
        raise ValueError(f"--last-evals must be >= 1, got {last_evaluations}")
    if in_run_from < 0:
        raise ValueError(f"--in-run-from must be >= 0 env steps, got {in_run_from}")
    sweep = Path(sweep)
    rows = check_sweep_rows(sweep)
    # every replacement sweep is checked before anything is written
    kinds = [(Path(other), replacement_kinds(Path(other))) for other in replace_from or []]
    model_rows, replacements, other_failed = model_error_rows(sweep, rows, [o for o, k in kinds if "model_error" in k])
    rows, run_replacements, not_run = training_rows(sweep, rows, [o for o, k in kinds if "train" in k])
    out = Path(out) if out is not None else sweep / "report"
    out.mkdir(parents=True, exist_ok=True)
    commands = [read_grid(sweep)["command"], command]
    written = []
    groups, left_out = group_rows(rows)
    if groups or left_out or not_run:
        summary = summarise(groups, reps, seed, in_run_from, last_evaluations)
        payload: dict[str, Any] = {"sweep": commands[0], "report": command, "reps": reps, "groups": summary}
        payload["replaced_from"] = run_replacements
        payload["left_out"] = [{"cell": row["cell"], "why": row["left_out"]} for row in left_out]
        payload["not_run"] = not_run
        if groups:
            curves, dropped = plot_learning_curves(groups, reps, seed)
            payload["learning_curve_dropped_steps"] = dropped
            _save(curves, out / "learning_curves.png")
            _save(plot_performance_profiles(groups, reps, seed), out / "performance_profiles.png")
            written += [out / "learning_curves.png", out / "performance_profiles.png"]
        atomic_write_json(out / "report.json", payload)
        atomic_write_text(out / "report.md", markdown(summary, left_out, commands, reps, not_run, run_replacements))
        written += [out / "report.json", out / "report.md"]
    if model_rows:
        aggregates = aggregate(model_rows)
        n_steps, horizons = sorted({r["n_steps"] for r in model_rows}), sorted({r["horizon"] for r in model_rows})
        tables = markdown_report(aggregates, n_steps, horizons)
        if len(n_steps) == len(horizons) > 1:  # the seed's paired layout above; every (size, horizon) pair too
            tables += "\n## Every (env steps, horizon) pair\n\n" + markdown_report(aggregates, n_steps, horizons, grid=True)
        failed = [
            f"- {row['cell']}: failed: {row.get('error', '')}"
            for row in rows + other_failed
            if row["kind"] == "model_error" and row["status"] != "done"
        ]
        text = "".join(f"{line}\n\n" for line in [f"Sweep: `{commands[0]}`", *replacements, f"Report: `{command}`"])
        text += f"{tables}\n"
        if failed:
            text += "\nCells left out (failed):\n\n" + "\n".join(failed) + "\n"
        atomic_write_text(out / "model_error.md", text)
        written.append(out / "model_error.md")
    return written


def main(argv: list[str] | None = None) -> int:
    parser = OneLineArgumentParser(
        prog="sb3_dpc.report", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("sweep", help="a sweep's results folder (python -m sb3_dpc.sweep --out)")
    parser.add_argument("--out", default=None, help="where to write (default <sweep>/report)")
    parser.add_argument("--reps", type=positive_int, default=2000, help="bootstrap resamples")
    parser.add_argument("--seed", type=int_at_least(0), default=0, help="the bootstrap's seed")
    parser.add_argument(
        "--replace-from",
        action="append",
        default=[],
        metavar="SWEEP",
        help="a sweep whose rows replace the sweep's: model-error rows of the same (task, confounding, model), training "
        "runs of the same (env, variant, algo), those of every such sweep together; repeatable",
    )
    parser.add_argument(
        "--in-run-from",
        type=int,
        default=IN_RUN_MEAN_FROM,
        metavar="STEP",
        help=f"first env step of the in-run model error averaged over each run (default {IN_RUN_MEAN_FROM})",
    )
    parser.add_argument(
        "--last-evals",
        type=positive_int,
        default=LAST_EVALUATIONS,
        metavar="N",
        help=f"evaluations averaged into the second endpoint score, each run's last N (default {LAST_EVALUATIONS})",
    )
    args = parser.parse_args(argv)
    command = "python -m sb3_dpc.report " + shlex.join(sys.argv[1:] if argv is None else argv)
    try:
        written = write_report(
            args.sweep, args.out, args.reps, args.seed, command, args.replace_from, args.in_run_from, args.last_evals
        )
    except ValueError as error:
        parser.error(str(error))
    for path in written:
        print(f"wrote {path}")
    return 0
