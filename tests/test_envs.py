import copy
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import sb3_dpc  # noqa: F401
from sb3_dpc.envs import (
    CONFOUNDING_STRUCTURES,
    LINEAR_ENV_ID,
    TASKS,
    ConfoundedLinearEnv,
    ConfoundedMujocoEnv,
    ConfoundingProcess,
    env_id_for,
)
from sb3_dpc.envs.scales import DEFAULT_STATE_CONFOUNDING, NATURAL_VELOCITY_SPREAD, natural_velocity_spread

CONFOUNDED = [s for s in CONFOUNDING_STRUCTURES if s != "none"]


#: the checkers' warnings that every MuJoCo task (and the analytic env) raises by design: gymnasium's own observation
#: spaces are unbounded, and InvertedPendulum's action range is gymnasium's [-3, 3]
EXPECTED_CHECKER_WARNINGS = (
    "A Box observation space maximum value is infinity",
    "A Box observation space minimum value is -infinity",
    "For Box action spaces, we recommend using a symmetric and normalized space",
)


def check_env_strictly(env: gym.Env) -> None:
    """Both env checkers with every other warning an error: gymnasium reports an observation outside its space, a wrong
    dtype or a NaN / inf reward only by a warning."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for message in EXPECTED_CHECKER_WARNINGS:
            warnings.filterwarnings("ignore", message=f".*{message}")
        gym_check_env(env.unwrapped, skip_render_check=True)
        sb3_check_env(env, warn=False)


def rollout(env: gym.Env, n_steps: int, seed: int) -> dict[str, np.ndarray]:
    """Uniform random agent actions; returns the stacked per-step arrays."""
    env.action_space.seed(seed)
    obs, info = env.reset(seed=seed)
    rows: dict[str, list] = {
        k: [] for k in ("obs", "action", "next_obs", "reward", "terminated", "proxy_w", "proxy_z", "applied")
    }
    rows["sim_state"] = []
    for _ in range(n_steps):
        action = env.action_space.sample()
        next_obs, reward, terminated, truncated, step_info = env.step(action)
        for key, value in (
            ("obs", obs),
            ("action", action),
            ("next_obs", next_obs),
            ("reward", reward),
            ("terminated", terminated),
            ("proxy_w", step_info["proxy_w"]),
            ("proxy_z", step_info["proxy_z"]),
            ("applied", step_info["applied_action"]),
            ("sim_state", info["sim_state"]),
        ):
            rows[key].append(value)
        obs, info = next_obs, step_info
        if terminated or truncated:
            obs, info = env.reset()
    return {k: np.array(v) for k, v in rows.items()}


@pytest.mark.parametrize("structure", CONFOUNDING_STRUCTURES)
@pytest.mark.parametrize("task", TASKS)
def test_check_env_every_task_and_structure(task: str, structure: str) -> None:
    env = gym.make(env_id_for(task), confounding=structure)
    check_env_strictly(env)
    obs, info = env.reset(seed=0)
    _, _, _, _, step_info = env.step(env.action_space.sample())
    # The confounder never leaves the env: only the documented keys are added to the base task's info.
    assert {"proxy_w", "proxy_z", "applied_action", "sim_state"} <= set(step_info)
    assert not any("confounder" in key or key == "u" for key in step_info)
    assert step_info["proxy_w"].dtype == np.float32 and step_info["proxy_w"].shape == env.action_space.shape


@pytest.mark.parametrize("structure", CONFOUNDING_STRUCTURES)
def test_check_env_linear(structure: str) -> None:
    env = gym.make(LINEAR_ENV_ID, confounding=structure)
    check_env_strictly(env)


def test_generic_id_matches_per_task_id() -> None:
    a = rollout(gym.make("ConfoundedMujoco-v0", task="Swimmer"), 20, seed=3)
    b = rollout(gym.make("ConfoundedSwimmer-v0"), 20, seed=3)
    np.testing.assert_array_equal(a["next_obs"], b["next_obs"])
    assert gym.make("sb3_dpc:ConfoundedMujoco-v0", task="Hopper").unwrapped.task == "Hopper"


@pytest.mark.parametrize("env_id", [env_id_for("Hopper"), env_id_for("Ant"), LINEAR_ENV_ID])
@pytest.mark.parametrize("structure", ["paper", "complex"])
def test_same_seed_same_trajectory(env_id: str, structure: str) -> None:
    a = rollout(gym.make(env_id, confounding=structure), 60, seed=7)
    b = rollout(gym.make(env_id, confounding=structure), 60, seed=7)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    c = rollout(gym.make(env_id, confounding=structure), 60, seed=8)
    assert not np.array_equal(a["proxy_w"], c["proxy_w"])


def test_confounder_and_reset_noise_come_from_different_streams() -> None:
    env = gym.make(env_id_for("Hopper")).unwrapped
    env.reset(seed=5)
    assert env.np_random_seed == 5 and env.base.np_random_seed not in (None, 5)  # U's stream is not the reset noise's
    seeds = set()
    for seed in range(3):
        env.reset(seed=seed)
        seeds.add(env.base.np_random_seed)
    env.reset(seed=1)
    assert len(seeds) == 3 and env.base.np_random_seed in seeds  # one derived seed per seed, the same every time


@pytest.mark.parametrize("env_id", [env_id_for("HalfCheetah"), LINEAR_ENV_ID])
def test_reflex_present_iff_kappa_positive(env_id: str) -> None:
    plain = rollout(gym.make(env_id, action_confounding=0.0), 400, seed=0)
    np.testing.assert_array_equal(plain["applied"], plain["action"].astype(np.float32))
    confounded = rollout(gym.make(env_id, action_confounding=1.0), 400, seed=0)
    deviation = confounded["applied"] - confounded["action"]
    assert np.abs(deviation).mean() > 0.1
    # The reflex 0.5 Z + 0.5 U moves with U, and so does W = tanh(U) + 0.2 U^2 + noise.
    corr = np.corrcoef(deviation[:, 0], confounded["proxy_w"][:, 0])[0, 1]
    assert corr > 0.3


@pytest.mark.parametrize("env_id", [env_id_for("HalfCheetah"), LINEAR_ENV_ID])
def test_independent_reflex_keeps_the_action_spread_and_cuts_its_tie_to_the_confounder(env_id: str) -> None:
    confounded = rollout(gym.make(env_id), 2000, seed=0)
    independent = rollout(gym.make(env_id, independent_reflex=True), 2000, seed=0)
    shared, own = (data["applied"] - data["action"] for data in (confounded, independent))
    # the same reflex term and clipping, so the executed actions spread alike ...
    np.testing.assert_allclose(own.std(axis=0), shared.std(axis=0), rtol=0.1)
    # ... but only the step's own reflex moves with its W (a proxy of the U that displaces the state)
    corr = [np.corrcoef(d[:, 0], data["proxy_w"][:, 0])[0, 1] for d, data in ((shared, confounded), (own, independent))]
    assert corr[0] > 0.3 and abs(corr[1]) < 0.1


def test_independent_reflex_data_regress_to_the_interventional_dynamics() -> None:
    """ConfoundedLinear-v0: s' = F s + G A + c sum(U) + noise. Least squares of s' on (s, A) recovers G from
    independent-reflex data; on confounded data the reflex's tie to U biases it."""
    errors = {}
    for independent in (False, True):
        env = gym.make(LINEAR_ENV_ID, independent_reflex=independent)
        data = rollout(env, 20_000, seed=3)
        design = np.column_stack([data["obs"], data["applied"], np.ones(len(data["obs"]))])
        coefficients = np.linalg.lstsq(design, data["next_obs"], rcond=None)[0]
        control = coefficients[env.unwrapped.state_dim : -1].T
        errors[independent] = np.abs(control - env.unwrapped.control_matrix).max()
    assert errors[False] > 0.3 and errors[True] < 0.05


def _displacement(env_id: str, kappa: float, n_steps: int, **kwargs: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    env = gym.make(env_id, action_confounding=kappa, reward_confounding=0.0, terminate_when_unhealthy=False, **kwargs)
    data = rollout(env, n_steps, seed=1)
    physics = np.array([env.unwrapped.physics_step(s, a) for s, a in zip(data["sim_state"], data["applied"], strict=True)])
    return data["applied"], data["next_obs"] - physics, data["next_obs"] - data["obs"]


def _slopes(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    design = np.column_stack([x, np.ones(len(x))])
    return np.linalg.lstsq(design, y, rcond=None)[0][:-1]


@pytest.mark.parametrize("effect", ["actuated_velocity", "velocity"])
def test_paper_confounding_is_real_and_removed_by_intervention(effect: str) -> None:
    """Hopper, paper structure, rho = 0: the displaced coordinates respond to U, which the reflex ties to the
    executed action; under kappa = 0 that tie is cut."""
    applied, displacement, change = _displacement(env_id_for("Hopper"), 1.0, 1500, state_effect=effect)
    applied0, displacement0, change0 = _displacement(env_id_for("Hopper"), 0.0, 1500, state_effect=effect)
    displaced = slice(8, 11) if effect == "actuated_velocity" else slice(5, 11)
    # shift = sum(U) and A ~ a + 0.5 Z + 0.5 U: the summed action predicts the displacement.
    corr = np.corrcoef(applied.sum(axis=1), displacement[:, displaced].sum(axis=1))[0, 1]
    corr0 = np.corrcoef(applied0.sum(axis=1), displacement0[:, displaced].sum(axis=1))[0, 1]
    assert corr > 0.4 and abs(corr0) < 0.1
    # The observed next-state change (what a naive model regresses) has a different action slope under kappa = 1,
    # by about the displacement's own slope on the action (up to the physics' response to the different actions).
    bias = _slopes(applied, change[:, displaced]) - _slopes(applied0, change0[:, displaced])
    own = _slopes(applied, displacement[:, displaced])
    assert np.abs(own).mean() > 0.05
    assert np.abs(bias - own).mean() < 0.35 * np.abs(own).mean() + 0.02


@pytest.mark.parametrize("task", ["HalfCheetah", "Swimmer", "Ant"])
def test_oracle_one_step_mean_matches_base_step(task: str) -> None:
    """Paper structure: E[shift] = 0, so the interventional 1-step mean is the base physics step."""
    env = gym.make(env_id_for(task), confounding="paper").unwrapped
    _, info = env.reset(seed=2)
    action = np.full(env.action_space.shape, 0.3)
    mean = env.interventional_mean(info["sim_state"], action, n_samples=400, seed=0)
    expected = env.physics_step(info["sim_state"], action)
    z = np.abs(mean.obs[0] - expected) / np.maximum(mean.obs_se[0], 1e-9)
    assert mean.obs_se[0].max() > 0  # the displacement is random
    assert np.quantile(z, 0.9) < 3.0 and z.max() < 5.0


@pytest.mark.parametrize("structure", CONFOUNDING_STRUCTURES)
def test_linear_oracle_matches_closed_form(structure: str) -> None:
    env = ConfoundedLinearEnv(confounding=structure, reward_confounding=0.3)
    _, info = env.reset(seed=0)
    actions = np.random.default_rng(0).uniform(-1, 1, (5, 2))
    mc = env.interventional_mean(info["sim_state"], actions, n_samples=3000, seed=1)
    obs, reward = env.analytic_interventional_mean(info["sim_state"][1:], actions)
    assert np.all(np.abs(mc.obs - obs) < 4.5 * mc.obs_se + 1e-9)
    assert np.all(np.abs(mc.reward - reward) < 4.5 * mc.reward_se + 1e-9)


def test_linear_closed_form_complex_has_nonzero_shift_mean() -> None:
    env = ConfoundedLinearEnv(confounding="complex")
    mean, var = env.shift_moments()
    u = np.random.default_rng(0).standard_normal((200_000, 2)) - 0.5
    psi = (u**4 / 40 + np.exp(-2.5 * u**2) + u / 6).sum(axis=1)
    assert mean == pytest.approx(psi.mean(), abs=0.01) and var == pytest.approx(psi.var(), rel=0.02)


@pytest.mark.parametrize("task", ["Hopper", "Ant", "InvertedDoublePendulum"])
def test_restoring_state_replays_bit_for_bit(task: str) -> None:
    env = (
        gym.make(env_id_for(task), terminate_when_unhealthy=False)
        if task != "InvertedDoublePendulum"
        else gym.make(env_id_for(task))
    )
    inner: ConfoundedMujocoEnv = env.unwrapped
    env.reset(seed=0)
    actions = np.random.default_rng(0).uniform(-1, 1, (30,) + env.action_space.shape)
    for a in actions[:10]:
        inner.step(a)
    saved_state, saved_rng = inner.get_sim_state(), copy.deepcopy(inner.np_random)
    first = [inner.step(a)[0] for a in actions[10:]]
    for a in actions[:5]:  # wander off
        inner.step(a)
    inner.set_sim_state(saved_state)
    inner.np_random = saved_rng
    second = [inner.step(a)[0] for a in actions[10:]]
    np.testing.assert_array_equal(np.array(first), np.array(second))


def test_oracle_leaves_env_untouched() -> None:
    env = gym.make(env_id_for("Hopper"))
    inner = env.unwrapped
    _, info = env.reset(seed=0)
    before, rng_before = inner.get_sim_state(), copy.deepcopy(inner.np_random.bit_generator.state)
    inner.interventional_mean(info["sim_state"], np.zeros((3, 3)), n_samples=5)
    np.testing.assert_array_equal(before, inner.get_sim_state())
    assert inner.np_random.bit_generator.state == rng_before


@pytest.mark.parametrize("task", ["Hopper", "Walker2d", "Ant", "InvertedPendulum", "InvertedDoublePendulum"])
def test_termination_fn_agrees_with_env(task: str) -> None:
    env = gym.make(env_id_for(task), action_confounding=1.0)
    data = rollout(env, 600, seed=0)
    predicted = env.unwrapped.termination_fn(data["obs"], data["applied"], data["next_obs"])
    assert predicted.shape == data["terminated"].shape
    np.testing.assert_array_equal(predicted, data["terminated"])
    assert data["terminated"].any()  # random actions do end episodes in these tasks


def test_termination_fn_disabled_and_never() -> None:
    env = gym.make(env_id_for("Hopper"), terminate_when_unhealthy=False)
    obs = np.zeros((4, 11))
    assert not env.unwrapped.termination_fn(obs, np.zeros((4, 3)), obs).any()
    for task, obs_dim, act_dim in (("HalfCheetah", 17, 6), ("Swimmer", 8, 2)):  # episodes end by time-out only
        done = gym.make(env_id_for(task)).unwrapped.termination_fn(np.zeros((2, obs_dim)), np.zeros((2, act_dim)),
                                                                   np.full((2, obs_dim), 1e6))  # fmt: skip
        assert done.shape == (2,) and not done.any()


@pytest.mark.parametrize("effect", ["velocity", "all"])
def test_state_effect_moves_the_documented_coordinates(effect: str) -> None:
    env = gym.make(env_id_for("HalfCheetah"), state_effect=effect, action_confounding=0.0).unwrapped
    _, info = env.reset(seed=0)
    action = np.zeros(6)
    next_obs, _, _, _, _ = env.step(action)
    footprint = next_obs - env.physics_step(info["sim_state"], action)
    positions, velocities = footprint[:8], footprint[8:]
    assert np.allclose(velocities, velocities[0]) and abs(velocities[0]) > 1e-6
    if effect == "velocity":
        np.testing.assert_allclose(positions, 0.0, atol=1e-12)
    else:
        np.testing.assert_allclose(positions, velocities[0])


@pytest.mark.parametrize(
    ("task", "actuated"), [("HalfCheetah", slice(11, 17)), ("Hopper", slice(8, 11)), ("Swimmer", slice(6, 8))]
)
@pytest.mark.parametrize("confounder_dim", [None, 5])  # 5: no task has 5 actions (a non-square reflex matrix)
def test_actuated_velocity_lands_on_the_actuated_joints(task: str, actuated: slice, confounder_dim: int | None) -> None:
    """c sigma_j [M U]_j on each actuated joint's velocity; positions and the root's velocities untouched."""
    env = gym.make(env_id_for(task), action_confounding=0.0, state_confounding=0.7, confounder_dim=confounder_dim).unwrapped
    assert env.state_effect == "actuated_velocity"
    spread = np.array(NATURAL_VELOCITY_SPREAD[task])
    _, info = env.reset(seed=0)
    for t in range(5):
        action = np.full(env.action_space.shape, 0.2)
        saved_rng = copy.deepcopy(env.np_random)
        draw = env.confounding.draw(saved_rng)  # the draw step() is about to make
        next_obs, _, _, _, step_info = env.step(action)
        footprint = next_obs - env.physics_step(info["sim_state"], action)
        expected = np.zeros_like(footprint)
        expected[actuated] = 0.7 * spread * (env.confounding.reflex_matrix @ draw.confounder)
        np.testing.assert_allclose(footprint, expected, atol=1e-9, err_msg=f"step {t}")
        info = step_info


def test_default_state_confounding_is_the_per_task_default() -> None:
    for task in TASKS:
        env = gym.make(env_id_for(task)).unwrapped
        assert env.confounding.state_confounding == DEFAULT_STATE_CONFOUNDING[task]
        assert len(NATURAL_VELOCITY_SPREAD[task]) == env.action_space.shape[0]
    assert gym.make(env_id_for("Hopper"), state_effect="velocity").unwrapped.confounding.state_confounding == 1.0


def test_shipped_natural_spread_matches_a_new_measurement() -> None:
    """The shipped unit of the channel is what benchmarks/natural_spread.py measures (1000 steps: within 15 %)."""
    for task in ("Hopper", "HalfCheetah"):
        np.testing.assert_allclose(
            natural_velocity_spread(task, n_steps=1000, seed=1), NATURAL_VELOCITY_SPREAD[task], rtol=0.15
        )


@pytest.mark.parametrize("structure", ["paper", "complex", "completeness_violation"])
def test_proxy_noise_scales_only_the_proxies_noise(structure: str) -> None:
    draws = {}
    for noise in (None, 0.0, 0.3):
        process = ConfoundingProcess(structure, action_dim=3, proxy_noise=noise)
        draws[noise] = [process.draw(np.random.default_rng(5)) for _ in range(1)][0]
    default_z, default_w = (0.08, 0.07) if structure == "complex" else (0.05, 0.05)
    base = draws[0.0]
    for draw in draws.values():
        np.testing.assert_array_equal(draw.confounder, base.confounder)  # the same U
    for key, default in (("proxy_z", default_z), ("proxy_w", default_w)):
        # each proxy's noise is proxy_noise (or the seed's default) times the same standard normal draw
        unit_noise = (getattr(draws[0.3], key) - getattr(base, key)) / 0.3
        assert np.abs(unit_noise).max() > 0.1
        np.testing.assert_allclose((getattr(draws[None], key) - getattr(base, key)) / default, unit_noise, rtol=1e-9)
    # the env passes it through, and the stronger noise makes W less informative about the reflex
    weak = rollout(gym.make(LINEAR_ENV_ID, proxy_noise=1.0), 2000, seed=0)
    strong = rollout(gym.make(LINEAR_ENV_ID), 2000, seed=0)

    def corr(data: dict[str, np.ndarray]) -> float:
        return np.corrcoef((data["applied"] - data["action"])[:, 0], data["proxy_w"][:, 0])[0, 1]

    assert corr(strong) > corr(weak) + 0.2


@pytest.mark.parametrize("proxy_noise", [-0.1, float("inf")])
def test_proxy_noise_is_validated(proxy_noise: float) -> None:
    with pytest.raises(ValueError, match="proxy_noise must be"):
        gym.make(env_id_for("Hopper"), proxy_noise=proxy_noise)
    with pytest.raises(ValueError, match="proxy_noise must be"):
        ConfoundedLinearEnv(proxy_noise=proxy_noise)


def test_confounder_dim_differs_from_action_dim() -> None:
    env = gym.make(env_id_for("Hopper"), confounder_dim=5).unwrapped
    np.testing.assert_allclose(np.linalg.norm(env.confounding.reflex_matrix, axis=1), 1.0)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.zeros(3))
    assert info["proxy_w"].shape == (5,) and info["proxy_z"].shape == (5,) and info["applied_action"].shape == (3,)
    same = gym.make(env_id_for("Hopper"), confounder_dim=5).unwrapped
    np.testing.assert_array_equal(env.confounding.reflex_matrix, same.confounding.reflex_matrix)


def test_completeness_violation_w_carries_no_information() -> None:
    data = rollout(gym.make(LINEAR_ENV_ID, confounding="completeness_violation"), 2000, seed=0)
    deviation = data["applied"] - data["action"]
    assert abs(np.corrcoef(deviation[:, 0], data["proxy_w"][:, 0])[0, 1]) < 0.1
    assert data["proxy_w"].mean() == pytest.approx(0.1, abs=0.01)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"task": "Humanoid"}, "task must be one of"),
        ({"confounding": "weird"}, "confounding must be one of"),
        ({"state_effect": "positions"}, "state_effect must be one of"),
        ({"action_confounding": -1.0}, "action_confounding must be"),
        ({"state_confounding": -0.1}, "state_confounding must be"),
        ({"reward_confounding": float("nan")}, "reward_confounding must be"),
        ({"confounder_dim": 0}, "confounder_dim must be"),
        ({"independent_reflex": "yes"}, "independent_reflex must be True or False, got 'yes'"),
        ({"not_a_kwarg": 1}, "unknown keyword argument"),
    ],
)
def test_invalid_kwargs_raise(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        ConfoundedMujocoEnv(**{"task": "Hopper", **kwargs})


def test_sim_state_from_another_task_is_rejected() -> None:
    cheetah = gym.make(env_id_for("HalfCheetah")).unwrapped
    walker = gym.make(env_id_for("Walker2d")).unwrapped
    _, info = walker.reset(seed=0)
    with pytest.raises(ValueError, match="does not belong to HalfCheetah"):
        cheetah.set_sim_state(info["sim_state"])
    with pytest.raises(ValueError, match="actions must have shape"):
        walker.interventional_mean(info["sim_state"], np.zeros((2, 2)))
    with pytest.raises(ValueError, match="does not belong"):
        ConfoundedLinearEnv().set_sim_state(info["sim_state"])


@pytest.mark.parametrize("env_id", [LINEAR_ENV_ID, env_id_for("Hopper")])
def test_demo_sees_the_confounding_and_its_absence(env_id: str, capsys) -> None:
    """corr(executed action, confounder displacement) is large under the reflex and vanishes at kappa = 0."""
    from sb3_dpc.envs import demo

    confounded, intervened = (demo.run_demo(env_id, 1000, 0, action_confounding=k) for k in (1.0, 0.0))
    assert confounded["corr_action_displacement"] > 0.5 and confounded["mean_reflex"] > 0.3
    assert abs(intervened["corr_action_displacement"]) < 0.1 and intervened["mean_reflex"] == 0.0
    assert confounded["episodes"] >= 1 and np.isfinite(confounded["mean_return"])
    assert demo.main(["--env", "Linear", "--n-steps", "200"]) == 0
    assert "outcome channel:" in capsys.readouterr().out


@pytest.mark.parametrize("structure", CONFOUNDED)
def test_proxies_and_reflex_follow_the_seed_equations(structure: str) -> None:
    """Z, W (as emitted), the reflex and the executed action recomputed from U and the noise draws by the seed's equations
    (H.2, eq. 26-28, H.4.2, H.4.3), on a du != da instance so the reflex matrix is not the identity."""
    process = ConfoundingProcess(structure, action_dim=3, confounder_dim=2, action_confounding=0.7, structure_seed=4)
    matrix = process.reflex_matrix
    assert matrix.shape == (3, 2) and np.allclose(np.linalg.norm(matrix, axis=1), 1.0)
    low, high = -np.ones(3), np.ones(3)
    action = np.array([0.2, -0.9, 0.5])
    for seed in range(5):
        draw, applied = process.confound(action, np.random.default_rng(seed), low, high)
        replay = np.random.default_rng(seed)  # the same words, in the order the process reads them
        u = replay.standard_normal(2)
        z_noise, w_noise = replay.standard_normal(2), replay.standard_normal(2)
        if structure == "complex":
            v = u - 0.5
            psi = v**4 / 40 + np.exp(-2.5 * v**2) + v / 6
            psi_w = u**4 / 55 + np.exp(-3 * u**2) + u / 5.5
            z = 1.4 * np.sin(process.omega * psi + process.phi) + 0.9 * np.cos((process.omega + 0.3) * u)
            z = z + 0.25 * psi**2 + 0.1 * u**3 + 0.08 * z_noise
            w = 0.55 * psi_w + 0.2 * psi_w**2 + 0.85 * np.sin(1.1 * u) + 0.6 * np.cos(0.9 * psi_w) + 0.07 * w_noise
        else:
            z = np.tanh(u) + 0.05 * z_noise
            w = 0.1 + 0.05 * w_noise if structure == "completeness_violation" else np.tanh(u) + 0.2 * u**2 + 0.05 * w_noise
        np.testing.assert_allclose(draw.confounder, u)
        np.testing.assert_allclose(draw.proxy_z, z, rtol=1e-12)
        expected_applied = np.clip(action + 0.7 * matrix @ (0.5 * z + 0.5 * u), low, high)
        np.testing.assert_allclose(applied, expected_applied, rtol=1e-12)
        if structure == "exclusion_violation":  # H.4.2: W carries 0.1 A_t, mapped back to du dims
            w = w + 0.1 * matrix.T @ expected_applied
        np.testing.assert_allclose(process.emitted_proxy_w(draw, applied), w, rtol=1e-12)
