import json
import os

import numpy as np
import pytest
import ray
import torch as th
import yaml
from agents import tiny_sac
from stable_baselines3 import SAC
from terminal import run_in_terminal

from sb3_dpc import utils
from sb3_dpc.algos import SACDPC
from sb3_dpc.experiments import aggregate
from sb3_dpc.experiments.cells import COMPLETE_FILE, Cell, execute_cell, resume_point, row_so_far, run_chain
from sb3_dpc.experiments.grid import checkpoint_flags, flow_value, model_error_cells, train_cells
from sb3_dpc.experiments.replace import run_settings
from sb3_dpc.experiments.report import write_report
from sb3_dpc.experiments.snapshot import snapshot
from sb3_dpc.experiments.sweep import GRID_FILE, read_grid, read_rows, run_sweep
from sb3_dpc.experiments.sweep_cli import grid_cells, make_parser
from sb3_dpc.experiments.sweep_cli import main as sweep_main
from sb3_dpc.model_error import run_benchmark
from sb3_dpc.zoo.callbacks import AtomicEvalCallback

TINY = tiny_sac()
TINY_MODEL_BASED = {
    "model_train_freq": 100,
    "rollout_batch_size": 40,
    "rollout_schedule": [0, 1, 1, 2],
    "world_model_kwargs": {"ensemble_size": 2, "n_elites": 1, "hidden_sizes": [16, 16], "weight_decays": [0, 0, 0]},
    "model_fit_kwargs": {"max_epochs": 2},
}
LINEAR = "ConfoundedLinear-v0"


@pytest.fixture(scope="module")
def local_ray():
    """Embedded Ray on this machine's 2 cores, shut down after the module's tests."""
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def _cells(algos=("sac", "sac-dpc"), env_kwargs=None, seeds=(0,)) -> list[Cell]:
    algo_params = {"sac-dpc": TINY_MODEL_BASED} if "sac-dpc" in algos else None
    return train_cells(
        ["Linear"], list(algos), list(seeds), params=TINY, algo_params=algo_params,
        env_kwargs=env_kwargs, preset="cpu", n_timesteps=300, eval_freq=150, eval_episodes=1,
        run_flags=["--verbose", "0", "--no-progress"],
    )  # fmt: skip


def test_flow_value_reads_back_as_the_value() -> None:
    for value in (1, 0.3, 1e-4, "paper", None, True, [0, 1, 1, 2], {"net_arch": [16, 16], "a": {"b": 1}}):
        assert yaml.safe_load(flow_value(value)) == value


def test_two_cell_sweep_on_embedded_ray_writes_rows_and_folders_and_resumes(local_ray, tmp_path) -> None:
    cells = _cells()
    rows = run_sweep(cells, tmp_path, command="test sweep", progress=False)
    assert [row["cell"] for row in rows] == [f"{LINEAR}-sac-seed0", f"{LINEAR}-sac-dpc-seed0"]
    assert all(row["status"] == "done" and row["attempt"] == 1 for row in rows)
    assert all(row["pid"] != os.getpid() for row in rows)  # ran in Ray's workers, not here
    grid = json.loads((tmp_path / GRID_FILE).read_text())
    assert grid["command"] == "test sweep" and [cell["cell_id"] for cell in grid["cells"]] == [row["cell"] for row in rows]
    for row in rows:
        assert json.loads((tmp_path / "rows" / f"{row['cell']}.json").read_text()) == row
        run = tmp_path / row["run"]
        assert run.name == f"{LINEAR}_1" and run.parent.name == row["algo"]
        # exactly a python -m sb3_dpc.run run: the zoo's folder and the command line
        for name in (f"{LINEAR}.zip", "evaluations.npz", "timing.json", f"{LINEAR}/args.yml", f"{LINEAR}/config.yml"):
            assert (run / name).exists(), name
        assert (run / LINEAR / "command.txt").read_text().strip() == row["command"]
        assert row["command"].startswith(f"python -m sb3_dpc.run --env {LINEAR} --algo {row['algo']} --preset cpu -n 300")
        evaluations = np.load(run / "evaluations.npz")
        assert row["timesteps"] == [150, 300] == list(evaluations["timesteps"])
        assert row["final_deployed_return"] == pytest.approx(float(evaluations["results"][-1].mean()))
        config = yaml.safe_load((run / LINEAR / "config.yml").read_text())
        assert config["gradient_steps"] == 1 and config["policy_kwargs"] == {
            "net_arch": [16, 16],
            "optimizer_kwargs": {"fused": True},
        }
    dpc_config = yaml.safe_load((tmp_path / rows[1]["run"] / LINEAR / "config.yml").read_text())
    assert dpc_config["world_model_kwargs"]["ensemble_size"] == 2  # the per-algo params reach sac-dpc only
    markers = {row["cell"]: (tmp_path / "cells" / row["cell"] / COMPLETE_FILE).stat().st_mtime_ns for row in rows}
    again = run_sweep(cells, tmp_path, command="test sweep", progress=False)
    assert again == rows
    assert {row["cell"]: (tmp_path / "cells" / row["cell"] / COMPLETE_FILE).stat().st_mtime_ns for row in again} == markers
    assert not list(tmp_path.glob("cells/*/logs/*/*_2"))
    log = (tmp_path / "sweep.log").read_text()
    assert log.count("skip ") == 2 and log.count("done ") == 2
    with pytest.raises(ValueError, match="holds another grid"):
        run_sweep(_cells(seeds=(1,)), tmp_path, progress=False)


def test_failed_cell_is_reported_and_the_other_completes(local_ray, tmp_path) -> None:
    good = _cells(algos=("sac",))
    bad = [Cell(f"{LINEAR}-sac-bad", "train", {"argv": [*good[0].spec["argv"], "--env-kwargs", "no_such_kwarg:1"]})]
    rows = run_sweep(good + bad, tmp_path, retries=1, progress=False)
    done, failed = rows
    assert done["status"] == "done" and (tmp_path / "cells" / done["cell"] / COMPLETE_FILE).exists()
    assert failed["status"] == "failed" and failed["attempt"] == 2  # re-run once by retries=1
    assert (
        failed["error"].startswith("RuntimeError: python -m sb3_dpc.run exited with status 2")
        and "no_such_kwarg" in failed["error"]
    )
    assert not (tmp_path / "cells" / failed["cell"] / COMPLETE_FILE).exists()
    assert "no_such_kwarg" in (tmp_path / "cells" / failed["cell"] / "cell.log").read_text()  # the traceback
    log = (tmp_path / "sweep.log").read_text()
    assert "retrying" in log and f"FAILED {failed['cell']}: RuntimeError" in log
    # a re-run skips the finished cell and tries the failed one again
    rows = run_sweep(good + bad, tmp_path, progress=False)
    assert rows[1]["status"] == "failed" and (tmp_path / "sweep.log").read_text().count(f"skip {done['cell']}") == 1


def test_in_process_sweep_lines_when_not_on_a_tty(tmp_path, capsys) -> None:
    (cell,) = _cells(algos=("sac",))
    (row,) = run_sweep([cell], tmp_path, workers=1)
    assert row["status"] == "done" and row["pid"] == os.getpid()
    err = capsys.readouterr().err.splitlines()
    assert err[0].startswith(f"[1/1] done {LINEAR}-sac-seed0 (final deployed return ")
    assert err[-1] == "sweep: 1 done, 0 failed of 1 cells"


def test_max_cells_runs_a_share_and_leaves_the_rest_for_a_later_run(tmp_path) -> None:
    cells = _cells(algos=("sac",), seeds=(0, 1, 2, 3))
    ids = [f"{LINEAR}-sac-seed{seed}" for seed in range(4)]
    rows = run_sweep(cells, tmp_path, workers=1, progress=False, max_cells=2)
    assert [row["cell"] for row in rows] == ids[:2]
    assert not (tmp_path / "cells" / ids[2]).exists()
    assert f"left for a later run (max_cells): 2 cells, {ids[2]}, {ids[3]}\n" in (tmp_path / "sweep.log").read_text()
    # an earlier failure of a cell left for later is not reported as this run's
    stale = {"cell": ids[3], "kind": "train", "status": "failed", "error": "earlier"}
    (tmp_path / "rows" / f"{ids[3]}.json").write_text(json.dumps(stale))
    assert [row["cell"] for row in run_sweep(cells, tmp_path, workers=1, progress=False, max_cells=1)] == ids[:3]
    # the same grid in another order resumes: the last cell now
    rows = run_sweep(cells[::-1], tmp_path, workers=1, progress=False, max_cells=2)
    assert [row["cell"] for row in rows] == ids and all(row["status"] == "done" for row in rows)
    assert (tmp_path / "sweep.log").read_text().count("skip ") == 5
    with pytest.raises(ValueError, match="max_cells must be >= 1"):
        run_sweep(cells, tmp_path, workers=1, progress=False, max_cells=0)


def test_sweep_cli_refuses_bad_input_in_one_line(tmp_path, capsys) -> None:
    for argv, message in (
        (["train", "--algo", "sac-dpcc", "--env", "Linear"], "unknown algo 'sac-dpcc'. Did you mean sac-dpc"),
        (["train", "--env", "Linear", "-params", "no_such_key:1"], "unknown hyperparameter(s) ['no_such_key'] in -params"),
        (["train", "--env", "Linear", "--vary", "gradient_steps:5"], "--vary expects key:[v1, v2, ...]"),
        (["train", "--env", "Linear", "--seeds", "0", "0"], "seeds must be distinct"),
        (["train", "--env", "Linear", "--seeds", "-1"], "--seeds: must be an integer >= 0, got -1"),
        (
            ["train", "--env", "Linear", "-params", "learning_rate:0.001", "--vary", "learning_rate:[0.0001, 0.0003]"],
            "['learning_rate'] given in both -params and --vary; give each key in one of them",
        ),
        (
            ["train", "--env", "Linear", "--env-kwargs", "proxy_noise:0.1", "--vary-env-kwargs", "proxy_noise:[0.3, 1.0]"],
            "['proxy_noise'] given in both --env-kwargs and --vary-env-kwargs",
        ),
        (["train", "--env", "Linear", "--env-kwargs", "no_such_kwarg:1"], "unknown env kwargs ['no_such_kwarg']"),
        (
            ["train", "--env", "Linear", "--vary-env-kwargs", "noise_std:[0.1, high]"],
            "noise_std must be a finite number >= 0, got 'high'",
        ),
        (["model-error", "--task", "Linear", "--seeds", "0"], "--seeds: must be an integer >= 1, got 0"),
        (["model-error", "--task", "Linear", "--threads", "0"], "--threads: must be an integer >= 1, got 0"),
        (["snapshot", "--to", str(tmp_path / "so_far")], "is not a sweep folder (it needs grid.json"),
    ):
        with pytest.raises(SystemExit) as exit_:
            sweep_main([*argv, "--out", str(tmp_path / "out")])
        assert exit_.value.code == 2
        err = capsys.readouterr().err
        assert err.startswith("sb3_dpc.sweep") and ": error: " in err and message in err and err.count("\n") == 1
    assert not (tmp_path / "out").exists()


def test_vary_makes_a_grid_dimension() -> None:
    cells = train_cells(["Linear"], ["sac"], [0, 1], vary_params={"gradient_steps": [1, 2]}, preset="cpu", n_timesteps=300)
    assert [cell.cell_id for cell in cells] == [
        f"{LINEAR}-sac-seed0-gradient_steps=1", f"{LINEAR}-sac-seed1-gradient_steps=1",
        f"{LINEAR}-sac-seed0-gradient_steps=2", f"{LINEAR}-sac-seed1-gradient_steps=2",
    ]  # fmt: skip
    assert cells[2].spec["argv"][-4:] == ["-params", "gradient_steps:2", "--seed", "0"]


def test_sweep_save_freq_checkpoints_every_run_with_its_replay_buffer() -> None:
    args = make_parser().parse_args(["train", "--env", "Linear", "--algo", "sac", "--save-freq", "500", "--out", "x"])
    (cell,) = grid_cells(args)
    flags = cell.spec["argv"]
    assert flags[flags.index("--save-freq") + 1] == "500" and "--save-replay-buffer" in flags
    (plain,) = grid_cells(make_parser().parse_args(["train", "--env", "Linear", "--out", "x"]))
    assert "--save-freq" not in plain.spec["argv"]
    with pytest.raises(ValueError, match="--save-freq must be >= 1"):
        checkpoint_flags(0)


def test_model_error_cell_is_the_benchmark_at_one_seed(tmp_path) -> None:
    benchmark = {
        "n_steps": [200], "horizons": [1, 2], "models": ["naive"], "n_starts": 5, "mc_samples": 5, "eval_steps": 200,
        "episode_length": 50, "n_rollouts": 4,
        "model_kwargs": {"naive": {"ensemble_size": 2, "n_elites": 1, "hidden_sizes": [16, 16], "weight_decays": [0, 0, 0],
                                   "max_epochs": 2}},
    }  # fmt: skip
    cells = model_error_cells(["Linear"], ["paper"], [0, 1], benchmark)
    rows = run_sweep(cells, tmp_path, workers=1, progress=False)
    assert [row["cell"] for row in rows] == ["Linear-paper-seed0", "Linear-paper-seed1"]
    direct = run_benchmark(["Linear"], ["paper"], seeds=[1], progress=False, **benchmark)
    assert [r["mse"] for r in rows[1]["rows"]] == [r["mse"] for r in direct]
    assert {r["seed"] for r in rows[0]["rows"]} == {0} and len(rows[0]["rows"]) == 2
    (report,) = write_report(tmp_path, reps=100, command="report")
    assert report.name == "model_error.md" and "| naive | 200 (1) |" in report.read_text()


def _synthetic_sweep(
    folder,
    finals: dict[str, list[float]],
    command: str = "python -m sb3_dpc.sweep train ...",
    first_seed: int = 0,
    n_timesteps: str = "200",
    without_row: tuple[int, ...] = (),
) -> None:
    """
    A sweep folder of rows only: one task, each algo's seeds (from ``first_seed``) with the given final returns, and a
    cell without a row for each seed in ``without_row``.
    """
    cells, rows = [], []
    for algo, values in finals.items():
        seeds = list(range(first_seed, first_seed + len(values))) + list(without_row)
        for seed in seeds:
            argv = ["--env", "T", "--algo", algo, "-n", n_timesteps, "--seed", str(seed)]
            labels = {"env": "T", "algo": algo, "seed": seed, "variant": ""}
            cells.append({"cell_id": f"T-{algo}-seed{seed}", "kind": "train", "spec": {"argv": argv}, "labels": labels})
        for seed, value in enumerate(values, start=first_seed):
            cell_id = f"T-{algo}-seed{seed}"
            rows.append({
                "cell": cell_id, "kind": "train", "env": "T", "algo": algo, "seed": seed, "variant": "", "status": "done",
                "timesteps": [100, 200], "deployed_return": [value / 2, value], "final_deployed_return": value,
                "timing": {"wall_seconds": 2.0, "n_timesteps": 200},
            })  # fmt: skip
    rows.append(
        {"cell": "T-sac-seed9", "kind": "train", "env": "T", "algo": "sac", "seed": 9, "status": "failed", "error": "E"}
    )
    (folder / "rows").mkdir(parents=True)
    (folder / GRID_FILE).write_text(json.dumps({"command": command, "cells": cells}))
    for row in rows:
        (folder / "rows" / f"{row['cell']}.json").write_text(json.dumps(row))


def _model_error_sweep(folder, command: str, models: dict[str, float], seeds=(0, 1), env_kwargs=None) -> None:
    """A model-error sweep folder of rows only: Linear at the given seeds, each model with the given mse."""
    base = {"task": "Linear", "confounding": "paper", "n_steps": 100, "horizon": 1, "reward_mse": 0.0, "truth_floor": 0.0,
            "mse_standardised": 0.0, "floor_standardised": 0.0, "reward_floor": 0.0, "protocol": "monte_carlo",
            "fit_seconds": 1.0, "epochs": 1}  # fmt: skip
    (folder / "rows").mkdir(parents=True)
    cells = []
    for seed in seeds:
        cell = f"Linear-paper-seed{seed}"
        spec = {"models": list(models), "seeds": [seed], "env_kwargs": env_kwargs or {}, "n_steps": [100], "horizons": [1]}
        labels = {"task": "Linear", "confounding": "paper"}
        cells.append({"cell_id": cell, "kind": "model_error", "spec": spec, "labels": labels})
        rows = [{**base, "model": model, "seed": seed, "mse": mse} for model, mse in models.items()]
        row = {"cell": cell, "kind": "model_error", "status": "done", "rows": rows}
        (folder / "rows" / f"{cell}.json").write_text(json.dumps(row))
    (folder / GRID_FILE).write_text(json.dumps({"command": command, "cells": cells}))


def test_snapshot_of_model_error_cells_keeps_their_rows_and_a_finished_cells_complete_json(tmp_path) -> None:
    sweep = tmp_path / "sweep"
    _model_error_sweep(sweep, "python -m sb3_dpc.sweep model-error", {"naive": 1.0, "dpc": 0.5})
    finished = sweep / "rows" / "Linear-paper-seed1.json"
    marker = sweep / "cells" / "Linear-paper-seed1" / COMPLETE_FILE  # stopped after the cell, before its row
    marker.parent.mkdir(parents=True)
    finished.rename(marker)
    rows = snapshot(sweep, tmp_path / "so_far")
    assert [row["cell"] for row in rows] == ["Linear-paper-seed0", "Linear-paper-seed1"]
    assert rows[1] == json.loads(marker.read_text()) and read_rows(tmp_path / "so_far") == rows


def test_report_replaces_a_models_rows_from_a_later_sweep(tmp_path) -> None:
    _model_error_sweep(tmp_path / "all", "sweep all", {"naive": 2.0, "dpc": 1.0})
    _model_error_sweep(tmp_path / "dpc", "sweep dpc", {"dpc": 0.5})
    (report,) = write_report(tmp_path / "all", reps=100, command="report", replace_from=[tmp_path / "dpc"])
    text = report.read_text()
    assert "| dpc | 100 (1) | 0.500 ± 0.000" in text and "| naive | 100 (1) | 2.000 ± 0.000" in text
    assert "Rows of Linear/paper/dpc from the sweep `sweep dpc`" in text
    (plain,) = write_report(tmp_path / "all", out=tmp_path / "plain", reps=100, command="report")
    assert "| dpc | 100 (1) | 1.000 ± 0.000" in plain.read_text()
    with pytest.raises(ValueError, match="is not a sweep folder"):
        write_report(tmp_path / "all", reps=100, replace_from=[tmp_path / "missing"])
    # a replacement must cover the same cells, measured with the same benchmark
    _model_error_sweep(tmp_path / "one_seed", "sweep dpc seed 0", {"dpc": 0.5}, seeds=(0,))
    with pytest.raises(ValueError, match="cover 1 .* the sweep's 2"):
        write_report(tmp_path / "all", reps=100, replace_from=[tmp_path / "one_seed"])
    _model_error_sweep(tmp_path / "noisy", "sweep dpc noisy", {"dpc": 0.5}, env_kwargs={"proxy_noise": 1.0})
    with pytest.raises(ValueError, match="with another benchmark"):
        write_report(tmp_path / "all", reps=100, replace_from=[tmp_path / "noisy"])


def test_report_replaces_an_algorithms_runs_with_those_of_later_sweeps_together(tmp_path) -> None:
    _synthetic_sweep(tmp_path / "grid", {"sac-dpc": [1.0, 2.0], "sac-mbpo": [0.0, 1.0]}, command="sweep grid")
    _synthetic_sweep(tmp_path / "s0", {"sac-dpc": [5.0]}, command="sweep seed 0")
    _synthetic_sweep(tmp_path / "s1", {"sac-dpc": [7.0]}, command="sweep seeds 1 2", first_seed=1, without_row=(2,))
    paths = write_report(tmp_path / "grid", reps=100, command="report", replace_from=[tmp_path / "s0", tmp_path / "s1"])
    report = json.loads(next(path for path in paths if path.name == "report.json").read_text())
    algos = {entry["algo"]: entry for entry in report["groups"][0]["algos"]}
    assert algos["sac-dpc"]["seeds"] == [0, 1] and algos["sac-dpc"]["mean"] == pytest.approx(6.0)
    assert algos["sac-mbpo"]["seeds"] == [0, 1] and algos["sac-mbpo"]["mean"] == pytest.approx(0.5)
    assert report["not_run"] == [f"T-sac-dpc-seed2 (of {tmp_path / 's1'})"]
    text = next(path for path in paths if path.name == "report.md").read_text()
    assert "Runs of T sac-dpc from the sweep `sweep seed 0`" in text and "from the sweep `sweep seeds 1 2`" in text
    # the same cell in two replacement sweeps, and a replacement run at other env steps, are refused
    with pytest.raises(ValueError, match="T-sac-dpc-seed0 is a cell of both"):
        write_report(tmp_path / "grid", reps=100, replace_from=[tmp_path / "s0", tmp_path / "s0"])
    _synthetic_sweep(tmp_path / "longer", {"sac-dpc": [5.0]}, n_timesteps="400")
    with pytest.raises(ValueError, match=r"ran with .*\('400',\).* not the same experiment"):
        write_report(tmp_path / "grid", reps=100, replace_from=[tmp_path / "longer"])
    assert run_settings({"spec": {"argv": ["-n", "5", "--env-kwargs", "a:1", "b:-2", "-params", "x:-1"]}}) == (
        (), ("5",), ("a:1", "b:-2"),
    )  # fmt: skip


def test_report_checks_every_replacement_sweep_before_it_writes(tmp_path) -> None:
    _synthetic_sweep(tmp_path / "train", {"sac-dpc": [1.0, 2.0], "sac-mbpo": [0.0, 1.0]})
    with pytest.raises(ValueError, match="is not a sweep folder"):
        write_report(tmp_path / "train", out=tmp_path / "out", reps=100, replace_from=[tmp_path / "missing"])
    assert not (tmp_path / "out").exists()  # no report.md / report.json / figures of a run that stopped


def test_bootstraps_are_seeded_and_profiles_are_the_fractions_above_tau() -> None:
    scores = {"a": np.array([[1.0], [2.0], [3.0], [4.0]]), "b": np.array([[2.0], [2.0], [5.0], [6.0]])}
    taus, profiles, cis = aggregate.performance_profiles(scores, n_taus=6, reps=200, seed=3)
    assert taus == pytest.approx([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    assert profiles["a"] == pytest.approx([0.75, 0.5, 0.25, 0.0, 0.0, 0.0])  # runs with return > tau
    assert profiles["b"] == pytest.approx([1.0, 0.5, 0.5, 0.5, 0.25, 0.0])
    # the bootstraps are seeded (rliable draws from numpy's global generator, whatever random_state it is given)
    rng = np.random.default_rng(0)
    scores = {"a": rng.normal(size=(7, 1)), "b": rng.normal(1.0, size=(6, 1))}
    cis = aggregate.performance_profiles(scores, reps=200, seed=3)[2]
    again = aggregate.performance_profiles(scores, reps=200, seed=3)[2]
    other = aggregate.performance_profiles(scores, reps=200, seed=4)[2]
    assert all(np.array_equal(cis[algo], again[algo]) for algo in scores)
    assert not all(np.array_equal(cis[algo], other[algo]) for algo in scores)
    iqm = aggregate.iqm_estimates(scores, 200, 3)
    assert aggregate.iqm_estimates(scores, 200, 3) == iqm != aggregate.iqm_estimates(scores, 200, 4)
    pairs = aggregate.improvement_probabilities(scores, [("b", "a")], 200, 3)
    assert aggregate.improvement_probabilities(scores, [("b", "a")], 200, 3) == pairs
    state = np.random.get_state()[1].copy()
    aggregate.iqm_estimates(scores, 200, 3)
    assert np.array_equal(np.random.get_state()[1], state)  # numpy's global generator is left as it was


def test_rliable_aggregation_of_synthetic_rows_gives_the_known_iqm(tmp_path) -> None:
    # IQM = mean of the middle half: 8 seeds 0..7 -> mean(2, 3, 4, 5) = 3.5; with an outlier 1000 -> mean(2..5) still
    finals = {
        "sac-dpc": [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 1000.0],
        "sac-mbpo": [-8.0, -7.0, -6.0, -5.0, -4.0, -3.0, -2.0, -1.0],
        "sac-mbpo-oracle": [10.0, 11.0, 12.0, 13.0, 14.0, 15.0, 16.0, 17.0],
    }
    _synthetic_sweep(tmp_path, finals)
    groups, left_out = aggregate.group_rows(read_rows(tmp_path))
    assert [row["cell"] for row in left_out] == ["T-sac-seed9"] and left_out[0]["left_out"] == "failed: E"
    (group,) = groups
    iqm = aggregate.iqm_estimates(aggregate.final_scores(group), reps=500)
    assert iqm["sac-dpc"][0] == pytest.approx(3.5)
    assert iqm["sac-mbpo"][0] == pytest.approx(-4.5) and iqm["sac-mbpo-oracle"][0] == pytest.approx(13.5)
    for point, low, high in iqm.values():
        assert low <= point <= high
    curves = aggregate.learning_curves(group, reps=200)
    assert list(curves.timesteps) == [100, 200] and curves.iqm["sac-dpc"] == pytest.approx([1.75, 3.5])
    written = write_report(tmp_path, reps=500, command="python -m sb3_dpc.report X")
    assert {path.name for path in written} == {"learning_curves.png", "performance_profiles.png", "report.json", "report.md"}
    report = json.loads((tmp_path / "report" / "report.json").read_text())
    (entry,) = report["groups"]
    assert {a["algo"]: a["iqm"] for a in entry["algos"]} == pytest.approx(
        {"sac-dpc": 3.5, "sac-mbpo": -4.5, "sac-mbpo-oracle": 13.5}
    )
    assert {a["algo"]: a["ms_per_env_step"] for a in entry["algos"]} == pytest.approx({a: 10.0 for a in finals})
    improvement = {(p["x"], p["y"]): p["probability"] for p in entry["probability_of_improvement"]}
    # sac-dpc beats every sac-mbpo run; it beats the oracle only with its outlier: 8 of 64 pairs
    assert improvement == pytest.approx({("sac-dpc", "sac-mbpo"): 1.0, ("sac-dpc", "sac-mbpo-oracle"): 8 / 64})
    text = (tmp_path / "report" / "report.md").read_text()
    assert "| sac-dpc | 8 | 200 | 3.50 [" in text and "- T-sac-seed9: failed: E" in text
    assert text.startswith("Sweep: `python -m sb3_dpc.sweep train ...`")
    # the steadier endpoint: each run's evaluations are (final / 2, final), so their mean is 0.75 final
    assert {a["algo"]: a["last_mean_iqm"] for a in entry["algos"]} == pytest.approx(
        {"sac-dpc": 0.75 * 3.5, "sac-mbpo": 0.75 * -4.5, "sac-mbpo-oracle": 0.75 * 13.5}
    )
    assert entry["last_evaluations"] == 10 and "The mean of each run's last 10 evaluations" in text
    assert "| sac-dpc | 2.62 [" in text
    last = {(p["x"], p["y"]): p["probability"] for p in entry["probability_of_improvement_last_mean"]}
    assert last == pytest.approx(improvement)  # a monotone map of every run's score keeps the ranks
    write_report(tmp_path, reps=100, last_evaluations=1)  # the last evaluation alone: the final return
    (entry,) = json.loads((tmp_path / "report" / "report.json").read_text())["groups"]
    assert [a["last_mean_iqm"] for a in entry["algos"]] == pytest.approx([a["iqm"] for a in entry["algos"]])
    with pytest.raises(ValueError, match="--last-evals must be >= 1"):
        write_report(tmp_path, last_evaluations=0)


def test_the_report_splits_the_oracle_gap_with_the_do_reference(tmp_path) -> None:
    finals = {"sac-dpc": [3.0], "sac-mbpo": [1.0], "sac-mbpo-oracle": [9.0], "sac-mbpo-do": [5.0]}
    _synthetic_sweep(tmp_path, finals)
    write_report(tmp_path, reps=100, command="report")
    (entry,) = json.loads((tmp_path / "report" / "report.json").read_text())["groups"]
    shares = {tuple(gap["algos"]): gap["final"] for gap in entry["gaps"]}
    assert shares == pytest.approx(
        {
            ("sac-dpc", "sac-mbpo", "sac-mbpo-oracle"): 2 / 8,
            ("sac-mbpo-do", "sac-mbpo", "sac-mbpo-oracle"): 4 / 8,  # what a model fitted on do() outcomes closes
            ("sac-dpc", "sac-mbpo", "sac-mbpo-do"): 2 / 4,  # the bridge's share of that
        }
    )
    pairs = {(p["x"], p["y"]): p["probability"] for p in entry["probability_of_improvement"]}
    assert pairs[("sac-dpc", "sac-mbpo-do")] == 0.0 and pairs[("sac-mbpo-do", "sac-mbpo")] == 1.0
    text = (tmp_path / "report" / "report.md").read_text()
    assert "gap that sac-mbpo-do closes on the final return, (IQM(sac-mbpo-do) − IQM(sac-mbpo)) / " \
        "(IQM(sac-mbpo-oracle) − IQM(sac-mbpo)): 50 %." in text  # fmt: skip
    assert "Share of the sac-mbpo → sac-mbpo-do gap that sac-dpc closes on the final return" in text


def test_each_algos_ci_is_its_own_and_the_report_says_what_it_cannot_estimate(tmp_path) -> None:
    rng = np.random.default_rng(1)
    scores = {"a": rng.normal(size=(6, 1)), "b": rng.normal(size=(5, 1))}
    both, alone = aggregate.iqm_estimates(scores, 200, 3), aggregate.iqm_estimates({"a": scores["a"]}, 200, 3)
    assert both["a"] == alone["a"]  # adding an algorithm (or a seed to another one) leaves a's CI as it was
    assert aggregate.iqm_estimates({"a": scores["a"], "b": scores["b"][:3]}, 200, 3)["a"] == alone["a"]
    assert aggregate.gap_closed({"sac-dpc": 2.0, "sac-mbpo": 1.0, "sac-mbpo-oracle": 5.0}) == pytest.approx(0.25)
    assert aggregate.gap_closed({"sac-dpc": 0.0, "sac-mbpo": 1.0, "sac-mbpo-oracle": 5.0}) == pytest.approx(-0.25)
    assert aggregate.gap_closed({"sac-dpc": 2.0, "sac-mbpo": 5.0, "sac-mbpo-oracle": 5.0}) is None  # no gap
    assert aggregate.gap_closed({"sac-dpc": 2.0, "sac-mbpo": 1.0}) is None
    # one sac-mbpo run, one oracle run (whose only evaluation is at 100), two sac-dpc runs; the grid has two more cells
    _synthetic_sweep(tmp_path, {"sac-dpc": [2.0, 4.0], "sac-mbpo": [1.0], "sac-mbpo-oracle": [9.0]})
    path = tmp_path / "rows" / "T-sac-mbpo-oracle-seed0.json"
    row = json.loads(path.read_text())
    path.write_text(json.dumps({**row, "timesteps": [100], "deployed_return": [9.0]}))
    grid = json.loads((tmp_path / GRID_FILE).read_text())
    grid["cells"] += [{"cell_id": "T-sac-mbpo-seed1", "kind": "train"}, {"cell_id": "T-sac-mbpo-oracle-seed1"}]
    (tmp_path / GRID_FILE).write_text(json.dumps(grid))
    write_report(tmp_path, reps=100, command="report")
    report = json.loads((tmp_path / "report" / "report.json").read_text())
    (entry,) = report["groups"]
    assert report["not_run"] == ["T-sac-mbpo-seed1", "T-sac-mbpo-oracle-seed1"]
    (gap,) = entry["gaps"]  # no sac-mbpo-do runs: the one gap of sac-dpc, sac-mbpo and the oracle
    assert gap["algos"] == ["sac-dpc", "sac-mbpo", "sac-mbpo-oracle"]
    assert gap["final"] == pytest.approx((3.0 - 1.0) / (9.0 - 1.0))  # IQM of 2 runs: their mean
    assert gap["last_mean"] == pytest.approx((2.25 - 0.75) / (9.0 - 0.75))  # (final / 2, final) means
    cis = {a["algo"]: a["ci"] for a in entry["algos"]}
    assert cis["sac-mbpo"] is None and cis["sac-mbpo-oracle"] is None and cis["sac-dpc"] == pytest.approx([2.0, 4.0])
    pairs = {(p["x"], p["y"]): p["ci"] for p in entry["probability_of_improvement"]}
    assert pairs[("sac-dpc", "sac-mbpo")] is not None  # two sac-dpc runs resample; one against one would not
    assert entry["short_runs"] == [{"algo": "sac-mbpo-oracle", "seed": 0, "final_step": 100}]
    text = (tmp_path / "report" / "report.md").read_text()
    assert "| sac-mbpo | 1 | 200 | 1.00 [one run: no CI] |" in text
    assert "gap that sac-dpc closes on the final return, (IQM(sac-dpc) − IQM(sac-mbpo)) / (IQM(sac-mbpo-oracle) − " \
        "IQM(sac-mbpo)): 25 %." in text  # fmt: skip
    assert "closes on the mean of the last 10 evaluations" in text and ": 18 %." in text
    assert "before the group's last one (200 env steps): sac-mbpo-oracle seed 0 (100)" in text
    assert "without a row yet (not run, or running): 2\n\n- T-sac-mbpo-seed1\n- T-sac-mbpo-oracle-seed1\n" in text
    _synthetic_sweep(tmp_path / "nogap", {"sac-dpc": [2.0], "sac-mbpo": [5.0], "sac-mbpo-oracle": [4.0]})
    write_report(tmp_path / "nogap", reps=100, command="report")
    text = (tmp_path / "nogap" / "report" / "report.md").read_text()
    assert "final return, (IQM(sac-dpc) − IQM(sac-mbpo)) / (IQM(sac-mbpo-oracle) − IQM(sac-mbpo)): undefined " \
        "(sac-mbpo-oracle's IQM is not above sac-mbpo's: no gap to close)." in text  # fmt: skip
    assert "one run: no CI" in text and "P(X > Y)" in text


def test_the_report_counts_the_runs_timed_on_each_machine(tmp_path) -> None:
    _synthetic_sweep(tmp_path, {"sac-dpc": [1.0, 2.0], "sac-mbpo": [0.0]})
    fast = {"cpu": "Fast CPU", "cores": 2, "torch_threads": 2, "torch": "2.13.0", "host": "a"}
    slow = {**fast, "cpu": "Slow CPU", "host": "b"}
    chain = [{"run": "T_1", "from": 0, "to": 100, "wall_seconds": 1.0, "machine": fast},
             {"run": "T_2", "from": 100, "to": 150, "wall_seconds": 1.0, "machine": slow},
             {"run": "T_3", "from": 150, "to": 200, "wall_seconds": 1.0, "machine": fast}]  # fmt: skip
    timings = {"sac-dpc-seed0": {"machine": fast}, "sac-dpc-seed1": {"segments": chain}}  # sac-mbpo: not recorded
    for cell, extra in timings.items():
        path = tmp_path / "rows" / f"T-{cell}.json"
        row = json.loads(path.read_text())
        path.write_text(json.dumps({**row, "timing": {**row["timing"], **extra}}))
    write_report(tmp_path, reps=50, command="report")
    (entry,) = json.loads((tmp_path / "report" / "report.json").read_text())["groups"]
    fast_label, slow_label = "Fast CPU, 2 cores, 2 torch threads", "Slow CPU, 2 cores, 2 torch threads"
    assert entry["machines"] == {fast_label: 2, slow_label: 1, "not recorded": 1}  # the chain once per machine
    text = (tmp_path / "report" / "report.md").read_text()
    assert f"a continued run once per machine it ran on): {fast_label}: 2; {slow_label}: 1; not recorded: 1." in text


def test_machine_names_the_cpu_generation_and_the_torch_threads(tmp_path, monkeypatch) -> None:
    block = "processor\t: {n}\nvendor_id\t: AuthenticAMD\ncpu family\t: {family}\nmodel\t\t: 1\nmodel name\t: AMD EPYC\n\n"
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text(block.format(n=0, family=25) + block.format(n=1, family=23))  # the first processor's counts
    monkeypatch.setattr(utils, "CPUINFO", str(cpuinfo))
    threads = th.get_num_threads()
    try:
        th.set_num_threads(1)
        one = utils.machine()
    finally:
        th.set_num_threads(threads)
    assert one["cpu"] == "AMD EPYC (family 25, model 1)" and one["torch_threads"] == 1
    monkeypatch.setattr(utils, "CPUINFO", str(tmp_path / "absent"))
    assert utils.machine()["cpu"]  # elsewhere: platform's name of the processor


def test_in_run_model_error_table_takes_the_evaluation_nearest_each_step(tmp_path) -> None:
    _synthetic_sweep(tmp_path, {"sac-dpc": [1.0, 2.0], "sac": [0.0, 0.0]})
    series = {  # seed -> (timesteps, kstep_error_1) of the held-out errors the run logged
        0: [(2250, 9.0), (9900, 0.5), (20500, 0.25)],
        1: [(2250, 7.0), (10250, 0.25), (14000, 5.0)],  # no evaluation within 10 % of 20k
    }
    for seed, entries in series.items():
        path = tmp_path / "rows" / f"T-sac-dpc-seed{seed}.json"
        row = json.loads(path.read_text())
        row["timing"]["kstep_errors"] = [
            {"timesteps": step, "model_fitted_at": step - 250, "reward_kstep_error_1": 3 * error, "kstep_error_5": 2 * error}
            | {"kstep_error_1": error}
            | ({"reference_kstep_error_1": error / 4} if seed == 0 else {})  # a reference model in seed 0's run
            for step, error in entries
        ]
        path.write_text(json.dumps(row))
    (group,) = aggregate.group_rows(read_rows(tmp_path))[0]
    cells = {(e["algo"], e["step"], e["key"]): e for e in aggregate.in_run_model_errors(group, (1000, 10000, 20000))}
    keys = ("kstep_error_1", "kstep_error_5", "reward_kstep_error_1", "reference_kstep_error_1")
    assert set(cells) == {("sac-dpc", step, key) for step in (10000, 20000) for key in keys}
    # the state's by horizon, then the reward's, the reference's last, whatever order the run logged them in
    assert [e["key"] for e in aggregate.in_run_model_errors(group, (10000,))] == list(keys)
    assert cells[("sac-dpc", 10000, "reference_kstep_error_1")]["n_seeds"] == 1
    assert cells[("sac-dpc", 10000, "kstep_error_1")]["mean"] == pytest.approx(0.375)  # 1000: 2250 is too far
    assert cells[("sac-dpc", 10000, "kstep_error_5")]["timesteps"] == [9900, 10250]
    late = cells[("sac-dpc", 20000, "kstep_error_1")]
    assert late["n_seeds"] == 1 and late["mean"] == 0.25
    write_report(tmp_path, reps=100, command="python -m sb3_dpc.report X")
    text = (tmp_path / "report" / "report.md").read_text()
    assert "| sac-dpc | kstep_error_1 | 0.375 ± 0.12 (2) | 0.25 ± 0 (1) |" in text
    # over the run from 7k: seed 0 (0.5 + 0.25) / 2, seed 1 (0.25 + 5.0) / 2; the 2250 evaluations are before it
    means = {(m["algo"], m["key"]): m for m in aggregate.in_run_error_means(group, 7000)}
    assert means[("sac-dpc", "kstep_error_1")]["per_seed"] == pytest.approx({0: 0.375, 1: 2.625})
    assert means[("sac-dpc", "kstep_error_1")]["mean"] == pytest.approx(1.5)
    assert means[("sac-dpc", "kstep_error_5")]["std"] == pytest.approx(2.25)
    assert means[("sac-dpc", "reference_kstep_error_1")]["n_seeds"] == 1
    assert means[("sac-dpc", "kstep_error_1")]["n_evaluations"] == [2, 2]
    assert aggregate.in_run_error_means(group, 0)[0]["per_seed"] == pytest.approx({0: 9.75 / 3, 1: 12.25 / 3})
    assert (
        "| sac-dpc | 1.5 ± 1.1 (2) [0.375 / 2.62] | 3 ± 2.2 (2) [0.75 / 5.25] | 4.5 ± 3.4 (2) [1.12 / 7.88] | "
        "0.09375 ± 0 (1) [0.0938] |"
    ) in text
    with pytest.raises(ValueError, match="start must be >= 0"):
        aggregate.in_run_error_means(group, -1)
    with pytest.raises(ValueError, match="--in-run-from must be >= 0"):
        write_report(tmp_path, reps=100, in_run_from=-1)


def test_host_ratios_pair_each_bridge_with_its_naive_host() -> None:
    def run(algo: str, seed: int, errors: list[float]) -> dict:
        logged = [{"timesteps": 8000 + 1000 * i, "kstep_error_1": e} for i, e in enumerate(errors)]
        return {"algo": algo, "seed": seed, "timing": {"kstep_errors": logged}}

    group = aggregate.Group("T", "", {
        "sac-mbpo": [run("sac-mbpo", 0, [0.4, 0.2]), run("sac-mbpo", 1, [0.2])],
        "sac-dpc": [run("sac-dpc", 0, [0.1, 0.3])],
        "sac-dpc-m2ac": [run("sac-dpc-m2ac", 0, [0.1])],  # its naive host is not in the group
    })  # fmt: skip
    means = aggregate.in_run_error_means(group)
    ratios = aggregate.host_ratios(means, {"sac-mbpo": 10.0, "sac-dpc": 12.0, "sac-dpc-m2ac": 5.0})
    assert ratios == [{
        "bridge": "sac-dpc", "naive": "sac-mbpo", "error_ratio": pytest.approx({"kstep_error_1": 0.2 / 0.25}),
        "ms_per_env_step_ratio": pytest.approx(1.2),
    }]  # fmt: skip


def test_progress_bar_on_a_terminal(tmp_path) -> None:
    import sys

    argv = ["train", "--env", "Linear", "--algo", "sac", "-n", "200", "--eval-freq", "100", "--eval-episodes", "1",
            "--preset", "cpu", "--verbose", "0", "-params", "learning_starts:100", "batch_size:32",
            "--workers", "1", "--out", str(tmp_path / "sweep")]  # fmt: skip
    env = {"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"}
    status, text = run_in_terminal([sys.executable, "-m", "sb3_dpc.sweep", *argv], env)
    assert status == 0
    assert "sweep: 100%" in text and "1/1" in text and "done 1, running 0, failed 0" in text
    assert f"[1/1] done {LINEAR}-sac-seed0" in text


def test_interrupted_cell_restarts_from_a_clean_folder(tmp_path) -> None:
    (cell,) = _cells(algos=("sac",))
    folder = tmp_path / "cells" / cell.cell_id
    partial = folder / "logs" / "sac" / f"{LINEAR}_1"
    (partial / LINEAR).mkdir(parents=True)  # what a run killed mid-way leaves: a run folder, no complete.json
    (partial / LINEAR / "args.yml").write_text("seed: 0\n")
    (row,) = run_sweep([cell], tmp_path, workers=1, progress=False)
    assert row["status"] == "done" and row["run"] == f"cells/{cell.cell_id}/logs/sac/{LINEAR}_1"
    assert sorted(path.name for path in (folder / "logs" / "sac").iterdir()) == [f"{LINEAR}_1"]  # no _2 beside it
    assert (partial / f"{LINEAR}.zip").exists() and (folder / COMPLETE_FILE).exists()


def test_sweep_cli_exit_status_1_when_a_cell_failed(tmp_path, capsys, monkeypatch) -> None:
    def fail(*args, **kwargs):
        raise FloatingPointError("the run diverged")

    monkeypatch.setattr(SAC, "learn", fail)  # a fault inside the run, after its input was accepted
    argv = ["train", "--env", "Linear", "--algo", "sac", "-n", "200", "--preset", "cpu",
            "--workers", "1", "--no-progress", "--out", str(tmp_path)]  # fmt: skip
    assert sweep_main(argv) == 1
    out = capsys.readouterr().out
    assert out.startswith("0 of 1 cells done") and f"failed: {LINEAR}-sac-seed0: FloatingPointError: the run diverged" in out


def test_interrupted_cell_with_checkpoints_continues_from_its_latest(tmp_path, monkeypatch, capsys) -> None:
    (cell,) = train_cells(
        ["Linear"], ["sac-dpc"], [0], params=TINY, algo_params={"sac-dpc": {**TINY_MODEL_BASED, "kstep_eval_freq": 2}},
        preset="cpu", n_timesteps=600, eval_freq=200, eval_episodes=1, run_flags=["--verbose", "0", *checkpoint_flags(100)],
    )  # fmt: skip
    evaluate = AtomicEvalCallback._on_step

    def killed_after_550(self):
        if self.num_timesteps > 550:
            raise FloatingPointError("the machine went away")
        return evaluate(self)

    monkeypatch.setattr(AtomicEvalCallback, "_on_step", killed_after_550)
    sweep = tmp_path / "sweep"
    (killed,) = run_sweep([cell], sweep, workers=1, progress=False)
    assert killed["status"] == "failed"
    monkeypatch.undo()
    # where it stands: its evaluations, the timing of its latest checkpoint, the failed attempt's error
    so_far = tmp_path / "so_far"
    (partial,) = snapshot(sweep, so_far)
    assert partial["status"] == "partial" and partial["timesteps"] == [200, 400] and partial["trained_to"] == 500
    assert partial["timing"]["n_timesteps"] == 500 and partial["last_error"] == killed["error"]
    assert read_rows(so_far) == [partial] and read_grid(so_far) == read_grid(sweep)
    (so_far / "rows" / "gone-seed9.json").write_text("{}")  # an earlier snapshot's row of a cell with none now
    assert sweep_main(["snapshot", "--out", str(sweep), "--to", str(so_far)]) == 0  # brings the snapshot up to date
    assert capsys.readouterr().out.endswith(f"unfinished: {cell.cell_id}: trained to 500 env steps\n")
    assert read_rows(so_far) == [partial]
    report = write_report(tmp_path / "so_far", command="python -m sb3_dpc.report so_far")
    assert f"- {cell.cell_id}: unfinished: trained to 500 env steps" in (tmp_path / "so_far/report/report.md").read_text()
    assert [path.name for path in report] == ["report.json", "report.md"]
    with pytest.raises(ValueError, match="must be outside the sweep"):
        snapshot(sweep, sweep / "so_far")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / GRID_FILE).write_text(json.dumps({"command": "another", "cells": []}))
    with pytest.raises(ValueError, match="holds another grid"):
        snapshot(sweep, tmp_path / "other")
    (tmp_path / "a_sweep").mkdir()
    (tmp_path / "a_sweep" / "sweep.log").write_text("")
    with pytest.raises(ValueError, match="is a sweep folder"):
        snapshot(sweep, tmp_path / "a_sweep")  # a sweep's rows are not a snapshot's to overwrite
    (tmp_path / "a_file").write_text("")
    with pytest.raises(ValueError, match="must be a folder"):
        snapshot(sweep, tmp_path / "a_file")
    (sweep / "cells").rename(tmp_path / "cells")  # the cell's folder where execute_cell below has it
    (sweep / "rows" / f"{cell.cell_id}.json").unlink()
    folder = tmp_path / "cells" / cell.cell_id
    (first,) = run_chain(folder)
    assert first.checkpoints() == [100, 200, 300, 400, 500]
    # the replay buffers of the latest two checkpoints are kept, the older ones' agents only
    assert sorted(path.name for path in first.path.glob("rl_model_replay_buffer_*")) == [
        "rl_model_replay_buffer_400_steps.pkl", "rl_model_replay_buffer_500_steps.pkl"
    ]  # fmt: skip
    stale = first.path / ".rl_model_replay_buffer_600_steps.partial.pkl"  # killed while writing a checkpoint
    stale.write_bytes(b"half a replay buffer")
    staged_best = first.path / ".partial"  # killed while writing a new best model
    staged_best.mkdir()
    (staged_best / "best_model.zip").write_bytes(b"PK\x03")
    staged_normalize = first.params_dir / ".vecnormalize.partial.pkl"
    staged_normalize.write_bytes(b"half")
    # killed between a checkpoint's moves: its replay buffer and timing landed, its agent zip (moved last) did not
    orphans = [first.checkpoint_file(600, "replay_buffer_", "pkl"), first.checkpoint_file(600, "timing_", "json")]
    for orphan in orphans:
        orphan.write_bytes(b"{}")
    kept = [first.checkpoint_file(500), *first.companion_files(first.checkpoint_file(500))[:1]]
    assert resume_point(folder) == (first, 500)
    assert not any(path.exists() for path in [stale, staged_best, staged_normalize, *orphans])
    assert all(path.exists() for path in kept)
    # a checkpoint whose last evaluation due (400) is missing is passed over: here no earlier one keeps its buffer
    evaluations = first.path / "evaluations.npz"
    saved = evaluations.read_bytes()
    data = dict(np.load(evaluations))
    assert list(data["timesteps"]) == [200, 400]
    np.savez(evaluations, **{key: value[data["timesteps"] < 400] for key, value in data.items()})
    assert resume_point(folder) is None
    evaluations.write_bytes(saved)
    # a checkpoint that does not load (a crash mid-write) is set aside, and the next attempt goes back further
    checkpoint = first.checkpoint_file(500)
    files = [checkpoint, first.checkpoint_file(500, "replay_buffer_", "pkl"), first.checkpoint_file(500, "timing_", "json")]
    saved_files = {path: path.read_bytes() for path in files}
    checkpoint.write_bytes(b"not a zip")
    failed = execute_cell(cell, tmp_path)
    assert failed["status"] == "failed" and "rl_model_500_steps.zip.unloadable" in failed["error"]
    assert resume_point(folder) == (first, 400)
    assert not files[1].exists()  # the set-aside checkpoint's companions go with it
    checkpoint.with_name(checkpoint.name + ".unloadable").unlink()
    for path, content in saved_files.items():
        path.write_bytes(content)

    (row,) = run_sweep([cell], tmp_path, workers=1, progress=False)  # the same cell, run again
    assert row["status"] == "done" and row["continued_from"] == 500 and row["run"].endswith(f"{LINEAR}_2")
    assert f"done {cell.cell_id} (final deployed return" in (log := (tmp_path / "sweep.log").read_text())
    assert "s, continued from step 500)" in log
    # the first run's evaluations to 500, then the continued run's at the steps an uninterrupted run evaluates
    assert row["timesteps"] == [200, 400, 600]
    assert "-i " in row["continued_with"][0] and "rl_model_500_steps.zip -n 100 " in row["continued_with"][0]
    timing = row["timing"]
    assert timing["n_timesteps"] == 600 and [(s["from"], s["to"]) for s in timing["segments"]] == [(0, 500), (500, 600)]
    here = {**utils.machine(), "torch_threads": cell.threads}  # both parts ran here, at the cell's threads
    assert [s["machine"] for s in timing["segments"]] == [here, here]
    first_timing = json.loads((first.path / "rl_model_timing_500_steps.json").read_text())
    assert timing["wall_seconds"] == pytest.approx(first_timing["wall_seconds"] + timing["segments"][1]["wall_seconds"])
    second = run_chain(folder)[1]
    assert second.checkpoints() == [600]  # at the multiples of the frequency, as the first run's
    second_timing = json.loads(second.timing_file.read_text())
    assert first_timing["kstep_errors"] and all(entry["timesteps"] <= 500 for entry in first_timing["kstep_errors"])
    assert timing["kstep_errors"] == first_timing["kstep_errors"] + second_timing["kstep_errors"]
    # the uninterrupted run's schedule (fits every 100 steps, an evaluation before every second): to 400 in the first
    # run's checkpoint, then at 600 (the fit due at 500 is the continued run's first, made at 501: the model scored)
    measured = [(entry["timesteps"], entry["model_fitted_at"]) for entry in timing["kstep_errors"]]
    assert measured == [(200, 100), (400, 300), (600, 501)]
    assert timing["model_fits"] == first_timing["model_fits"] + second_timing["model_fits"]
    # the continued run started from the checkpoint's agent and replay buffer, not empty ones: the checkpoint at 500
    # holds 499 transitions (SB3's CheckpointCallback runs before the step's transition is stored), 100 more since
    agent = SACDPC.load(second.model_file)
    assert agent.num_timesteps == 600
    agent.load_replay_buffer(second.replay_buffer_file)
    assert agent.replay_buffer.size() == 499 + 100
    # stopped after its run finished but before its row was written: the row is built, nothing trains again
    (folder / COMPLETE_FILE).unlink()
    so_far = row_so_far(cell, tmp_path)
    assert so_far["status"] == "partial" and so_far["trained_to"] == 600
    assert so_far["timesteps"] == row["timesteps"] and so_far["timing"] == timing
    # a continued run still training: the chain's timing to its latest checkpoint
    unsaved = [second.timing_file, second.checkpoint_file(600, "timing_", "json")]
    unsaved[0].rename(unsaved[0].with_suffix(".away"))
    so_far = row_so_far(cell, tmp_path)
    assert [(s["from"], s["to"]) for s in so_far["timing"]["segments"]] == [(0, 500), (500, 600)]
    at_600 = json.loads(unsaved[1].read_text())
    assert so_far["timing"]["kstep_errors"] == first_timing["kstep_errors"] + at_600["kstep_errors"]
    assert so_far["timing"]["wall_seconds"] == pytest.approx(first_timing["wall_seconds"] + at_600["wall_seconds"])
    assert so_far["trained_to"] == 600
    # one that has saved nothing yet: the chain's timing to the checkpoint it continued from
    unsaved[1].rename(unsaved[1].with_suffix(".away"))
    so_far = row_so_far(cell, tmp_path)
    assert so_far["timing"] == first_timing and so_far["timesteps"] == row["timesteps"] and so_far["trained_to"] == 600
    for path in unsaved:
        path.with_suffix(".away").rename(path)
    (again,) = run_sweep([cell], tmp_path, workers=1, progress=False)
    assert again["continued_from"] == 600 and again["timesteps"] == row["timesteps"] and again["timing"] == timing
    assert [run.path.name for run in run_chain(folder)] == [f"{LINEAR}_1", f"{LINEAR}_2"]
    # a finished cell is not continued again
    assert run_sweep([cell], tmp_path, workers=1, progress=False)[0]["cell_seconds"] == again["cell_seconds"]
    assert f"skip {cell.cell_id}" in (tmp_path / "sweep.log").read_text()
    assert row_so_far(cell, tmp_path) == again  # a finished cell: its row


def test_ctrl_c_in_a_continued_run_reports_the_absolute_step(tmp_path, monkeypatch) -> None:
    (cell,) = train_cells(
        ["Linear"], ["sac"], [0], params=TINY, preset="cpu", n_timesteps=600, eval_freq=200, eval_episodes=1,
        run_flags=["--verbose", "0", *checkpoint_flags(100)],
    )  # fmt: skip
    evaluate = AtomicEvalCallback._on_step

    def stopped_after(steps: int, error: BaseException):
        def on_step(self):
            if self.num_timesteps > steps:
                raise error
            return evaluate(self)

        return on_step

    monkeypatch.setattr(AtomicEvalCallback, "_on_step", stopped_after(350, FloatingPointError("the machine went away")))
    assert execute_cell(cell, tmp_path)["status"] == "failed"
    monkeypatch.setattr(AtomicEvalCallback, "_on_step", stopped_after(450, KeyboardInterrupt()))
    # the continued run (from 300) trained 151 steps of its own: the cell stopped at step 451 of its 600
    with pytest.raises(KeyboardInterrupt, match=r"_2 stopped at step 451 of 600$"):
        execute_cell(cell, tmp_path)
