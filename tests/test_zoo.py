"""The RL Zoo side: continuing runs, rl_zoo3's loaders and plots on our runs, enjoy, -optimize, the zoo's config keys."""

import argparse
import json
import pickle
import re
import shutil
import subprocess
import sys

import matplotlib
import numpy as np
import optuna
import pytest
import torch as th
import yaml
from matplotlib import pyplot as plt
from rl_zoo3.plots.plot_train import plot_train
from rl_zoo3.utils import ALGOS as ZOO_ALGOS
from rl_zoo3.utils import EnvironmentName, get_model_path, get_saved_hyperparams
from stable_baselines3.common.monitor import load_results
from terminal import run_in_terminal
from test_run_cli import LINEAR, TINY, TINY_MODEL_BASED, _argv

import sb3_dpc  # noqa: F401
from sb3_dpc import enjoy, run
from sb3_dpc.zoo.deployment import deployment_env
from sb3_dpc.zoo.envs import check_env_kwargs, train_env_kwargs
from sb3_dpc.zoo.layout import find_run_folder

ENV = {"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin", "MPLBACKEND": "Agg"}


def _module(module: str, argv: list[str], cwd=None, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", module, *argv], capture_output=True, text=True, cwd=cwd, env={**ENV, **env})


@pytest.fixture(scope="module")
def dpc_run(tmp_path_factory):
    """A finished sac-dpc run on the analytic env (300 steps), saved with its replay buffer, a checkpoint at 200."""
    th.set_num_threads(1)
    tmp_path = tmp_path_factory.mktemp("dpc")
    assert run.main([*_argv("Linear", "sac-dpc", tmp_path), "--save-replay-buffer", "--save-freq", "200"]) == 0
    return tmp_path / "logs" / "sac-dpc" / f"{LINEAR}_1"


def _continue(folder, tmp_path, *extra: str) -> subprocess.CompletedProcess:
    argv = ["-i", str(folder), "-n", "200", "-f", str(tmp_path / "logs"), "--eval-freq", "100", "--eval-episodes", "1",
            "--no-progress", *extra]  # fmt: skip
    return _module("sb3_dpc.run", argv)


def test_continue_training_with_the_saved_replay_buffer(dpc_run, tmp_path) -> None:
    assert (dpc_run / "replay_buffer.pkl").exists()
    result = _continue(dpc_run, tmp_path, "-params", "gradient_steps:2")
    assert result.returncode == 0, result.stderr
    (folder,) = (tmp_path / "logs" / "sac-dpc").iterdir()
    assert list(np.load(folder / "evaluations.npz")["timesteps"]) == [400, 500]  # the step count goes on from 300
    timing = json.loads((folder / "timing.json").read_text())
    # the refill of the model buffer at 301 (the last fit was at 300), then the fits due at 400 and 500
    assert timing["n_timesteps"] == 200 and timing["skipped_fits"] == 0 and timing["model_fits"] == 3
    assert yaml.safe_load((folder / LINEAR / "config.yml").read_text())["gradient_steps"] == 2
    assert yaml.safe_load((folder / LINEAR / "args.yml").read_text())["trained_agent"].endswith(f"{LINEAR}.zip")
    agent, _ = run.load_run(folder, device="cpu")
    assert agent.num_timesteps == 500 and agent.gradient_steps == 2


def test_continue_from_a_checkpoint_with_its_own_replay_buffer(dpc_run, tmp_path) -> None:
    checkpoint = dpc_run / "rl_model_200_steps.zip"
    assert (dpc_run / "rl_model_replay_buffer_200_steps.pkl").exists() and (dpc_run / "replay_buffer.pkl").exists()
    saved = json.loads((dpc_run / "rl_model_timing_200_steps.json").read_text())
    assert saved["n_timesteps"] == 200 and saved["model_fits"] == 1  # the fit at 100; the checkpoint precedes 200's
    result = _continue(checkpoint, tmp_path, "--save-replay-buffer")
    assert result.returncode == 0, result.stderr
    (folder,) = (tmp_path / "logs" / "sac-dpc").iterdir()
    assert list(np.load(folder / "evaluations.npz")["timesteps"]) == [300, 400]
    agent, _ = run.load_run(folder, device="cpu")
    agent.load_replay_buffer(folder / "replay_buffer.pkl")
    # the checkpoint's 199 transitions (taken before step 200's is stored) and 200 more, not the final buffer's 300
    assert agent.num_timesteps == 400 and agent.replay_buffer.size() == 199 + 200
    # the continued run's env stream is a new one: its first episode does not start where the first run's did
    first_obs = agent.replay_buffer.observations[[0, 199], 0]
    assert not np.allclose(first_obs[0], first_obs[1])
    # its fits go on with the saved schedule: the fit due at 200 (made at 201), then 300 and 400
    assert json.loads((folder / "timing.json").read_text())["model_fits"] == 3


def test_continue_training_without_a_replay_buffer_skips_fits_until_there_is_data(dpc_run, tmp_path) -> None:
    source = tmp_path / "source" / "sac-dpc" / f"{LINEAR}_1"
    shutil.copytree(dpc_run, source)
    (source / "replay_buffer.pkl").unlink()
    result = _continue(source / f"{LINEAR}.zip", tmp_path)
    assert result.returncode == 0, result.stderr
    assert "the replay buffer starts empty" in result.stdout and "world-model fit skipped at step 301" in result.stdout
    (folder,) = (tmp_path / "logs" / "sac-dpc").iterdir()
    timing = json.loads((folder / "timing.json").read_text())
    # 1, 2, 3 rows are too few; the refill at 304, then the fits due at 400 and 500
    assert timing["skipped_fits"] == 3 and timing["model_fits"] == 3


def test_continue_training_rejects_what_cannot_change(dpc_run, tmp_path, capsys) -> None:
    for extra, message in (
        (["--algo", "sac"], "--algo sac does not match the trained agent's sac-dpc"),
        (["-params", "policy_kwargs:{net_arch: [8]}"], "cannot change a continued run (-i); allowed:"),
        (["--env-kwargs", "state_dim:4"], "-conf and --env-kwargs cannot change a continued run"),
    ):
        with pytest.raises(SystemExit) as exit_info:
            run.main(["-i", str(dpc_run), "-n", "100", "-f", str(tmp_path / "logs"), "--no-progress", *extra])
        err = capsys.readouterr().err
        assert exit_info.value.code == 2 and message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "logs").exists()


def test_checkpoints_leave_a_runs_numbers_unchanged(dpc_run, tmp_path) -> None:
    # the policy grids add --save-freq to some cells and not to others: a checkpointed run must be the same run
    th.set_num_threads(1)
    assert run.main(_argv("Linear", "sac-dpc", tmp_path)) == 0
    plain = tmp_path / "logs" / "sac-dpc" / f"{LINEAR}_1"
    assert not list(plain.glob("rl_model_*_steps.zip")) and list(dpc_run.glob("rl_model_*_steps.zip"))
    checkpointed, uninterrupted = np.load(dpc_run / "evaluations.npz"), np.load(plain / "evaluations.npz")
    assert list(checkpointed["timesteps"]) == [150, 300]
    np.testing.assert_array_equal(checkpointed["results"], uninterrupted["results"])
    errors = [json.loads((folder / "timing.json").read_text())["kstep_errors"] for folder in (dpc_run, plain)]
    assert errors[0] == errors[1] and len(errors[0]) >= 2
    models = [th.load(folder / "world_model.pt", map_location="cpu", weights_only=False) for folder in (dpc_run, plain)]
    for part in ("network", "normalizers"):
        assert models[0][part].keys() == models[1][part].keys()
        for name, value in models[0][part].items():
            assert th.equal(value, models[1][part][name]), (part, name)


def test_truncated_agent_zip_is_one_line(dpc_run, tmp_path, capsys) -> None:
    import zipfile

    broken = tmp_path / "sac-dpc" / f"{LINEAR}_1"
    shutil.copytree(dpc_run, broken)
    with zipfile.ZipFile(dpc_run / f"{LINEAR}.zip") as source, zipfile.ZipFile(broken / f"{LINEAR}.zip", "w") as target:
        for item in source.infolist():
            data = source.read(item.filename)
            target.writestr(item, data[: len(data) // 2] if item.filename == "policy.pth" else data)
    for main, argv in ((run.main, ["--eval-only", str(broken)]), (enjoy.main, ["--run", str(broken)])):
        with pytest.raises(SystemExit) as exit_info:
            main(argv)
        err = capsys.readouterr().err
        assert exit_info.value.code == 2 and len(err.splitlines()) == 1, err
        assert "cannot read the agent" in err and "failed reading zip archive" in err


def test_rl_zoo3_loaders_and_plots_read_a_sac_run(tmp_path, monkeypatch) -> None:
    th.set_num_threads(1)
    # two episodes per evaluation: all_plots averages the last evaluation's episodes (one run of one episode fails there)
    assert run.main([*_argv("Linear", "sac", tmp_path, n=600), "--eval-episodes", "2"]) == 0
    logs = tmp_path / "logs"
    _, model_path, log_path = get_model_path(0, str(logs), "sac", EnvironmentName(LINEAR))
    assert model_path == str(logs / "sac" / f"{LINEAR}_1" / f"{LINEAR}.zip")
    hyperparams, stats_path = get_saved_hyperparams(f"{log_path}/{LINEAR}")
    assert hyperparams["n_timesteps"] == 600 and hyperparams["normalize"] is False and stats_path is not None
    agent = ZOO_ALGOS["sac"].load(model_path, device="cpu")
    assert agent.num_timesteps == 600
    monitor = load_results(log_path)  # what rl_zoo3's plot_train reads
    assert list(monitor["l"]) == [200, 200, 200]
    result = _module("rl_zoo3.plots.all_plots", ["-a", "sac", "-e", LINEAR, "-f", str(logs), "--no-display", "-o",
                                                 str(tmp_path / "plot")])  # fmt: skip
    assert result.returncode == 0, result.stderr
    (row,) = [line for line in result.stdout.splitlines() if line.startswith(f"|{LINEAR}|")]
    last = np.load(log_path + "/evaluations.npz")["results"][-1]
    assert f"{np.mean(last):.0f} +/- " in row and (tmp_path / "plot.pkl").exists()  # the results table of our run
    matplotlib.use("Agg")
    monkeypatch.setattr(sys, "argv", ["plot_train", "-a", "sac", "-e", LINEAR, "-f", str(logs), "-w", "1"])
    plot_train()
    (axes,) = plt.gcf().axes
    np.testing.assert_array_equal(axes.lines[0].get_ydata(), monitor["r"])  # the monitor file's episode returns
    plt.close("all")


def test_enjoy_reports_episodes_and_the_deployed_return(dpc_run, capsys) -> None:
    logs = dpc_run.parent.parent
    result = _module("sb3_dpc.enjoy", ["--algo", "sac-dpc", "--env", "Linear", "-f", str(logs), "--n-episodes", "2"])
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert lines[-3].startswith("episode 1: return ") and lines[-2].startswith("episode 2: return ")
    returns = [float(line.split("return ")[1].split(",")[0]) for line in lines[-3:-1]]
    assert lines[-1].startswith("deployed return ") and lines[-1].endswith(" over 2 episodes")
    assert float(lines[-1].split()[2]) == pytest.approx(np.mean(returns), abs=0.011)
    assert enjoy.main(["--run", str(dpc_run), "--load-best", "--n-episodes", "1"]) == 0
    assert "best_model.zip (sac-dpc)" in capsys.readouterr().out
    for argv, message in (
        (["--algo", "sac-dpc", "--env", "Linear", "-f", str(logs), "--exp-id", "7"], "no agent found"),
        (["--run", str(dpc_run), "--video", str(dpc_run / "videos")], "ConfoundedLinear-v0 cannot render 'rgb_array'"),
        (["--algo", "sac-dpc"], "give --run RUN_OR_ZIP, or --algo and --env"),
        (["--run", str(dpc_run), "--n-episodes", "0"], "--n-episodes: must be an integer >= 1"),
    ):
        with pytest.raises(SystemExit) as exit_info:
            enjoy.main(argv)
        err = capsys.readouterr().err
        assert exit_info.value.code == 2 and message in err and len(err.splitlines()) == 1


def test_enjoy_render_modes_of_the_video_and_the_evaluation() -> None:
    def modes(env_id: str, video: str | None, render: bool):
        return enjoy._render_modes(env_id, argparse.Namespace(video=video, render=render))

    assert modes("ConfoundedHopper-v0", "videos", True) == ("rgb_array", "human")  # the window after the video
    assert modes("ConfoundedHopper-v0", "videos", False) == ("rgb_array", None)
    assert modes("ConfoundedHopper-v0", None, True) == (None, "human")
    assert modes("ConfoundedLinear-v0", None, False) == (None, None)
    with pytest.raises(ValueError, match="cannot render 'human'"):
        modes("ConfoundedLinear-v0", None, True)


@pytest.fixture(scope="module")
def pendulum_run(tmp_path_factory):
    """A finished 200-step sac run on the confounded InvertedPendulum (a MuJoCo env that renders rgb_array)."""
    th.set_num_threads(1)
    tmp_path = tmp_path_factory.mktemp("pendulum")
    assert run.main(_argv("InvertedPendulum", "sac", tmp_path, n=200)) == 0
    return tmp_path / "logs" / "sac" / "ConfoundedInvertedPendulum-v0_1"


def test_enjoy_writes_the_video_of_a_run(pendulum_run, tmp_path, monkeypatch, capsys) -> None:
    """--video on a machine that renders (MuJoCo's renderer replaced by blank frames): an .mp4 of the asked length."""
    from gymnasium.envs.mujoco.mujoco_env import MujocoEnv

    frames = []

    def render(self):
        frames.append(self.unwrapped.data.time)
        return np.zeros((32, 32, 3), dtype=np.uint8)

    monkeypatch.setattr(MujocoEnv, "render", render)
    videos = tmp_path / "videos"
    argv = ["--run", str(pendulum_run), "--video", str(videos), "--video-length", "12", "--n-episodes", "1", "--threads", "1"]
    assert enjoy.main(argv) == 0
    assert "video of 12 steps written to" in capsys.readouterr().out
    (video,) = videos.glob("*.mp4")
    assert video.name.startswith("sac-ConfoundedInvertedPendulum-v0_1") and video.stat().st_size > 0
    assert len(frames) >= 12  # a frame per recorded step (and the check's first one)


def test_enjoy_video_names_a_renderer_that_fails(pendulum_run, tmp_path, monkeypatch, capsys) -> None:
    from gymnasium.envs.mujoco.mujoco_env import MujocoEnv

    def render(self):
        raise RuntimeError("gladLoadGL error")  # what MuJoCo raises without an OpenGL context

    monkeypatch.setattr(MujocoEnv, "render", render)
    argv = ["--run", str(pendulum_run), "--video", str(tmp_path / "videos"), "--n-episodes", "1", "--threads", "1"]
    with pytest.raises(SystemExit) as exit_info:
        enjoy.main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "cannot render ConfoundedInvertedPendulum-v0 on this machine (gladLoadGL error)" in err and "MUJOCO_GL=egl" in err
    assert not (tmp_path / "videos").exists()


@pytest.mark.slow
def test_enjoy_records_a_video_where_the_machine_renders(pendulum_run, tmp_path) -> None:
    argv = ["--run", str(pendulum_run), "--video", str(tmp_path / "videos"), "--video-length", "20", "--n-episodes", "1"]
    headless = _module("sb3_dpc.enjoy", argv, MUJOCO_GL="glfw")
    assert headless.returncode == 2 and "cannot render ConfoundedInvertedPendulum-v0 on this machine" in headless.stderr
    result = _module("sb3_dpc.enjoy", argv, MUJOCO_GL="egl")
    if result.returncode == 2 and "cannot render" in result.stderr:
        pytest.skip("no EGL on this machine: the real renderer cannot be tested here")
    assert result.returncode == 0, result.stderr
    assert list((tmp_path / "videos").glob("*.mp4"))


def test_optimize_shares_one_study_and_writes_the_best_yaml(tmp_path) -> None:
    storage = f"sqlite:///{tmp_path / 'study.db'}"
    params = [*TINY, *TINY_MODEL_BASED]
    argv = ["--env", "Linear", "--algo", "sac-dpc", "-optimize", "--n-trials", "2", "--sampler", "random", "--pruner",
            "none", "--storage", storage, "--study-name", "linear", "-n", "150", "--eval-episodes", "1",
            "--n-evaluations", "1", "-f", str(tmp_path / "logs"), "--preset", "cpu", "--verbose", "0",
            "-params", *params]  # fmt: skip
    result = _module("sb3_dpc.run", argv)
    assert result.returncode == 0, result.stderr
    (report,) = (tmp_path / "logs" / "sac-dpc").glob(f"report_{LINEAR}_2-trials-150-random-none_*.yml")
    section = yaml.safe_load(report.read_text())[LINEAR]
    assert {"learning_rate", "gamma", "batch_size", "model_train_freq", "rollout_batch_size", "real_ratio"} <= set(section)
    assert section["rollout_schedule"][:3] == [0, 1, 1] and 1 <= section["rollout_schedule"][3] <= 15
    assert {"ensemble_size", "n_elites", "n_proxy_samples", "hidden_sizes"} <= set(section["world_model_kwargs"])
    # a sampled rows budget (the same work for either model's minibatch) beside the config's own fit kwargs
    fit_kwargs = section["model_fit_kwargs"]
    assert fit_kwargs["max_rows"] in (25_600, 76_800, 256_000) and fit_kwargs["max_epochs"] == 2
    th.set_num_threads(1)
    second = [*argv, "--n-jobs", "2", "--pruner", "halving"]  # the last --pruner wins
    assert run.main(second) == 0
    study = optuna.load_study(study_name="linear", storage=storage)
    assert len(study.trials) == 4  # the second worker (two trials in parallel) joined the first one's study
    reports = sorted((tmp_path / "logs" / "sac-dpc").glob("report_*_2-trials-*.yml"), key=lambda path: path.stat().st_mtime)
    assert f"best of 4 trials of study 'linear': trial {study.best_trial.number}" in reports[-1].read_text()


def test_n_envs_and_normalize_keys(tmp_path) -> None:
    th.set_num_threads(1)
    argv = _argv("Linear", "sac-mbpo", tmp_path, n=400, extra_params=("n_envs:2", "normalize:{norm_reward: false}"))
    assert run.main([*argv, "--n-eval-envs", "2"]) == 0
    folder = tmp_path / "logs" / "sac-mbpo" / f"{LINEAR}_1"
    assert (folder / "0.monitor.csv").exists() and (folder / "1.monitor.csv").exists()
    assert (folder / LINEAR / "vecnormalize.pkl").exists()
    assert list(np.load(folder / "evaluations.npz")["timesteps"]) == [150, 300]  # eval_freq in env steps, as the zoo
    agent, config = run.load_run(folder, device="cpu")
    assert agent.num_timesteps == 400 and config["n_envs"] == 2 and config["normalize"] == {"norm_reward": False}
    hyperparams, _ = get_saved_hyperparams(str(folder / LINEAR))
    assert hyperparams["normalize_kwargs"] == {"norm_reward": False}  # how rl_zoo3 reads it back
    mean, _ = run.evaluate_run(folder, n_episodes=1, seed=0, device="cpu")
    assert np.isfinite(mean)
    # the evaluations' env: kappa = 0, the run's statistics, frozen, rewards as the env gives them
    deployed = deployment_env(find_run_folder(folder), 1, 0)
    with open(folder / LINEAR / "vecnormalize.pkl", "rb") as file:
        saved = pickle.load(file)
    assert deployed.training is False and deployed.norm_reward is False and saved.training is True
    np.testing.assert_array_equal(deployed.obs_rms.mean, saved.obs_rms.mean)
    np.testing.assert_array_equal(deployed.obs_rms.var, saved.obs_rms.var)
    assert deployed.venv.envs[0].unwrapped.confounding.action_confounding == 0.0


def test_progress_bar_on_a_terminal(tmp_path) -> None:
    argv = _argv("Linear", "sac", tmp_path, n=200)
    argv.remove("--no-progress")
    status, text = run_in_terminal([sys.executable, "-m", "sb3_dpc.run", *argv], ENV)
    assert status == 0
    assert "━" in text and "200/200" in text  # SB3's (rich) progress bar
    assert "progress: " not in text  # the plain lines are for files and pipes


def test_frame_stack_subproc_envs_and_checkpoints(tmp_path, capsys) -> None:
    th.set_num_threads(1)
    argv = _argv("Linear", "sac", tmp_path, n=300, extra_params=("frame_stack:2", "n_envs:2"))
    assert run.main([*argv, "--vec-env", "subproc", "--save-freq", "100"]) == 0
    folder = tmp_path / "logs" / "sac" / f"{LINEAR}_1"
    assert sorted(p.name for p in folder.glob("rl_model_*_steps.zip")) == [
        "rl_model_100_steps.zip", "rl_model_200_steps.zip", "rl_model_300_steps.zip",
    ]  # fmt: skip
    agent, config = run.load_run(folder, device="cpu")
    assert agent.observation_space.shape == (6,) and config["frame_stack"] == 2  # two stacked 3-dim observations
    assert enjoy.main(["--run", str(folder), "--load-last-checkpoint", "--n-episodes", "1"]) == 0
    assert "rl_model_300_steps.zip (sac)" in capsys.readouterr().out


def test_the_oracle_trains_unconfounded_and_says_so_when_given_another_kappa() -> None:
    with pytest.warns(UserWarning, match=r"sac-mbpo-oracle trains at action_confounding 0.0 .* not at the env kwargs' 2.0"):
        assert train_env_kwargs("sac-mbpo-oracle", {"action_confounding": 2.0}) == {"action_confounding": 0.0}
    assert train_env_kwargs("sac-dpc", {"action_confounding": 2.0}) == {"action_confounding": 2.0}
    # a kwarg the env id fixes is refused only where it disagrees with the id
    check_env_kwargs("ConfoundedHopper-v0", {"task": "Hopper"})
    with pytest.raises(ValueError, match=r"env kwargs \['task'\] are fixed by the env id ConfoundedHopper-v0"):
        check_env_kwargs("ConfoundedHopper-v0", {"task": "Ant"})


def test_load_agent_refuses_a_zip_of_another_model_based_algo(dpc_run) -> None:
    from sb3_dpc.zoo.agents import load_agent

    for algo, saved in (("sac-mbpo", "a dpc world model with the mbpo host fitted on observed data"),
                        ("sac-mbpo-do", "(naive, mbpo, interventional)")):  # fmt: skip
        with pytest.raises(ValueError, match=re.escape(saved)):
            load_agent(dpc_run / f"{LINEAR}.zip", algo, device="cpu")
    assert load_agent(dpc_run / f"{LINEAR}.zip", "sac-dpc", device="cpu").fit_on == "observed"
