import glob
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch as th
import yaml
from stable_baselines3 import SAC
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import sb3_dpc  # noqa: F401
from sb3_dpc import enjoy, run
from sb3_dpc.algos import ALGOS, SACDPC
from sb3_dpc.world_models import WorldModel
from sb3_dpc.zoo.experiment import resolve_run

TINY = [
    "learning_starts:100",
    "batch_size:32",
    "buffer_size:2000",
    "gradient_steps:1",
    "policy_kwargs:{net_arch: [16, 16]}",
]
TINY_MODEL_BASED = [
    "model_train_freq:100",
    "rollout_batch_size:40",
    "rollout_schedule:[0, 1, 1, 2]",
    "world_model_kwargs:{ensemble_size: 2, n_elites: 1, hidden_sizes: [16, 16], weight_decays: [0, 0, 0]}",
    "model_fit_kwargs:{max_epochs: 2}",
    "kstep_eval_freq:1",
    "kstep_horizon:2",
]
BASE_ALGOS = ["sac", "sac-mbpo", "sac-dpc", "sac-mbpo-oracle", "sac-mbpo-do"]
LINEAR = "ConfoundedLinear-v0"
ROOT = Path(__file__).resolve().parent.parent


def _argv(env: str, algo: str, tmp_path, n: int = 300, extra_params: tuple[str, ...] = ()) -> list[str]:
    params = TINY + ([] if ALGOS[algo].world_model is None else TINY_MODEL_BASED) + list(extra_params)
    return [
        "--env", env, "--algo", algo, "-n", str(n), "-f", str(tmp_path / "logs"), "-tb", str(tmp_path / "tb"),
        "--eval-freq", "150", "--eval-episodes", "1", "--no-progress", "--verbose", "0", "--preset", "cpu", "--threads", "1",
        "-params", *params,
    ]  # fmt: skip


def _cli(argv: list[str], cwd=None) -> subprocess.CompletedProcess:
    """``python -m sb3_dpc.run`` in a subprocess, its output a pipe (not a terminal)."""
    env = {"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"}
    return subprocess.run([sys.executable, "-m", "sb3_dpc.run", *argv], capture_output=True, text=True, cwd=cwd, env=env)


@pytest.mark.parametrize("env", ["Linear", "InvertedPendulum"])
@pytest.mark.parametrize("algo", BASE_ALGOS)
def test_run_each_algo_end_to_end(env: str, algo: str, tmp_path, capsys) -> None:
    th.set_num_threads(1)
    assert run.main(_argv(env, algo, tmp_path)) == 0
    (folder,) = (tmp_path / "logs" / algo).iterdir()
    env_id = folder.name.rsplit("_", 1)[0]
    # the RL Zoo's layout
    for name in (f"{env_id}.zip", "best_model.zip", "evaluations.npz", "0.monitor.csv", "timing.json"):
        assert (folder / name).exists(), name
    for name in ("args.yml", "config.yml", "command.txt"):
        assert (folder / env_id / name).exists(), name
    config = yaml.safe_load((folder / env_id / "config.yml").read_text())
    assert config["n_timesteps"] == 300 and config["gradient_steps"] == 1 and config["n_envs"] == 1
    args = yaml.safe_load((folder / env_id / "args.yml").read_text())
    assert args["algo"] == algo and args["env"] == env_id and args["seed"] == 0
    assert (folder / env_id / "command.txt").read_text().startswith("python -m sb3_dpc.run --env")
    evaluations = np.load(folder / "evaluations.npz")
    assert list(evaluations["timesteps"]) == [150, 300]
    agent, _ = run.load_run(folder, device="cpu")
    assert agent.num_timesteps == 300
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(4, agent.observation_space.shape[0])).astype(np.float32)
    if ALGOS[algo].world_model is not None:
        assert isinstance(agent, SACDPC)
        actions = rng.uniform(-1, 1, (4, agent.action_space.shape[0])).astype(np.float32)
        # the zip holds the fitted world model: the loaded agent's predicts what the trained one saved beside it
        # (world_model.pt is written from the model in memory at the end of training), not a fresh one
        saved = WorldModel.load(folder / "world_model.pt", device="cpu")
        fresh = agent._make_world_model(agent.world_model_name, agent.world_model_kwargs)
        loaded_mean = agent.world_model.predict(obs, actions)[0]
        np.testing.assert_allclose(loaded_mean, saved.predict(obs, actions)[0], rtol=1e-6, atol=1e-6)
        # (a tiny fit may keep a member's initial weights, MBPO's snapshot rule; its data statistics always change)
        fitted, initial = agent.world_model.normalizers.state_dict(), fresh.normalizers.state_dict()
        assert any(not th.equal(fitted[name], initial[name]) for name in initial)
        # the model buffer and the replay buffer stay out of the zip
        assert (folder / f"{env_id}.zip").stat().st_size < 1_000_000
    mean, std = run.evaluate_run(folder, n_episodes=1, seed=0, device="cpu")
    assert np.isfinite(mean)
    assert list((tmp_path / "tb" / env_id).iterdir())[0].name == f"{algo.upper()}_1"
    capsys.readouterr()
    assert enjoy.main(["--algo", algo, "--env", env, "-f", str(tmp_path / "logs"), "--n-episodes", "1"]) == 0
    shown = capsys.readouterr().out.splitlines()
    assert shown[-3] == f"{folder / f'{env_id}.zip'} ({algo}) in {env_id}, kappa = 0:"
    assert float(shown[-1].split()[2]) == pytest.approx(mean, abs=0.01)  # deterministic: the same deployed return


@pytest.mark.parametrize("solver", ["gradient", "closed_form"])
def test_sac_dpc_trains_with_the_corrected_bridge(tmp_path, solver: str) -> None:
    from sb3_dpc.world_models.bridge import CorrectedBridge

    th.set_num_threads(1)
    corrected = (
        "world_model_kwargs:{ensemble_size: 2, n_elites: 1, hidden_sizes: [16, 16], weight_decays: [0, 0, 0], "
        "warm_start_loss: nll, warm_start_steps: 4, moment_correction: linear, refit_warm_steps: 0, "
        f"correction_solver: {solver}}}"
    )
    argv = _argv("Linear", "sac-dpc", tmp_path)
    argv[argv.index(TINY_MODEL_BASED[3])] = corrected
    assert run.main(argv) == 0
    (folder,) = (tmp_path / "logs" / "sac-dpc").iterdir()
    agent, _ = run.load_run(folder, device="cpu")
    assert isinstance(agent.world_model.network, CorrectedBridge) and agent.world_model.correction_solver == solver
    assert agent.world_model.network.correction.weight.abs().sum() > 0  # the moment stage ran in the loop's fits
    assert agent.world_model.gradient_steps_done > 4  # past the NLL warm start


def test_run_writes_model_scalars_to_tensorboard(tmp_path) -> None:
    th.set_num_threads(1)
    assert run.main(_argv("Linear", "sac-dpc", tmp_path)) == 0
    (event_file,) = glob.glob(str(tmp_path / "tb" / LINEAR / "SAC-DPC_1" / "events.out.tfevents.*"))
    accumulator = EventAccumulator(event_file)
    accumulator.Reload()
    tags = set(accumulator.Tags()["scalars"])
    expected = {"model/fit_loss", "model/holdout_loss", "model/fit_seconds", "model/rollout_horizon", "model/skipped_fits"}
    assert (
        expected | {"model/rollout_steps_per_second", "model/kstep_error_1", "model/kstep_error_2", "eval/mean_reward"} <= tags
    )
    # SB3 keeps these off tensorboard (stdout only); the README's table lists only what reaches it
    assert not tags & {"time/episodes", "time/time_elapsed", "time/total_timesteps", "train/n_updates"}
    fits = accumulator.Scalars("model/fit_seconds")
    assert [event.step for event in fits] == [100, 200, 300]  # dumped at the step of each fit


def test_run_numbers_folders_as_rl_zoo(tmp_path) -> None:
    assert run.next_run_folder(tmp_path, "sac", "ConfoundedHopper-v0").name == "ConfoundedHopper-v0_1"
    (tmp_path / "sac" / "ConfoundedHopper-v0_3").mkdir(parents=True)
    (tmp_path / "sac" / "ConfoundedHopper-v0_3x").mkdir(parents=True)
    assert run.next_run_folder(tmp_path, "sac", "ConfoundedHopper-v0").name == "ConfoundedHopper-v0_4"


BAD_INPUT = [
    (["--env", "Hoper"], "Did you mean Hopper"),
    (["--env", "Hopper-v5"], "is not a sb3_dpc confounded env"),
    (["--algo", "sac-dcp"], "Did you mean sac-dpc"),
    (["-params", "gradient_steps"], "key:value"),
    (["-params", "not_a_key:1"], "unknown hyperparameter"),
    (["-params", "learning_rate:abc"], "learning_rate in -params must be a number > 0, got 'abc'"),
    (["-params", "world_model_kwargs:{bogus: 1}"], "unknown world_model_kwargs ['bogus'] in -params for sac-dpc; allowed:"),
    (["-params", "model_fit_kwargs:{bogus: 1}"], "allowed: ['max_epochs', 'max_gradient_steps', 'max_rows']"),
    (["-params", "model_fit_kwargs:{max_rows: 7.68e4}"], "model_fit_kwargs max_rows in -params for sac-dpc must be an int"),
    (["-params", "policy_kwargs:{bogus: 1}"], "cannot build sac-dpc from these hyperparameters"),
    (["-params", "batch_size:1.5"], "batch_size in -params must be an integer >= 1"),
    (["-params", "n_envs:0"], "n_envs in -params must be an integer >= 1"),
    (["-params", "normalize:abc"], "normalize in -params must be true, false or a mapping of VecNormalize kwargs"),
    (["-params", "normalize:{bogus: 1}"], "unknown normalize kwargs ['bogus']"),
    (["-params", "frame_stack:2"], "frame_stack in -params applies to the model-free algo only (sac)"),
    (["--algo", "sac", "-params", "frame_stack:0"], "frame_stack in -params must be an integer >= 1"),
    (["-n", "0"], "n_timesteps in the command line must be an integer >= 1, got 0"),
    (["-n", "-100"], "n_timesteps in the command line must be an integer >= 1, got -100"),
    (["--eval-episodes", "0"], "eval_episodes in the command line must be an integer >= 1, got 0"),
    (["--eval-freq", "0"], "or -1 (no evaluation), got 0"),
    (["--n-eval-envs", "0"], "--n-eval-envs must be >= 1"),
    (["--save-freq", "0"], "--save-freq must be >= 1 (env steps between checkpoints) or -1"),
    (["--log-interval", "0"], "--log-interval must be >= 1"),
    (["--verbose", "3"], "invalid choice: 3 (choose from 0, 1, 2)"),
    (["--vec-env", "ray"], "invalid choice: 'ray' (choose from 'dummy', 'subproc')"),
    (["--threads", "0"], "--threads: must be an integer >= 1"),
    (["-i", "missing_run"], "does not exist; give a run folder"),
    (["-optimize", "--sampler", "grid"], "invalid choice: 'grid' (choose from 'tpe', 'random')"),
    (["-optimize", "--n-trials", "0"], "--n-trials: must be an integer >= 1"),
    (["-optimize", "--storage", "nodb://x", "-n", "10"], "cannot open the optuna study (--storage 'nodb://x')"),
    (["-params", "gradient_steps:5", "gradient_steps:10"], "-params gives 'gradient_steps' twice; give each key once"),
    (["-params", "gradient_steps:-5"], "gradient_steps in -params must be an integer >= 1, or -1"),
    (["-params", "train_freq:[4, bogus]"], "train_freq in -params must be an integer >= 1 or [n, 'step' | 'episode']"),
    (["-params", "train_freq:[0, step]"], "with n >= 1, got [0, 'step']"),
    (
        ["--env-kwargs", "no_such_kwarg:1"],
        "unknown env kwargs ['no_such_kwarg'] for ConfoundedLinear-v0; allowed: ['state_dim'",
    ),
    (["--env-kwargs", "action_confounding:high"], "action_confounding must be a finite number >= 0, got 'high'"),
    (["--env-kwargs", "noise_std:high"], "noise_std must be a finite number >= 0, got 'high'"),
    (["--env", "Hopper", "--env-kwargs", "no_such_kwarg:1"], "allowed: ['task', 'confounding', 'action_confounding'"),
    (["--env", "Hopper", "--env-kwargs", "task:Ant"], "env kwargs ['task'] are fixed by the env id ConfoundedHopper-v0"),
    (["--env-kwargs", "structure_seed:1.7"], "structure_seed must be an integer >= 0, got 1.7"),
    (["--seed", "-1"], "--seed: must be an integer >= 0, got -1"),
    (["--device", "gpu"], "--device: must be auto or a torch device such as cpu, cuda, cuda:1; got 'gpu'"),
    (["-params", "rollout_schedule:[20, 100, 1, 1.5]"], "rollout_schedule must be [e0, e1, k0, k1] of integers"),
    (["-params", "world_model_kwargs:{learning_rate: 1e-3}"], "learning_rate must be a finite number > 0.0, got '1e-3'"),
    (
        ["--algo", "sac-m2ac", "-params", "world_model_kwargs:{n_elites: 1}"],
        "m2ac rollouts need a world model with n_elites >= 2, got 1",
    ),
    (["--algo", "sac-dpc-macura", "-params", "world_model_kwargs:{n_elites: 1}"], "macura rollouts need"),
    (["--n-trials", "3"], "--n-trials has no effect in training (without -optimize); drop it"),
    (["-optimize", "--eval-freq", "500", "-tb", "tb"], "-tb/--tensorboard-log, --eval-freq have no effect in -optimize"),
    (["--eval-only", "missing_run", "-n", "10"], "-n/--n-timesteps has no effect in --eval-only; drop it"),
    (["--eval-only", "missing_run", "--env", "Hopper"], "--env has no effect in --eval-only"),
    (["--eval-only", "missing_run"], "does not exist"),
    (["--eval-only", "missing_run", "--eval-episodes", "0"], "the number of episodes must be >= 1, got 0"),
]


def test_params_mapping_goes_on_top_of_the_configs_mapping() -> None:
    preset = yaml.safe_load((ROOT / "zoo_configs" / "cpu" / "sac-dpc.yml").read_text())["default"]
    params = {"world_model_kwargs": {"ensemble_size": 4}, "policy_kwargs": {"net_arch": [64, 64]}, "batch_size": 128}
    _, _, resolved = resolve_run("Linear", "sac-dpc", "cpu", None, params, {}, None, None, None)
    assert resolved["world_model_kwargs"] == {**preset["world_model_kwargs"], "ensemble_size": 4}
    assert resolved["world_model_kwargs"]["refit_warm_steps"] == 50  # the preset's other keys stay
    assert resolved["policy_kwargs"] == {"net_arch": [64, 64], "optimizer_kwargs": {"fused": True}}
    assert resolved["batch_size"] == 128
    # a value that is not a mapping on both sides replaces the config's
    _, _, resolved = resolve_run("Linear", "sac-dpc", "cpu", None, {"rollout_schedule": [1, 2, 1, 1]}, {}, None, None, None)
    assert resolved["rollout_schedule"] == [1, 2, 1, 1]


def test_train_freq_with_a_unit_from_yaml_reaches_sb3(tmp_path) -> None:
    argv = ["--env", "Linear", "--algo", "sac", "-n", "200", "-params", *TINY, "train_freq:[2, episode]", "--eval-freq", "-1",
            "-f", str(tmp_path / "logs"), "--verbose", "0", "--no-progress", "--threads", "1"]  # fmt: skip
    assert run.main(argv) == 0
    agent = SAC.load(tmp_path / "logs" / "sac" / f"{LINEAR}_1" / f"{LINEAR}.zip")
    assert agent.train_freq.frequency == 2 and agent.train_freq.unit.value == "episode"


@pytest.mark.parametrize("argv, message", BAD_INPUT, ids=[" ".join(argv) for argv, _ in BAD_INPUT])
def test_bad_input_is_one_line_with_status_2_and_no_run_folder(
    argv: list[str], message: str, tmp_path, capsys, monkeypatch
) -> None:
    monkeypatch.chdir(tmp_path)  # a mode without -f would write under the working directory
    extra = [] if "--env" in argv or "--eval-only" in argv else ["--env", "Linear"]
    extra += [] if "--eval-only" in argv else ["-f", str(tmp_path / "logs")]  # flags a mode does not read are refused
    extra += [] if "--eval-only" in argv or "-optimize" in argv else ["--no-progress"]
    with pytest.raises(SystemExit) as exit_info:
        run.main([*argv, *extra])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and err.startswith("sb3_dpc.run: error: ")
    assert message in err
    assert not list(tmp_path.iterdir())


def test_bad_config_file(tmp_path, capsys) -> None:
    cases = (("default: [unclosed", "not valid YAML"), ("default: {n_timesteps: 0}", "must be an integer >= 1"))
    for content, message in cases:
        bad = tmp_path / "bad.yml"
        bad.write_text(content)
        with pytest.raises(SystemExit) as exit_info:
            run.main(["-conf", str(bad), "--env", "Linear", "-f", str(tmp_path / "logs"), "--no-progress"])
        assert exit_info.value.code == 2 and message in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        run.main(["-conf", str(tmp_path / "missing.yml"), "-f", str(tmp_path / "logs")])
    assert exit_info.value.code == 2 and "cannot read" in capsys.readouterr().err
    assert not (tmp_path / "logs").exists()


def test_failure_before_first_step_leaves_no_run_folder(tmp_path, monkeypatch, capsys) -> None:
    th.set_num_threads(1)

    def fail(*args, **kwargs):
        raise ValueError("the first step failed")

    monkeypatch.setattr(SACDPC, "learn", fail)
    with pytest.raises(SystemExit) as exit_info:
        run.main(_argv("Linear", "sac-dpc", tmp_path))
    assert exit_info.value.code == 2 and "the first step failed" in capsys.readouterr().err
    assert not (tmp_path / "logs").exists()
    assert not list((tmp_path / "tb").glob("*/*"))
    monkeypatch.undo()
    assert run.main(_argv("Linear", "sac-dpc", tmp_path)) == 0  # the failed run took no run number
    assert [p.name for p in (tmp_path / "logs" / "sac-dpc").iterdir()] == [f"{LINEAR}_1"]


def test_cli_bad_input_through_subprocess(tmp_path) -> None:
    result = _cli(["--env", "Linear", "-n", "0", "-f", str(tmp_path / "logs")])
    assert result.returncode == 2 and result.stdout == ""
    assert result.stderr.strip() == "sb3_dpc.run: error: n_timesteps in the command line must be an integer >= 1, got 0"
    assert not (tmp_path / "logs").exists()


def test_logs_off_a_terminal(tmp_path) -> None:
    """Redirected output: SB3's log table (--verbose 1, the default), evaluations, and plain progress lines."""
    argv = _argv("Linear", "sac-dpc", tmp_path, n=400)
    argv[argv.index("--verbose") + 1] = "1"
    argv.remove("--no-progress")
    result = _cli([*argv, "--log-interval", "1"])
    assert result.returncode == 0, result.stderr
    out = result.stdout
    assert "| rollout/" in out and "ep_rew_mean" in out  # the table of an episode end (200-step episodes)
    assert "| model/" in out and "Eval num_timesteps=150" in out
    progress = [line for line in out.splitlines() if line.startswith("progress: ")]
    assert len(progress) >= 10 and progress[-1].startswith("progress: 400/400 steps (100%)")


def test_verbose_0_and_no_progress_are_quiet(tmp_path, capsys) -> None:
    th.set_num_threads(1)
    assert run.main(_argv("Linear", "sac", tmp_path, n=200)) == 0
    out = capsys.readouterr().out
    assert "| train/" not in out and "progress:" not in out and "Eval num_timesteps" not in out
    assert out.splitlines()[-1].startswith("run written to")
