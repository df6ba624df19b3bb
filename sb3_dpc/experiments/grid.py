"""
Grids of cells: training runs (env × algo × seed × variants of ``-params`` / ``--env-kwargs``) and the model-error
benchmark (task × confounding × seed). Every cell is checked here, before anything runs.
"""

import itertools
import re
from collections.abc import Sequence
from typing import Any

import yaml

from sb3_dpc.experiments.cells import Cell
from sb3_dpc.model_error import check_benchmark
from sb3_dpc.zoo.experiment import resolve_run


def flow_value(value: Any) -> str:
    """A value as one line of YAML flow text (what ``-params key:<text>`` reads back as ``value``)."""
    text = yaml.safe_dump(value, default_flow_style=True, width=10**9).strip()
    return text[:-3].strip() if text.endswith("...") else text


def _key_values(mapping: dict[str, Any]) -> list[str]:
    return [f"{key}:{flow_value(value)}" for key, value in mapping.items()]


def expand_variants(vary: dict[str, Any], flag: str) -> list[dict[str, Any]]:
    """
    The Cartesian product of ``{key: [v1, v2, ...]}``: one dict per combination (``[{}]`` when nothing varies).

    :param vary: the values of each varied key
    :param flag: the CLI flag, named in errors
    """
    for key, values in vary.items():
        if not isinstance(values, list) or not values:
            raise ValueError(f"{flag} expects key:[v1, v2, ...] (a non-empty YAML list), got {key}:{flow_value(values)}")
    keys = list(vary)
    return [dict(zip(keys, combination, strict=True)) for combination in itertools.product(*(vary[key] for key in keys))]


def _variant_name(params: dict[str, Any], env_kwargs: dict[str, Any]) -> str:
    parts = [f"{key}={flow_value(value)}" for key, value in {**params, **env_kwargs}.items()]
    return re.sub(r"[^A-Za-z0-9_.,=+-]", "", ",".join(parts))


def checkpoint_flags(save_freq: int | None) -> list[str]:
    """
    The run flags of a grid whose interrupted training cells continue from their latest checkpoint (every
    ``save_freq`` env steps, with the replay buffer) instead of starting again; [] for ``None``.

    :raises ValueError: ``save_freq`` < 1
    """
    if save_freq is None:
        return []
    if save_freq < 1:
        raise ValueError(f"--save-freq must be >= 1 (env steps between checkpoints), got {save_freq}")
    return ["--save-freq", str(save_freq), "--save-replay-buffer"]


def train_cells(
    envs: Sequence[str],
    algos: Sequence[str],
    seeds: Sequence[int],
    params: dict[str, Any] | None = None,
    env_kwargs: dict[str, Any] | None = None,
    vary_params: dict[str, Any] | None = None,
    vary_env_kwargs: dict[str, Any] | None = None,
    algo_params: dict[str, dict[str, Any]] | None = None,
    preset: str = "full",
    conf: str | None = None,
    n_timesteps: int | None = None,
    eval_freq: int | None = None,
    eval_episodes: int | None = None,
    run_flags: Sequence[str] = (),
    threads: int = 1,
) -> list[Cell]:
    """
    One training cell per env × algo × seed × variant, each the ``python -m sb3_dpc.run`` run of those arguments.

    :param envs: task names or env ids
    :param algos: ``--algo`` names
    :param seeds: the seeds
    :param params: ``-params`` of every cell
    :param env_kwargs: ``--env-kwargs`` of every cell
    :param vary_params: ``{key: [values]}``: a grid dimension per key, added to ``-params``
    :param vary_env_kwargs: ``{key: [values]}``: a grid dimension per key, added to ``--env-kwargs``
    :param algo_params: further ``-params`` for one algo only (``{algo: {key: value}}``)
    :param preset: ``--preset``
    :param conf: ``-conf``
    :param n_timesteps: ``-n``
    :param eval_freq: ``--eval-freq``
    :param eval_episodes: ``--eval-episodes``
    :param run_flags: further ``python -m sb3_dpc.run`` flags of every cell (e.g. ``["--verbose", "0"]``)
    :param threads: torch threads per cell (``--threads``)
    :raises ValueError: a bad env, algo, hyperparameter or value, named with what is allowed
    """
    params, env_kwargs, algo_params = params or {}, env_kwargs or {}, algo_params or {}
    unknown = sorted(set(algo_params) - set(algos))
    if unknown:
        raise ValueError(f"per-algo params for {unknown}, which are not in the grid's algos {list(algos)}")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be distinct, got {list(seeds)}")
    fixed_params = set(params).union(*map(set, algo_params.values()))
    for fixed, flag, varied, vary_flag in (
        (fixed_params, "-params", vary_params or {}, "--vary"),
        (set(env_kwargs), "--env-kwargs", vary_env_kwargs or {}, "--vary-env-kwargs"),
    ):
        both = sorted(fixed & set(varied))
        if both:
            raise ValueError(f"{both} given in both {flag} and {vary_flag}; give each key in one of them")
    cells = []
    for env in envs:
        for algo in algos:
            for varied in expand_variants(vary_params or {}, "--vary"):
                for varied_env in expand_variants(vary_env_kwargs or {}, "--vary-env-kwargs"):
                    cell_params = {**params, **algo_params.get(algo, {}), **varied}
                    cell_env_kwargs = {**env_kwargs, **varied_env}
                    env_id, algo_name, _ = resolve_run(
                        env, algo, preset, conf, cell_params, cell_env_kwargs, n_timesteps, eval_freq, eval_episodes
                    )
                    variant = _variant_name(varied, varied_env)
                    argv = ["--env", env_id, "--algo", algo_name, "--preset", preset]
                    for flag, value in (("-conf", conf), ("-n", n_timesteps), ("--eval-freq", eval_freq),
                                        ("--eval-episodes", eval_episodes)):  # fmt: skip
                        if value is not None:
                            argv += [flag, str(value)]
                    argv += list(run_flags)
                    if cell_params:
                        argv += ["-params", *_key_values(cell_params)]
                    if cell_env_kwargs:
                        argv += ["--env-kwargs", *_key_values(cell_env_kwargs)]
                    for seed in seeds:
                        cells.append(
                            Cell(
                                cell_id=f"{env_id}-{algo_name}-seed{seed}" + (f"-{variant}" if variant else ""),
                                kind="train",
                                spec={"argv": [*argv, "--seed", str(seed)]},
                                labels={"env": env_id, "algo": algo_name, "seed": int(seed), "variant": variant},
                                threads=threads,
                            )
                        )
    return cells


def model_error_cells(
    tasks: Sequence[str], confoundings: Sequence[str], seeds: Sequence[int], benchmark: dict[str, Any], threads: int = 1
) -> list[Cell]:
    """
    One model-error cell per task × confounding × seed: :func:`sb3_dpc.model_error.run_benchmark` on that task,
    structure and seed with ``benchmark`` (its other keyword arguments); the cell's rows are that call's rows.

    :param tasks: task names or env ids
    :param confoundings: confounding structures
    :param seeds: the seeds
    :param benchmark: ``run_benchmark``'s other keyword arguments (``n_steps``, ``horizons``, ``models``, ...)
    :param threads: torch threads per cell
    :raises ValueError: a bad task, seed list or benchmark argument (:func:`sb3_dpc.model_error.check_benchmark`)
    """
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be distinct, got {list(seeds)}")
    check_benchmark(tasks, confoundings, seeds, **benchmark)
    cells = []
    for task in tasks:
        for structure in confoundings:
            for seed in seeds:
                spec = {"tasks": [task], "confoundings": [structure], "seeds": [int(seed)], **benchmark}
                labels = {"task": task, "confounding": structure, "seed": int(seed)}
                cells.append(Cell(f"{task}-{structure}-seed{seed}", "model_error", spec, labels, threads))
    return cells
