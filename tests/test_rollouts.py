import json
import re
from types import SimpleNamespace

import numpy as np
import pytest
import torch as th
from agents import tiny_sac
from gymnasium import spaces
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from sb3_dpc.algos import ALGOS
from sb3_dpc.buffers import ModelReplayBuffer
from sb3_dpc.hyperparams import check_keys, config_path, load_hyperparams
from sb3_dpc.rollouts import (
    M2ACRollout,
    MACURARollout,
    MBPORollout,
    geometric_jsd,
    keep_count,
    keep_ratio,
    make_rollout_strategy,
    one_vs_rest_kl,
    pairwise_geometric_jsd,
)
from sb3_dpc.rollouts.base import ROLLOUT_PROXY_SAMPLES
from sb3_dpc.run import WORLD_MODEL_FILE, load_run, train
from sb3_dpc.world_models import WorldModel

OBS_SPACE = spaces.Box(-np.inf, np.inf, (3,), np.float32)
ACTION_SPACE = spaces.Box(-1.0, 1.0, (1,), np.float32)


class ZeroPolicy:
    """Stand-in for an SB3 policy: zero actions, identity scaling."""

    def predict(self, obs: np.ndarray, deterministic: bool = False) -> tuple[np.ndarray, None]:
        return np.zeros((len(obs), 1), dtype=np.float32), None

    def scale_action(self, action: np.ndarray) -> np.ndarray:
        return action


class DisagreementModel:
    """
    Two-member stand-in with a known uncertainty. Observations are [row id, free, step]; both members predict the
    id and step + 1 exactly (zero variance) and reward 1 exactly; on the free column member j predicts
    (j - 1/2) * d(id, step) with unit variance. Then M2AC's one-vs-rest KL is d^2 / 2 and MACURA's geometric JSD
    d^2 / 8, whichever member a row is stepped with.
    """

    def __init__(self, disagreement):
        self.disagreement = disagreement

    def member_predictions(
        self, obs: np.ndarray, action: np.ndarray, rng: np.random.Generator, proxy_samples: int | None
    ) -> tuple:
        assert proxy_samples == ROLLOUT_PROXY_SAMPLES  # the hosts' one shared w draw per row
        ids, steps = obs[:, 0].astype(int), obs[:, 2].astype(int)
        d = np.asarray(self.disagreement(ids, steps), dtype=np.float32)
        mean = np.zeros((2, len(obs), 4), np.float32)
        mean[:, :, 0], mean[:, :, 2], mean[:, :, 3] = obs[:, 0], obs[:, 2] + 1, 1.0
        mean[0, :, 1], mean[1, :, 1] = -d / 2, d / 2
        var = np.zeros_like(mean)
        var[:, :, 1] = 1.0
        return mean, var


def _starts(n: int) -> np.ndarray:
    return np.stack([np.arange(n), np.zeros(n), np.zeros(n)], axis=1).astype(np.float32)


def _stored(buffer: ModelReplayBuffer) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(ids, steps, rewards, dones) of the stored rows."""
    n = buffer.size()
    obs = buffer.observations[:n, 0]
    return obs[:, 0].astype(int), obs[:, 2].astype(int), buffer.rewards[:n, 0], buffer.dones[:n, 0]


def _run(strategy, model: DisagreementModel, n_rows: int, termination_fn=None, seed: int = 0):
    buffer = ModelReplayBuffer(strategy.max_stored_per_round(n_rows), OBS_SPACE, ACTION_SPACE, device="cpu")
    termination_fn = termination_fn or (lambda obs, action, next_obs: np.zeros(len(obs), dtype=bool))
    result = strategy.rollout_from(model, ZeroPolicy(), _starts(n_rows), buffer, termination_fn, np.random.default_rng(seed))
    return result, buffer


def test_one_vs_rest_kl_matches_hand_computation() -> None:
    # member 0 ~ N(0, 1); rest = mixture of N(1, 1) and N(3, 1), moment-matched to N(2, 2)
    mean = np.array([0.0, 1.0, 3.0]).reshape(3, 1, 1)
    var = np.ones((3, 1, 1))
    expected = 0.5 * (np.log(2.0) + (1.0 + 4.0) / 2.0 - 1.0)
    np.testing.assert_allclose(one_vs_rest_kl(mean, var, np.array([0])), [expected], rtol=1e-12)


@pytest.mark.parametrize("alpha", [0.5, 0.3])
def test_geometric_jsd_matches_its_definition(alpha: float) -> None:
    # (1 - a) KL(p1 || G) + a KL(p2 || G), G the normalised p1^(1-a) p2^a, by quadrature on a grid
    (m1, v1), (m2, v2) = (0.3, 0.5), (-1.2, 2.0)
    x = np.linspace(-15.0, 15.0, 200_001)
    dx = x[1] - x[0]

    def log_density(m: float, v: float) -> np.ndarray:
        return -0.5 * np.log(2 * np.pi * v) - (x - m) ** 2 / (2 * v)

    log_p1, log_p2 = log_density(m1, v1), log_density(m2, v2)
    log_g = (1 - alpha) * log_p1 + alpha * log_p2
    log_g -= np.log(np.exp(log_g).sum() * dx)
    kl_1 = (np.exp(log_p1) * (log_p1 - log_g)).sum() * dx
    kl_2 = (np.exp(log_p2) * (log_p2 - log_g)).sum() * dx
    value = geometric_jsd(np.array([m1]), np.array([v1]), np.array([m2]), np.array([v2]), alpha)
    np.testing.assert_allclose(value, (1 - alpha) * kl_1 + alpha * kl_2, rtol=1e-6)
    # pairs are averaged; a member with itself contributes nothing
    mean, var = np.array([[[m1]], [[m2]], [[m1]]]), np.array([[[v1]], [[v2]], [[v1]]])
    pair = geometric_jsd(np.array([m1]), np.array([v1]), np.array([m2]), np.array([v2]))
    np.testing.assert_allclose(pairwise_geometric_jsd(mean, var), [2 * pair / 3], rtol=1e-12)


class StepModel:
    """Stand-in for a world model's ``sample``: the step column (2) goes up by one, the reward is the step it left."""

    def sample(self, obs: np.ndarray, action: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        return obs + np.array([0.0, 0.0, 1.0], np.float32), obs[:, 2].copy()


class SpacedZeroPolicy(ZeroPolicy):
    observation_space, action_space = OBS_SPACE, ACTION_SPACE


def test_mbpo_stores_terminal_observations_and_restarts_from_real_states() -> None:
    # even row ids terminate on reaching step 2; odd ones run into the horizon (3) and are truncated there
    strategy = MBPORollout((0, 0, 3, 3))
    buffer = strategy.make_model_buffer(3 * 4, OBS_SPACE, ACTION_SPACE, "cpu", 4)
    starts = np.stack([np.arange(4) * 2.0, np.zeros(4), np.zeros(4)], axis=1).astype(np.float32)  # even ids only

    def terminate(obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        return (next_obs[:, 0] % 2 == 0) & (next_obs[:, 2] >= 2)

    result = strategy.rollout(StepModel(), SpacedZeroPolicy(), starts, buffer, terminate, 4, 0, np.random.default_rng(0))
    assert result.n_stored == 12 and result.metrics["mean_horizon"] == 3.0 and buffer.size() == 3
    obs, next_obs = buffer.observations[:, :, 2], buffer.next_observations[:, :, 2]
    # step 1: 0 -> 1; step 2: 1 -> 2 terminates and is stored with its terminal state (2), not the restart's (0)
    np.testing.assert_array_equal(obs[:2], [[0, 0, 0, 0], [1, 1, 1, 1]])
    np.testing.assert_array_equal(next_obs[:2], [[1, 1, 1, 1], [2, 2, 2, 2]])
    np.testing.assert_array_equal(buffer.dones[:2], [[0, 0, 0, 0], [1, 1, 1, 1]])
    # step 3 starts again from real states (step 0, an id of start_obs) and is not a terminal step
    np.testing.assert_array_equal(obs[2], [0, 0, 0, 0])
    np.testing.assert_array_equal(next_obs[2], [1, 1, 1, 1])
    assert set(buffer.observations[2, :, 0]) <= {0.0, 2.0, 4.0, 6.0} and not buffer.dones[2].any()
    np.testing.assert_array_equal(buffer.rewards, [[0] * 4, [1] * 4, [0] * 4])
    # an odd id runs into the horizon: stored as a timeout (done, but not terminal for the critic's target)
    odd = starts.copy()
    odd[:, 0] += 1
    buffer = strategy.make_model_buffer(3 * 4, OBS_SPACE, ACTION_SPACE, "cpu", 4)
    strategy.rollout(StepModel(), SpacedZeroPolicy(), odd, buffer, terminate, 4, 0, np.random.default_rng(0))
    np.testing.assert_array_equal(buffer.next_observations[:, :, 2], [[1] * 4, [2] * 4, [3] * 4])
    np.testing.assert_array_equal(buffer.dones, [[0] * 4, [0] * 4, [1] * 4])
    np.testing.assert_array_equal(buffer.timeouts, [[0] * 4, [0] * 4, [1] * 4])


def test_m2ac_stores_a_kept_terminal_transition_once_as_done() -> None:
    """The least uncertain rows (ids 0-4) end at step 0: kept there with done = True, never stepped again."""
    n_rows, horizon = 50, 4
    model = DisagreementModel(lambda ids, steps: 0.1 * np.where(steps % 2 == 0, ids, n_rows - ids))

    def termination_fn(obs, action, next_obs):
        return (obs[:, 0] < 5) & (obs[:, 2] == 0)

    result, buffer = _run(M2ACRollout(horizon=horizon, penalty_coef=1e-3), model, n_rows, termination_fn)
    ids, steps, _, dones = _stored(buffer)
    first = steps == 0
    assert sorted(ids[first]) == list(range(20))  # int(50 * 4 / 10) least uncertain at step 0
    np.testing.assert_array_equal(dones[first], ids[first] < 5)
    assert not dones[~first].any() and not np.isin(ids[~first], range(5)).any()
    assert sorted(ids[steps == 1]) == list(range(37, 50))  # int(45 * 3 / 10) of the 45 left, ranking reversed
    assert result.n_stored == len(ids)


def test_m2ac_keep_rates() -> None:
    assert keep_ratio(0, 1) == 0.5
    assert [keep_ratio(h, 4) for h in range(4)] == [0.4, 0.3, 0.2, 0.1]
    assert keep_count(50, 1, 4) == 15 and keep_count(7, 0, 1) == 3
    with pytest.raises(ValueError, match=re.escape("step must be in [0, 4), got 4")):
        keep_ratio(4, 4)


@pytest.mark.parametrize("terminate_from", [None, 40])
def test_m2ac_keeps_the_least_uncertain_share_and_penalises(terminate_from: int | None) -> None:
    n_rows, horizon = 50, 4
    # ids ranked by uncertainty; the ranking reverses every other step, so rows masked at step 0 must still be
    # propagated to be kept at step 1
    model = DisagreementModel(lambda ids, steps: 0.1 * np.where(steps % 2 == 0, ids, n_rows - ids))
    termination_fn = None
    if terminate_from is not None:  # rows with id >= terminate_from end at step 0 (that transition may be stored)

        def termination_fn(obs, action, next_obs):
            return (obs[:, 0] >= terminate_from) & (obs[:, 2] == 0)

    strategy = M2ACRollout(horizon=horizon, penalty_coef=1e-3)
    result, buffer = _run(strategy, model, n_rows, termination_fn)
    ids, steps, rewards, dones = _stored(buffer)
    alive = [n_rows] + [n_rows if terminate_from is None else terminate_from] * (horizon - 1)
    for h in range(horizon):
        n_keep = int(alive[h] * (horizon - h) / (2 * (horizon + 1)))
        ranked = np.arange(alive[h]) if h % 2 == 0 else np.arange(alive[h])[::-1]
        assert sorted(ids[steps == h]) == sorted(ranked[:n_keep])
        assert result.metrics[f"kept_fraction_{h + 1}"] == n_keep / n_rows
    assert result.n_stored == len(ids) and not dones.any()  # the terminating rows (ids >= 40) were never kept
    # reward r - alpha u with r = 1 and u = d^2 / 2
    d = 0.1 * np.where(steps % 2 == 0, ids, n_rows - ids)
    np.testing.assert_allclose(rewards, 1.0 - 1e-3 * d**2 / 2, rtol=1e-6)
    assert result.metrics["mean_horizon"] == len(ids) / n_rows
    assert result.metrics["reward_penalty"] == pytest.approx(np.mean(1e-3 * d**2 / 2), rel=1e-5)


def test_macura_stops_rows_at_their_first_uncertain_step() -> None:
    # u(id, step) = d^2 / 8; rows: 0 always certain, 1 uncertain at step 2 then certain again, 2 uncertain from
    # the start, 3 certain but terminating at step 1, 4 uncertain at step 0 only
    table = np.array(
        [
            [0.1, 0.1, 0.1, 0.1, 0.1, 0.1],
            [0.1, 0.1, 5.0, 0.1, 0.1, 0.1],
            [5.0, 5.0, 5.0, 5.0, 5.0, 5.0],
            [0.1, 0.1, 0.1, 0.1, 0.1, 0.1],
            [0.3, 0.01, 0.01, 0.01, 0.01, 0.01],
        ]
    )
    model = DisagreementModel(lambda ids, steps: np.sqrt(8 * table[ids, steps]))

    def termination_fn(obs, action, next_obs):
        return (obs[:, 0] == 3) & (obs[:, 2] == 1)

    # border = 2 x median(u_0) = 2 x 0.1: rows need u < 0.2
    strategy = MACURARollout(zeta=50, xi=2.0, max_horizon=4)
    result, buffer = _run(strategy, model, 5, termination_fn)
    ids, steps, _, dones = _stored(buffer)
    stored = sorted(zip(ids.tolist(), steps.tolist(), strict=True))
    assert stored == [(0, 0), (0, 1), (0, 2), (0, 3), (1, 0), (1, 1), (3, 0), (3, 1)]  # max horizon 4, no resuming
    np.testing.assert_array_equal(dones, (ids == 3) & (steps == 1))  # the terminal transition is stored, as done
    assert result.metrics["uncertainty_border"] == pytest.approx(0.2, rel=1e-5)
    assert result.metrics["uncertainty_threshold"] == pytest.approx(0.2, rel=1e-5)
    kept = [result.metrics[f"kept_fraction_{j}"] for j in range(1, 5)]
    assert kept == [3 / 5, 3 / 5, 1 / 5, 1 / 5] and result.metrics["mean_horizon"] == 8 / 5


def test_macura_threshold_is_the_running_mean_of_borders() -> None:
    # u_0 = [0.1, 0.1, 0.1, 0.3, 5.0] x scale; 90th percentile (linear) = 0.3 + 0.6 x 4.7 = 3.12 x scale
    strategy = MACURARollout(zeta=90, xi=0.5, max_horizon=2, border_history=2)
    u_0 = np.array([0.1, 0.1, 5.0, 0.1, 0.3])
    borders, thresholds = [], []
    for scale in (1.0, 2.0, 4.0):
        model = DisagreementModel(lambda ids, steps, scale=scale: np.sqrt(8 * scale * u_0[ids]))
        result, _ = _run(strategy, model, 5)
        borders.append(result.metrics["uncertainty_border"])
        thresholds.append(result.metrics["uncertainty_threshold"])
    np.testing.assert_allclose(borders, [1.56, 3.12, 6.24], rtol=1e-5)
    np.testing.assert_allclose(thresholds, [1.56, (1.56 + 3.12) / 2, (3.12 + 6.24) / 2], rtol=1e-5)


def test_strategy_arguments_are_validated() -> None:
    assert (MACURARollout(task="Hopper").zeta, MACURARollout(task="Hopper").xi) == (90.0, 30.0)
    assert MACURARollout(xi=1.0, task="Walker2d").zeta == 95.0
    assert MACURARollout(zeta=80, xi=1.5, task="Linear").xi == 1.5
    with pytest.raises(ValueError, match="no default .*Linear.*pass both zeta and xi"):
        MACURARollout(task="Linear")
    with pytest.raises(ValueError, match="zeta must be a number in"):
        MACURARollout(zeta=0, xi=1.0)
    with pytest.raises(ValueError, match="horizon must be an int"):
        M2ACRollout(horizon=2.5)
    with pytest.raises(ValueError, match=r"rollout_strategy must be one of \['mbpo', 'm2ac', 'macura'\]"):
        make_rollout_strategy("pets")
    with pytest.raises(ValueError, match="unknown rollout_kwargs .*'H'.*allowed: \\['horizon', 'penalty_coef'\\]"):
        make_rollout_strategy("m2ac", {"H": 10})
    with pytest.raises(ValueError, match="unknown rollout_kwargs"):
        check_keys({"rollout_kwargs": {"zeta": 90}}, "sac-m2ac", "test")
    assert isinstance(make_rollout_strategy("mbpo", rollout_schedule=(1, 2, 1, 3)), MBPORollout)
    one_member = SimpleNamespace(member_predictions=lambda obs, action, rng, proxy_samples: (np.zeros((1, len(obs), 4)),) * 2)
    with pytest.raises(ValueError, match=">= 2 elites"):
        _run(M2ACRollout(horizon=1), one_member, 4)


TINY = {
    **tiny_sac(),
    "model_train_freq": 100,
    "rollout_batch_size": 50,
    "epoch_length": 100,
    "world_model_kwargs": {"ensemble_size": 3, "n_elites": 2, "hidden_sizes": [16, 16], "weight_decays": [0.0, 0.0, 0.0]},
    "model_fit_kwargs": {"max_epochs": 2},
}
HOST_KWARGS = {"m2ac": {"horizon": 3}, "macura": {"zeta": 95, "xi": 2.0, "max_horizon": 3}}


@pytest.mark.parametrize("algo", ["sac-m2ac", "sac-dpc-m2ac", "sac-macura", "sac-dpc-macura"])
def test_new_hosts_train_save_and_reload(algo: str, tmp_path) -> None:
    th.set_num_threads(1)
    host = ALGOS[algo].rollout_strategy
    params = {**TINY, "rollout_kwargs": HOST_KWARGS[host]}
    if algo == "sac-dpc-m2ac":
        params["world_model_kwargs"] = {**TINY["world_model_kwargs"], "n_proxy_samples": 4}
    folder = train("Linear", algo, log_folder=tmp_path, preset="cpu", params=params, n_timesteps=300, eval_freq=300,
                   eval_episodes=1, device="cpu", tensorboard_log=str(tmp_path / "tb"))  # fmt: skip
    timing = json.loads((folder / "timing.json").read_text())
    assert timing["model_fits"] == 3
    if host == "m2ac":  # no termination on the analytic env: int(50 w_h) rows at h = 0, 1, 2 of every round
        assert timing["rollout_transitions"] == 3 * (18 + 12 + 6)
    events = EventAccumulator(str(tmp_path / "tb" / "ConfoundedLinear-v0" / f"{algo.upper()}_1")).Reload()
    tags = set(events.Tags()["scalars"])
    if host == "macura":  # rows stop at their first uncertain step: each round's stored rows are 50 x its mean horizon
        horizons = [event.value for event in events.Scalars("model/mean_horizon")]
        assert len(horizons) == 3 and all(0 < h <= 3 for h in horizons)
        assert timing["rollout_transitions"] == pytest.approx(50 * sum(horizons))
    expected = {"model/kept_fraction", "model/mean_horizon", "model/uncertainty_q50", "model/kept_fraction_3"}
    expected |= {"model/reward_penalty"} if host == "m2ac" else {"model/uncertainty_threshold", "model/uncertainty_border"}
    assert expected <= tags
    agent, config = load_run(folder, device="cpu")
    preset = load_hyperparams(config_path(algo, "cpu"), "ConfoundedLinear-v0", algo)["rollout_kwargs"]
    assert config["rollout_kwargs"] == {**preset, **HOST_KWARGS[host]}  # -params' keys on top of the preset's
    assert agent.rollout_strategy_name == host and agent.env_task == "Linear"
    strategy = agent.rollout_strategy
    if host == "m2ac":
        assert isinstance(strategy, M2ACRollout) and strategy.horizon == 3
    else:
        assert isinstance(strategy, MACURARollout) and (strategy.zeta, strategy.xi, strategy.max_horizon) == (95, 2.0, 3)
    saved = WorldModel.load(folder / WORLD_MODEL_FILE, device="cpu")
    obs = np.random.default_rng(0).normal(size=(8, 3)).astype(np.float32)
    actions = np.random.default_rng(1).uniform(-1, 1, (8, 2)).astype(np.float32)
    for a, b in zip(agent.world_model.predict(obs, actions), saved.predict(obs, actions), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
    assert (folder / "ConfoundedLinear-v0.zip").stat().st_size < 2_000_000
