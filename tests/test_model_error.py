import json

import gymnasium as gym
import numpy as np
import pytest

import sb3_dpc  # noqa: F401
from sb3_dpc import model_error
from sb3_dpc.data import collect
from sb3_dpc.envs import LINEAR_ENV_ID, env_id_for
from sb3_dpc.evaluation import interventional_truth, kstep_error, open_loop_rollout, sampled_rollouts
from sb3_dpc.world_models.base import Transitions


class AnalyticModel:
    """
    A perfect 'world model' of ConfoundedLinear-v0 under do(A = a): ``predict`` is the closed-form one-step mean,
    ``sample`` a draw of the true interventional transition (fresh U, kappa = 0); ``bias`` offsets both.
    """

    def __init__(self, env: gym.Env, bias: float = 0.0):
        self.env, self.bias = env.unwrapped, bias

    def predict(self, obs: np.ndarray, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        shift_mean, _ = self.env.shift_moments()
        next_obs = obs @ self.env.transition_matrix.T + np.clip(action, -1, 1) @ self.env.control_matrix.T + shift_mean
        reward = -0.1 * (obs**2).sum(-1) - 0.1 * (np.clip(action, -1, 1) ** 2).sum(-1)
        return next_obs + self.bias, reward

    def sample(self, obs: np.ndarray, action: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        env, applied = self.env, np.clip(action, -1, 1).astype(np.float64)
        next_obs, reward = np.empty(obs.shape), np.empty(len(obs))
        for i, (s, a) in enumerate(zip(obs.astype(np.float64), applied, strict=True)):
            draw = env.confounding.draw(rng)
            reward[i] = env._reward(s, a) + env.confounding.reward_shift(draw)
            next_obs[i] = env._step_state(s, a, env.confounding.state_shift(draw), rng)
        return next_obs + self.bias, reward


def test_collect_records_applied_actions_and_states() -> None:
    env = gym.make(env_id_for("Hopper"), max_episode_steps=30)
    data = collect(env, 100, seed=0)
    assert isinstance(data.transitions, Transitions) and len(data) == 100
    assert not np.allclose(data.transitions.action, data.agent_action)  # the reflex acted
    # sim_state[i] restores transitions.obs[i]
    np.testing.assert_allclose(env.unwrapped.set_sim_state(data.sim_state[17]), data.transitions.obs[17], rtol=1e-6)
    # episodes are contiguous and numbered in order: a new id exactly where the step count starts again, the step
    # count going up by one within an episode and, with a 30-step time limit, never past 29
    new_episode = np.diff(data.episode)
    assert set(new_episode) <= {0, 1} and data.step[0] == 0 and data.step.max() <= 29
    np.testing.assert_array_equal(new_episode == 1, data.step[1:] == 0)
    np.testing.assert_array_equal(data.step[1:][new_episode == 0], data.step[:-1][new_episode == 0] + 1)
    starts = data.start_indices(5)
    assert np.all(data.episode[starts] == data.episode[starts + 4])
    np.testing.assert_array_equal(data.action_sequences(starts[:3], 5)[:, 0], data.agent_action[starts[:3]])


def test_kstep_error_of_exact_model_is_the_monte_carlo_floor() -> None:
    env = gym.make(LINEAR_ENV_ID)
    held_out = collect(env, 600, seed=1)
    truth = interventional_truth(env, held_out, horizon=4, n_starts=40, n_samples=200, seed=0)
    exact = kstep_error(AnalyticModel(env), truth, protocol="mean")
    biased = kstep_error(AnalyticModel(env, bias=0.5), truth, protocol="mean")
    assert exact.mse.shape == (4,)
    # An exact model's squared error is the Monte-Carlo noise of the truth: mean of se^2 (within sampling error).
    np.testing.assert_allclose(exact.mse, exact.truth_floor, rtol=0.5)
    # A constant 0.5 offset adds 0.25 at step 1 (later steps also carry it through the dynamics).
    assert biased.mse[0] == pytest.approx(0.25 + exact.mse[0], rel=0.2)
    assert np.all(biased.mse > exact.mse + 0.1)


def test_monte_carlo_protocol_perfect_model_sits_on_its_floor() -> None:
    """A perfect sampler's error under the Monte-Carlo protocol is its reported floor, Var (1/N + 1/M), within the
    standard error over start states; a biased one is well above it."""
    env = gym.make(LINEAR_ENV_ID, reward_confounding=0.3)
    held_out = collect(env, 800, seed=2)
    truth = interventional_truth(env, held_out, horizon=3, n_starts=150, n_samples=40, seed=0)
    exact = kstep_error(AnalyticModel(env), truth, protocol="monte_carlo", n_rollouts=20, seed=3)
    samples, reward_samples = sampled_rollouts(
        AnalyticModel(env), truth.start_obs, truth.actions, 20, np.random.default_rng(3)
    )
    per_start = ((samples.mean(axis=0) - truth.obs) ** 2).mean(axis=2)  # (n, k), what exact.mse averages
    np.testing.assert_allclose(per_start.mean(axis=0), exact.mse)
    standard_error = per_start.std(axis=0, ddof=1) / np.sqrt(len(per_start))
    assert np.all(np.abs(exact.mse - exact.truth_floor) < 3 * standard_error)
    assert np.all(exact.truth_floor > 0)
    np.testing.assert_allclose(exact.truth_floor, (truth.obs_se**2).mean(axis=(0, 2)) * (1 + 40 / 20))
    per_start_reward = (reward_samples.mean(axis=0) - truth.reward) ** 2  # the confounded reward: the same check
    np.testing.assert_allclose(per_start_reward.mean(axis=0), exact.reward_mse)
    reward_error = per_start_reward.std(axis=0, ddof=1) / np.sqrt(len(per_start_reward))
    assert np.all(np.abs(exact.reward_mse - exact.reward_floor) < 3 * reward_error) and np.all(exact.reward_floor > 0)
    biased = kstep_error(AnalyticModel(env, bias=0.3), truth, protocol="monte_carlo", n_rollouts=20, seed=3)
    assert biased.mse[0] == pytest.approx(0.09 + exact.mse[0], rel=0.2)
    # standardised units divide each coordinate by its std
    std = truth.start_obs.std(axis=0)
    assert exact.mse_standardised[0] == pytest.approx((((samples.mean(0) - truth.obs) / std) ** 2).mean(axis=(0, 2))[0])
    with pytest.raises(ValueError, match="protocol must be one of"):
        kstep_error(AnalyticModel(env), truth, protocol="exact")


def test_open_loop_rollout_feeds_each_prediction_back() -> None:
    env = gym.make(LINEAR_ENV_ID)
    model, rng = AnalyticModel(env), np.random.default_rng(0)
    start, actions = rng.normal(size=(5, 3)), rng.uniform(-1, 1, (5, 7, 2))
    obs, reward = open_loop_rollout(model, start, actions)
    assert obs.shape == (5, 7, 3) and reward.shape == (5, 7)
    previous = start.astype(np.float32)
    for t in range(7):  # step t starts from step t - 1's prediction under the t-th action
        expected_obs, expected_reward = model.predict(previous, actions[:, t].astype(np.float32))
        np.testing.assert_allclose(obs[:, t], expected_obs, rtol=1e-6)
        np.testing.assert_allclose(reward[:, t], expected_reward, rtol=1e-6)
        previous = obs[:, t].astype(np.float32)
    assert not np.allclose(obs[:, 1], obs[:, 0])


def test_model_error_cli_writes_rows_and_table(tmp_path) -> None:
    out_json, out_md = tmp_path / "out.json", tmp_path / "out.md"
    argv = [
        "--task", "Linear", "--n-steps", "300", "600", "--horizons", "1", "3", "--seeds", "1",
        "--models", "naive", "adjusted", "dpc", "oracle", "--model-kwargs", "ensemble_size:2", "n_elites:1",
        "hidden_sizes:[16,16]", "weight_decays:[0,0,0]", "max_epochs:3", "--n-starts", "10", "--mc-samples", "5",
        "--eval-steps", "300",
        "--json", str(out_json), "--markdown", str(out_md), "--no-progress", "--threads", "1",
    ]  # fmt: skip
    assert model_error.main(argv) == 0
    rows = json.loads(out_json.read_text())
    plain = [r for r in rows if not r.get("aggregate")]
    assert len(plain) == 4 * 2 * 2
    assert set(plain[0]) >= {"task", "confounding", "model", "n_steps", "horizon", "seed", "mse", "fit_seconds"}
    assert {r["model"] for r in rows} == {"naive", "adjusted", "dpc", "oracle"}
    assert all(np.isfinite(r["mse"]) and r["mse"] > 0 for r in plain)  # a learnt model is never exact
    table = out_md.read_text()
    assert table.startswith("Command: `python -m sb3_dpc.model_error") and "| naive | 300 (1) |" in table
    assert "| perfect model (floor) | 300 (1) |" in table and "| adjusted | 300 (1) |" in table
    assert "(DPC / adjusted in brackets)" in table
    assert all(r["protocol"] == "monte_carlo" and r["truth_floor"] > 0 and r["mse_standardised"] > 0 for r in plain)
    assert all(not np.isclose(r["mse_standardised"], r["mse"], rtol=1e-3) for r in plain)  # the states' std is not 1


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--task", "Hoper"], "unknown env 'Hoper'. Did you mean Hopper"),
        (["--model-kwargs", "no_colon"], "--model-kwargs expects key:value pairs"),
        (["--seeds", "0"], "--seeds: must be an integer >= 1, got 0"),
        (["--threads", "0"], "--threads: must be an integer >= 1, got 0"),
        (["--mc-samples", "1"], "--mc-samples: must be an integer >= 2, got 1"),
        (["--n-steps", "1000", "-5"], "--n-steps: must be an integer >= 1, got -5"),
        (["--rollouts", "0"], "--rollouts: must be an integer >= 1, got 0"),
        # refused before any data is collected (the CLI would otherwise run the whole collection first)
        (["--task", "Linear", "--naive-kwargs", "bogus:1"], "the naive model's kwargs {'bogus': 1}: "),
        (["--task", "Linear", "--dpc-kwargs", "n_proxy_samples:2.5"], "n_proxy_samples must be an integer >= 1, got 2.5"),
        (["--task", "Linear", "--env-kwargs", "bogus:1"], "rejected by ConfoundedLinear-v0"),
        (["--task", "Linear", "--models", "naive", "naive"], "models names a value twice (['naive', 'naive'])"),
        (["--task", "Linear", "--horizons", "1", "1"], "horizons names a value twice"),
        (["--task", "Linear", "Linear"], "tasks names a value twice"),
    ],
)
def test_model_error_cli_rejects_bad_input(argv: list[str], message: str, capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        model_error.main([*argv, "--no-progress"])
    assert exit_info.value.code == 2 and message in capsys.readouterr().err


def test_report_from_refuses_files_that_give_a_row_twice(tmp_path, capsys) -> None:
    row = {"task": "Linear", "confounding": "paper", "model": "naive", "n_steps": 100, "horizon": 1, "seed": 0, "mse": 1.0}
    for name in ("a.json", "b.json"):
        (tmp_path / name).write_text(json.dumps([row]))
    with pytest.raises(SystemExit) as exit_info:
        model_error.main(["--report-from", str(tmp_path / "a.json"), str(tmp_path / "b.json")])
    assert exit_info.value.code == 2 and "the files give 1 rows twice" in capsys.readouterr().err


def test_variants_are_bridges_with_their_own_kwargs_on_the_same_data() -> None:
    tiny = {"ensemble_size": 2, "n_elites": 1, "hidden_sizes": [16, 16], "weight_decays": [0, 0, 0], "max_epochs": 20}
    kwargs = {"naive": tiny, "dpc": {**tiny, "warm_start_steps": 0}}
    common = {"n_starts": 5, "mc_samples": 5, "eval_steps": 300, "progress": False}
    variants = {"same as dpc": ("dpc", {}), "anchored": ("dpc", {"regression_weight": 1.0})}
    rows = model_error.run_benchmark(
        ["Linear"], ["paper"], [300], [1], [0], ["dpc", *variants], {}, kwargs, variants=variants, **common
    )
    error = {row["model"]: row["mse"] for row in rows}
    assert set(error) == {"dpc", "same as dpc", "anchored"}
    assert error["same as dpc"] == error["dpc"]  # same data, same seed, same kwargs
    assert error["anchored"] != error["dpc"]
    with pytest.raises(ValueError, match="must not be one of"):
        model_error.run_benchmark(["Linear"], ["paper"], [300], [1], [0], ["dpc"], variants={"dpc": ("dpc", {})})
    with pytest.raises(ValueError, match="unknown model"):
        model_error.run_benchmark(["Linear"], ["paper"], [300], [1], [0], ["anchor"])


def test_the_oracle_learns_from_independent_reflex_data_of_the_same_env(monkeypatch: pytest.MonkeyPatch) -> None:
    """The oracle's data keep kappa (so the executed actions spread as in the confounded data) with the reflex
    driven by an independent copy of U; the other data sets are the confounded env's."""
    tiny = {"ensemble_size": 2, "n_elites": 1, "hidden_sizes": [16], "weight_decays": [0, 0], "max_epochs": 2}
    seen = []

    def recording_collect(env, n_steps, seed, policy=None):  # noqa: ANN001, ANN202 (collect's signature)
        process = env.unwrapped.confounding
        seen.append((process.action_confounding, process.proxy_w_noise, process.independent_reflex))
        return collect(env, n_steps, seed, policy)

    monkeypatch.setattr(model_error, "collect", recording_collect)
    model_error.run_benchmark(
        ["Linear"], ["paper"], [100], [1], [0], ["naive", "oracle"], {"action_confounding": 0.8, "proxy_noise": 0.3},
        {"naive": tiny}, n_starts=5, mc_samples=5, eval_steps=100, progress=False,
    )  # fmt: skip
    assert seen == [(0.8, 0.3, False), (0.8, 0.3, False), (0.8, 0.3, True)]  # confounded, held-out, the oracle's


def test_a_behaviour_policy_collects_every_data_set(monkeypatch: pytest.MonkeyPatch) -> None:
    tiny = {"ensemble_size": 2, "n_elites": 1, "hidden_sizes": [16], "weight_decays": [0, 0], "max_epochs": 2}
    seen_actions = []

    def recording_collect(env, n_steps, seed, policy=None):  # noqa: ANN001, ANN202 (collect's signature)
        data = collect(env, n_steps, seed, policy)
        seen_actions.append(data.agent_action)
        return data

    monkeypatch.setattr(model_error, "collect", recording_collect)
    constant = np.array([0.25, -0.5], dtype=np.float32)
    model_error.run_benchmark(
        ["Linear"], ["paper"], [100], [1], [0], ["naive", "oracle"], {}, {"naive": tiny},
        n_starts=5, mc_samples=5, eval_steps=100, progress=False, behaviour=lambda obs: constant,
    )  # fmt: skip
    assert len(seen_actions) == 3  # confounded, held-out, unconfounded
    for actions in seen_actions:
        np.testing.assert_array_equal(actions, np.broadcast_to(constant, actions.shape))
    seen_actions.clear()
    model_error.run_benchmark(
        ["Linear"], ["paper"], [100], [1], [0], ["naive"], {}, {"naive": tiny},
        n_starts=5, mc_samples=5, eval_steps=100, progress=False,
    )  # fmt: skip
    assert len({tuple(row) for row in seen_actions[0]}) > 1  # the default: uniform random actions


def test_the_truth_can_take_a_policy_s_actions_at_the_data_s_states() -> None:
    env = gym.make(LINEAR_ENV_ID)
    data = collect(env, 200, seed=0)
    truth = interventional_truth(env, data, 3, 10, 5, seed=1, action_policy=lambda obs: 0.1 * obs[:, :2])
    starts = np.array([np.flatnonzero((data.transitions.obs == start).all(axis=1))[0] for start in truth.start_obs])
    for j in range(3):
        np.testing.assert_allclose(truth.actions[:, j], 0.1 * data.transitions.obs[starts + j, :2], rtol=1e-6)
    with pytest.raises(ValueError, match="not both"):
        interventional_truth(env, data, 1, 5, 5, actions=np.zeros((5, 1, 2)), action_policy=lambda obs: obs[:, :2])
    with pytest.raises(ValueError, match=r"to \(n, 2\) actions"):
        interventional_truth(env, data, 1, 5, 5, action_policy=lambda obs: obs)


@pytest.mark.parametrize("kappa", [1.0, 0.0])
def test_bridge_and_naive_on_the_analytic_env(kappa: float) -> None:
    """ConfoundedLinear-v0 end to end (collect -> fit -> 1-step interventional error against the closed form)."""
    import torch as th

    from sb3_dpc.world_models import make_world_model

    th.set_num_threads(1)
    env = gym.make(LINEAR_ENV_ID, action_confounding=kappa)
    data = collect(env, 4000, seed=0, policy=None).transitions
    rng = np.random.default_rng(1)
    obs = rng.normal(0, 1.0, (500, 3)).astype(np.float32)
    actions = rng.uniform(-1, 1, (500, 2)).astype(np.float32)
    truth = np.array([env.unwrapped.analytic_interventional_mean(o, a[None])[0][0] for o, a in zip(obs, actions, strict=True)])
    errors, predictions = {}, {}
    for name in ("naive", "dpc"):
        model = make_world_model(name, 3, 2, 2, seed=0, ensemble_size=3, n_elites=2, hidden_sizes=[64, 64],
                                 weight_decays=[2.5e-5, 5e-5, 1e-4], max_epochs=150, patience=20)  # fmt: skip
        model.fit(data)
        predictions[name] = model.predict(obs, actions)[0]
        errors[name] = float(((predictions[name] - truth) ** 2).mean())
    if kappa > 0:
        # Measured: naive 0.67 (the reflex bias E[sum U | A] on all 3 coordinates), bridge 0.08 (W = tanh U + 0.2 U^2
        # is not injective for U < -1.1, which leaves a floor); 0.5x leaves room for seeds and platforms.
        assert errors["dpc"] < 0.5 * errors["naive"]
        assert errors["dpc"] < 0.2  # the closed form, within 0.2 mean squared error (state variance here ~ 3)
    else:
        # No reflex: both are unbiased, agree with each other and with the closed form.
        assert errors["naive"] < 0.05 and errors["dpc"] < 0.1
        assert float(((predictions["naive"] - predictions["dpc"]) ** 2).mean()) < 0.1


def test_markdown_report_counts_the_cells_dpc_wins_and_lists_reward_errors() -> None:
    def cell(task: str, model: str, mse: float, reward: float) -> dict:
        return {"task": task, "confounding": "paper", "model": model, "n_steps": 1000, "horizon": 1, "mse_mean": mse,
                "mse_std": 0.0, "mse_standardised_mean": mse, "reward_mse_mean": reward, "truth_floor": 0.0,
                "floor_standardised": 0.0, "protocol": "monte_carlo"}  # fmt: skip

    aggregates = [cell("A", "naive", 2.0, 0.5), cell("A", "dpc", 1.0, 0.25), cell("A", "oracle", 0.5, 0.125)]
    aggregates += [cell("B", "naive", 1.0, 0.5), cell("B", "dpc", 3.0, 0.75)]
    text = model_error.markdown_report(aggregates, [1000], [1])
    assert "| 1000 (1) | 0.50 / 0.67 | 3.00 |" in text  # ratio / share of (naive - oracle) removed; B has no oracle
    assert "DPC below naive in 1 of 2 cells (50 %)." in text
    assert "| dpc | 1000 (1) | 0.25 | 0.75 |" in text


def test_rollout_figure_draws_the_three_rollout_bands(tmp_path, capsys) -> None:
    from matplotlib.image import imread

    from sb3_dpc import rollout_figure

    out = tmp_path / "rollouts.png"
    argv = ["--task", "Linear", "--n-steps", "300", "--horizon", "3", "--rollouts", "5", "--episode-length", "20",
            "--coordinate", "0", "--model-kwargs", "ensemble_size:2", "n_elites:1", "hidden_sizes:[8]",
            "weight_decays:[0,0]", "max_epochs:2", "--out", str(out)]  # fmt: skip
    assert rollout_figure.main(argv) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    image = imread(out)
    assert image.shape[:2] == (480, 840) and image.std() > 0.05  # 7 x 4 inches at 120 dpi, not blank
    assert not list(tmp_path.glob("*.tmp.png"))
    with pytest.raises(SystemExit) as exit_info:
        rollout_figure.main([*argv[:8], "--coordinate", "3", "--out", str(out)])
    assert exit_info.value.code == 2 and "--coordinate must be in [0, 3)" in capsys.readouterr().err
