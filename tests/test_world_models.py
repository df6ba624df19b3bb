import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch as th

from sb3_dpc.world_models import (
    AdjustedWorldModel,
    BridgeWorldModel,
    EnsembleLinear,
    EnsembleMLP,
    KNNProxySampler,
    MarginalProxySampler,
    NaiveWorldModel,
    Normalizer,
    Transitions,
    WorldModel,
    make_world_model,
)


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread() -> Iterator[None]:
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)


# B of s' = 0.9 s + B a + c ΣU 1 + noise
B_MATRIX = np.array([[0.5, -0.3], [0.2, 0.4], [-0.4, 0.1]])
# small ensembles: each fit of the learning tests takes a few seconds on one CPU core
PROXY_NOISE_TEST = 0.5
SMALL = {"ensemble_size": 3, "n_elites": 2, "hidden_sizes": (64, 64), "weight_decays": (2.5e-5, 5e-5, 1e-4), "seed": 0}
TINY = {"ensemble_size": 3, "n_elites": 2, "hidden_sizes": (16,), "weight_decays": (1e-5, 1e-5), "seed": 0}


def confounded_linear_data(
    n: int,
    kappa: float,
    seed: int = 0,
    state_confounding: float = 1.0,
    reward_confounding: float = 0.5,
    injective_w: bool = False,
    proxy_noise: float = 0.05,
) -> Transitions:
    """
    The seed's `paper` proxy structure on a linear-Gaussian system: U ~ N(0, I_2) hidden, Z = tanh(U) + noise,
    W = tanh(U) + 0.2 U^2 + noise (or the injective tanh(U) + 0.2 U), applied a = clip(a0 + κ(0.5 Z + 0.5 U)); the
    proxies' noise has std ``proxy_noise``.
    """
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((n, 3))
    confounder = rng.standard_normal((n, 2))
    proxy_z = np.tanh(confounder) + proxy_noise * rng.standard_normal((n, 2))
    outcome_proxy = 0.2 * confounder if injective_w else 0.2 * confounder**2
    proxy_w = np.tanh(confounder) + outcome_proxy + proxy_noise * rng.standard_normal((n, 2))
    agent_action = rng.uniform(-1.0, 1.0, (n, 2))
    action = np.clip(agent_action + kappa * (0.5 * proxy_z + 0.5 * confounder), -1.0, 1.0)
    shift = confounder.sum(1, keepdims=True)
    next_obs = 0.9 * obs + action @ B_MATRIX.T + state_confounding * shift + 0.05 * rng.standard_normal((n, 3))
    reward = -0.1 * (obs**2).sum(1) - 0.1 * (action**2).sum(1) + reward_confounding * shift[:, 0]
    return Transitions.from_arrays(obs, action, next_obs, reward, proxy_w, proxy_z)


def interventional_truth(obs: np.ndarray, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """E[s', r | s, do(a)]: E[ΣU] = 0 removes the confounder's terms."""
    return 0.9 * obs + action @ B_MATRIX.T, -0.1 * (obs**2).sum(1) - 0.1 * (action**2).sum(1)


def query_points(n: int = 500, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.standard_normal((n, 3)).astype(np.float32), rng.uniform(-1.0, 1.0, (n, 2)).astype(np.float32)


def interventional_errors(
    next_obs: np.ndarray, reward: np.ndarray, obs: np.ndarray, action: np.ndarray
) -> tuple[float, float]:
    true_obs, true_reward = interventional_truth(obs, action)
    return float(((next_obs - true_obs) ** 2).mean()), float(((reward - true_reward) ** 2).mean())


def action_slope_error(next_obs: np.ndarray, obs: np.ndarray, action: np.ndarray) -> float:
    """Largest error of the least-squares slopes of the predicted s' on a against B."""
    features = np.concatenate([obs, action, np.ones((len(obs), 1))], axis=1)
    coefficients = np.linalg.lstsq(features, next_obs, rcond=None)[0].T
    return float(np.abs(coefficients[:, 3:5] - B_MATRIX).max())


@pytest.fixture(scope="module")
def confounded_fits() -> tuple[Transitions, NaiveWorldModel, BridgeWorldModel]:
    data = confounded_linear_data(4000, kappa=1.0)
    naive = NaiveWorldModel(3, 2, max_epochs=200, **SMALL)
    naive.fit(data)
    bridge = BridgeWorldModel(3, 2, 2, 2, max_epochs=150, n_proxy_samples=64, **SMALL)
    bridge.fit(data)
    return data, naive, bridge


@pytest.fixture(scope="module")
def tiny_data() -> Transitions:
    return confounded_linear_data(600, kappa=1.0, seed=3)


def tiny_model(name: str, **kwargs: object) -> WorldModel:
    return make_world_model(name, 3, 2, 2, **{**TINY, "max_epochs": 2, **kwargs})


# ---------------------------------------------------------------------------------------------------------------
# layers
def test_ensemble_linear_equals_separate_linear_maps() -> None:
    layer = EnsembleLinear(4, 5, 3, generator=th.Generator().manual_seed(0))
    with th.no_grad():
        layer.bias.normal_()
    x = th.randn(4, 7, 5)
    out = layer(x)
    for member in range(4):
        th.testing.assert_close(out[member], x[member] @ layer.weight[member] + layer.bias[member])
    shared = th.randn(7, 5)
    th.testing.assert_close(layer(shared), th.stack([shared @ layer.weight[m] + layer.bias[m] for m in range(4)]))
    members = th.tensor([2, 0])
    th.testing.assert_close(layer(x[members], members), out[members])


def test_ensemble_mlp_weight_decay_and_shapes() -> None:
    mlp = EnsembleMLP(3, 4, 2, hidden_sizes=(8, 8), weight_decays=(0.1, 0.2, 0.3), generator=th.Generator().manual_seed(0))
    assert mlp(th.randn(10, 4)).shape == (3, 10, 2)
    expected = sum(0.5 * d * layer.weight.pow(2).sum() for d, layer in zip((0.1, 0.2, 0.3), mlp.layers, strict=True))
    th.testing.assert_close(mlp.weight_decay_loss(), expected)
    with pytest.raises(ValueError, match=r"one value per layer \(len\(hidden_sizes\) \+ 1 = 3\)"):
        EnsembleMLP(3, 4, 2, hidden_sizes=(8, 8), weight_decays=(0.1,))


def test_normalizer_standardises_and_floors_std() -> None:
    normalizer = Normalizer(2)
    x = th.stack([th.linspace(-3.0, 5.0, 50), th.full((50,), 2.0)], dim=1)
    normalizer.fit(x)
    z = normalizer(x)
    th.testing.assert_close(z[:, 0].mean(), th.tensor(0.0), atol=1e-6, rtol=0)
    th.testing.assert_close(z[:, 0].std(unbiased=False), th.tensor(1.0))
    assert normalizer.std[1].item() == pytest.approx(1e-6)
    th.testing.assert_close(normalizer.inverse(z), x)
    assert set(normalizer.state_dict()) == {"mean", "std"}
    with pytest.raises(ValueError, match=r"\(n >= 1, 2\)"):
        normalizer.fit(th.zeros(4, 3))


# ---------------------------------------------------------------------------------------------------------------
# transitions
def test_transitions_from_arrays_validates_and_indexes() -> None:
    rng = np.random.default_rng(0)
    data = Transitions.from_arrays(rng.random((5, 3)), rng.random((5, 2)), rng.random((5, 3)), rng.random((5, 1)))
    assert data.reward.shape == (5,) and data.proxy_w.shape == (5, 0) and data.terminated.dtype == np.bool_
    assert all(field.dtype == np.float32 for field in data[:6])
    joined = Transitions.concatenate([data, data.index(np.array([0, 2]))])
    assert joined.n_transitions == 7
    np.testing.assert_array_equal(joined.obs[5:], data.obs[[0, 2]])
    with pytest.raises(ValueError, match=r"next_obs must be \(n, 3\) with n = 5 rows"):
        Transitions.from_arrays(rng.random((5, 3)), rng.random((5, 2)), rng.random((5, 4)), rng.random(5))
    with pytest.raises(ValueError, match=r"reward must be \(n,\) with n = 5 rows"):
        Transitions.from_arrays(rng.random((5, 3)), rng.random((5, 2)), rng.random((5, 3)), rng.random(4))
    with pytest.raises(ValueError, match="NaN or inf"):
        Transitions.from_arrays(np.full((5, 3), np.nan), rng.random((5, 2)), rng.random((5, 3)), rng.random(5))
    with pytest.raises(ValueError, match="must be float32"):
        data._replace(obs=data.obs.astype(np.float64)).validate()


# ---------------------------------------------------------------------------------------------------------------
# learning on the confounded linear system
def test_bridge_beats_naive_under_confounding(confounded_fits: tuple[Transitions, NaiveWorldModel, BridgeWorldModel]) -> None:
    _, naive, bridge = confounded_fits
    obs, action = query_points()
    naive_obs_error, naive_reward_error = interventional_errors(*naive.predict(obs, action), obs, action)
    bridge_obs_error, bridge_reward_error = interventional_errors(*bridge.predict(obs, action), obs, action)
    # the naive model learns E[s'|s,a], biased by c E[ΣU | a], which grows with Σa (measured MSE ≈ 0.64); the
    # bridge (default warm start) removes most of it (measured ≈ 0.09; what remains is the bias from
    # W = tanh(U) + 0.2U² not being injective for U < -1.1, so no exact bridge exists, plus the Monte-Carlo error of
    # the w integral)
    assert naive_obs_error > 0.4
    assert bridge_obs_error < 0.5 * naive_obs_error
    assert bridge_obs_error < 0.2
    # reward: confounded by 0.5 ΣU (naive measured ≈ 0.17, bridge ≈ 0.03; ≈ 0.08 without the warm start)
    assert bridge_reward_error < 0.7 * naive_reward_error
    # the slopes of s' on a: naive off B by up to ≈ 1.06 (the reflex term), bridge measured ≈ 0.23
    assert action_slope_error(bridge.predict(obs, action)[0], obs, action) < 0.5 * action_slope_error(
        naive.predict(obs, action)[0], obs, action
    )


def test_bridge_recovers_the_closed_form_with_an_injective_proxy() -> None:
    # with W = tanh(U) + 0.2U (injective) an exact bridge h = 0.9s + Ba + g(w) exists
    data = confounded_linear_data(4000, kappa=1.0, injective_w=True)
    bridge = BridgeWorldModel(3, 2, 2, 2, max_epochs=150, n_proxy_samples=64, **SMALL)
    bridge.fit(data)
    obs, action = query_points()
    next_obs, reward = bridge.predict(obs, action)
    obs_error, reward_error = interventional_errors(next_obs, reward, obs, action)
    # measured ≈ 0.016 (of which ≈ 0.01 is the Monte-Carlo error of 2 elites x 64 w draws with Var ΣU = 2)
    # against ≈ 0.64 for the naive model; reward ≈ 0.005 (naive ≈ 0.17); slopes of s' on a within ≈ 0.035 of B
    # (naive ≈ 1.06); without the warm start ≈ 0.025 / 0.05 / 0.17
    assert obs_error < 0.08
    assert reward_error < 0.1
    assert action_slope_error(next_obs, obs, action) < 0.3


def test_models_agree_without_confounding() -> None:
    data = confounded_linear_data(4000, kappa=0.0)
    naive = NaiveWorldModel(3, 2, max_epochs=200, **SMALL)
    naive.fit(data)
    bridge = BridgeWorldModel(3, 2, 2, 2, max_epochs=150, n_proxy_samples=64, **SMALL)
    bridge.fit(data)
    obs, action = query_points()
    naive_prediction, bridge_prediction = naive.predict(obs, action), bridge.predict(obs, action)
    # κ = 0: E[s'|s,a] is the interventional mean, so both are unbiased; measured naive ≈ 0.006 / 0.03 (reward),
    # bridge ≈ 0.02 / 0.005 (0.02 / 0.07 without the warm start; the MMR fit is less efficient than least squares,
    # plus Monte-Carlo error); apart ≈ 0.025 / 0.03 (measured without the warm start)
    for prediction in (naive_prediction, bridge_prediction):
        obs_error, reward_error = interventional_errors(*prediction, obs, action)
        assert obs_error < 0.08 and reward_error < 0.12
    assert float(((naive_prediction[0] - bridge_prediction[0]) ** 2).mean()) < 0.08
    assert float(((naive_prediction[1] - bridge_prediction[1]) ** 2).mean()) < 0.12


def test_interventional_prediction_integrates_w_given_s_only(
    confounded_fits: tuple[Transitions, NaiveWorldModel, BridgeWorldModel],
) -> None:
    data, naive, bridge = confounded_fits
    obs, action = query_points()
    # average the same bridge over w drawn given (s, a): the W of the 25 training rows nearest in (s, a)
    train_sa = np.concatenate([data.obs, data.action], axis=1)
    mean, std = train_sa.mean(0), train_sa.std(0)
    queries = (np.concatenate([obs, action], axis=1) - mean) / std
    distances = ((queries[:, None] - (train_sa - mean) / std) ** 2).sum(-1)
    neighbours = np.argsort(distances, axis=1)[:, :25]
    next_obs, reward = bridge.bridge_prediction(
        np.repeat(obs, 25, axis=0), np.repeat(action, 25, axis=0), data.proxy_w[neighbours].reshape(-1, 2)
    )
    conditional_obs = next_obs.reshape(len(obs), 25, 3).mean(1)
    conditional_error = interventional_errors(conditional_obs, reward.reshape(len(obs), 25).mean(1), obs, action)[0]
    interventional_error = interventional_errors(*bridge.predict(obs, action), obs, action)[0]
    # measured: conditional ≈ 0.65 (the confounded answer, within ≈ 0.04 of the naive model), predict ≈ 0.09
    assert conditional_error > 3.0 * interventional_error
    assert float(((conditional_obs - naive.predict(obs, action)[0]) ** 2).mean()) < 0.2


def test_adjusted_integrates_w_given_s_only(
    confounded_fits: tuple[Transitions, NaiveWorldModel, BridgeWorldModel],
) -> None:
    """The backdoor-adjusted model averages E[s'|s,a,w] over p(w | s); over w drawn given (s, a) it would give the
    confounded answer back."""
    data, naive, _ = confounded_fits
    adjusted = AdjustedWorldModel(3, 2, 2, max_epochs=200, n_proxy_samples=64, **SMALL)
    adjusted.fit(data)
    obs, action = query_points()
    train_sa = np.concatenate([data.obs, data.action], axis=1)
    mean, std = train_sa.mean(0), train_sa.std(0)
    queries = (np.concatenate([obs, action], axis=1) - mean) / std
    neighbours = np.argsort(((queries[:, None] - (train_sa - mean) / std) ** 2).sum(-1), axis=1)[:, :25]
    next_obs, _ = adjusted.conditional_prediction(
        np.repeat(obs, 25, axis=0), np.repeat(action, 25, axis=0), data.proxy_w[neighbours].reshape(-1, 2)
    )
    conditional_obs = next_obs.reshape(len(obs), 25, 3).mean(1)
    conditional_error = interventional_errors(conditional_obs, np.zeros(len(obs)), obs, action)[0]
    adjusted_error = interventional_errors(*adjusted.predict(obs, action), obs, action)[0]
    naive_error = interventional_errors(*naive.predict(obs, action), obs, action)[0]
    # W = tanh U + 0.2 U^2 + N(0, 0.05^2) is nearly a function of U: the adjustment removes most of the bias
    assert adjusted_error < 0.5 * naive_error
    assert conditional_error > 3.0 * adjusted_error
    assert float(((conditional_obs - naive.predict(obs, action)[0]) ** 2).mean()) < 0.2


def test_bridge_beats_adjustment_when_the_proxies_are_noisy() -> None:
    """With noisy proxies, conditioning on W no longer blocks U (adjustment stays biased); the bridge still
    identifies the interventional mean."""
    data = confounded_linear_data(6000, kappa=1.0, proxy_noise=PROXY_NOISE_TEST)
    adjusted = AdjustedWorldModel(3, 2, 2, max_epochs=200, n_proxy_samples=64, **SMALL)
    adjusted.fit(data)
    bridge = BridgeWorldModel(3, 2, 2, 2, max_epochs=150, n_proxy_samples=64, **SMALL)
    bridge.fit(data)
    obs, action = query_points()
    adjusted_error = interventional_errors(*adjusted.predict(obs, action), obs, action)[0]
    bridge_error = interventional_errors(*bridge.predict(obs, action), obs, action)[0]
    # measured (proxy noise 0.5 on Z and W): adjusted ≈ 0.33, bridge ≈ 0.15 (0.17 without the warm start; naive
    # ≈ 0.64 at noise 0.05)
    assert bridge_error < 0.7 * adjusted_error


def test_bridge_warm_start_regresses_first_then_uses_the_moment_loss(
    tiny_data: Transitions, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import sb3_dpc.world_models.bridge as bridge_module

    calls = []
    original = bridge_module.mmr_loss
    monkeypatch.setattr(bridge_module, "mmr_loss", lambda *args, **kwargs: calls.append(1) or original(*args, **kwargs))
    model = tiny_model("bridge", warm_start_steps=4, batch_size=64)
    model.fit(tiny_data, max_gradient_steps=3)  # three regression steps
    assert model.gradient_steps_done == 3
    held_out_calls = len(calls)  # only the held-out U-statistic (before the fit and after its one epoch)
    assert held_out_calls == 2
    model.fit(tiny_data, max_gradient_steps=3)  # one more regression step, then two moment-loss steps
    assert model.gradient_steps_done == 6
    assert len(calls) == 2 * held_out_calls + 2
    model.save(tmp_path / "bridge.pt")
    assert WorldModel.load(tmp_path / "bridge.pt").gradient_steps_done == 6
    with pytest.raises(ValueError, match="warm_start_steps must be an integer >= 0"):
        tiny_model("bridge", warm_start_steps=-1)


def test_refit_warm_steps_regress_at_the_start_of_every_fit(tiny_data: Transitions, monkeypatch: pytest.MonkeyPatch) -> None:
    import sb3_dpc.world_models.bridge as bridge_module

    calls = []
    original = bridge_module.mmr_loss
    monkeypatch.setattr(bridge_module, "mmr_loss", lambda *args, **kwargs: calls.append(1) or original(*args, **kwargs))
    model = tiny_model("bridge", warm_start_steps=2, refit_warm_steps=1, batch_size=64)
    model.fit(tiny_data, max_gradient_steps=3)  # the first warm start (2 steps), then one moment-loss step
    assert len(calls) == 2 + 1  # the held-out U-statistic before and after the one epoch, and that step
    model.fit(tiny_data, max_gradient_steps=3)  # one regression step again, then two moment-loss steps
    assert len(calls) == 3 + 2 + 2
    with pytest.raises(ValueError, match="refit_warm_steps must be an integer >= 0"):
        tiny_model("bridge", refit_warm_steps=-1)


def _adam_steps(model: WorldModel) -> int:
    """The step count of Adam's state for the network's first parameter (0: no state)."""
    state = model.optimizer.state.get(next(model.network.parameters()), {})
    return int(state["step"]) if "step" in state else 0


def test_reset_optimizer_on_phase_change_restarts_adam_at_each_change_of_loss(tiny_data: Transitions, tmp_path: Path) -> None:
    kept, reset = (
        tiny_model("bridge", warm_start_steps=2, refit_warm_steps=1, batch_size=64, reset_optimizer_on_phase_change=flag)
        for flag in (False, True)
    )
    for model in (kept, reset):
        model.fit(tiny_data, max_gradient_steps=3)  # warm, warm, moment
    assert _adam_steps(kept) == 3
    assert _adam_steps(reset) == 1  # cleared before the moment-loss step
    reset.fit(tiny_data, max_gradient_steps=1)  # the refit's warm step: a change of loss again
    assert _adam_steps(reset) == 1
    reset.fit(tiny_data, max_gradient_steps=3)  # warm (no change: the last step was warm), then two moment steps
    assert _adam_steps(reset) == 2
    reset.save(tmp_path / "bridge.pt")  # the last step's phase is saved: a loaded model resets where this one would
    loaded = WorldModel.load(tmp_path / "bridge.pt")
    assert loaded._warm_phase is False and _adam_steps(loaded) == 2
    loaded.fit(tiny_data, max_gradient_steps=1)
    assert _adam_steps(loaded) == 1
    with pytest.raises(ValueError, match="reset_optimizer_on_phase_change must be True or False, got 1"):
        tiny_model("bridge", reset_optimizer_on_phase_change=1)


def test_moment_learning_rate_is_adams_step_size_in_the_moment_phase_only(tiny_data: Transitions, tmp_path: Path) -> None:
    def step_sizes(model: WorldModel) -> set[float]:
        return {group["lr"] for group in model.optimizer.param_groups}

    model = tiny_model("bridge", warm_start_steps=2, refit_warm_steps=1, batch_size=64, moment_learning_rate=1e-4)
    model.fit(tiny_data, max_gradient_steps=2)  # the warm start only
    assert step_sizes(model) == {model.learning_rate}
    model.fit(tiny_data, max_gradient_steps=1)  # the refit's warm step
    assert step_sizes(model) == {model.learning_rate}
    model.fit(tiny_data, max_gradient_steps=2)  # warm, then moment
    assert step_sizes(model) == {1e-4}
    model.save(tmp_path / "bridge.pt")
    loaded = WorldModel.load(tmp_path / "bridge.pt")
    assert loaded.moment_learning_rate == 1e-4 and step_sizes(loaded) == {1e-4}
    loaded.fit(tiny_data, max_gradient_steps=1)  # a refit's warm step goes back to learning_rate
    assert step_sizes(loaded) == {loaded.learning_rate}
    default = tiny_model("bridge", warm_start_steps=1, batch_size=64)
    default.fit(tiny_data, max_gradient_steps=2)
    assert step_sizes(default) == {default.learning_rate}
    with pytest.raises(ValueError, match="moment_learning_rate must be"):
        tiny_model("bridge", moment_learning_rate=0.0)


@pytest.mark.parametrize("warm_start_loss", ["mse", "nll"])
def test_moment_correction_fits_the_regression_then_a_linear_correction_by_the_moment_loss(
    tiny_data: Transitions, tmp_path: Path, warm_start_loss: str
) -> None:
    from sb3_dpc.world_models.bridge import CorrectedBridge
    from sb3_dpc.world_models.kernels import mmr_loss

    def fitted(**kwargs: object) -> WorldModel:
        model = tiny_model(
            "bridge", warm_start_loss=warm_start_loss, warm_start_steps=2, moment_correction="linear", batch_size=64, **kwargs
        )
        model.fit(tiny_data, max_epochs=3)
        return model

    model, regression_only = fitted(), fitted(moment_weight=0.0)
    assert isinstance(model.network, CorrectedBridge) and model._stage is None
    # the regression stage is the same in both (same seed, same split): g is equal, and only the full model has a δ
    for fitted_g, ablated_g in zip(
        model._regression_network.parameters(), regression_only._regression_network.parameters(), strict=True
    ):
        th.testing.assert_close(fitted_g, ablated_g)
    assert model.network.correction.weight.abs().sum() > 0
    assert not regression_only.network.correction.weight.any() and not regression_only.network.correction.bias.any()
    permutation = np.random.default_rng(0).permutation(tiny_data.n_transitions)
    train, holdout = model._prepare_fit(tiny_data, permutation[120:], permutation[:120])
    rows = th.as_tensor(np.random.default_rng(1).integers(0, 480, size=(model.ensemble_size, 64)))
    inputs, targets = train["inputs"][rows], train["targets"][rows]
    correction = model.network.correction
    th.testing.assert_close(model._mean(inputs), model._regression_mean(inputs) + correction(inputs))
    model._stage = "correction"  # a correction step: the MMR loss of y - g - δ, with gradient to δ only
    with th.no_grad():
        expected = mmr_loss(targets - model._mean(inputs), model._kernel(train["instruments"][rows]), "U")
    model.optimizer.zero_grad()
    loss, member_losses = model._training_loss(train, rows)
    th.testing.assert_close(member_losses, expected)
    loss.backward()
    assert correction.weight.grad.abs().sum() > 0
    assert all(param.grad is None for param in model._regression_network.parameters())
    with th.no_grad():
        th.testing.assert_close(
            model._holdout_loss(holdout), mmr_loss(model._holdout_residuals(holdout), holdout["kernels"], "U").mean(dim=1)
        )
        model._stage = "regression"  # g's squared error, with no gradient to δ
        regression_error = (
            holdout["targets"] - model._regression_mean(holdout["inputs"]).view(model.ensemble_size, *holdout["targets"].shape)
        ) ** 2
        th.testing.assert_close(model._holdout_loss(holdout), regression_error.sum(dim=3).mean(dim=(1, 2)))
    model.optimizer.zero_grad()
    loss, member_losses = model._training_loss(train, rows)  # after the warm start: g's squared error, whatever its loss
    th.testing.assert_close(member_losses, ((targets - model._regression_mean(inputs)) ** 2).sum(dim=2).mean(dim=1))
    loss.backward()
    assert correction.weight.grad is None
    model._stage = None
    model.save(tmp_path / "bridge.pt")
    loaded = WorldModel.load(tmp_path / "bridge.pt")
    obs, action = tiny_data.obs[:7], tiny_data.action[:7]
    for before, after in zip(model.predict(obs, action), loaded.predict(obs, action), strict=True):
        np.testing.assert_allclose(before, after)
    with pytest.raises(ValueError, match=r"moment_correction must be one of \(None, 'linear'\)"):
        tiny_model("bridge", moment_correction="mlp")
    with pytest.raises(ValueError, match="needs regression_weight=0 and refit_warm_steps=0"):
        tiny_model("bridge", moment_correction="linear", refit_warm_steps=5)


def test_closed_form_correction_minimises_the_training_statistic_and_keeps_the_held_out_best(
    tiny_data: Transitions, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from sb3_dpc.world_models import bridge as bridge_module
    from sb3_dpc.world_models.kernels import mmr_loss

    # one kernel block of all training rows, bandwidths on all of them, no ridge: the solution is the exact minimiser
    # of the training statistic (the default U-statistic) of y - g - δ over the training rows, whatever order the
    # solver drew
    monkeypatch.setattr(bridge_module, "MEDIAN_HEURISTIC_ROWS", 10_000)
    monkeypatch.setattr(bridge_module, "CORRECTION_RIDGES", (0.0,))
    model = tiny_model(
        "bridge", moment_correction="linear", correction_solver="closed_form", correction_kernel_rows=10_000, batch_size=64
    )
    start = model._generator.get_state()
    stats = model.fit(tiny_data, max_epochs=3)
    assert stats["gradient_steps"] == stats["regression_epochs"] * (480 // 64)  # the correction takes no gradient steps
    assert stats["corrected_members"] >= 1 and stats["correction_ridge"] == 0.0
    assert 0 < stats["correction_seconds"] < stats["fit_seconds"]
    model._generator.set_state(start)  # the fit's split
    train, holdout = model._prepare_fit(tiny_data, *model._split_rows(tiny_data.n_transitions))
    kernel = model._kernel(train["instruments"])
    correction = model.network.correction
    corrected = correction.weight.flatten(1).abs().sum(dim=1) > 0
    assert int(corrected.sum()) == stats["corrected_members"]

    def statistic_gradient() -> th.Tensor:
        correction.zero_grad()
        mmr_loss(train["targets"] - model._mean(train["inputs"]), kernel, "U").sum().backward()
        return th.cat([correction.weight.grad.flatten(1), correction.bias.grad.flatten(1)], dim=1).norm(dim=1)

    at_solution = statistic_gradient()

    def held_out_statistic() -> th.Tensor:  # the choice's criterion: the V-statistic, which cannot go negative
        return mmr_loss(model._holdout_residuals(holdout), holdout["kernels"], "V").mean(dim=1)

    with th.no_grad():
        solved = {"weight": correction.weight.clone(), "bias": correction.bias.clone()}
        held_out = held_out_statistic()
        correction.weight.zero_()
        correction.bias.zero_()
        uncorrected = held_out_statistic()
    at_zero = statistic_gradient()
    assert (at_solution[corrected] < 1e-3 * at_zero[corrected]).all()  # stationary: the quadratic's minimum
    assert (held_out[corrected] < uncorrected[corrected]).all()  # kept because it beat δ = 0 on held-out rows
    assert (held_out[~corrected] == uncorrected[~corrected]).all()
    assert stats["holdout_loss"] == pytest.approx(held_out[model.elites].mean().item(), rel=1e-5)
    with th.no_grad():
        correction.weight.copy_(solved["weight"])
        correction.bias.copy_(solved["bias"])
    model._stage = None
    model.save(tmp_path / "closed_form.pt")
    loaded = WorldModel.load(tmp_path / "closed_form.pt")
    assert loaded.correction_solver == "closed_form" and loaded.correction_kernel_rows == 10_000
    obs, action = tiny_data.obs[:7], tiny_data.action[:7]
    for before, after in zip(model.predict(obs, action), loaded.predict(obs, action), strict=True):
        np.testing.assert_allclose(before, after)


def test_closed_form_correction_with_blocks_ridges_and_bootstrap(tiny_data: Transitions) -> None:
    def fitted(**kwargs: object) -> WorldModel:
        model = tiny_model("bridge", moment_correction="linear", correction_solver="closed_form", batch_size=64, **kwargs)
        return model, model.fit(tiny_data, max_epochs=2)

    (blocks, stats), (whole, _) = fitted(correction_kernel_rows=100), fitted()
    assert stats["epochs"] == stats["regression_epochs"] == 2
    # the same g (same seed and split); four blocks of 120 rows instead of one of 480 give another δ
    th.testing.assert_close(blocks.network.base.layers[0].weight, whole.network.base.layers[0].weight)
    assert not th.allclose(blocks.network.correction.weight, whole.network.correction.weight)
    bootstrapped, _ = fitted(bootstrap=True)
    assert not th.allclose(bootstrapped.network.correction.weight, whole.network.correction.weight)
    with pytest.raises(ValueError, match=r"correction_solver must be one of \('gradient', 'closed_form'\)"):
        tiny_model("bridge", moment_correction="linear", correction_solver="exact")
    with pytest.raises(ValueError, match="correction_solver='closed_form' needs a moment_correction"):
        tiny_model("bridge", correction_solver="closed_form")
    with pytest.raises(ValueError, match="correction_kernel_rows must be"):
        tiny_model("bridge", moment_correction="linear", correction_solver="closed_form", correction_kernel_rows=1)


@pytest.mark.parametrize("warm_start_loss", ["mse", "nll"])
def test_warm_start_patience_lets_the_regression_stage_stop_inside_the_warm_start(
    tiny_data: Transitions, warm_start_loss: str
) -> None:
    def regression_epochs(**kwargs: object) -> tuple[WorldModel, dict[str, float]]:
        # no epoch counts as an improvement, so the stage stops as soon as patience counts (480 rows: 7 steps an epoch)
        model = tiny_model(
            "bridge",
            moment_correction="linear",
            correction_solver="closed_form",
            warm_start_loss=warm_start_loss,
            warm_start_steps=50,
            batch_size=64,
            patience=1,
            improvement_threshold=10.0,
            max_epochs=None,
            **kwargs,
        )
        return model, model.fit(tiny_data)

    paused_model, paused = regression_epochs()
    counted_model, counted = regression_epochs(warm_start_patience=True)
    assert paused["regression_epochs"] == 8  # patience counts from the end of the 8th epoch (56 >= 50 steps)
    assert counted["regression_epochs"] == 1 and counted["gradient_steps"] == 7
    assert counted_model.gradient_steps_done == 7  # the rest of the warm start is left to the next fit
    assert "corrected_members" in counted and "corrected_members" in paused  # the correction stage ran in both
    assert counted_model.warm_start_patience and not paused_model.warm_start_patience
    with pytest.raises(ValueError, match="warm_start_patience=True needs a moment_correction"):
        tiny_model("bridge", warm_start_patience=True)
    with pytest.raises(ValueError, match="warm_start_patience must be True or False, got 'yes'"):
        tiny_model("bridge", moment_correction="linear", warm_start_patience="yes")


def test_nll_warm_start_fits_a_variance_head_then_the_moment_loss_on_the_mean(tiny_data: Transitions) -> None:
    from sb3_dpc.world_models.kernels import mmr_loss
    from sb3_dpc.world_models.naive import GaussianEnsemble

    model = tiny_model("bridge", warm_start_steps=1, warm_start_loss="nll")
    assert isinstance(model.network, GaussianEnsemble)
    permutation = np.random.default_rng(0).permutation(tiny_data.n_transitions)
    train, _ = model._prepare_fit(tiny_data, permutation[120:], permutation[:120])
    rows = th.as_tensor(np.random.default_rng(1).integers(0, 480, size=(model.ensemble_size, 64)))
    with th.no_grad():
        mean, logvar = model.network(train["inputs"][rows])
        targets = train["targets"][rows]
        _, warm = model._training_loss(train, rows)  # the one warm-start step: the Gaussian NLL
        th.testing.assert_close(warm, (((mean - targets) ** 2) * th.exp(-logvar) + logvar).mean(dim=(1, 2)))
        kernel = model._kernel(train["instruments"][rows])
        _, moment = model._training_loss(train, rows)  # then the MMR loss of the mean head's residuals
        th.testing.assert_close(moment, mmr_loss(targets - mean, kernel, model.statistic))
    # the moment phase leaves the variance head alone: no gradient reaches its log-variance bounds
    model.optimizer.zero_grad()
    model._training_loss(train, rows)[0].backward()
    assert model.network.max_logvar.grad is None or not model.network.max_logvar.grad.any()
    assert model.network.mlp.layers[0].weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match=r"warm_start_loss must be one of \('mse', 'nll'\)"):
        tiny_model("bridge", warm_start_loss="mae")
    with pytest.raises(ValueError, match="needs warm_start_steps >= 1"):
        tiny_model("bridge", warm_start_loss="nll", warm_start_steps=0)


def test_regression_weight_adds_the_squared_error_to_the_moment_loss(tiny_data: Transitions) -> None:
    weight = 0.5
    plain, anchored = (tiny_model("bridge", warm_start_steps=0, regression_weight=w, seed=1) for w in (0.0, weight))
    permutation = np.random.default_rng(0).permutation(tiny_data.n_transitions)
    prepared = [model._prepare_fit(tiny_data, permutation[120:], permutation[:120]) for model in (plain, anchored)]
    rows = th.as_tensor(np.random.default_rng(1).integers(0, 480, size=(plain.ensemble_size, 64)))
    (train, holdout), (train_anchored, holdout_anchored) = prepared
    with th.no_grad():
        _, moment = plain._training_loss(train, rows)
        _, combined = anchored._training_loss(train_anchored, rows)
        residuals = train["targets"][rows] - plain.network(train["inputs"][rows])
        expected = moment + weight * (residuals**2).sum(dim=2).mean(dim=1)
        th.testing.assert_close(combined, expected)
        held_out = plain._holdout_residuals(holdout)
        expected = plain._holdout_loss(holdout) + weight * (held_out**2).sum(dim=3).mean(dim=(1, 2))
        th.testing.assert_close(anchored._holdout_loss(holdout_anchored), expected)
    assert not th.allclose(combined, moment)
    with pytest.raises(ValueError, match="regression_weight must be a finite number >= 0"):
        tiny_model("bridge", regression_weight=-0.1)


def test_moment_weight_zero_leaves_the_regression_only(tiny_data: Transitions) -> None:
    anchored, regression = (
        tiny_model("bridge", warm_start_steps=0, regression_weight=1.0, moment_weight=mu, seed=1) for mu in (1.0, 0.0)
    )
    permutation = np.random.default_rng(0).permutation(tiny_data.n_transitions)
    (train, holdout), (train_r, holdout_r) = (
        m._prepare_fit(tiny_data, permutation[120:], permutation[:120]) for m in (anchored, regression)
    )
    rows = th.as_tensor(np.random.default_rng(1).integers(0, 480, size=(anchored.ensemble_size, 64)))
    with th.no_grad():
        _, with_moment = anchored._training_loss(train, rows)
        _, squared_error = regression._training_loss(train_r, rows)
        residuals = train["targets"][rows] - anchored.network(train["inputs"][rows])
        th.testing.assert_close(squared_error, (residuals**2).sum(dim=2).mean(dim=1))
        assert not th.allclose(with_moment, squared_error)
        held_out = regression._holdout_residuals(holdout_r)
        th.testing.assert_close(regression._holdout_loss(holdout_r), (held_out**2).sum(dim=3).mean(dim=(1, 2)))
    with pytest.raises(ValueError, match="moment_weight=0 needs regression_weight > 0"):
        tiny_model("bridge", moment_weight=0.0)
    with pytest.raises(ValueError, match="moment_weight must be a finite number >= 0"):
        tiny_model("bridge", moment_weight=-1.0)


def test_proxy_samplers_draw_from_the_right_rows() -> None:
    obs = th.arange(100, dtype=th.float32)[:, None]
    proxy_w = obs * 10.0
    rng = np.random.default_rng(0)
    knn = KNNProxySampler(n_neighbors=3)
    knn.fit(obs, proxy_w, th.Generator().manual_seed(0))
    draws = knn.sample(th.tensor([[10.2], [80.0]]), 200, rng)
    assert draws.shape == (2, 200, 1)
    assert set(draws[0, :, 0].tolist()) == {90.0, 100.0, 110.0}
    assert set(draws[1, :, 0].tolist()) == {790.0, 800.0, 810.0}
    marginal = MarginalProxySampler(max_rows=50)
    marginal.fit(obs, proxy_w, th.Generator().manual_seed(0))
    assert marginal.tensors["proxy_w"].shape == (50, 1)
    kept = set(marginal.tensors["proxy_w"][:, 0].tolist())
    assert len(kept) == 50 and kept <= set(proxy_w[:, 0].tolist())  # 50 distinct rows of the data
    drawn = set(marginal.sample(th.zeros(1, 1), 500, rng)[0, :, 0].tolist())
    assert drawn <= kept and len(drawn) > 40  # from the kept rows only, whatever the state; 500 draws reach most
    with pytest.raises(RuntimeError, match="fit the world model first"):
        MarginalProxySampler().sample(th.zeros(1, 1), 2, rng)


# ---------------------------------------------------------------------------------------------------------------
# fit budgets
@pytest.mark.parametrize("name", ["naive", "dpc"])
def test_max_rows_is_the_same_work_whatever_the_minibatch(name: str, tiny_data: Transitions) -> None:
    """A rows budget gives each model ceil(rows / its minibatch) steps; with a step cap the tighter one wins."""
    model = tiny_model(name, max_epochs=None, patience=10**6, batch_size=64 if name == "naive" else 128)
    assert model.fit(tiny_data, max_rows=1000)["gradient_steps"] == -(-1000 // model.batch_size)
    assert model.fit(tiny_data, max_rows=1000, max_gradient_steps=2)["gradient_steps"] == 2
    with pytest.raises(ValueError, match="max_rows must be an integer >= 1 or None"):
        model.fit(tiny_data, max_rows=0)


# shared w draws
@pytest.mark.parametrize("name", ["dpc", "adjusted"])
@pytest.mark.parametrize("proxy_samples", [None, 1, 5])
def test_shared_draws_equal_a_per_member_loop(name: str, proxy_samples: int | None, tiny_data: Transitions) -> None:
    """Every elite integrates over the same K draws of w: the batched moments equal one member at a time on them."""
    model = tiny_model(name)
    model.fit(tiny_data)
    obs, action = query_points(6)
    mean, var = model.member_predictions(obs, action, np.random.default_rng(3), proxy_samples=proxy_samples)
    k = model.n_proxy_samples if proxy_samples is None else proxy_samples
    obs_t, action_t = th.as_tensor(obs), th.as_tensor(action)
    draws = model.proxy_w_sampler.sample(obs_t, k, np.random.default_rng(3))  # the same generator state
    assert mean.shape == (model.n_elites, 6, 4)
    for index, member in enumerate(model.elites.tolist()):
        rows = []
        for j in range(k):
            inputs = model.normalizers["inputs"](th.cat([obs_t, action_t, draws[:, j]], dim=1))
            with th.no_grad():
                out = model.network(inputs, th.tensor([member]))
            rows.append(model.normalizers["targets"].inverse(out[0] if name == "dpc" else out[0][0]))
        expected = th.stack(rows).mean(dim=0).numpy()
        expected[:, :3] += obs
        np.testing.assert_allclose(mean[index], expected, rtol=1e-5, atol=1e-5)
    if k == 1 and name == "dpc":  # one shared draw: the residual variance, the members' bridges at one w
        np.testing.assert_allclose(var, model.residual_var[model.elites, None, :].expand(-1, 6, -1).numpy())
    with pytest.raises(ValueError, match="proxy_samples must be >= 1"):
        model.member_predictions(obs, action, proxy_samples=0)


def test_bridge_sample_adds_the_elites_residual_noise(tiny_data: Transitions, tmp_path: Path) -> None:
    """With ``sample_residual_noise`` a sampled step is the plain one (same w and elite) plus sigma_k x N(0, 1)."""
    plain, noisy = tiny_model("dpc"), tiny_model("dpc", sample_residual_noise=True)
    plain.fit(tiny_data)
    noisy.fit(tiny_data)
    obs, action = query_points(50)
    # the same fit either way (the option acts on sampling only); members differ in their residual variance
    np.testing.assert_array_equal(plain.predict(obs, action)[0], noisy.predict(obs, action)[0])
    scales = 10.0 ** th.arange(noisy.ensemble_size, dtype=th.float32)[:, None]
    noisy.residual_var = scales * th.tensor([0.01, 0.04, 0.09, 0.16])
    rng = np.random.default_rng(5)
    noisy_obs, noisy_reward = noisy.sample(obs, action, rng)
    plain_obs, plain_reward = plain.sample(obs, action, np.random.default_rng(5))
    # the draws the step consumed, in order: w, the elite per row, then the noise
    replay = np.random.default_rng(5)
    noisy.proxy_w_sampler.sample(th.as_tensor(obs), 1, replay)
    members = noisy.elites[th.as_tensor(replay.integers(noisy.n_elites, size=50))].numpy()
    noise = replay.standard_normal((50, 4))
    expected = np.concatenate([plain_obs, plain_reward[:, None]], axis=1) + noisy.residual_var[members].sqrt().numpy() * noise
    np.testing.assert_allclose(np.concatenate([noisy_obs, noisy_reward[:, None]], axis=1), expected, rtol=1e-5, atol=1e-5)
    assert rng.standard_normal() == replay.standard_normal()  # nothing else was drawn
    noisy.save(tmp_path / "noisy.pt")
    assert WorldModel.load(tmp_path / "noisy.pt", device="cpu").sample_residual_noise is True
    with pytest.raises(ValueError, match="sample_residual_noise must be True or False"):
        tiny_model("dpc", sample_residual_noise="yes")


# interface
@pytest.mark.parametrize("name", ["naive", "dpc", "adjusted"])
def test_prediction_shapes_and_dtypes(name: str, tiny_data: Transitions) -> None:
    model = tiny_model(name)
    model.fit(tiny_data)
    obs, action = query_points(7)
    next_obs, reward = model.predict(obs, action)
    assert next_obs.shape == (7, 3) and reward.shape == (7,)
    assert next_obs.dtype == reward.dtype == np.float32
    single_obs, single_reward = model.predict(obs[0], action[0])
    assert single_obs.shape == (3,) and single_reward.shape == ()
    np.testing.assert_allclose(single_obs, next_obs[0], rtol=1e-5, atol=1e-5)
    sampled_obs, sampled_reward = model.sample(obs, action, np.random.default_rng(0))
    assert sampled_obs.shape == (7, 3) and sampled_reward.shape == (7,) and sampled_obs.dtype == np.float32
    assert model.sample(obs[0], action[0], np.random.default_rng(0))[0].shape == (3,)
    mean, var = model.member_predictions(obs, action)
    assert mean.shape == var.shape == (2, 7, 4) and (var > 0).all()
    np.testing.assert_allclose(mean.mean(0)[:, :3], next_obs, rtol=1e-6)
    np.testing.assert_allclose(mean.mean(0)[:, 3], reward, rtol=1e-6, atol=1e-7)
    assert model.member_predictions(obs[0], action[0])[0].shape == (2, 4)
    empty_obs, empty_reward = model.predict(np.zeros((0, 3)), np.zeros((0, 2)))
    assert empty_obs.shape == (0, 3) and empty_reward.shape == (0,)


def test_bridge_prediction_shapes(tiny_data: Transitions) -> None:
    model = tiny_model("bridge")
    model.fit(tiny_data)
    assert isinstance(model, BridgeWorldModel)
    obs, action = query_points(5)
    next_obs, reward = model.bridge_prediction(obs, action, np.zeros((5, 2)))
    assert next_obs.shape == (5, 3) and reward.shape == (5,)
    assert model.bridge_prediction(obs[0], action[0], np.zeros(2))[0].shape == (3,)
    with pytest.raises(ValueError, match=r"proxy_w must be \(5, 2\)"):
        model.bridge_prediction(obs, action, np.zeros((5, 3)))


@pytest.mark.parametrize("name", ["naive", "dpc"])
def test_bad_shapes_raise(name: str, tiny_data: Transitions) -> None:
    model = tiny_model(name)
    expected = r"obs \(3,\) and action \(2,\), or obs \(n, 3\) and action \(n, 2\)"
    with pytest.raises(ValueError, match=expected):
        model.predict(np.zeros((4, 4)), np.zeros((4, 2)))
    with pytest.raises(ValueError, match=expected):
        model.predict(np.zeros((4, 3)), np.zeros(2))
    with pytest.raises(ValueError, match=expected):
        model.predict(np.zeros((4, 3)), np.zeros((5, 2)))
    with pytest.raises(ValueError, match=expected):
        model.sample(np.zeros((1, 4, 3)), np.zeros((1, 4, 2)), np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"obs \(n, 3\) and action \(n, 2\)"):
        model.fit(tiny_data._replace(action=tiny_data.action[:, :1]))
    with pytest.raises(ValueError, match="at least 4 transitions"):
        model.fit(tiny_data.index(slice(0, 3)))


@pytest.mark.parametrize("kwargs", [{}, {"warm_start_loss": "nll", "moment_correction": "linear"}])
def test_additive_bridge_separates_the_action_from_the_proxy(kwargs: dict[str, object], tiny_data: Transitions) -> None:
    model = tiny_model("dpc", bridge_form="additive", **kwargs)
    model.fit(tiny_data)
    assert model.gradient_steps_done > 0
    obs, action = query_points(20)
    other_action = np.clip(action[::-1] + 0.3, -1.0, 1.0)
    proxy_w = tiny_data.proxy_w[:20]
    other_w = tiny_data.proxy_w[20:40]

    def action_effect(model: WorldModel, w: np.ndarray) -> np.ndarray:
        next_obs, reward = model.bridge_prediction(obs, action, w)
        other_next_obs, other_reward = model.bridge_prediction(obs, other_action, w)
        return np.c_[next_obs - other_next_obs, reward - other_reward]

    # h = f(s, a) + k(s, w): how h changes with the action does not depend on w
    np.testing.assert_allclose(action_effect(model, proxy_w), action_effect(model, other_w), atol=1e-5)
    joint = tiny_model("dpc", **kwargs)
    joint.fit(tiny_data)
    assert np.abs(action_effect(joint, proxy_w) - action_effect(joint, other_w)).max() > 1e-3
    with pytest.raises(ValueError, match=r"bridge_form must be one of \('joint', 'additive'\)"):
        tiny_model("dpc", bridge_form="sum")


def test_bridge_rejects_data_without_its_proxies(tiny_data: Transitions) -> None:
    with pytest.raises(ValueError, match=r"proxy_w \(n, 2\) and proxy_z \(n, 2\)"):
        tiny_model("bridge").fit(tiny_data._replace(proxy_z=tiny_data.proxy_z[:, :1]))


@pytest.mark.parametrize(
    ("name", "kwargs"),
    [
        ("naive", {}),
        ("dpc", {}),
        ("dpc", {"proxy_sampler": "knn", "statistic": "V"}),
        ("dpc", {"warm_start_loss": "nll", "warm_start_steps": 2}),
        ("dpc", {"bridge_form": "additive", "warm_start_loss": "nll", "moment_correction": "linear"}),
        ("adjusted", {"proxy_sampler": "knn"}),
    ],
)
def test_save_load_round_trip(name: str, kwargs: dict[str, object], tiny_data: Transitions, tmp_path: Path) -> None:
    model = tiny_model(name, **kwargs)
    model.fit(tiny_data)
    path = tmp_path / "sub" / "model.pt"
    model.save(path)
    assert [p.name for p in path.parent.iterdir()] == ["model.pt"]  # no temporary file left behind
    loaded = WorldModel.load(path, device="cpu")
    assert type(loaded) is type(model)
    obs, action = query_points(20)
    for original, restored in zip(model.predict(obs, action), loaded.predict(obs, action), strict=True):
        np.testing.assert_array_equal(original, restored)
    for original, restored in zip(
        model.sample(obs, action, np.random.default_rng(4)), loaded.sample(obs, action, np.random.default_rng(4)), strict=True
    ):
        np.testing.assert_array_equal(original, restored)
    np.testing.assert_array_equal(model.member_predictions(obs, action)[1], loaded.member_predictions(obs, action)[1])
    # the generator and optimiser are restored too: continuing the fit gives the same model
    model.fit(tiny_data)
    loaded.fit(tiny_data)
    np.testing.assert_array_equal(model.predict(obs, action)[0], loaded.predict(obs, action)[0])


def test_load_checks_the_saved_class(tiny_data: Transitions, tmp_path: Path) -> None:
    tiny_model("naive").save(tmp_path / "naive.pt")
    assert isinstance(NaiveWorldModel.load(tmp_path / "naive.pt"), NaiveWorldModel)
    with pytest.raises(ValueError, match="holds a NaiveWorldModel, not a BridgeWorldModel"):
        BridgeWorldModel.load(tmp_path / "naive.pt")


def test_a_state_saved_before_an_argument_existed_loads_with_its_default(tiny_data: Transitions) -> None:
    model = tiny_model("bridge")
    model.fit(tiny_data)
    state = model.state_dict()
    del state["kwargs"]["warm_start_loss"]  # as saved by the version before the argument was added
    restored = tiny_model("bridge")
    restored.load_state_dict(state)
    obs, action = query_points(10)
    np.testing.assert_array_equal(model.predict(obs, action)[0], restored.predict(obs, action)[0])
    with pytest.raises(ValueError, match="does not fit"):  # a saved argument that differs still refuses
        tiny_model("bridge", warm_start_steps=7).load_state_dict(state)
    with pytest.raises(ValueError, match="does not fit"):  # and so does a new argument set to a non-default
        tiny_model("bridge", warm_start_loss="nll").load_state_dict({**state, "network": {}})


@pytest.mark.parametrize("name", ["naive", "dpc", "adjusted"])
def test_seeded_fits_are_reproducible(name: str, tiny_data: Transitions) -> None:
    obs, action = query_points(20)
    first, second, other = tiny_model(name), tiny_model(name), tiny_model(name, seed=1)
    stats = [model.fit(tiny_data) for model in (first, second, other)]
    np.testing.assert_array_equal(first.predict(obs, action)[0], second.predict(obs, action)[0])
    assert {k: v for k, v in stats[0].items() if k != "fit_seconds"} == {
        k: v for k, v in stats[1].items() if k != "fit_seconds"
    }
    assert not np.array_equal(first.predict(obs, action)[0], other.predict(obs, action)[0])


@pytest.mark.parametrize("name", ["naive", "dpc"])
def test_refitting_continues_from_the_current_weights(name: str, tiny_data: Transitions) -> None:
    trained = tiny_model(name, hidden_sizes=(32,), max_epochs=40, batch_size=64)
    trained.fit(tiny_data)
    fresh = tiny_model(name, hidden_sizes=(32,), batch_size=64)
    # one gradient step: the reported training loss is that of the weights the fit started from
    continued_loss = trained.fit(tiny_data, max_gradient_steps=1)["train_loss"]
    fresh_loss = fresh.fit(tiny_data, max_gradient_steps=1)["train_loss"]
    assert continued_loss < fresh_loss - 0.5 * abs(fresh_loss)
    one_epoch = trained.fit(tiny_data, max_epochs=1)["gradient_steps"]
    stats = trained.fit(tiny_data, max_epochs=3)
    assert one_epoch >= 1 and stats["epochs"] == 3 and stats["gradient_steps"] == 3 * one_epoch


def test_fit_stops_early_and_reports(tiny_data: Transitions) -> None:
    model = tiny_model("naive", max_epochs=None, patience=2, improvement_threshold=0.5)
    stats = model.fit(tiny_data)
    # a 50 % relative improvement per epoch cannot last: patience stops the fit
    assert 2 <= stats["epochs"] < 20
    assert stats["n_train"] + stats["n_holdout"] == tiny_data.n_transitions and stats["n_holdout"] == 120
    assert {"train_loss", "holdout_loss", "fit_seconds", "epochs", "gradient_steps"} <= set(stats)
    assert sorted(model.elites.tolist()) == model.elites.tolist() and len(model.elites) == 2


def test_fit_reports_the_members_it_updated(tiny_data: Transitions) -> None:
    model = tiny_model("naive", max_epochs=30)
    assert model.fit(tiny_data)["updated_members"] == model.ensemble_size  # fresh weights: every member improves
    before = [param.detach().clone() for param in model.network.parameters()]
    model.improvement_threshold = 1.0  # a held-out MSE would have to turn negative to count
    assert model.fit(tiny_data)["updated_members"] == 0
    assert all(th.equal(old, new) for old, new in zip(before, model.network.parameters(), strict=True))


def test_make_world_model_and_constructor_errors() -> None:
    assert isinstance(make_world_model("naive", 3, 2, 2), NaiveWorldModel)
    bridge = make_world_model("bridge", 3, 2, (4, 1))
    assert isinstance(bridge, BridgeWorldModel) and (bridge.proxy_w_dim, bridge.proxy_z_dim) == (4, 1)
    adjusted = make_world_model("adjusted", 3, 2, (4, 1))
    assert isinstance(adjusted, AdjustedWorldModel) and adjusted.proxy_w_dim == 4
    with pytest.raises(ValueError, match="proxy_w_dim must be an integer >= 1"):
        make_world_model("adjusted", 3, 2, 0)
    with pytest.raises(ValueError, match="n_proxy_samples must be an integer >= 1"):
        AdjustedWorldModel(3, 2, 2, n_proxy_samples=0)
    with pytest.raises(ValueError, match=r"allowed: \['naive', 'dpc', 'bridge', 'adjusted'\]"):
        make_world_model("mbpo", 3, 2, 2)
    with pytest.raises(ValueError, match=r"n_elites must be an integer in \[1, 3\] \(at most ensemble_size\), got 4"):
        NaiveWorldModel(3, 2, ensemble_size=3, n_elites=4)
    with pytest.raises(ValueError, match=r"statistic must be one of \('U', 'V'\)"):
        BridgeWorldModel(3, 2, 2, 2, statistic="W")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"allowed: \['knn', 'marginal'\]"):
        BridgeWorldModel(3, 2, 2, 2, proxy_sampler="conditional")
    with pytest.raises(ValueError, match="proxy_z_dim must be an integer >= 1"):
        BridgeWorldModel(3, 2, 2, 0)
    with pytest.raises(ValueError, match=r"holdout_ratio must be a number in \(0, 1\)"):
        NaiveWorldModel(3, 2, holdout_ratio=0.0)


@pytest.mark.parametrize(
    ("name", "kwargs", "message"),
    [
        # sizes that are not integers are refused, not truncated or left to fail in fit / predict
        ("naive", {"n_elites": 2.5}, "n_elites must be an integer in [1, 7] (at most ensemble_size), got 2.5"),
        ("naive", {"batch_size": 100.5}, "batch_size must be an integer >= 1, got 100.5"),
        ("naive", {"patience": 2.5}, "patience must be an integer >= 1, got 2.5"),
        ("naive", {"max_epochs": 2.5}, "max_epochs must be an integer >= 1 or None, got 2.5"),
        ("naive", {"hidden_sizes": [64.7]}, "hidden_sizes must be a list of integers >= 1, got [64.7]"),
        # a scalar where a list belongs (``hidden_sizes: 64`` in a YAML file) is named, not a TypeError from iteration
        ("naive", {"hidden_sizes": 64}, "hidden_sizes must be a list of integers >= 1, got 64"),
        ("bridge", {"weight_decays": 1e-4}, "weight_decays must be a list of finite numbers >= 0, got 0.0001"),
        ("naive", {"weight_decays": [1e-4, float("inf")]}, "weight_decays must be a list of finite numbers >= 0"),
        ("naive", {"learning_rate": "1e-3"}, "learning_rate must be a finite number > 0.0, got '1e-3'"),
        ("naive", {"improvement_threshold": float("nan")}, "improvement_threshold must be a finite number >= 0.0"),
        ("naive", {"bootstrap": "no"}, "bootstrap must be True or False, got 'no'"),
        ("naive", {"seed": -1}, "seed must be an integer >= 0 or None, got -1"),
        ("bridge", {"n_proxy_samples": 2.5}, "n_proxy_samples must be an integer >= 1, got 2.5"),
        ("bridge", {"warm_start_steps": 10.5}, "warm_start_steps must be an integer >= 0, got 10.5"),
        ("bridge", {"bandwidth_multiplier": float("nan")}, "bandwidth_multiplier must be a finite number > 0.0"),
        ("bridge", {"regression_weight": float("inf")}, "regression_weight must be a finite number >= 0.0, got inf"),
        ("bridge", {"discrete_action": "yes"}, "discrete_action must be True or False, got 'yes'"),
        ("bridge", {"batch_size": 1}, "batch_size must be an integer >= 2 for a kernel loss"),
    ],
)
def test_constructor_refuses_values_of_the_wrong_type(name: str, kwargs: dict, message: str) -> None:
    build = NaiveWorldModel if name == "naive" else BridgeWorldModel
    proxies = () if name == "naive" else (2, 2)
    with pytest.raises(ValueError, match=re.escape(message)):
        build(3, 2, *proxies, **kwargs)


@pytest.mark.parametrize("override", [{"max_epochs": 0}, {"max_epochs": -3}, {"max_gradient_steps": 0}])
def test_fit_refuses_a_cap_that_trains_nothing(override: dict, tiny_data: Transitions) -> None:
    name = next(iter(override))
    with pytest.raises(ValueError, match=f"{name} must be an integer >= 1 or None, got {override[name]}"):
        tiny_model("naive").fit(tiny_data, **override)


def test_discrete_action_kernel_is_rbf_times_delta() -> None:
    model = BridgeWorldModel(2, 1, 1, 1, discrete_action=True, **TINY)
    gen = th.Generator().manual_seed(0)
    obs, proxy_z = th.randn(40, 2, generator=gen), th.randn(40, 1, generator=gen)
    action = (th.rand(40, 1, generator=gen) > 0.4).float()
    kernel = model._kernel(th.cat([obs, action, proxy_z], dim=1))
    same = action == action.T
    assert th.all(kernel[~same] == 0) and th.all(kernel[same] > 0)
    rbf = BridgeWorldModel(2, 1, 1, 1, **TINY)._kernel(th.cat([obs, th.zeros_like(action), proxy_z], dim=1))
    th.testing.assert_close(kernel, rbf * same)
