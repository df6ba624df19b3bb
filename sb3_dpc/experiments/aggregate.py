"""
rliable aggregation of a training sweep's rows (Agarwal et al. 2021, "Deep RL at the edge of the statistical
precipice"): per task, the IQM of the final deployed return over seeds with stratified-bootstrap 95 % CIs, the
probability of improvement of one algorithm over another, performance profiles (fraction of runs above a return
tau) and IQM learning curves with CI bands. Each task is its own score matrix (runs × 1 task): returns of
different tasks are not on one scale, so nothing is averaged across tasks.
"""

import contextlib
import warnings
import zlib
from collections import defaultdict
from collections.abc import Iterator, Sequence
from typing import Any, NamedTuple

import numpy as np
from rliable import library as rly
from rliable import metrics

#: env steps of the in-run model-error table (the seed's Table 3 layout)
IN_RUN_ERROR_STEPS: tuple[int, ...] = (1000, 10000, 20000, 30000)

#: first env step of the in-run error averaged over a run: the model fits before it are on a few thousand rows
IN_RUN_MEAN_FROM: int = 7000

#: (the bridge, the naive model) in each host: the pairs of the in-run error's bridge / naive ratios
HOST_PAIRS: tuple[tuple[str, str], ...] = (
    ("sac-dpc", "sac-mbpo"),
    ("sac-dpc-m2ac", "sac-m2ac"),
    ("sac-dpc-macura", "sac-macura"),
)

#: evaluations averaged into the steadier endpoint score (:func:`last_mean_scores`)
LAST_EVALUATIONS = 10

#: (sac-dpc vs sac-mbpo, and vs the unconfounded reference), the comparisons the issue asks for; and, where a sweep
#: has the reference agent whose model sees do() outcomes, sac-dpc against it and it against sac-mbpo
DEFAULT_PAIRS: tuple[tuple[str, str], ...] = (
    ("sac-dpc", "sac-mbpo"),
    ("sac-dpc", "sac-mbpo-oracle"),
    ("sac-dpc", "sac-mbpo-do"),
    ("sac-mbpo-do", "sac-mbpo"),
)

#: (the bridge, the confounded naive model, the unconfounded reference): the gap of :func:`gap_closed`
GAP_ALGOS: tuple[str, str, str] = ("sac-dpc", "sac-mbpo", "sac-mbpo-oracle")

#: the gaps a report states where a sweep has their three algos: the bridge's share of the confounded → unconfounded
#: gap; the share sac-mbpo-do closes (a world model fitted on do() outcomes at the confounded agent's own states: the
#: most any deconfounding model can close, the rest being the reflex in the real data); the bridge's share of that
GAPS: tuple[tuple[str, str, str], ...] = (
    GAP_ALGOS,
    ("sac-mbpo-do", "sac-mbpo", "sac-mbpo-oracle"),
    ("sac-dpc", "sac-mbpo", "sac-mbpo-do"),
)


@contextlib.contextmanager
def _seeded_bootstrap(seed: int) -> Iterator[np.random.RandomState]:
    """
    A reproducible rliable bootstrap: yields the ``random_state`` to pass, and seeds numpy's global generator for the
    block, because rliable's bootstraps draw their resampled indices with ``np.random.choice`` (the global
    generator), not from ``random_state``; the global state is restored on exit. Also quiets arch's warning that its
    ``random_state`` argument will go (it still takes it).
    """
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", "random_state is deprecated", FutureWarning)
            yield np.random.RandomState(seed)
    finally:
        np.random.set_state(state)


def _key_seed(seed: int, key: str) -> int:
    """
    The bootstrap seed of one algorithm (or pair) under the report's ``seed``: derived from both, so that one key's
    CI does not depend on which other keys are aggregated beside it (adding a seed to one algorithm of a grid leaves
    the others' CIs as they were).
    """
    return int(np.random.SeedSequence([seed, zlib.crc32(key.encode())]).generate_state(1)[0])


def _interval_estimates(
    scores: dict[str, Any], metric: Any, reps: int, seed: int
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """rliable's ``get_interval_estimates``, one key at a time, each with its own seeded bootstrap."""
    points, intervals = {}, {}
    for key, value in scores.items():
        with _seeded_bootstrap(_key_seed(seed, key)) as random_state:
            point, interval = rly.get_interval_estimates({key: value}, metric, reps=reps, random_state=random_state)
        points[key], intervals[key] = point[key], interval[key]
    return points, intervals


class Group(NamedTuple):
    """The runs of one task (and variant): ``algo -> rows`` of the done training cells with evaluations."""

    env: str
    variant: str
    runs: dict[str, list[dict[str, Any]]]

    @property
    def name(self) -> str:
        return self.env + (f" [{self.variant}]" if self.variant else "")


def group_rows(rows: Sequence[dict[str, Any]]) -> tuple[list[Group], list[dict[str, Any]]]:
    """
    The done training rows with evaluations, grouped by (env, variant) and algo (seed order); and the training rows
    left out (failed cells, a snapshot's unfinished ones, runs without evaluations), each with the reason in
    ``"left_out"``.
    """
    groups: dict[tuple[str, str], dict[str, list[dict[str, Any]]]] = defaultdict(lambda: defaultdict(list))
    left_out = []
    for row in rows:
        if row.get("kind") != "train":
            continue
        if row["status"] == "partial":  # a snapshot's unfinished cell (sb3_dpc.experiments.snapshot)
            left_out.append({**row, "left_out": f"unfinished: trained to {row['trained_to']} env steps"})
        elif row["status"] != "done":
            left_out.append({**row, "left_out": f"failed: {row.get('error', '')}"})
        elif "final_deployed_return" not in row:
            left_out.append({**row, "left_out": "no evaluations (run with --eval-freq -1)"})
        else:
            groups[(row["env"], row.get("variant", ""))][row["algo"]].append(row)
    out = []
    for (env, variant), runs in groups.items():
        ordered = {algo: sorted(group, key=lambda row: row["seed"]) for algo, group in runs.items()}
        out.append(Group(env, variant, ordered))
    return out, left_out


def final_scores(group: Group) -> dict[str, np.ndarray]:
    """``algo -> (n_seeds, 1)`` matrix of final deployed returns (rliable's runs × tasks)."""
    return {algo: np.array([[row["final_deployed_return"]] for row in runs]) for algo, runs in group.runs.items()}


def last_mean_scores(group: Group, last: int = LAST_EVALUATIONS) -> dict[str, np.ndarray]:
    """
    ``algo -> (n_seeds, 1)`` matrix of each run's mean deployed return over its last ``last`` evaluations (all of them
    where it has fewer): an endpoint less noisy than the last evaluation alone.
    """
    if last < 1:
        raise ValueError(f"last must be >= 1 evaluation, got {last}")
    return {
        algo: np.array([[float(np.mean(row["deployed_return"][-last:]))] for row in runs]) for algo, runs in group.runs.items()
    }


def iqm_estimates(scores: dict[str, np.ndarray], reps: int = 2000, seed: int = 0) -> dict[str, tuple[float, float, float]]:
    """``algo -> (IQM, CI low, CI high)``: the interquartile mean with its stratified-bootstrap 95 % CI."""
    point, interval = _interval_estimates(scores, lambda x: np.array([metrics.aggregate_iqm(x)]), reps, seed)
    return {algo: (float(point[algo][0]), float(interval[algo][0, 0]), float(interval[algo][1, 0])) for algo in scores}


def improvement_probabilities(
    scores: dict[str, np.ndarray], pairs: Sequence[tuple[str, str]] = DEFAULT_PAIRS, reps: int = 2000, seed: int = 0
) -> dict[tuple[str, str], tuple[float, float, float]]:
    """
    ``(x, y) -> (P(X > Y), CI low, CI high)`` for the pairs whose both algorithms have runs: the probability that a
    run of X beats a run of Y (Mann-Whitney U / (n_x n_y)) with a stratified independent bootstrap 95 % CI.
    """
    present = [(x, y) for x, y in pairs if x in scores and y in scores]
    if not present:
        return {}
    point, interval = _interval_estimates(
        {f"{x},{y}": [scores[x], scores[y]] for x, y in present}, metrics.probability_of_improvement, reps, seed
    )
    out = {}
    for x, y in present:
        low, high = np.ravel(interval[f"{x},{y}"])
        out[(x, y)] = (float(point[f"{x},{y}"]), float(low), float(high))
    return out


def gap_closed(values: dict[str, float], algos: tuple[str, str, str] = GAP_ALGOS) -> float | None:
    """
    The share of the naive → reference gap the bridge closes, ``(bridge − naive) / (reference − naive)``, on one score
    per algo (the IQMs): 1 where the bridge matches the reference, 0 where it matches the naive model, below 0 where
    it is below the naive model. ``None`` where an algo is missing or the reference is not above the naive model
    (no gap to close).
    """
    bridge, naive, reference = algos
    if not all(algo in values for algo in algos) or values[reference] <= values[naive]:
        return None
    return (values[bridge] - values[naive]) / (values[reference] - values[naive])


def performance_profiles(
    scores: dict[str, np.ndarray], n_taus: int = 101, reps: int = 2000, seed: int = 0
) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, np.ndarray]]:
    """
    Score distributions: for each tau on a grid over the observed returns, the fraction of runs above tau, with
    95 % CIs (stratified bootstrap seeded by ``seed``); returns ``(taus, profiles, profile_cis)``.
    """
    values = np.concatenate([matrix.ravel() for matrix in scores.values()])
    taus = np.linspace(values.min(), values.max(), n_taus)
    # rliable's create_performance_profile, seeded (it takes no seed)
    profiles, cis = _interval_estimates(scores, lambda x: rly.score_distributions(x, taus), reps, seed)
    return taus, profiles, cis


class Curves(NamedTuple):
    """IQM learning curves: evaluation steps, ``algo -> IQM`` per step and ``algo -> (2, steps)`` CI."""

    timesteps: np.ndarray
    iqm: dict[str, np.ndarray]
    ci: dict[str, np.ndarray]
    dropped_steps: dict[str, int]


def learning_curves(group: Group, reps: int = 2000, seed: int = 0) -> Curves:
    """
    The IQM over seeds of the deployed return at each evaluation step, with stratified-bootstrap 95 % CIs; steps
    are those every run of the group evaluated at (``dropped_steps``: how many of an algo's steps were not).
    """
    common = sorted(set.intersection(*(set(row["timesteps"]) for runs in group.runs.values() for row in runs)))
    curves: dict[str, np.ndarray] = {}
    dropped: dict[str, int] = {}
    for algo, runs in group.runs.items():
        by_step = [dict(zip(row["timesteps"], row["deployed_return"], strict=True)) for row in runs]
        curves[algo] = np.array([[[returns[step] for step in common]] for returns in by_step])  # runs × 1 × steps
        dropped[algo] = max(len(row["timesteps"]) for row in runs) - len(common)

    def iqm_per_step(scores: np.ndarray) -> np.ndarray:
        return np.array([metrics.aggregate_iqm(scores[..., step]) for step in range(scores.shape[-1])])

    point, interval = _interval_estimates(curves, iqm_per_step, reps, seed)
    return Curves(np.array(common), point, interval, dropped)


def in_run_model_errors(group: Group, steps: Sequence[int] = IN_RUN_ERROR_STEPS) -> list[dict[str, Any]]:
    """
    The seed's Table 3 analogue: the held-out k-step interventional error of each run's world model as the training
    run logged it (``timing["kstep_errors"]``, see :class:`~sb3_dpc.callbacks.DPCDynamicsCallback`), at the
    evaluation nearest each of ``steps`` (within 10 % of it, or 500 steps), mean ± std over the seeds that have one;
    with the runs' ``reference_kstep_error_*`` (a ``reference_world_model``) after their own keys.

    :return: one entry per (algo, step, key) with ``mean``, ``std``, ``n_seeds`` and the ``timesteps`` used; algos
        without a logged series (model-free, or no oracle) are left out
    """
    out = []
    for algo, runs in group.runs.items():
        series = [row.get("timing", {}).get("kstep_errors") or [] for row in runs]
        keys = error_keys(series)
        for target in steps:
            nearest = [min(run, key=lambda entry: abs(entry["timesteps"] - target)) for run in series if run]
            picked = [entry for entry in nearest if abs(entry["timesteps"] - target) <= max(0.1 * target, 500)]
            for key in keys:
                values = [entry[key] for entry in picked if key in entry]
                if values:
                    out.append({
                        "algo": algo, "step": target, "key": key, "mean": float(np.mean(values)),
                        "std": float(np.std(values)), "n_seeds": len(values),
                        "timesteps": sorted(entry["timesteps"] for entry in picked if key in entry),
                    })  # fmt: skip
    return out


def error_key_order(key: str) -> tuple[bool, bool, int]:
    """Sort key of the in-run error keys: the run's model before a reference model, the state before the reward, by horizon."""
    return key.startswith("reference_"), "reward_" in key, int(key.rsplit("_", 1)[1])


def error_keys(series: list[list[dict[str, Any]]]) -> list[str]:
    """The logged ``*kstep_error_<k>`` keys (state and reward, :func:`error_key_order`)."""
    return sorted({key for run in series for entry in run for key in entry if "kstep_error_" in key}, key=error_key_order)


def in_run_error_means(group: Group, start: int = IN_RUN_MEAN_FROM) -> list[dict[str, Any]]:
    """
    The in-run k-step error averaged over a run: per seed the mean of the evaluations the run logged at
    ``timesteps >= start``, then mean ± std over the seeds.

    :return: one entry per (algo, key) with ``mean``, ``std``, ``n_seeds``, ``per_seed`` (seed -> mean) and
        ``n_evaluations`` (per seed, in seed order); algos without a logged series are left out
    :raises ValueError: ``start`` < 0
    """
    if start < 0:
        raise ValueError(f"start must be >= 0 env steps, got {start}")
    out = []
    for algo, runs in group.runs.items():
        series = [
            [entry for entry in row.get("timing", {}).get("kstep_errors") or [] if entry["timesteps"] >= start] for row in runs
        ]
        for key in error_keys(series):
            per_seed = {row["seed"]: [e[key] for e in run if key in e] for row, run in zip(runs, series, strict=True)}
            per_seed = {seed: float(np.mean(values)) for seed, values in per_seed.items() if values}
            counts = [sum(key in e for e in run) for run in series]
            values = list(per_seed.values())
            out.append({
                "algo": algo, "key": key, "from": start, "mean": float(np.mean(values)), "std": float(np.std(values)),
                "n_seeds": len(values), "per_seed": per_seed, "n_evaluations": [n for n in counts if n],
            })  # fmt: skip
    return out


def host_ratios(
    means: Sequence[dict[str, Any]], ms_per_env_step: dict[str, float], pairs: Sequence[tuple[str, str]] = HOST_PAIRS
) -> list[dict[str, Any]]:
    """
    Bridge / naive in each host the group has both of: the ratio of the seed means of each in-run error key (from
    :func:`in_run_error_means`) and of the wall clock per env step.
    """
    cells = {(m["algo"], m["key"]): m for m in means}
    out = []
    for bridge, naive in pairs:
        keys = [key for (algo, key) in cells if algo == bridge and (naive, key) in cells]
        if not keys:
            continue
        out.append({
            "bridge": bridge, "naive": naive,
            "error_ratio": {key: cells[(bridge, key)]["mean"] / cells[(naive, key)]["mean"] for key in keys},
            "ms_per_env_step_ratio": ms_per_env_step[bridge] / ms_per_env_step[naive],
        })  # fmt: skip
    return out
