"""
The rows a report aggregates: a sweep's own, with some taken from other sweeps instead (``python -m sb3_dpc.report
--replace-from``), for one model or one algorithm re-measured after a change while the rest of the grid stands.

Model-error rows of a (task, confounding, model) come from the last replacement sweep that has them, which must cover
the same (size, horizon, seed) cells with the same benchmark; training runs of an (env, variant, algo) come from every
replacement sweep that has that algorithm's cells, together (one sweep per seed adds up), run at the same preset, env
steps and env kwargs as the sweep's runs of that env.
"""

from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from sb3_dpc.experiments.sweep import GRID_FILE, read_grid, read_rows


def finished_model_error_rows(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The per-(model, size, horizon, seed) rows of a sweep's finished model-error cells."""
    return [cell_row for row in rows if row["kind"] == "model_error" and row["status"] == "done" for cell_row in row["rows"]]


def check_sweep_rows(sweep: Path) -> list[dict[str, Any]]:
    """The sweep's cell rows; a ValueError unless ``sweep`` is a sweep folder with rows."""
    if not (sweep / GRID_FILE).exists():
        raise ValueError(f"{sweep} is not a sweep folder (it needs {GRID_FILE}; python -m sb3_dpc.sweep writes one)")
    rows = read_rows(sweep)
    if not rows:
        raise ValueError(f"{sweep} has no rows yet (rows/*.json): run its sweep first")
    return rows


def replacement_kinds(sweep: Path) -> set[str]:
    """The kinds of cell (``"train"``, ``"model_error"``) a replacement sweep has; a ValueError unless it has rows."""
    check_sweep_rows(sweep)
    return {cell.get("kind", "train") for cell in read_grid(sweep)["cells"]}


#: what may differ between a sweep and one whose rows replace some of its models' rows
_REPLACEABLE_SPEC_KEYS = ("models", "model_kwargs", "seeds")


def _benchmark_specs(sweep: Path) -> dict[tuple[str, str], dict[str, Any]]:
    """(task, confounding) -> the benchmark spec of the sweep's model-error cells, less what a replacement may change."""
    specs = {}
    for cell in read_grid(sweep)["cells"]:
        if cell.get("kind") == "model_error":
            spec = {key: value for key, value in cell["spec"].items() if key not in _REPLACEABLE_SPEC_KEYS}
            specs[(cell["labels"]["task"], cell["labels"]["confounding"])] = spec
    return specs


def replace_model_rows(
    base: list[dict[str, Any]], newer: list[dict[str, Any]]
) -> tuple[list[dict[str, Any]], list[tuple[str, str, str]]]:
    """
    Model-error rows of ``base`` with every (task, confounding, model) that ``newer`` has taken from ``newer`` instead
    (all its sizes, horizons and seeds); returns the rows and the replaced keys.

    :raises ValueError: ``newer`` lacks a (size, horizon, seed) that ``base`` has for that task and confounding, or has
        one it lacks (the tables would then average the models over different cells)
    """
    replaced = sorted({(r["task"], r["confounding"], r["model"]) for r in newer})
    for task, confounding, model in replaced:
        have = {(r["n_steps"], r["horizon"], r["seed"]) for r in base if (r["task"], r["confounding"]) == (task, confounding)}
        got = {
            (r["n_steps"], r["horizon"], r["seed"])
            for r in newer
            if (r["task"], r["confounding"], r["model"]) == (task, confounding, model)
        }
        if have and got != have:
            raise ValueError(
                f"the rows of {task}/{confounding}/{model} to replace with cover {len(got)} (size, horizon, seed) cells, "
                f"the sweep's {len(have)}; missing {sorted(have - got)[:3]}, extra {sorted(got - have)[:3]}"
            )
    replaced_keys = set(replaced)
    keep = [r for r in base if (r["task"], r["confounding"], r["model"]) not in replaced_keys]
    return keep + list(newer), replaced


def model_error_rows(
    sweep: Path, rows: list[dict[str, Any]], replace_from: Sequence[str | Path] = ()
) -> tuple[list[dict[str, Any]], list[str], list[dict[str, Any]]]:
    """
    The finished model-error rows of ``sweep`` (whose rows, :func:`check_sweep_rows`, are ``rows``), with the rows of
    every sweep in ``replace_from`` replacing those of the same (task, confounding, model), in order; returns the rows,
    one line per replacement naming its sweep's command, and the replacement sweeps' unfinished cells.

    :raises ValueError: a replacement sweep has no finished model-error rows, measured with another benchmark (only
        ``_REPLACEABLE_SPEC_KEYS`` may differ), or covers other (size, horizon, seed) cells
    """
    model_rows = finished_model_error_rows(rows)
    replacements, other_failed = [], []
    specs = _benchmark_specs(sweep) if replace_from else {}
    for other in map(Path, replace_from):
        other_rows = check_sweep_rows(other)
        newer = finished_model_error_rows(other_rows)
        if not newer:
            raise ValueError(f"{other} has no finished model-error rows to replace with")
        for key, spec in _benchmark_specs(other).items():
            if specs.get(key) != spec:
                raise ValueError(
                    f"{other} measured {'/'.join(key)} with another benchmark than {sweep} (env kwargs, sizes, horizons "
                    f"or protocol differ; only {', '.join(_REPLACEABLE_SPEC_KEYS)} may): not the same cells, its rows "
                    "cannot replace these"
                )
        model_rows, replaced = replace_model_rows(model_rows, newer)
        other_failed += [
            {**row, "cell": f"{row['cell']} (of {other})"}
            for row in other_rows
            if row["kind"] == "model_error" and row["status"] != "done"
        ]
        keys = ", ".join("/".join(key) for key in replaced)
        replacements.append(f"Rows of {keys} from the sweep `{read_grid(other)['command']}`")
    return model_rows, replacements, other_failed


#: the ``python -m sb3_dpc.run`` flags whose values a replacement run must share with the sweep's runs of its env
COMPARED_RUN_FLAGS = ("--preset", "-n", "--env-kwargs")

TrainKey = tuple[str, str, str]


def _cell_key(cell: dict[str, Any]) -> TrainKey:
    labels = cell["labels"]
    return labels["env"], labels.get("variant", ""), labels["algo"]


def _row_key(row: dict[str, Any]) -> TrainKey:
    return row["env"], row.get("variant", ""), row["algo"]


def _key_name(key: TrainKey) -> str:
    env, variant, algo = key
    return f"{env}{f' [{variant}]' if variant else ''} {algo}"


def run_settings(cell: dict[str, Any]) -> tuple[tuple[str, ...], ...]:
    """The values of :data:`COMPARED_RUN_FLAGS` in a training cell's argv (each flag's values up to the next flag)."""
    argv = cell["spec"]["argv"]
    settings = []
    for flag in COMPARED_RUN_FLAGS:
        values: list[str] = []
        if flag in argv:
            for token in argv[argv.index(flag) + 1 :]:
                if token.startswith("-") and not token.lstrip("-").replace(".", "", 1).isdigit():
                    break
                values.append(token)
        settings.append(tuple(values))
    return tuple(settings)


def _train_cells(sweep: Path) -> list[dict[str, Any]]:
    return [cell for cell in read_grid(sweep)["cells"] if cell.get("kind", "train") == "train"]


def _without_row(cells: list[dict[str, Any]], rows: list[dict[str, Any]]) -> list[str]:
    have = {row["cell"] for row in rows}
    return [cell["cell_id"] for cell in cells if cell["cell_id"] not in have]


def training_rows(
    sweep: Path, rows: list[dict[str, Any]], replace_from: Sequence[str | Path] = ()
) -> tuple[list[dict[str, Any]], list[str], list[str]]:
    """
    The rows of ``sweep`` (``rows``, :func:`check_sweep_rows`) with the training runs of every (env, variant, algo)
    that a sweep in ``replace_from`` has cells of taken from those sweeps instead, all of them together (a sweep's
    rows replace none of another replacement's); returns the rows, one line per replacement sweep naming its command,
    and the training cells without a row (the sweep's cells not replaced, then the replacements', with their sweep).

    :raises ValueError: a replacement sweep without training cells, a cell of two replacement sweeps, or a
        replacement cell run with other ``COMPARED_RUN_FLAGS`` values than every cell of its (env, variant) in ``sweep``
    """
    cells = _train_cells(sweep)
    if not replace_from:
        return rows, [], _without_row(cells, [row for row in rows if row.get("kind") == "train"])
    settings: dict[tuple[str, str], set[tuple[tuple[str, ...], ...]]] = defaultdict(set)
    for cell in cells:
        settings[_cell_key(cell)[:2]].add(run_settings(cell))
    new_rows, new_cells, not_run, lines, owner = [], [], [], [], {}
    for other in map(Path, replace_from):
        other_cells = _train_cells(other)
        if not other_cells:
            raise ValueError(f"{other} has no training cells to replace runs with")
        for cell in other_cells:
            if cell["cell_id"] in owner:
                raise ValueError(f"{cell['cell_id']} is a cell of both {owner[cell['cell_id']]} and {other}: give one")
            owner[cell["cell_id"]] = other
            env_key, given = _cell_key(cell)[:2], run_settings(cell)
            if env_key in settings and given not in settings[env_key]:
                theirs = " or ".join(map(str, sorted(settings[env_key])))
                raise ValueError(
                    f"{other}'s cell {cell['cell_id']} ran with {COMPARED_RUN_FLAGS} = {given}, {sweep}'s runs of "
                    f"{'/'.join(env_key)} with {theirs}: not the same experiment, its runs cannot replace these"
                )
        other_rows = [row for row in read_rows(other) if row.get("kind") == "train"]
        new_rows += other_rows
        new_cells += other_cells
        not_run += [f"{cell_id} (of {other})" for cell_id in _without_row(other_cells, other_rows)]
        keys = ", ".join(_key_name(key) for key in sorted({_cell_key(cell) for cell in other_cells}))
        lines.append(f"Runs of {keys} from the sweep `{read_grid(other)['command']}`")
    replaced = {_cell_key(cell) for cell in new_cells}
    merged, placed = [], set()  # a replaced algorithm's runs where its first run was (the tables keep the grid's order)
    for row in rows:
        key = _row_key(row) if row.get("kind") == "train" else None
        if key not in replaced:
            merged.append(row)
        elif key not in placed:
            placed.add(key)
            merged += [new for new in new_rows if _row_key(new) == key]
    merged += [row for row in new_rows if _row_key(row) not in placed]
    kept_cells = [cell for cell in cells if _cell_key(cell) not in replaced]
    base_not_run = _without_row(kept_cells, [row for row in rows if row.get("kind") == "train"])
    return merged, lines, base_not_run + not_run
