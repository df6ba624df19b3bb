"""The summary-table scripts under benchmarks/ read sweep rows as the sweep writes them; the scores they compute."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch as th

ROOT = Path(__file__).resolve().parents[1]


def _load_script(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


FIT_SECONDS = {"naive": 10.0, "dpc": 15.0}  # x (seed + 1)


def _sweep_folder(path: Path, env_kwargs: dict, errors: dict[str, list[float]]) -> Path:
    """A model-error sweep folder with one done cell per seed; errors: model -> MSE per seed (10k rows, horizon 1)."""
    (path / "rows").mkdir(parents=True)
    n_seeds = len(next(iter(errors.values())))
    labels = {"task": "Hopper", "confounding": "paper"}
    cells = [
        {"cell_id": f"Hopper-paper-seed{seed}", "kind": "model_error", "labels": {**labels, "seed": seed}, "spec": {
            "env_kwargs": env_kwargs, "n_steps": [10_000], "horizons": [1], "models": list(errors), "seeds": [seed]
        }}
        for seed in range(n_seeds)
    ]  # fmt: skip
    (path / "grid.json").write_text(json.dumps({"command": f"sweep {path.name}", "cells": cells}))
    for seed, cell in enumerate(cells):
        rows = [
            {
                **labels,
                "model": model,
                "n_steps": 10_000,
                "horizon": 1,
                "seed": seed,
                "mse": values[seed],
                "fit_seconds": FIT_SECONDS.get(model, 1.0) * (seed + 1),
            }
            for model, values in errors.items()
        ]
        row = {"cell": cell["cell_id"], "kind": "model_error", "status": "done", "rows": rows}
        (path / "rows" / f"{cell['cell_id']}.json").write_text(json.dumps(row))
    return path


def _main_folder(tmp_path: Path, env_kwargs: dict) -> Path:
    """Two seeds of naive 2.0, adjusted 1.5, dpc 1.0 / 1.4 and a bad oracle 9.0, in ``main/Hopper_<σ>``."""
    errors = {"naive": [2.0, 2.0], "adjusted": [1.5, 1.5], "dpc": [1.0, 1.4], "oracle": [9.0, 9.0]}
    return _sweep_folder(tmp_path / "main" / f"Hopper_{env_kwargs['proxy_noise']}", env_kwargs, errors)


def test_proxy_noise_table_takes_the_oracle_from_the_oracle_folder(tmp_path: Path) -> None:
    script = _load_script("proxy_noise_table")
    kwargs = {"proxy_noise": 0.3}
    main = _main_folder(tmp_path, kwargs)
    oracle = _sweep_folder(tmp_path / "oracle" / "Hopper_0.3", kwargs, {"oracle": [0.5, 0.5]})
    own = script.table([main]).splitlines()[-1].split(" | ")
    replaced = script.table([main], [[oracle]]).splitlines()[-1].split(" | ")
    # columns: task, σ, horizon, seeds, naive, adjusted, dpc, oracle, DPC/adjusted, diff, DPC/naive, share, fit s
    assert own[7] == "9.000" and replaced[7] == "0.500"
    assert replaced[4:7] == own[4:7] == ["2.000", "1.500", "1.200"]
    assert replaced[11] == "0.53"  # (2.0 - 1.2) / (2.0 - 0.5)
    assert replaced[12] == "22 / 15 |"  # medians of 15, 30 and of 10, 20
    assert replaced[8] == "0.80 (2/2)"


def test_proxy_noise_table_refuses_an_oracle_folder_of_other_cells(tmp_path: Path) -> None:
    script = _load_script("proxy_noise_table")
    main = _sweep_folder(tmp_path / "a" / "Hopper_0.3", {"proxy_noise": 0.3}, {m: [1.0] for m in script.MODELS})
    other = _sweep_folder(tmp_path / "b" / "Hopper_1.0", {"proxy_noise": 1.0}, {"oracle": [0.5]})
    with pytest.raises(ValueError, match="not the same cells"):
        script.table([main], [[other]])
    with pytest.raises(ValueError, match="one folder per folder"):
        script.table([main, main], [[other]])


def test_proxy_noise_table_replaces_groups_in_order(tmp_path: Path) -> None:
    script = _load_script("proxy_noise_table")
    kwargs = {"proxy_noise": 1.0}
    main = _main_folder(tmp_path, kwargs)
    oracle = _sweep_folder(tmp_path / "oracle" / "Hopper_1.0", kwargs, {"oracle": [0.5, 0.5]})
    dpc = _sweep_folder(tmp_path / "dpc" / "Hopper_1.0", kwargs, {"dpc": [1.6, 1.2]})
    line = script.table([main], [[oracle], [dpc]]).splitlines()[-1].split(" | ")
    assert line[6:8] == ["1.400", "0.500"]  # dpc from the dpc folder, the oracle from the oracle folder
    assert line[8] == "0.93 (1/2)"  # 1.4 / 1.5; seed 1 only below adjusted
    assert line[11] == "0.40"  # (2.0 - 1.4) / (2.0 - 0.5)


def test_proxy_noise_table_compares_the_dpc_with_another_bridges_rows(tmp_path: Path) -> None:
    script = _load_script("proxy_noise_table")
    kwargs = {"proxy_noise": 0.3}
    main = _main_folder(tmp_path, kwargs)
    other = _sweep_folder(tmp_path / "other" / "Hopper_0.3", kwargs, {"dpc": [1.5, 1.2]})
    line = script.table([main], compare_dpc=[other]).splitlines()[-1].split(" | ")
    assert line[13:] == ["1.350", "-0.150 ± 0.350 (1/2)", "22 |"]  # dpc 1.0 / 1.4 against 1.5 / 1.2
    fewer = _sweep_folder(tmp_path / "fewer" / "Hopper_0.3", kwargs, {"dpc": [1.5]})
    with pytest.raises(ValueError, match="not measured on the seeds"):
        script.table([main], compare_dpc=[fewer])
    with pytest.raises(ValueError, match="one folder per folder"):
        script.table([main, main], compare_dpc=[other])


def test_rollout_spread_scores_a_shifted_and_a_collapsed_model_against_the_truth() -> None:
    script = _load_script("rollout_spread")
    rng = np.random.default_rng(0)
    truth_obs, truth_reward = rng.normal(size=(400, 30, 3)), rng.normal(size=(400, 30))
    scale = np.full(3, 2.0)
    own = script.scores(truth_obs[::-1], truth_reward[::-1], truth_obs, truth_reward, scale)
    assert own["state_mean_se"] == pytest.approx(0.0, abs=1e-12)
    assert own["state_var"] == pytest.approx(3 * 0.25, rel=0.05)  # three dims of variance 1 in units of 2
    shifted = script.scores(truth_obs + 2.0, truth_reward + 0.5, truth_obs, truth_reward, scale)
    assert shifted["state_mean_se"] == pytest.approx(3 * 1.0)  # (2 / 2)^2 per dim
    assert shifted["reward_mean_se"] == pytest.approx(0.25)
    assert shifted["state_var"] == pytest.approx(own["state_var"])
    collapsed = script.scores(np.zeros_like(truth_obs), np.zeros_like(truth_reward), truth_obs, truth_reward, scale)
    assert collapsed["state_var"] == 0.0 and collapsed["reward_var"] == 0.0
    fresh = script.scores(rng.normal(size=truth_obs.shape), truth_reward, truth_obs, truth_reward, scale)
    assert fresh["energy_score"] < collapsed["energy_score"] < shifted["energy_score"]
    floor = script.oracle_scores(truth_obs, truth_reward, scale)
    # a perfect model's 400 draws against 400 true ones: 2 var / M per dim, 3 dims of variance 1 / 4 in units of 2
    assert floor["state_mean_se"] == pytest.approx(3 * 2 * 0.25 / 400, rel=0.3)
    assert floor["reward_mean_se"] == pytest.approx(2 * 1.0 / 400, rel=0.3)
    assert floor["state_mean_se"] == pytest.approx(fresh["state_mean_se"], rel=0.3)  # a perfect model is at the floor
    assert floor["energy_score"] == pytest.approx(fresh["energy_score"], abs=0.02)
    true_done = np.zeros((4, 3), dtype=bool)
    true_done[:2, 0] = True  # state 0 ends half the time, the others never
    never_done = script.termination_scores(np.zeros_like(true_done), true_done)
    assert never_done == {"terminated": 0.0, "terminated_prob_ae": pytest.approx(0.5 / 3)}
    assert script.termination_scores(true_done[::-1], true_done) == {"terminated": 2 / 12, "terminated_prob_ae": 0.0}


def test_action_response_separates_a_damped_a_spurious_and_a_level_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))  # it imports its sibling rollout_spread
    script = _load_script("action_response")
    rng = np.random.default_rng(0)
    truth = rng.normal(size=(50, 1, 2)) + rng.normal(size=(50, 6, 2))  # a level per state, a response per action
    exact = script.response_scores(truth, truth)
    assert exact == {"mse": 0.0, "action_mse": 0.0, "action_slope": pytest.approx(1.0), "action_corr": pytest.approx(1.0)}
    level = script.response_scores(truth + rng.normal(size=(50, 1, 2)), truth)  # wrong levels, the right response
    assert level["mse"] > 1.0 and level["action_mse"] == pytest.approx(0.0, abs=1e-12)
    assert level["action_slope"] == pytest.approx(1.0)
    state_mean = truth.mean(axis=1, keepdims=True)
    damped = script.response_scores(state_mean + 0.5 * (truth - state_mean), truth)
    assert damped["action_slope"] == pytest.approx(0.5) and damped["action_corr"] == pytest.approx(1.0)
    flat = script.response_scores(np.broadcast_to(state_mean, truth.shape), truth)
    assert flat["action_slope"] == pytest.approx(0.0, abs=1e-12) and flat["action_corr"] == 0.0
    spurious = script.response_scores(truth + rng.normal(size=truth.shape), truth)  # a response the truth does not have
    assert spurious["action_mse"] > 1.0 and spurious["action_slope"] == pytest.approx(1.0, abs=0.15)
    assert spurious["action_corr"] < 0.9
    mean_action = np.array([[0.0, 0.9], [-0.5, 0.2]], dtype=np.float32)
    actions = script.perturbed_actions(mean_action, 5, 0.5, -np.ones(2), np.ones(2), rng)
    assert actions.shape == (2, 5, 2) and actions.dtype == np.float32
    np.testing.assert_array_equal(actions[:, 0], mean_action)  # the mean action first, then perturbations
    assert np.abs(actions).max() <= 1.0 and (actions[:, 1:] != mean_action[:, None]).all()


def test_overlap_control_replays_recorded_rows_and_its_control_breaks_the_confounding(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import gymnasium as gym

    from sb3_dpc.buffers import ProxyReplayBuffer

    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))  # it imports its siblings
    script = _load_script("overlap_control")
    kwargs = {"reward_confounding": 0.3}
    env = gym.make("ConfoundedHopper-v0", **kwargs).unwrapped
    buffer = ProxyReplayBuffer(100, env.observation_space, env.action_space, device="cpu")
    obs, info = env.reset(seed=3)
    starts, agent_actions, outcomes = [info["sim_state"]], [], []
    rng = np.random.default_rng(0)
    for t in range(30):
        action = rng.uniform(-1.0, 1.0, size=3).astype(np.float32)
        next_obs, reward, _, _, info = env.step(action)
        done = t == 9  # an episode boundary after row 9: row 10's start counts as unrecorded
        buffer.add(obs[None], next_obs[None], buffer.scale_action(action[None]), np.array([reward]), np.array([done]), [info])
        starts.append(info["sim_state"])
        agent_actions.append(action)
        outcomes.append((next_obs, reward))
        obs = next_obs
    sim_states, start_obs, actions = script.recorded_starts(buffer)
    kept = [t for t in range(1, 30) if t != 10]
    np.testing.assert_array_equal(sim_states, np.stack(starts)[kept])
    np.testing.assert_allclose(start_obs, buffer.observations[kept, 0])
    np.testing.assert_allclose(actions, np.stack(agent_actions)[kept], atol=1e-6)

    # replayed in order from the env's own seed, the steps are the original ones
    replayed = script.replay(gym.make("ConfoundedHopper-v0", **kwargs).unwrapped, np.stack(starts[:-1]),
                             np.stack(agent_actions), seed=3)  # fmt: skip
    np.testing.assert_allclose(replayed.next_obs, np.stack([o for o, _ in outcomes]), atol=1e-5)
    np.testing.assert_allclose(replayed.reward, [r for _, r in outcomes], atol=1e-5)
    control_env = gym.make("ConfoundedHopper-v0", **kwargs, independent_reflex=True).unwrapped
    control = script.replay(control_env, np.stack(starts[:-1]), np.stack(agent_actions), seed=3)
    np.testing.assert_array_equal(control.obs, replayed.obs)  # the same start states
    assert not np.allclose(control.action, replayed.action)  # a reflex of another U
    assert not np.allclose(control.reward, replayed.reward)


def test_action_overlap_measures_how_much_of_the_executed_action_the_proxy_predicts() -> None:
    import gymnasium as gym

    from sb3_dpc.buffers import ProxyReplayBuffer

    script = _load_script("action_overlap")

    class ConstantPolicy:  # the policy's mean action everywhere
        def predict(self, obs: np.ndarray, deterministic: bool = True) -> tuple[np.ndarray, None]:
            return np.full((len(obs), 3), 0.1, dtype=np.float32), None

    def filled(independent_reflex: bool, noise: float) -> ProxyReplayBuffer:
        env = gym.make("ConfoundedHopper-v0", independent_reflex=independent_reflex).unwrapped
        buffer = ProxyReplayBuffer(400, env.observation_space, env.action_space, device="cpu")
        obs, _ = env.reset(seed=0)
        rng = np.random.default_rng(1)
        for _ in range(300):
            action = (0.1 + noise * rng.standard_normal(3)).astype(np.float32)
            next_obs, reward, terminated, truncated, info = env.step(action)
            done = terminated or truncated
            scaled = buffer.scale_action(action[None])
            buffer.add(obs[None], next_obs[None], scaled, np.array([reward]), np.array([done]), [info])
            obs = env.reset()[0] if done else next_obs
        return buffer

    confounded = script.action_overlap(ConstantPolicy(), filled(False, 0.0), recent=250)
    noisy = script.action_overlap(ConstantPolicy(), filled(False, 0.3), recent=250)
    control = script.action_overlap(ConstantPolicy(), filled(True, 0.0), recent=250)
    assert confounded["noise_std"] == pytest.approx(0.0, abs=1e-6) and noisy["noise_std"] == pytest.approx(0.3, rel=0.15)
    assert 0.4 < confounded["reflex_std"] < 0.9 and 0.0 < confounded["clipped"] < 1.0
    # without agent noise Z predicts most of the executed deviation; the agent's noise dilutes it; with the reflex
    # driven by another draw of U it predicts nothing
    assert confounded["z_r2"] > 0.8 and noisy["z_r2"] < confounded["z_r2"] - 0.05
    assert control["z_r2"] < 0.1
    with pytest.raises(ValueError, match="more than the buffer's 300 rows"):
        script.action_overlap(ConstantPolicy(), filled(False, 0.0), recent=301)


def test_response_trace_statistics_are_the_held_out_residuals_of_h_and_of_its_regression(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from sb3_dpc.world_models import BridgeWorldModel, Transitions

    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))  # it imports its siblings
    script = _load_script("response_trace")
    rng = np.random.default_rng(0)
    obs, action, proxy_w, proxy_z = (rng.standard_normal((600, 2)) for _ in range(4))
    next_obs = obs + 0.5 * action + 0.3 * proxy_w + 0.1 * rng.standard_normal((600, 2))
    reward = action.sum(1) + proxy_w[:, 0] + 0.1 * rng.standard_normal(600)
    data = Transitions.from_arrays(obs, action, next_obs, reward, proxy_w, proxy_z)
    model = BridgeWorldModel(
        2, 2, 2, 2, ensemble_size=1, n_elites=1, hidden_sizes=(16, 16), weight_decays=(1e-5,) * 3, batch_size=64,
        max_gradient_steps=30, warm_start_steps=10, warm_start_loss="nll", moment_correction="linear",
        correction_solver="closed_form", seed=0,
    )  # fmt: skip
    model.fit(data.index(np.arange(400)))
    held_out = data.index(np.arange(400, 600))
    stats = script.held_out_statistics(model, held_out, chunk_rows=100)
    # h's squared errors from the public prediction at the held-out proxies, in the targets' standardised units
    predicted_obs, predicted_reward = model.bridge_prediction(held_out.obs, held_out.action, held_out.proxy_w)
    std = model.normalizers["targets"].std.numpy()
    state_residual = (held_out.next_obs - predicted_obs) / std[:2]
    reward_residual = (held_out.reward - predicted_reward) / std[2]
    assert stats["h_reward_mse"] == pytest.approx((reward_residual**2).mean(), rel=1e-4)
    assert stats["h_mse"] == pytest.approx((state_residual**2).sum(1).mean() + (reward_residual**2).mean(), rel=1e-4)
    assert stats["h_mse"] != pytest.approx(stats["g_mse"], rel=1e-3)  # the correction changes h
    with th.no_grad():
        for param in model.network.correction.parameters():
            param.zero_()
    regression_only = script.held_out_statistics(model, held_out, chunk_rows=100)
    for name in ("mse", "reward_mse", "U", "reward_U", "reward_U_az", "reward_U_z"):
        assert regression_only[f"h_{name}"] == pytest.approx(regression_only[f"g_{name}"])
        assert regression_only[f"g_{name}"] == pytest.approx(stats[f"g_{name}"])  # g does not depend on δ


def test_fit_cost_alternates_the_first_model_and_pairs_each_repeats_fits() -> None:
    fit_cost = _load_script("fit_cost")
    calls = []
    seconds = iter([1.0, 1.2, 3.0, 2.0, 1.0, 1.1])

    def fit(name: str) -> float:
        calls.append(name)
        return next(seconds)

    runs = fit_cost.time_pairs(fit, repeats=3)
    assert calls == ["naive", "dpc", "dpc", "naive", "naive", "dpc"]
    assert runs == {"naive": [1.0, 2.0, 1.0], "dpc": [1.2, 3.0, 1.1]}
    medians, ratios = fit_cost.summarize(runs)
    assert medians == {"naive": 1.0, "dpc": 1.2}
    assert ratios == pytest.approx([1.2, 1.5, 1.1])


def test_same_seed_table_reads_done_and_partial_rows_and_marks_an_unfinished_window(tmp_path: Path) -> None:
    table = _load_script("same_seed_table")
    row, partial = tmp_path / "row.json", tmp_path / "partial.json"
    errors = [{"timesteps": 2250, "kstep_error_1": 0.5}, {"timesteps": 4750, "kstep_error_1": 0.25}]
    row.write_text(json.dumps({
        "kind": "train", "status": "done", "timesteps": [2000, 4000, 6000], "deployed_return": [10.0, 20.0, 30.0],
        "timing": {"kstep_errors": errors},
    }))  # fmt: skip
    so_far = {"kind": "train", "status": "partial", "timesteps": [2000, 4000], "deployed_return": [2.0, 0.0]}
    partial.write_text(json.dumps(so_far))
    timesteps, returns = table.read_curve(partial)
    line = table.table_line(0, "do", timesteps, returns, [2000, 4000, 6000, 8000], (2000, 8000))
    assert line == "| 0 | do | 2 | 0 |  |  | 1 (to 4k) |"
    assert table.kilo(2500) == "2.5k" and table.kilo(60000) == "60k"
    finished = table.table_line(1, "mbpo", *table.read_curve(row), [4000], (4000, 6000))
    assert finished == "| 1 | mbpo | 20 | 25 |"
    steps, values = table.read_curve(row, "kstep_error_1")
    assert table.table_line(1, "mbpo", steps, values, [2500, 5000], (0, 5000), digits=2) == "| 1 | mbpo | 0.50 | 0.25 | 0.38 |"
    with pytest.raises(ValueError, match="no logged kstep_error_5; it has kstep_error_1"):
        table.read_curve(row, "kstep_error_5")
    with pytest.raises(ValueError, match="no logged kstep_error_1; it has no model errors"):
        table.read_curve(partial, "kstep_error_1")
    failed = tmp_path / "failed.json"
    failed.write_text(json.dumps({"kind": "train", "status": "failed", "error": "RuntimeError: x"}))
    with pytest.raises(ValueError, match="not a done or partial training row"):
        table.read_curve(failed)
    with pytest.raises(ValueError, match=r"expected a sweep row \(rows/<cell>.json\), got .npz"):
        table.read_curve(tmp_path / "evaluations.npz")
