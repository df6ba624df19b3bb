import contextlib
import copy
import itertools
import re
from pathlib import Path
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from agents import tiny_sac
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.save_util import load_from_zip_file, save_to_zip_file
from stable_baselines3.common.vec_env import VecNormalize
from torch.utils.flop_counter import FlopCounterMode

import sb3_dpc  # noqa: F401
import sb3_dpc.callbacks as callbacks_module
from sb3_dpc.algos import SACDPC
from sb3_dpc.buffers import ProxyReplayBuffer, RetainedReplayBuffer
from sb3_dpc.callbacks import DPCDynamicsCallback
from sb3_dpc.envs import LINEAR_ENV_ID
from sb3_dpc.envs.wrappers import InterventionalOutcome
from sb3_dpc.rollouts.mbpo import rollout_horizon
from sb3_dpc.sac_step import critic_frozen_in_actor_loss
from sb3_dpc.vec_env import ModelVecEnv
from sb3_dpc.world_models import NaiveWorldModel

TINY_MODEL = {"ensemble_size": 2, "n_elites": 1, "hidden_sizes": [16, 16], "weight_decays": [0.0, 0.0, 0.0]}
TINY_AGENT = {
    **tiny_sac(),
    "model_train_freq": 100,
    "rollout_batch_size": 50,
    "rollout_schedule": [0, 1, 1, 3],
    "epoch_length": 100,
    "world_model_kwargs": TINY_MODEL,
    "model_fit_kwargs": {"max_epochs": 2},
}


class ShiftModel:
    """Deterministic stand-in for a world model: next_obs = obs + 1, reward = sum(obs)."""

    def sample(self, obs: np.ndarray, action: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        return obs + 1.0, obs.sum(axis=1)


def _model_env(num_envs: int = 4, horizon: int = 3, termination_fn=None) -> ModelVecEnv:
    obs_space = spaces.Box(-np.inf, np.inf, (2,), np.float64)
    act_space = spaces.Box(-1, 1, (1,), np.float32)
    kwargs = {} if termination_fn is None else {"termination_fn": termination_fn}
    return ModelVecEnv(
        ShiftModel(),
        obs_space,
        act_space,
        num_envs,
        lambda n, rng: np.zeros((n, 2)),
        max_episode_steps=horizon,
        seed=0,
        **kwargs,
    )


def test_model_vec_env_truncates_at_horizon_and_resets() -> None:
    env = _model_env(num_envs=4, horizon=3)
    obs = env.reset()
    assert obs.shape == (4, 2) and obs.dtype == np.float32
    for step in range(1, 4):
        obs, rewards, dones, infos = env.step(np.zeros((4, 1)))
        assert obs.shape == (4, 2) and rewards.shape == (4,) and dones.shape == (4,) and len(infos) == 4
        if step < 3:
            assert not dones.any()
            np.testing.assert_array_equal(obs, np.full((4, 2), float(step)))
    assert dones.all()
    for info in infos:
        assert info["TimeLimit.truncated"] is True
        np.testing.assert_array_equal(info["terminal_observation"], [3.0, 3.0])
    np.testing.assert_array_equal(obs, 0.0)  # auto-reset to start states


def test_model_vec_env_termination_is_not_truncation() -> None:
    env = _model_env(num_envs=3, horizon=10, termination_fn=lambda o, a, n: n[:, 0] >= 2.0)
    env.reset()
    env.step(np.zeros((3, 1)))
    _, _, dones, infos = env.step(np.zeros((3, 1)))
    assert dones.all() and not any(info["TimeLimit.truncated"] for info in infos)
    assert env.get_attr("render_mode") == [None] * 3 and env.env_is_wrapped(gym.Wrapper) == [False] * 3


def _filled_buffer(n_envs: int, infos_seen: list | None = None) -> tuple[ProxyReplayBuffer, gym.Env]:
    """50 steps of ``n_envs`` Linear envs in a proxy buffer; ``infos_seen`` (if given) gets every step's infos."""
    vec = make_vec_env(LINEAR_ENV_ID, n_envs=n_envs, seed=0)
    buffer = ProxyReplayBuffer(400, vec.observation_space, vec.action_space, device="cpu", n_envs=n_envs)
    obs = vec.reset()
    for _ in range(50):
        actions = np.stack([vec.action_space.sample() for _ in range(n_envs)])
        next_obs, rewards, dones, infos = vec.step(actions)
        buffer.add(obs, next_obs, actions, rewards, dones, infos)
        if infos_seen is not None:
            infos_seen.append(copy.deepcopy(infos))
        obs = next_obs
    return buffer, vec


@pytest.mark.parametrize("n_envs", [1, 2])
def test_proxy_buffer_stores_applied_actions_and_proxies(n_envs: int) -> None:
    infos: list = []
    buffer, _ = _filled_buffer(n_envs, infos)
    real = buffer.real_transitions()
    assert real.obs.shape == (50 * n_envs, 3) and real.proxy_w.shape == (50 * n_envs, 2)
    flat_policy_actions = buffer.actions[:50].reshape(-1, 2)
    for key in ("applied_action", "proxy_w", "proxy_z"):  # what the env reported, step-major and env-minor
        reported = np.stack([info[key] for step in infos for info in step])
        np.testing.assert_array_equal(getattr(real, "action" if key == "applied_action" else key), reported)
    assert not np.allclose(real.action, flat_policy_actions)  # the reflex moved the executed action
    samples = buffer.sample_real(16)
    assert samples.proxy_w.shape == (16, 2) and samples.applied_actions.shape == (16, 2)
    # Real rows for policy training carry the scaled applied action.
    np.testing.assert_allclose(samples.actions.numpy(), buffer.scale_action(samples.applied_actions.numpy()), atol=1e-6)
    assert buffer.real_next_sim_states().shape == (50 * n_envs, 4)


def test_proxy_buffer_mixes_model_rows_by_real_ratio() -> None:
    buffer, vec = _filled_buffer(1)
    buffer.real_ratio = 0.25
    model_buffer = ReplayBuffer(100, vec.observation_space, vec.action_space, device="cpu", n_envs=10)
    assert buffer.sample(8).observations.shape == (8, 3)  # no model data yet: all real
    for _ in range(3):
        obs = np.full((10, 3), 99.0, dtype=np.float32)
        model_buffer.add(obs, obs, np.zeros((10, 2)), np.zeros(10), np.zeros(10), [{} for _ in range(10)])
    buffer.attach_model_buffer(model_buffer)
    batch = buffer.sample(40)
    from_model = (batch.observations == 99.0).all(dim=1)
    assert int(from_model.sum()) == 30


def test_proxy_buffer_rejects_envs_without_proxies() -> None:
    vec = make_vec_env("Pendulum-v1", n_envs=1, seed=0)
    buffer = ProxyReplayBuffer(100, vec.observation_space, vec.action_space, device="cpu")
    obs = vec.reset()
    next_obs, rewards, dones, infos = vec.step(np.zeros((1, 1)))
    with pytest.raises(ValueError, match=r"ProxyReplayBuffer needs .* in every info; missing \['applied_action', 'proxy_w'"):
        buffer.add(obs, next_obs, np.zeros((1, 1)), rewards, dones, infos)


def test_rollout_horizon_schedule() -> None:
    assert [rollout_horizon(e, (20, 100, 1, 25)) for e in (0, 20, 60, 100, 300)] == [1, 1, 13, 25, 25]
    assert rollout_horizon(5, (1, 15, 1, 1)) == 1


@pytest.mark.parametrize("world_model", ["dpc", "naive"])
def test_sacdpc_end_to_end_on_linear(world_model: str, tmp_path) -> None:
    th.set_num_threads(1)
    env = make_vec_env(LINEAR_ENV_ID, n_envs=1, seed=0)
    agent = SACDPC("MlpPolicy", env, world_model=world_model, oracle_env=gym.make(LINEAR_ENV_ID), seed=0, kstep_eval_freq=1,
                   device="cpu", **TINY_AGENT)  # fmt: skip
    fitted: list = []
    original_fit = agent.world_model.fit

    def recording_fit(data, **kwargs):
        fitted.append(data)
        return original_fit(data, **kwargs)

    agent.world_model.fit = recording_fit
    agent.learn(300)
    assert len(fitted) == 3  # at 100 (learning starts), 200 and 300 steps
    # the oracle error of the model fitted at 100 (200), from the states of steps 101-200 (201-300), before each refit
    errors = agent.dynamics_callback.kstep_errors
    assert [(e["timesteps"], e["model_fitted_at"]) for e in errors] == [(200, 100), (300, 200)]
    assert all(np.isfinite(e["kstep_error_1"]) and e["kstep_error_1"] > 0 for e in errors)
    buffer = agent.replay_buffer
    n = len(fitted[-1].action)
    np.testing.assert_array_equal(fitted[-1].action, buffer.extras["applied_action"][:n, 0])
    assert not np.allclose(fitted[-1].action, buffer.actions[:n, 0])  # applied, not policy actions
    assert buffer.model_buffer is not None and buffer.model_buffer.size() > 0
    path = tmp_path / "agent.zip"
    agent.save(path)
    loaded = SACDPC.load(path, device="cpu")
    obs = np.random.default_rng(0).normal(size=(8, 3)).astype(np.float32)
    actions = np.random.default_rng(1).uniform(-1, 1, (8, 2)).astype(np.float32)
    np.testing.assert_array_equal(agent.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    for a, b in zip(agent.world_model.predict(obs, actions), loaded.world_model.predict(obs, actions), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
    assert path.stat().st_size < 2_000_000


def _agent_with_filled_buffer(agent_class: type, optimizer_kwargs: dict | None = None, **kwargs):
    """200 env steps and no update yet (learning_starts above them): every call gives the same buffer and weights."""
    policy_kwargs = {"net_arch": [32, 32], "optimizer_kwargs": optimizer_kwargs or {}}
    agent = agent_class("MlpPolicy", gym.make(LINEAR_ENV_ID), learning_starts=1000, batch_size=64, seed=0, device="cpu",
                        policy_kwargs=policy_kwargs, **kwargs)  # fmt: skip
    agent.learn(200)
    return agent


def _twin_agents(agent_class: type, **kwargs) -> list:
    return [_agent_with_filled_buffer(agent_class, **kwargs) for _ in range(2)]


def test_fused_adam_of_the_zoo_configs_gives_the_plain_updates() -> None:
    """The configs' fused Adam (a faster kernel on this CPU) makes the same SAC updates as SB3's default Adam."""
    th.set_num_threads(1)
    agents = []
    for optimizer_kwargs in ({}, {"fused": True}):
        agent = _agent_with_filled_buffer(SAC, optimizer_kwargs)
        agent.train(gradient_steps=20, batch_size=64)  # from the global RNG state its seeded construction left
        agents.append(agent)
    for plain, fused in zip(agents[0].policy.parameters(), agents[1].policy.parameters(), strict=True):
        np.testing.assert_allclose(plain.detach().numpy(), fused.detach().numpy(), rtol=1e-4, atol=1e-5)
    assert any(group.get("fused") for group in agents[1].actor.optimizer.param_groups)


def _same_parameters(first, second) -> bool:
    modules = ("actor", "critic", "critic_target")
    return th.equal(first.log_ent_coef, second.log_ent_coef) and all(
        th.equal(a, b)
        for module in modules
        for a, b in zip(getattr(first, module).parameters(), getattr(second, module).parameters(), strict=True)
    )


def test_critic_frozen_in_the_actor_loss_gives_sb3s_updates_with_fewer_flops() -> None:
    th.set_num_threads(1)
    plain, frozen = _twin_agents(SAC)
    flops = []
    for agent, context in ((plain, contextlib.nullcontext()), (frozen, critic_frozen_in_actor_loss(frozen))):
        th.manual_seed(1)
        np.random.seed(1)
        with FlopCounterMode(display=False) as counter, context:
            agent.train(gradient_steps=10, batch_size=64)
        flops.append(counter.get_total_flops())
    assert _same_parameters(plain, frozen)  # bitwise: the actor's gradients do not depend on the critic's
    assert flops[1] < 0.95 * flops[0]
    # on exit the optimisers are SB3's and the critic trains as before
    assert "step" not in vars(frozen.critic.optimizer) and "step" not in vars(frozen.actor.optimizer)
    assert all(param.requires_grad for param in frozen.critic.parameters())
    frozen.train(gradient_steps=1, batch_size=64)
    assert all(param.grad is not None for param in frozen.critic.parameters())


def test_sacdpc_makes_sb3s_sac_updates() -> None:
    """SACDPC.train (critic frozen in the actor loss) and SB3's SAC.train make the same updates from the same buffer."""
    th.set_num_threads(1)
    agents = _twin_agents(SACDPC, world_model="naive", model_train_freq=100, rollout_batch_size=50, real_ratio=1.0,
                          world_model_kwargs=TINY_MODEL, model_fit_kwargs={"max_epochs": 2})  # fmt: skip
    flops = []
    for agent, train in zip(agents, (SAC.train, SACDPC.train), strict=True):
        th.manual_seed(1)
        np.random.seed(1)
        with FlopCounterMode(display=False) as counter:
            train(agent, gradient_steps=10, batch_size=64)
        flops.append(counter.get_total_flops())
    assert _same_parameters(*agents)
    assert flops[1] < 0.95 * flops[0]


def test_held_out_oracle_error_every_kstep_eval_freq_fits() -> None:
    """With kstep_eval_freq 2 the models of fits 1 and 3 are evaluated, just before fits 2 and 4."""
    th.set_num_threads(1)
    env = make_vec_env(LINEAR_ENV_ID, n_envs=1, seed=0)
    agent = SACDPC("MlpPolicy", env, world_model="naive", oracle_env=gym.make(LINEAR_ENV_ID), seed=0, kstep_eval_freq=2,
                   device="cpu", **TINY_AGENT)  # fmt: skip
    agent.learn(400)  # fits at 100, 200, 300, 400
    errors = agent.dynamics_callback.kstep_errors
    assert [(e["timesteps"], e["model_fitted_at"]) for e in errors] == [(200, 100), (400, 300)]


def test_a_reference_model_is_fitted_beside_and_scored_on_the_same_truth(tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:
    th.set_num_threads(1)
    env = make_vec_env(LINEAR_ENV_ID, n_envs=1, seed=0)
    agent = SACDPC("MlpPolicy", env, world_model="dpc", reference_world_model="naive", oracle_env=gym.make(LINEAR_ENV_ID),
                   seed=0, kstep_eval_freq=1, device="cpu", **TINY_AGENT)  # fmt: skip
    assert isinstance(agent.reference_world_model, NaiveWorldModel)
    fitted_rows: list[int] = []
    original_fit = agent.reference_world_model.fit
    agent.reference_world_model.fit = lambda data, **kwargs: fitted_rows.append(len(data.obs)) or original_fit(data, **kwargs)
    scored: list = []
    original_error = callbacks_module.kstep_error

    seeds: list[int] = []

    def recording_error(model, truth, seed):
        seeds.append(seed)
        scored.append((model, truth, original_error(model, truth, seed=seed)))
        return scored[-1][2]

    monkeypatch.setattr(callbacks_module, "kstep_error", recording_error)
    agent.learn(300)
    assert fitted_rows == [100, 200, 300]  # at every fit, on the same real data as the world model in use
    errors = agent.dynamics_callback.kstep_errors
    assert [(e["timesteps"], e["model_fitted_at"]) for e in errors] == [(200, 100), (300, 200)]
    assert all(
        set(e) >= {"kstep_error_1", "kstep_error_5", "reference_kstep_error_1", "reference_kstep_error_5"} for e in errors
    )
    assert all(e["reference_kstep_error_1"] != e["kstep_error_1"] for e in errors)
    # both models on one truth per evaluation: the same start states and actions
    assert [model for model, _, _ in scored] == [agent.world_model, agent.reference_world_model] * 2
    assert scored[0][1] is scored[1][1] and scored[2][1] is scored[3][1]
    # and the same sampling draws for both, new ones at every evaluation
    assert seeds[0] == seeds[1] and seeds[2] == seeds[3] and seeds[0] != seeds[2]
    # what the callback logs is the benchmark's error: its first and its last (5th) step
    for entry, (_, _, own), (_, _, reference) in zip(errors, scored[::2], scored[1::2], strict=True):
        assert len(own.mse) == len(reference.mse) == 5
        assert (entry["kstep_error_1"], entry["kstep_error_5"]) == (own.mse[0], own.mse[-1])
        assert (entry["reference_kstep_error_1"], entry["reference_kstep_error_5"]) == (reference.mse[0], reference.mse[-1])
        assert (entry["reward_kstep_error_1"], entry["reward_kstep_error_5"]) == (own.reward_mse[0], own.reward_mse[-1])
        assert entry["reference_reward_kstep_error_5"] == reference.reward_mse[-1]
    agent.save(tmp_path / "agent.zip")  # the reference is saved with the agent, as the world model is
    loaded = SACDPC.load(tmp_path / "agent.zip", device="cpu").reference_world_model
    assert isinstance(loaded, NaiveWorldModel)
    obs = np.random.default_rng(0).normal(size=(5, 3)).astype(np.float32)
    actions = np.random.default_rng(1).uniform(-1, 1, (5, 2)).astype(np.float32)
    for a, b in zip(loaded.predict(obs, actions), agent.reference_world_model.predict(obs, actions), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="reference_world_model must be one of"):
        SACDPC("MlpPolicy", env, reference_world_model="linear", oracle_env=gym.make(LINEAR_ENV_ID), **TINY_AGENT)
    with pytest.raises(ValueError, match="pass oracle_env too"):
        SACDPC("MlpPolicy", env, reference_world_model="naive", **TINY_AGENT)


def test_rows_since_a_fit_follow_the_ring_buffer() -> None:
    buffer = SimpleNamespace(pos=2, buffer_size=5, n_envs=2)  # the last 4 slots written: 3, 4, 0, 1
    np.testing.assert_array_equal(DPCDynamicsCallback._rows_since(buffer, 4), [6, 7, 8, 9, 0, 1, 2, 3])
    assert len(DPCDynamicsCallback._rows_since(buffer, 0)) == 0
    assert sorted(DPCDynamicsCallback._rows_since(buffer, 5)) == list(range(10))  # a whole turn: every row


def test_model_vec_env_vecenv_contract() -> None:
    env = _model_env(num_envs=3, horizon=2)
    env.set_options(None)
    env.set_options({})
    with pytest.raises(ValueError, match="takes no reset options"):
        env.set_options({"low": 0.0})
    with pytest.raises(NotImplementedError, match="call the world model"):
        env.env_method("reset")
    env.set_attr("max_episode_steps", 5)
    assert env.get_attr("max_episode_steps", indices=[0, 2]) == [5, 5]
    with pytest.raises(ValueError, match="for all indices"):
        env.set_attr("max_episode_steps", 1, indices=[0])
    assert env.get_images() == [None] * 3 and env.render() is None
    random_starts = ModelVecEnv(ShiftModel(), env.observation_space, env.action_space, 3,
                                lambda n, rng: rng.normal(size=(n, 2)), max_episode_steps=2, seed=0)  # fmt: skip
    resets = []
    for seed in (3, 3, 4):
        random_starts.seed(seed)
        resets.append(random_starts.reset())
    np.testing.assert_array_equal(resets[1], resets[0])  # the seed fixes the start states
    assert not np.allclose(resets[2], resets[0])


def test_readme_dpc_callback_with_plain_sac_runs(capsys) -> None:
    """The README's standalone DPCDynamicsCallback + SAC example, executed as written."""
    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    marker = "<!-- example: DPCDynamicsCallback with plain SAC"
    block = readme[readme.index(marker) :].split("```python\n", 1)[1].split("```", 1)[0]
    th.set_num_threads(1)
    exec(compile(block, "README.md", "exec"), {})
    n_fits, model_rows = map(int, capsys.readouterr().out.split()[:2])
    assert n_fits == 4 and model_rows > 0  # fits at 250, 500, 750, 1000 (learning_starts 200)


def _recording_policy(agent: SACDPC, vec_normalize) -> list:
    calls: list = []
    original = agent.policy.predict

    def predict(observation, state=None, episode_start=None, deterministic=False):
        calls.append((np.array(observation), vec_normalize.obs_rms.mean.copy(), vec_normalize.obs_rms.var.copy()))
        return original(observation, state, episode_start, deterministic)

    agent.policy.predict = predict
    return calls


def test_retained_buffer_is_a_fifo_pool_whose_size_can_change() -> None:
    space = spaces.Box(-10, 10, (1,), np.float32)
    buffer = RetainedReplayBuffer(10, space, space, device="cpu", n_envs=1)

    def add(value: float) -> None:
        row = np.full((1, 1), value, np.float32)
        buffer.add(row, row, np.zeros((1, 1), np.float32), np.zeros(1), np.zeros(1), [{}])

    for value in range(6):
        add(value)
    assert buffer.size() == 6  # no retain(): SB3's buffer
    buffer.retain(4)
    assert buffer.size() == 4 and sorted(buffer.observations[buffer.retained_slots(), 0, 0]) == [2, 3, 4, 5]
    assert set(buffer.sample(200).observations.numpy().ravel()) == {2, 3, 4, 5}  # the newest 4 only
    buffer.retain(8)  # a larger pool keeps what it holds (rows 0, 1 were dropped) and fills up
    assert buffer.size() == 4
    for value in range(6, 13):  # wraps around the ring of 10
        add(value)
    assert buffer.size() == 8 and sorted(buffer.observations[buffer.retained_slots(), 0, 0]) == list(range(5, 13))
    assert set(buffer.sample(400).observations.numpy().ravel()) == set(range(5, 13))
    with pytest.raises(ValueError, match="retain\\(\\) takes 1 to buffer_size \\(10\\) slots, got 11"):
        buffer.retain(11)


def test_mbpo_model_pool_follows_the_scheduled_horizon(monkeypatch) -> None:
    """MBPO's pool is model_retain_epochs x rounds per epoch x the epoch's horizon rows, not sized for the largest."""
    th.set_num_threads(1)
    seen = []
    original = DPCDynamicsCallback._on_rollout_end

    def recording(self) -> None:
        fits = self.n_fits
        original(self)
        if self.n_fits > fits:
            seen.append((self.epoch(), self.model_buffer.size(), self.model_buffer.retained))

    monkeypatch.setattr(DPCDynamicsCallback, "_on_rollout_end", recording)
    kwargs = {**TINY_AGENT, "rollout_schedule": [1, 5, 1, 5], "model_train_freq": 50, "learning_starts": 100}
    agent = SACDPC("MlpPolicy", make_vec_env(LINEAR_ENV_ID, n_envs=1, seed=0), world_model="naive", seed=0, device="cpu",
                   **kwargs)  # fmt: skip
    agent.learn(700)
    assert agent.replay_buffer.model_buffer.buffer_size == 2 * 5  # storage: 2 rounds per epoch x the largest horizon
    held = 0
    for epoch, size, retained in seen:
        horizon = rollout_horizon(epoch, kwargs["rollout_schedule"])
        assert retained == 2 * horizon  # slots of 50 rows: 2 rounds of this epoch's horizon
        held = min(min(held, retained) + horizon, retained)
        assert size == held
    assert [epoch for epoch, _, _ in seen][:3] == [0, 0, 1] and seen[1][1] == 2  # epoch 0 (horizon 1): 2 slots, not 10
    assert seen[-1][1] == 10  # the full pool at horizon 5


def test_normalize_world_model_raw_and_policy_normalised() -> None:
    """Under VecNormalize the world model and the model buffer work in raw space and the policy sees normalised rows."""
    th.set_num_threads(1)
    env = VecNormalize(make_vec_env(LINEAR_ENV_ID, n_envs=1, seed=0), norm_reward=False)
    kwargs = {**TINY_AGENT, "rollout_schedule": [0, 1, 1, 1]}  # horizon 1: every rollout row is a real start state
    agent = SACDPC("MlpPolicy", env, world_model="naive", seed=0, device="cpu", **kwargs)
    calls = _recording_policy(agent, env)
    agent.learn(300)
    buffer = agent.replay_buffer
    raw = buffer.observations[: buffer.pos, 0]
    assert not np.allclose(raw, env.normalize_obs(raw), atol=1e-2)  # the normalisation is not the identity here
    rollout_calls = [call for call in calls if len(call[0]) == kwargs["rollout_batch_size"]]
    assert len(rollout_calls) == 3  # one per fit
    for observation, mean, var in rollout_calls:
        unnormalised = observation * np.sqrt(var + env.epsilon) + mean
        distance = np.abs(unnormalised[:, None, :] - raw[None, :, :]).max(axis=2).min(axis=1)
        assert distance.max() < 1e-4  # the policy saw the normalised version of real raw start states
    model_buffer = buffer.model_buffer
    stored = model_buffer.observations[model_buffer.retained_slots()].reshape(-1, raw.shape[1])  # every row served
    assert np.abs(stored[:, None, :] - raw[None, :, :]).max(axis=2).min(axis=1).max() < 1e-6  # stored raw
    batch = model_buffer.sample(16, env).observations.numpy()
    normalised = env.normalize_obs(stored)
    assert np.abs(batch[:, None, :] - normalised[None, :, :]).max(axis=2).min(axis=1).max() < 1e-5  # normalised rows
    assert np.abs(batch[:, None, :] - stored[None, :, :]).max(axis=2).min(axis=1).min() > 1e-2  # not the raw ones


@pytest.mark.parametrize("with_buffer", [True, False])
def test_load_and_continue_learning(with_buffer: bool, tmp_path) -> None:
    th.set_num_threads(1)
    env = make_vec_env(LINEAR_ENV_ID, n_envs=1, seed=0)
    agent = SACDPC("MlpPolicy", env, world_model="naive", seed=0, device="cpu", **TINY_AGENT)
    agent.learn(200)
    agent.save(tmp_path / "agent.zip")
    agent.save_replay_buffer(tmp_path / "buffer.pkl")
    loaded = SACDPC.load(tmp_path / "agent.zip", env=env, device="cpu")
    if with_buffer:
        loaded.load_replay_buffer(tmp_path / "buffer.pkl")
        assert loaded.replay_buffer.size() == 200 and loaded.replay_buffer.model_buffer is None
    loaded.learn(150, reset_num_timesteps=False)
    callback = loaded.dynamics_callback
    assert loaded.num_timesteps == 350
    # the saved schedule: the last fit at 200, the next due at 300; the model buffer is refilled at the first chance
    if with_buffer:
        assert callback.n_skipped_fits == 0 and callback.n_fits == 2  # at 201 (the refill) and 300
    else:
        assert callback.n_skipped_fits == 3 and callback.n_fits == 2  # 1-3 rows are too few; fits at 204 and 300
    assert callback.schedule_state()["last_fit_step"] == 300 and callback.fit_index == 3  # 100, 200, 300


class _Snapshot(BaseCallback):
    """What a continued run should get back, copied at one step (after the checkpoint callback before it)."""

    def __init__(self, at: int):
        super().__init__()
        self.at = at
        self.saved: dict = {}

    def _on_step(self) -> bool:
        if self.num_timesteps == self.at:
            agent = self.model
            self.saved = copy.deepcopy({
                "optimizer": agent.world_model.optimizer.state_dict(),
                "reference": agent.reference_world_model.state_dict(include_optimizer=True),
                "borders": list(agent.rollout_strategy.borders),
            })  # fmt: skip
        return True


def _assert_same_tensors(left, right) -> None:
    if isinstance(left, th.Tensor):
        assert th.equal(left, right)
    elif isinstance(left, dict):
        assert left.keys() == right.keys()
        for key in left:
            _assert_same_tensors(left[key], right[key])
    elif isinstance(left, list | tuple):
        assert len(left) == len(right)
        for a, b in zip(left, right, strict=True):
            _assert_same_tensors(a, b)
    else:
        assert left == right


def test_a_continued_run_keeps_the_schedule_and_the_models_state(tmp_path) -> None:
    """
    From a checkpoint, the fits and the k-step evaluations fall on the steps of the uninterrupted run, and the zip
    gives back the world model's optimiser, the reference model (weights and optimiser) and MACURA's borders.
    """
    th.set_num_threads(1)
    kwargs = {**TINY_AGENT, "world_model_kwargs": {**TINY_MODEL, "ensemble_size": 3, "n_elites": 2}, "kstep_eval_freq": 2,
              "rollout_strategy": "macura", "rollout_kwargs": {"zeta": 95, "xi": 2.0, "max_horizon": 3},
              "reference_world_model": "naive"}  # fmt: skip
    env = make_vec_env(LINEAR_ENV_ID, n_envs=1, seed=0)
    agent = SACDPC("MlpPolicy", env, world_model="naive", oracle_env=gym.make(LINEAR_ENV_ID), seed=0, device="cpu", **kwargs)
    snapshot = _Snapshot(300)
    agent.learn(600, callback=[CheckpointCallback(300, str(tmp_path), save_replay_buffer=True), snapshot])
    assert snapshot.saved["optimizer"]["state"] and snapshot.saved["borders"]  # fitted, rolled out: something to keep

    loaded = SACDPC.load(tmp_path / "rl_model_300_steps.zip", env=make_vec_env(LINEAR_ENV_ID, n_envs=1, seed=1),
                         oracle_env=gym.make(LINEAR_ENV_ID), device="cpu")  # fmt: skip
    _assert_same_tensors(loaded.world_model.optimizer.state_dict(), snapshot.saved["optimizer"])
    _assert_same_tensors(loaded.reference_world_model.state_dict(include_optimizer=True), snapshot.saved["reference"])
    assert list(loaded.rollout_strategy.borders) == snapshot.saved["borders"]
    loaded.load_replay_buffer(tmp_path / "rl_model_replay_buffer_300_steps.pkl")
    loaded.learn(300, reset_num_timesteps=False)
    # uninterrupted: fits at 100, 200, ..., 600, k-step evaluations before every second (200, 400, 600); the checkpoint
    # at 300 comes before that step's fit, which the continued run makes at 301 in its place
    steps = [(entry["timesteps"], entry["model_fitted_at"]) for entry in agent.dynamics_callback.kstep_errors]
    assert steps == [(200, 100), (400, 300), (600, 500)]
    continued = loaded.dynamics_callback
    # the same evaluation steps; the model each scores is the one fitted last (the refill at 301 stands for 300)
    assert [(entry["timesteps"], entry["model_fitted_at"]) for entry in continued.kstep_errors] == [(400, 301), (600, 500)]
    assert continued.n_fits == 4 and continued.schedule_state()["last_fit_step"] == 600 and continued.fit_index == 6
    assert "reference_kstep_error_1" in continued.kstep_errors[0]

    # a zip from before the optimisers and the reference model were saved loads, with those as built
    data, params, variables = load_from_zip_file(tmp_path / "rl_model_300_steps.zip", device="cpu")
    older = {name: value for name, value in params.items() if not name.endswith("optimizer") or "world_model" not in name}
    older.pop("reference_world_model")
    save_to_zip_file(tmp_path / "older.zip", data=data, params=older, pytorch_variables=variables)
    old = SACDPC.load(tmp_path / "older.zip", env=env, oracle_env=gym.make(LINEAR_ENV_ID), device="cpu")
    assert not old.world_model.optimizer.state_dict()["state"] and old.critic.optimizer.state_dict()["state"]


def _kstep_run(tmp_path, n_envs: int, save_freq: int, steps: int) -> SACDPC:
    """A sac-dpc run on the analytic env scoring its model before every fit, checkpointed every ``save_freq`` calls."""
    env = make_vec_env(LINEAR_ENV_ID, n_envs=n_envs, seed=0)
    agent = SACDPC("MlpPolicy", env, world_model="naive", oracle_env=gym.make(LINEAR_ENV_ID), seed=0, device="cpu",
                   kstep_eval_freq=1, **TINY_AGENT)  # fmt: skip
    return agent.learn(steps, callback=CheckpointCallback(save_freq, str(tmp_path), save_replay_buffer=True))


def _continue_from(tmp_path, steps: int, n_envs: int = 1, with_buffer: bool = True) -> DPCDynamicsCallback:
    env = make_vec_env(LINEAR_ENV_ID, n_envs=n_envs, seed=1)
    loaded = SACDPC.load(tmp_path / f"rl_model_{steps}_steps.zip", env=env, oracle_env=gym.make(LINEAR_ENV_ID), device="cpu")
    if with_buffer:
        loaded.load_replay_buffer(tmp_path / f"rl_model_replay_buffer_{steps}_steps.pkl")
    return loaded


@pytest.mark.parametrize(("save_freq", "continued_fits"), [(68, [207, 306, 408, 510]), (101, [306, 408, 510])])
def test_a_continued_runs_fits_keep_the_uninterrupted_steps_with_several_envs(save_freq, continued_fits, tmp_path) -> None:
    th.set_num_threads(1)
    # 3 envs: rollout ends every 3 steps, fits at 102, 204, 306, 408, 510 (each the first step 100 past the last)
    agent = _kstep_run(tmp_path, n_envs=3, save_freq=save_freq, steps=510)
    uninterrupted = [entry["timesteps"] for entry in agent.dynamics_callback.kstep_errors]
    assert uninterrupted == [204, 306, 408, 510]
    checkpoint = 3 * save_freq
    loaded = _continue_from(tmp_path, checkpoint, n_envs=3)
    loaded.learn(510 - checkpoint, reset_num_timesteps=False)
    continued = loaded.dynamics_callback
    # from 204 (saved before that step's fit) the fit due there is made at the first rollout end, 207; from 303 the
    # first rollout end, 306, is the uninterrupted run's fit step; the later fits fall where that run's did
    assert [entry["timesteps"] for entry in continued.kstep_errors] == continued_fits
    assert continued.schedule_state()["last_fit_step"] == 510 and continued.fit_index == agent.dynamics_callback.fit_index


def _scored_rows(monkeypatch) -> list[int]:
    """The number of start-state rows each k-step evaluation of the loop draws from."""
    counts = []
    rows_since = DPCDynamicsCallback._rows_since

    def counting(buffer, written):
        counts.append(written)
        return rows_since(buffer, written)

    monkeypatch.setattr(DPCDynamicsCallback, "_rows_since", staticmethod(counting))
    return counts


def test_a_continued_run_scores_its_model_only_on_states_it_was_not_fitted_on(tmp_path, monkeypatch) -> None:
    th.set_num_threads(1)
    _kstep_run(tmp_path, n_envs=1, save_freq=100, steps=400)  # checkpoints before the fits at 100, …, 400
    counts = _scored_rows(monkeypatch)
    loaded = _continue_from(tmp_path, 300)
    loaded.learn(100, reset_num_timesteps=False)
    # the fit due at 300 is made at 301 and scores the model fitted at 200 on the states since: 201 … 299 and 301 (the
    # checkpoint's buffer lacks step 300's), 100 rows, not 101; then the refilled model from 302 … 400
    entries = [(entry["timesteps"], entry["model_fitted_at"]) for entry in loaded.dynamics_callback.kstep_errors]
    assert entries == [(301, 200), (400, 301)] and counts == [100, 99]


def test_an_off_grid_continuation_scores_the_refilled_model_on_later_states(tmp_path, monkeypatch) -> None:
    th.set_num_threads(1)
    _kstep_run(tmp_path, n_envs=1, save_freq=350, steps=400)  # a checkpoint at 350, between the fits at 300 and 400
    counts = _scored_rows(monkeypatch)
    loaded = _continue_from(tmp_path, 350)
    loaded.learn(50, reset_num_timesteps=False)
    # the refill at 351 fitted the model on the states up to 350: the evaluation at 400 scores it on those since
    assert [(entry["timesteps"], entry["model_fitted_at"]) for entry in loaded.dynamics_callback.kstep_errors] == [(400, 351)]
    assert counts == [49]


def test_a_continued_run_without_its_replay_buffer_scores_the_rows_it_has(tmp_path) -> None:
    th.set_num_threads(1)
    _kstep_run(tmp_path, n_envs=1, save_freq=300, steps=300)  # a checkpoint at 300, before that step's fit
    loaded = _continue_from(tmp_path, 300, with_buffer=False)
    loaded.learn(100, reset_num_timesteps=False)
    callback = loaded.dynamics_callback
    # 1-3 rows are too few to fit; at 304 the fit due at 300 is made, the model fitted at 200 scored on the 4 new rows
    assert callback.n_skipped_fits == 3 and callback.kstep_errors[0]["timesteps"] == 304
    assert callback.kstep_errors[0]["model_fitted_at"] == 200 and np.isfinite(callback.kstep_errors[0]["kstep_error_1"])
    assert callback.schedule_state()["last_fit_step"] == 400 and callback.fit_index == 4  # 100, 200, 300 (at 304), 400


def _model_buffer_after(agent: SACDPC, steps: int) -> np.ndarray:
    agent.learn(steps)
    buffer = agent.dynamics_callback.model_buffer
    return buffer.observations[: buffer.size()].copy()


def test_measuring_the_model_does_not_change_the_training_run() -> None:
    """The k-step evaluation draws from its own stream: the same seed fills the same model buffer with or without it."""
    th.set_num_threads(1)
    buffers = []
    for oracle_env in (None, gym.make(LINEAR_ENV_ID)):
        env = make_vec_env(LINEAR_ENV_ID, n_envs=1, seed=0)
        agent = SACDPC("MlpPolicy", env, world_model="naive", oracle_env=oracle_env, seed=0, kstep_eval_freq=1,
                       device="cpu", **TINY_AGENT)  # fmt: skip
        buffers.append(_model_buffer_after(agent, 300))
    assert len(agent.dynamics_callback.kstep_errors) == 2
    np.testing.assert_array_equal(*buffers)


def test_a_continued_run_draws_new_rollout_randomness(monkeypatch: pytest.MonkeyPatch) -> None:
    """learn() builds a new callback each call; a continued run must not replay the first call's random stream."""
    th.set_num_threads(1)
    seeds, first_draws = [], []
    original_init = DPCDynamicsCallback.__init__

    def init(self, *args, seed=None, **kwargs):
        original_init(self, *args, seed=seed, **kwargs)
        seeds.append(seed)
        first_draws.append(copy.deepcopy(self.rng).random(4))  # what its rollouts would draw first

    monkeypatch.setattr(DPCDynamicsCallback, "__init__", init)
    env = make_vec_env(LINEAR_ENV_ID, n_envs=1, seed=0)
    agent = SACDPC("MlpPolicy", env, world_model="naive", seed=0, device="cpu", **TINY_AGENT)
    agent.learn(100)
    agent.learn(100, reset_num_timesteps=False)
    assert seeds[0] == 0 and seeds[1] not in (None, 0)
    assert not np.allclose(first_draws[1], first_draws[0])
    # the first learn's rollouts draw from the seed's rollout child, not from default_rng(0), the first env's stream
    np.testing.assert_array_equal(first_draws[0], np.random.default_rng(np.random.SeedSequence(0, spawn_key=(1,))).random(4))
    # a continued zoo run reseeds its envs with the callback's new seed (experiment.py): still another stream
    assert not np.isin(first_draws[1], np.random.default_rng(seeds[1]).random(4)).any()


def test_the_agents_streams_are_not_the_first_envs_or_torchs() -> None:
    """
    An agent seeded s: SB3 seeds the first training env with default_rng(s) and torch with manual_seed(s); the
    rollouts, the k-step evaluation and the world model's generator each read other words.
    """
    env = make_vec_env(LINEAR_ENV_ID, n_envs=1, seed=3)
    agent = SACDPC("MlpPolicy", env, world_model="naive", seed=3, device="cpu", **TINY_AGENT)
    callback = agent.make_dynamics_callback()
    env_draws = np.random.default_rng(3).random(8)
    draws = [callback.rng.random(8), callback.kstep_rng.random(8)]
    for first, second in itertools.combinations([env_draws, *draws], 2):
        assert not np.isin(first, second).any()
    model_seed = agent.world_model._generator.initial_seed()
    model_draws = th.rand(8, generator=th.Generator().manual_seed(model_seed))
    assert not th.isin(model_draws, th.rand(8, generator=th.Generator().manual_seed(3))).any()


def test_an_env_without_a_termination_function_is_refused() -> None:
    env = make_vec_env(LINEAR_ENV_ID, n_envs=1, seed=0)
    del env.envs[0].unwrapped.termination_fn
    agent = SACDPC("MlpPolicy", env, world_model="naive", seed=0, device="cpu", **TINY_AGENT)
    with pytest.raises(ValueError, match="no `termination_fn` attribute"):
        agent.learn(10)


def test_a_termination_function_given_to_the_agent_serves_an_env_without_one() -> None:
    env = make_vec_env(LINEAR_ENV_ID, n_envs=1, seed=0)
    del env.envs[0].unwrapped.termination_fn
    calls = []

    def never_logged(obs, action, next_obs):
        calls.append(len(obs))
        return np.zeros(len(obs), dtype=bool)

    agent = SACDPC("MlpPolicy", env, world_model="naive", seed=0, device="cpu", termination_fn=never_logged, **TINY_AGENT)
    agent.learn(TINY_AGENT["learning_starts"] + 2 * TINY_AGENT["model_train_freq"])
    assert agent.dynamics_callback.termination_fn is never_logged
    assert calls, "the model rollouts never called the given termination function"
    # every model step of every round (MBPO stores all of them) went through it, one call per step of 50 rows
    assert set(calls) == {TINY_AGENT["rollout_batch_size"]}
    assert sum(calls) == agent.dynamics_callback.total_rollout_transitions


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"kstep_n_starts": 0}, "kstep_n_starts must be an integer >= 1, got 0"),
        ({"kstep_mc_samples": 1}, "kstep_mc_samples must be an integer >= 2 (the oracle's mean and its spread), got 1"),
        ({"learning_starts": -10}, "learning_starts must be an integer >= 0 or None (the agent's), got -10"),
        ({"model_train_freq": 2.5}, "model_train_freq must be an integer >= 1, got 2.5"),
        ({"fit_kwargs": {"bogus": 1}}, "unknown fit budget keys ['bogus']; allowed: ['max_epochs', 'max_gradient_steps'"),
        ({"fit_kwargs": {"max_epochs": 0}}, "max_epochs must be an integer >= 1 or None, got 0"),
        ({"rollout_schedule": [20, 100, 1, 1.5]}, "rollout_schedule must be [e0, e1, k0, k1] of integers"),
    ],
)
def test_callback_refuses_bad_arguments_when_built(kwargs: dict, message: str) -> None:
    """Each is refused at construction, not half-way through a run (or silently, as an unknown fit budget key)."""
    with pytest.raises(ValueError, match=re.escape(message)):
        DPCDynamicsCallback(NaiveWorldModel(3, 2, **TINY_MODEL), **kwargs)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"model_train_freq": 0}, "model_train_freq must be an integer >= 1, got 0"),
        ({"epoch_length": 100.5}, "epoch_length must be an integer >= 1, got 100.5"),
        ({"kstep_eval_freq": None}, "kstep_eval_freq must be an integer >= 1, got None"),
        ({"model_fit_kwargs": {"max_epoch": 5}}, "unknown fit budget keys ['max_epoch']; allowed: ['max_epochs'"),
    ],
)
def test_agent_refuses_bad_callback_arguments_when_built(kwargs: dict, message: str) -> None:
    """SACDPC hands these to the dynamics callback at learn(); built directly it refuses them at once, as the CLI does."""
    env = make_vec_env(LINEAR_ENV_ID, n_envs=1, seed=0)
    with pytest.raises(ValueError, match=re.escape(message)):
        SACDPC("MlpPolicy", env, world_model="naive", seed=0, device="cpu", **{**TINY_AGENT, **kwargs})


def test_interventional_outcome_is_a_do_draw_and_leaves_the_confounded_trajectory_alone() -> None:
    plain, wrapped = gym.make(LINEAR_ENV_ID), InterventionalOutcome(gym.make(LINEAR_ENV_ID))
    obs_plain, _ = plain.reset(seed=3)
    obs, _ = wrapped.reset(seed=3)
    inner = wrapped.unwrapped
    actions = np.random.default_rng(0).uniform(-1, 1, (3000, 2))
    do_errors, observed_errors = [], []
    for action in actions:
        expected, _ = inner.analytic_interventional_mean(obs, action[None])
        next_plain, reward_plain, *_ = plain.step(action)
        next_obs, reward, _, _, info = wrapped.step(action)
        # the wrapper's draws come from its own stream: the confounded trajectory is the unwrapped env's
        np.testing.assert_array_equal(next_obs, next_plain)
        assert reward == reward_plain and info["do_next_obs"].dtype == np.float32
        do_errors.append(info["do_next_obs"] - expected[0])
        observed_errors.append(next_obs - expected[0])
        obs = next_obs
    # the do() draw is centred on the closed-form interventional mean (within 4 standard errors); the observed next
    # state is not (the reflex moved the executed action off a_t)
    do_errors, observed_errors = np.array(do_errors), np.array(observed_errors)
    se = do_errors.std(axis=0) / np.sqrt(len(do_errors))
    assert np.all(np.abs(do_errors.mean(axis=0)) < 4 * se)
    assert np.abs((observed_errors * actions[:, :1]).mean()) > 10 * np.abs((do_errors * actions[:, :1]).mean())
    with pytest.raises(RuntimeError, match="call reset"):
        InterventionalOutcome(gym.make(LINEAR_ENV_ID)).step(actions[0])
    with pytest.raises(ValueError, match="needs an env with the oracle methods"):
        InterventionalOutcome(gym.make("Pendulum-v1"))


def test_interventional_transitions_hold_the_agents_actions_and_the_do_outcomes() -> None:
    vec = make_vec_env(LINEAR_ENV_ID, n_envs=2, seed=0, wrapper_class=InterventionalOutcome)
    buffer = ProxyReplayBuffer(100, vec.observation_space, vec.action_space, device="cpu", n_envs=2,
                               interventional_outcomes=True)  # fmt: skip
    obs, seen = vec.reset(), []
    for _ in range(20):
        actions = np.stack([vec.action_space.sample() for _ in range(2)])
        next_obs, rewards, dones, infos = vec.step(actions)
        buffer.add(obs, next_obs, buffer.scale_action(actions), rewards, dones, infos)
        seen.append((actions, infos))
        obs = next_obs
    real, do = buffer.real_transitions(), buffer.interventional_transitions()
    np.testing.assert_array_equal(do.obs, real.obs)
    np.testing.assert_allclose(do.action, np.concatenate([actions for actions, _ in seen]), atol=1e-6)
    np.testing.assert_array_equal(do.next_obs, np.stack([info["do_next_obs"] for _, infos in seen for info in infos]))
    np.testing.assert_allclose(do.reward, [info["do_reward"] for _, infos in seen for info in infos], rtol=1e-6)
    assert not np.allclose(do.next_obs, real.next_obs)
    plain, _ = _filled_buffer(1)
    with pytest.raises(ValueError, match="does not store interventional outcomes"):
        plain.interventional_transitions()
    unwrapped = make_vec_env(LINEAR_ENV_ID, n_envs=1, seed=0)
    agent = SACDPC("MlpPolicy", unwrapped, world_model="naive", fit_on="interventional", seed=0, device="cpu",
                   **TINY_AGENT)  # fmt: skip
    with pytest.raises(ValueError, match=r"missing \['do_next_obs', 'do_reward'\].*InterventionalOutcome"):
        agent.learn(10)
    with pytest.raises(ValueError, match=r"fit_on must be one of \['observed', 'interventional'\]"):
        SACDPC("MlpPolicy", unwrapped, world_model="naive", fit_on="oracle", **TINY_AGENT)


def test_sac_mbpo_do_fits_its_model_on_the_do_outcomes() -> None:
    th.set_num_threads(1)
    env = make_vec_env(LINEAR_ENV_ID, n_envs=1, seed=0, wrapper_class=InterventionalOutcome)
    agent = SACDPC("MlpPolicy", env, world_model="naive", fit_on="interventional", seed=0, device="cpu", **TINY_AGENT)
    fitted: list = []
    original_fit = agent.world_model.fit
    agent.world_model.fit = lambda data, **kwargs: fitted.append(data) or original_fit(data, **kwargs)
    agent.learn(200)
    assert len(fitted) == 2
    expected = agent.replay_buffer.interventional_transitions()
    for name in ("obs", "action", "next_obs", "reward"):
        np.testing.assert_array_equal(getattr(fitted[-1], name), getattr(expected, name))
    assert agent.replay_buffer.model_buffer.size() > 0
